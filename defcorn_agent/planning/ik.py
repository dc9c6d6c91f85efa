"""Inverse kinematics of the Panda with mink (differential IK on the MuJoCo model, joint limits on).

A target is a 4x4 world pose of a frame: the hand body ``panda0_link7`` (the frame grasps are
planned in) or the ``end_effector`` site. ``solve`` iterates mink's QP until the frame is within
tolerance, restarting from perturbed seeds when it stalls; a target it cannot reach raises
``IKError`` with the residual -- nothing is silently approximated. ``grasp_configurations`` and
``place_configurations`` chain the stages of a pick (pre-grasp, grasp, lift) or a place
(pre-place, place, retreat), each warm-started from the previous one. The envs move the joints linearly
between waypoints, which bends the hand's path between two poses 10 cm apart by 2-8 mm: the final
approach to a grasp and the descent to a place are therefore ``line_configurations``, IK solutions
at most ``step`` apart on the straight line.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import mink
import numpy as np

from defcorn_agent.planning.errors import IKError, PlanningInputError
from defcorn_env import robot

HAND_FRAME = (robot.HAND_BODY, "body")
SITE_FRAME = (robot.EE_SITE, "site")


@dataclass(frozen=True)
class IKConfig:
    """Solver settings (metres, radians)."""

    dt: float = 0.1
    max_iters: int = 200
    position_tolerance: float = 2e-3
    orientation_tolerance: float = 1e-2
    posture_cost: float = 1e-3  # pull towards the seed: short, natural joint motions
    damping: float = 1e-4
    restarts: int = 8  # extra tries from seeds perturbed by restart_noise (rad)
    restart_noise: float = 1.5
    seed: int = 0


def pose(rotation, position) -> np.ndarray:
    """(4, 4) from rotation (3, 3) and position (3,)."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, position
    return out


class PandaIK:
    """IK of ``frame`` (name, "body" | "site") of a Panda whose base stands at ``base_pos`` (3,)."""

    def __init__(self, base_pos=(0.0, 0.0, 0.0), config: IKConfig | None = None, frame: tuple[str, str] = HAND_FRAME):
        spec = robot.panda_spec()
        spec.body(robot.BASE_BODY).pos = tuple(float(v) for v in base_pos)
        self.model = spec.compile()
        self.base_pos = np.asarray(base_pos, np.float64)
        self.config = config or IKConfig()
        self.frame = frame
        self.configuration = mink.Configuration(self.model)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.joint_ranges = robot.arm_joint_ranges()

    def fk(self, q) -> np.ndarray:
        """(4, 4) world pose of the frame at arm joints q (7,)."""
        self.configuration.update(self._full(q))
        return self.configuration.get_transform_frame_to_world(*self.frame).as_matrix()

    def _full(self, q) -> np.ndarray:
        q = np.asarray(q, np.float64).reshape(-1)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise PlanningInputError(f"arm configuration must be 7 finite numbers, got {q}")
        return np.concatenate([q, [robot.FINGER_OPEN] * 2])

    def errors(self, target: np.ndarray) -> tuple[float, float]:
        """Position (m) and orientation (rad) error of the current solver state to ``target`` (4, 4)."""
        now = self.configuration.get_transform_frame_to_world(*self.frame).as_matrix()
        rel = now[:3, :3].T @ target[:3, :3]
        angle = float(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0)))
        return float(np.linalg.norm(now[:3, 3] - target[:3, 3])), angle

    def _attempt(self, target: np.ndarray, seed: np.ndarray,
                 orientation: bool = True) -> tuple[np.ndarray, float, float]:
        cfg = self.config
        self.configuration.update(self._full(seed))
        task = mink.FrameTask(*self.frame, position_cost=1.0, orientation_cost=1.0 if orientation else 0.0)
        task.set_target(mink.SE3.from_matrix(target))
        posture = mink.PostureTask(self.model, cost=cfg.posture_cost)
        posture.set_target(self._full(seed))
        for _ in range(cfg.max_iters):
            velocity = mink.solve_ik(self.configuration, [task, posture], cfg.dt, "daqp", damping=cfg.damping,
                                     limits=self.limits)
            self.configuration.integrate_inplace(velocity, cfg.dt)
            pos_err, rot_err = self.errors(target)
            rot_err = rot_err if orientation else 0.0
            if pos_err <= cfg.position_tolerance and rot_err <= cfg.orientation_tolerance:
                break
        return self.configuration.q[:7].copy(), pos_err, rot_err

    def solve(self, target, q_init, stage: str = "target", restarts: int | None = None,
              orientation: bool = True) -> np.ndarray:
        """Arm joints (7,) within the joint limits putting the frame at ``target`` (4, 4) (with ``orientation``
        False only at its position, any orientation).

        Raises IKError (naming ``stage``) when neither the seed ``q_init`` (7,) nor the ``restarts`` (default
        the config's) perturbed seeds reach it.
        """
        target = np.asarray(target, np.float64)
        if target.shape != (4, 4) or not np.all(np.isfinite(target)):
            raise PlanningInputError(f"{stage}: target must be a finite 4x4 pose")
        cfg = self.config
        lo, hi = self.joint_ranges[:, 0], self.joint_ranges[:, 1]
        seed = np.clip(np.asarray(q_init, np.float64), lo, hi)
        best = (np.inf, np.inf)
        restarts = cfg.restarts if restarts is None else restarts
        # The restarts' seeds depend on the problem alone, never on earlier calls: a plan is the same
        # whatever was planned before it.
        rng = np.random.default_rng([cfg.seed, zlib.crc32(target.tobytes() + seed.tobytes())])
        for attempt in range(restarts + 1):
            start = seed if attempt == 0 else np.clip(seed + rng.normal(0, cfg.restart_noise, 7), lo, hi)
            q, pos_err, rot_err = self._attempt(target, start, orientation)
            if pos_err <= cfg.position_tolerance and rot_err <= cfg.orientation_tolerance:
                if np.any(q < lo - 1e-6) or np.any(q > hi + 1e-6):
                    raise IKError(f"{stage}: solution leaves the joint limits")  # mink's limits forbid this
                return np.clip(q, lo, hi)
            best = min(best, (pos_err, rot_err))
        raise IKError(f"{stage}: unreachable, best residual {best[0] * 1000:.1f} mm / {np.degrees(best[1]):.1f} deg "
                      f"after {restarts + 1} tries")


def _shift(target: np.ndarray, offset) -> np.ndarray:
    out = target.copy()
    out[:3, 3] += offset
    return out


def line_configurations(ik: PandaIK, start_pose, end_pose, q_start, step: float = 0.02, stage: str = "line",
                        restarts: int | None = None) -> np.ndarray:
    """Configurations (n, 7) that move the frame from ``start_pose`` to ``end_pose`` (4, 4) on the straight line
    (the position interpolated, ``end_pose``'s orientation held), at most ``step`` m apart, each solved from the
    one before (``q_start`` (7,) at ``start_pose``); the last reaches ``end_pose``. IKError names ``stage``."""
    start, end = np.asarray(start_pose, np.float64), np.asarray(end_pose, np.float64)
    n = max(1, int(np.ceil(np.linalg.norm(end[:3, 3] - start[:3, 3]) / step - 1e-9)))
    path, q = [], q_start
    for t in np.arange(1, n + 1) / n:
        target = end.copy()
        target[:3, 3] = (1 - t) * start[:3, 3] + t * end[:3, 3]
        q = ik.solve(target, q, stage, restarts)
        path.append(q)
    return np.stack(path)


LIFT_PULLS = (0.1, 0.2)  # m: how far towards the base a lift out of reach straight up is moved, in turn
LIFT_RAISE = 0.10  # m: a moved lift first rises this much straight up


def lift_configurations(ik: PandaIK, grasp_pose, q_grasp, lift: float, restarts: int | None = None) -> np.ndarray:
    """Configurations (n, 7) that raise the hand ``lift`` m from ``grasp_pose`` (4, 4), solved from ``q_grasp`` (7,).

    Straight up in the grasp's orientation, else at that position alone (the held object may turn, the fingers
    keep it), else -- a tilted or far grasp lifted 55 cm is often out of the Panda's reach -- pulled
    ``LIFT_PULLS`` towards the base, position only, after a first ``LIFT_RAISE`` m straight up (a lift counts
    the rise). One row for a straight lift, two for a pulled one; the last is the lift. IKError names "lift".
    """
    grasp_pose = np.asarray(grasp_pose, np.float64)
    up = _shift(grasp_pose, (0, 0, lift))
    for orientation in (True, False):
        try:
            return ik.solve(up, q_grasp, "lift", restarts, orientation=orientation)[None]
        except IKError as exc:
            error = exc
    inward = (ik.base_pos - grasp_pose[:3, 3]) * [1.0, 1.0, 0.0]
    if lift <= LIFT_RAISE or np.linalg.norm(inward) < 1e-6:
        raise error
    inward /= np.linalg.norm(inward)
    q_raise = ik.solve(_shift(grasp_pose, (0, 0, LIFT_RAISE)), q_grasp, "lift", restarts, orientation=False)
    for pull in LIFT_PULLS:
        try:
            return np.stack([q_raise, ik.solve(_shift(up, pull * inward), q_raise, "lift", restarts,
                                               orientation=False)])
        except IKError as exc:
            error = exc
    raise error


def grasp_configurations(ik: PandaIK, grasp_pose, q_start, approach: float = 0.10, lift: float = 0.10,
                         restarts: int | None = None, step: float = 0.02) -> dict:
    """Pre-grasp (backed off ``approach`` m along the gripper's -z), approach, grasp, lift (``lift`` m up in the world).

    Returns {"pregrasp", "grasp", "lift"} -> (7,), "approach" -> (n, 7), the straight line pre-grasp -> grasp
    in ``step`` m steps (its last row is "grasp"), and "lift_path" -> (m, 7), the waypoints of the lift
    (:func:`lift_configurations`; its last row is "lift"); raises IKError naming the first unreachable stage.
    ``restarts``: of each stage's solve (default the IK config's).
    """
    grasp_pose = np.asarray(grasp_pose, np.float64)
    pre = _shift(grasp_pose, -approach * grasp_pose[:3, 2])
    q_pre = ik.solve(pre, q_start, "pregrasp", restarts)
    line = line_configurations(ik, pre, grasp_pose, q_pre, step, "grasp", restarts)
    lifting = lift_configurations(ik, grasp_pose, line[-1], lift, restarts)
    return {"pregrasp": q_pre, "approach": line, "grasp": line[-1], "lift": lifting[-1], "lift_path": lifting}


def place_configurations(ik: PandaIK, place_pose, q_start, approach: float = 0.10, restarts: int | None = None,
                         step: float = 0.02) -> dict:
    """Pre-place (``approach`` m above), descent, place, retreat (backed off along the gripper's -z).

    Returns {"preplace", "place", "retreat"} -> (7,) and "descent" -> (n, 7), the straight line pre-place -> place
    in ``step`` m steps (its last row is "place").
    """
    place_pose = np.asarray(place_pose, np.float64)
    above = _shift(place_pose, (0, 0, approach))
    q_pre = ik.solve(above, q_start, "preplace", restarts)
    line = line_configurations(ik, above, place_pose, q_pre, step, "place", restarts)
    retreat = _shift(place_pose, -approach * place_pose[:3, 2])
    return {"preplace": q_pre, "descent": line, "place": line[-1],
            "retreat": ik.solve(retreat, line[-1], "retreat", restarts)}
