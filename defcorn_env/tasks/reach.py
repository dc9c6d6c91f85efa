"""Joint configurations for a Panda end-effector pose (mink), and true robot collisions in a scene.

Tasks use these to set up problems (start and goal configurations) and to score paths against
the true geometry; planners bring their own IK and collision models.
"""
from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from defcorn_env import robot
from defcorn_env.scenes import SceneModel


def forward_rotation(roll: float = 0.0) -> np.ndarray:
    """(3, 3) end-effector rotation with the gripper pointing along world +x, rolled about it by ``roll``."""
    base = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    c, s = np.cos(roll), np.sin(roll)
    return base @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Reacher:
    """Differential IK (mink, joint limits on) of the ``end_effector`` site of a Panda at ``base`` (3,)."""

    def __init__(self, base, dt: float = 0.05, max_iters: int = 300, tolerance: float = 1e-3):
        spec = robot.panda_spec()
        spec.body(robot.BASE_BODY).pos = tuple(float(v) for v in base)
        self.model = spec.compile()
        self.configuration = mink.Configuration(self.model)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.dt, self.max_iters, self.tolerance = dt, max_iters, tolerance

    def solve(self, rotation: np.ndarray, position: np.ndarray, q_init: np.ndarray) -> np.ndarray | None:
        """Arm joints (7,) placing the site at (rotation (3, 3), position (3,)), or None if not reached."""
        self.configuration.update(np.concatenate([q_init, [robot.FINGER_OPEN] * 2]))
        task = mink.FrameTask(robot.EE_SITE, "site", position_cost=1.0, orientation_cost=0.5)
        task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rotation), position))
        posture = mink.PostureTask(self.model, cost=1e-3)
        posture.set_target(self.configuration.q.copy())
        for _ in range(self.max_iters):
            velocity = mink.solve_ik(self.configuration, [task, posture], self.dt, "daqp", limits=self.limits)
            self.configuration.integrate_inplace(velocity, self.dt)
            if np.linalg.norm(task.compute_error(self.configuration)) < self.tolerance:
                return self.configuration.q[:7].copy()
        return None


@dataclass(frozen=True)
class RobotContacts:
    """True contacts of the robot at one configuration: with the scene, and between its own links."""

    scene: bool
    penetration: float  # m, deepest robot-scene overlap (0 when none)
    self_collision: bool


def robot_bodies(built: SceneModel) -> np.ndarray:
    """Body ids of the Panda's links and fingers in a compiled scene."""
    model = built.model
    names = [f"panda0_link{i}" for i in range(8)] + list(robot.FINGER_BODIES)
    return np.array([model.body(n).id for n in names])


def robot_contacts(built: SceneModel, data: mujoco.MjData, arm_qpos: np.ndarray, margin: float = 0.0) -> RobotContacts:
    """Set the arm to ``arm_qpos`` (7,) (fingers as they are, objects where they are) and collide.

    A contact counts when its distance is below ``-0`` (``margin`` > 0: below ``margin``, i.e. the
    robot must keep that clearance). ``data`` is left at the configuration.
    """
    model = built.model
    data.qpos[built.arm_qpos] = arm_qpos
    bodies = robot_bodies(built)
    geoms = np.flatnonzero(np.isin(model.geom_bodyid, bodies))
    saved = model.geom_margin[geoms].copy()
    model.geom_margin[geoms] = margin
    try:
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
    finally:
        model.geom_margin[geoms] = saved
    scene, depth, own = False, 0.0, False
    for c in data.contact[:data.ncon]:
        in1, in2 = model.geom_bodyid[c.geom1] in bodies, model.geom_bodyid[c.geom2] in bodies
        if not (in1 or in2) or c.dist >= margin:
            continue
        if in1 and in2:
            own = True
        else:
            scene = True
            depth = max(depth, -float(c.dist))
    return RobotContacts(scene=scene, penetration=depth, self_collision=own)
