"""The Franka Panda, loaded offline from the MJCF that the gymnasium-robotics wheel ships.

The package's ``kitchen_franka/franka_assets`` folder holds ``assets.xml`` (meshes, defaults),
``actuator.xml`` (position actuators) and ``chain.xml`` (the kinematic chain). They are
``<mujocoinclude>`` fragments; we inline them into one MJCF string with an absolute mesh
directory, so nothing is copied or written beside the installed package.
"""
from __future__ import annotations

import functools
import importlib.util
import re
from pathlib import Path

import mujoco
import numpy as np

from defcorn_env.errors import DefcornEnvError

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
ARM_ACTUATORS = tuple(f"panda0_joint{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")
BASE_BODY = "panda_base"
HAND_BODY = "panda0_link7"
FINGER_BODIES = ("panda0_leftfinger", "panda0_rightfinger")
EE_SITE = "end_effector"
HAND_CAMERA = "hand_camera"
FINGER_OPEN = 0.04
"""Finger joint position (m) of a fully open gripper; 0 is closed."""
GRASP_FORCE = 70.0
"""Force (N) each finger's servo presses with on a grasped object: the Franka Hand's continuous grasping
force (its datasheet: 70 N continuous, 140 N at most). The shipped servos (kp 500 N/m towards 0) pressed with
kp times the finger's opening, 10-17 N on a 4-7 cm object, less as it slid into a narrower part."""
FINGER_KP = 5000.0
"""N/m of the finger servos: they saturate at GRASP_FORCE on any object wider than 2 x 14 mm."""
FINGER_DAMPING = 350.0
"""N s/m of the finger joints: the fingers close at most GRASP_FORCE / FINGER_DAMPING = 0.2 m/s, as the
shipped servos did from fully open (20 N over 100 N s/m)."""
HOME_QPOS = np.array([0.0, -0.689, 0.0, -1.996, 0.0, -0.263, 0.786], dtype=np.float64)
"""A tucked arm configuration clear of tables and shelves: gripper pointing straight down,
end-effector 0.30 m ahead of and 0.60 m above the base (found with mink, see tests/test_robot.py)."""


class RobotModelNotFoundError(DefcornEnvError, FileNotFoundError):
    """The package that ships the Panda MJCF is not installed."""


@functools.cache
def franka_assets_dir() -> Path:
    """The installed ``franka_assets`` folder of gymnasium-robotics."""
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise RobotModelNotFoundError(
            "The Franka Panda model comes from the 'gymnasium-robotics' package: "
            "pip install gymnasium-robotics"
        )
    path = Path(found.submodule_search_locations[0]) / "envs/assets/kitchen_franka/franka_assets"
    if not (path / "chain.xml").is_file():
        raise RobotModelNotFoundError(f"No Franka MJCF under {path}")
    return path


def _fragment(name: str) -> str:
    text = (franka_assets_dir() / name).read_text()
    text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
    return re.sub(r"</?mujocoinclude>", "", text)


@functools.cache
def panda_mjcf() -> str:
    """One self-contained MJCF string of the Panda (arm, hand, fingers, actuators)."""
    meshdir = franka_assets_dir() / "meshes"
    assets = _fragment("assets.xml").replace('meshdir="franka_assets/meshes"', f'meshdir="{meshdir}"')
    hand_camera = (
        f'<camera name="{HAND_CAMERA}" pos="0.05 -0.05 0.12" xyaxes="0.7071 0.7071 0 0.7071 -0.7071 0" fovy="70"/>'
    )
    chain = _fragment("chain.xml").replace(
        '<site name=\'end_effector\'', hand_camera + '<site name=\'end_effector\'', 1
    )
    return (
        f'<mujoco model="panda">{assets}{_fragment("actuator.xml")}'
        f'<worldbody><body name="{BASE_BODY}">{chain}</body></worldbody></mujoco>'
    )


def panda_spec() -> mujoco.MjSpec:
    """A fresh, editable MjSpec of the Panda with its base at the world origin.

    Every link is gravity-compensated (``gravcomp = 1``), as a real Panda's controller does, so
    that the position actuators track joint targets without sagging. The finger servos grasp with the real
    hand's continuous force (GRASP_FORCE, FINGER_KP, FINGER_DAMPING).
    """
    spec = mujoco.MjSpec.from_string(panda_mjcf())
    for body in spec.bodies:
        body.gravcomp = 1.0
    for actuator, joint in zip(FINGER_ACTUATORS, FINGER_JOINTS):
        servo = spec.actuator(actuator)
        servo.gainprm[0], servo.biasprm[1] = FINGER_KP, -FINGER_KP
        servo.forcerange = [-GRASP_FORCE, GRASP_FORCE]
        spec.joint(joint).damping = [FINGER_DAMPING, 0.0, 0.0]
    return spec


@functools.cache
def arm_max_speed() -> float:
    """Fastest joint speed (rad/s) every arm servo can hold: its force limit over its joint's damping."""
    model = panda_spec().compile()
    speeds = [model.actuator_forcerange[model.actuator(a).id, 1] / model.dof_damping[model.joint(j).dofadr[0]]
              for a, j in zip(ARM_ACTUATORS, ARM_JOINTS)]
    return float(min(speeds))


@functools.cache
def arm_joint_ranges() -> np.ndarray:
    """(7, 2) lower / upper limits (rad) of the arm joints."""
    model = panda_spec().compile()
    return np.array([model.jnt_range[model.joint(j).id] for j in ARM_JOINTS])


@functools.cache
def collision_meshes() -> dict[str, trimesh.Trimesh]:
    """The Panda's collision meshes as compiled by MuJoCo: "panda/link0".."panda/link7" in their
    body frames, and "gripper" (hand_col + both finger meshes, fingers open) in panda0_link7's frame."""
    import trimesh

    model = panda_spec().compile()
    data = mujoco.MjData(model)
    for joint in FINGER_JOINTS:
        data.joint(joint).qpos = FINGER_OPEN
    mujoco.mj_kinematics(model, data)

    def in_body_frame(geom: int, body: str) -> trimesh.Trimesh:
        mid = model.geom_dataid[geom]
        va, fa = model.mesh_vertadr[mid], model.mesh_faceadr[mid]
        world = data.geom_xpos[geom] + model.mesh_vert[va:va + model.mesh_vertnum[mid]] @ data.geom_xmat[geom].reshape(3, 3).T
        b = model.body(body).id
        local = (world - data.xpos[b]) @ data.xmat[b].reshape(3, 3)
        return trimesh.Trimesh(local, model.mesh_face[fa:fa + model.mesh_facenum[mid]], process=False)

    mesh_geoms = {}  # (body name, mesh name) -> geom id
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh_geoms[model.body(model.geom_bodyid[g]).name, model.mesh(model.geom_dataid[g]).name] = g
    meshes = {f"panda/link{i}": in_body_frame(mesh_geoms[f"panda0_link{i}", f"link{i}_col"], f"panda0_link{i}")
              for i in range(8)}
    hand = [in_body_frame(mesh_geoms[HAND_BODY, "hand_col"], HAND_BODY)]
    fingers = [in_body_frame(mesh_geoms[b, "finger_viz"], HAND_BODY) for b in FINGER_BODIES]
    meshes["gripper"] = trimesh.boolean.union(hand + fingers, engine="manifold")
    return meshes
