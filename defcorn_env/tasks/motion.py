"""``defcorn/MotionPlan-v0``: move the Panda between two shelf compartments without touching anything.

A shelf scene (2-3 boards, objects on them) seen by fixed cameras. The start configuration puts
the gripper inside one compartment and the goal configuration inside another, both pointing into
the shelf, so a path has to leave one narrow opening and enter another. One action is a
joint-space path (K, 7); the env scores it on the TRUE geometry (MuJoCo collision of the robot at
``check_nodes`` equally spaced nodes of the polyline start -> path[0] -> ... -> path[-1]):
success = the path ends at the goal and no node touches the scene; also the nodes in collision,
the deepest penetration and the nodes in self-collision (reported, not part of success).
``objects=load_mesh_folder(folder)`` stands your own objects on the boards instead of the
library's (``num_objects`` of them, None: all, at most 7; each must fit under a board).
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from defcorn_env import conventions as C
from defcorn_env import robot
from defcorn_env.errors import InvalidActionError, InvalidSceneError
from defcorn_env.render import SceneRenderer
from defcorn_env.scenes import SceneModel, SceneSpec, build_scene, sample_scene
from defcorn_env.tasks.actions import validate_arm_path
from defcorn_env.objects import ObjectSpec, build_object
from defcorn_env.tasks.options import (
    check_images, check_int, check_object_list, check_objects, check_range, check_real, configure,
)
from defcorn_env.tasks.reach import Reacher, forward_rotation, robot_contacts
from defcorn_env.tasks.viewer import SceneViewerMixin

OBS_GOAL_QPOS = "goal_qpos"
OBS_BOXES = C.OBS_BOXES
MAX_BOXES = 8  # pedestal, up to 3 boards, roof, two walls, back
MAX_PATH = 512


@dataclass(frozen=True)
class MotionPlanConfig:
    """Settings of the motion-planning task (lengths in metres, angles in radians)."""

    num_objects: int | None = None  # 1-7 on the boards, or None to draw it
    num_views: int = 3  # fixed cameras, 2-5
    height: int = 128  # pixels, >= 16
    width: int = 128  # pixels, >= 16
    split: str = "test"  # novel shapes, as the paper evaluates
    check_nodes: int = 200
    goal_tolerance: float = 1e-2  # max |joint error| of the path's last waypoint
    clearance: float = 0.01  # start and goal keep this far from the scene
    insert_depth: tuple[float, float] = (0.03, 0.12)  # end-effector site beyond the shelf front
    max_problem_tries: int = 60
    # your own objects instead of the procedural library (as PickPlaceConfig.objects)
    objects: tuple[ObjectSpec, ...] | None = None

    def __post_init__(self):
        """Every option checked (InvalidSceneError naming it), so a bad one fails at ``gym.make``."""
        check_objects(self.num_objects, self.split)
        object.__setattr__(self, "objects", check_object_list(self.objects, self.num_objects))
        check_images(self.height, self.width, self.num_views)
        check_int("check_nodes", self.check_nodes, 2)
        check_int("max_problem_tries", self.max_problem_tries, 1)
        check_real("goal_tolerance", self.goal_tolerance)
        check_real("clearance", self.clearance, low_open=False)
        check_range("insert_depth", self.insert_depth)


def default_config() -> MotionPlanConfig:
    return MotionPlanConfig()


@dataclass(frozen=True)
class PathReport:
    """How a path fared against the true geometry."""

    success: bool
    reached_goal: bool
    nodes_in_collision: int
    max_penetration: float  # m
    self_collision_nodes: int

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def densify(path: np.ndarray, count: int) -> np.ndarray:
    """``count`` nodes (count, 7) equally spaced by joint-space arc length along the polyline ``path`` (K, 7)."""
    path = np.asarray(path, np.float64)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        return np.repeat(path[:1], count, axis=0)
    s = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(s, arc, path[:, j]) for j in range(path.shape[1])], axis=1)


def box_array(scene: SceneSpec) -> np.ndarray:
    """(MAX_BOXES, 6) centre and half-sizes of the scene's static boxes; unused rows are zero."""
    out = np.zeros((MAX_BOXES, 6), np.float32)
    if len(scene.boxes) > MAX_BOXES:
        raise InvalidSceneError(f"scene has {len(scene.boxes)} boxes, more than {MAX_BOXES}")
    for i, box in enumerate(scene.boxes):
        out[i] = (*box.pos, *box.half)
    return out


def compartments(scene: SceneSpec) -> list[tuple[float, float]]:
    """(bottom, top) heights of the free space above each shelf board (from the scene's boxes)."""
    boards = sorted((b for b in scene.boxes if b.name.startswith("shelf_board") or b.name == "shelf_roof"),
                    key=lambda b: b.pos[2])
    return [(lo.top, hi.pos[2] - hi.half[2]) for lo, hi in zip(boards[:-1], boards[1:])]


class MotionPlanEnv(SceneViewerMixin, gym.Env):
    """Collision-free motion planning for a Franka Panda between shelf compartments."""

    viewer_elevation = -20.0
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: MotionPlanConfig | None = None, render_mode: str | None = None, **overrides):
        self.config = configure(config or default_config(), overrides)
        for spec in self.config.objects or ():
            build_object(spec)  # a user mesh that cannot be read fails here (InvalidMeshError), not at reset
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        cfg = self.config
        arm_range = robot.arm_joint_ranges()
        lo, hi = arm_range[:, 0].astype(np.float32), arm_range[:, 1].astype(np.float32)
        self.observation_space = spaces.Dict({
            C.OBS_IMAGES: spaces.Box(0, 255, (cfg.num_views, cfg.height, cfg.width, 3), np.uint8),
            C.OBS_INTRINSICS: spaces.Box(-np.inf, np.inf, (cfg.num_views, 4), np.float32),
            C.OBS_EXTRINSICS: spaces.Box(-np.inf, np.inf, (cfg.num_views, 4, 4), np.float32),
            C.OBS_QPOS: spaces.Box(-np.inf, np.inf, (9,), np.float32),
            OBS_GOAL_QPOS: spaces.Box(lo, hi, dtype=np.float32),
            OBS_BOXES: spaces.Box(-np.inf, np.inf, (MAX_BOXES, 6), np.float32),
            C.OBS_ROBOT_BASE: spaces.Box(-np.inf, np.inf, (3,), np.float32),
        })
        self.action_space = spaces.Dict({"path": spaces.Box(np.tile(lo, (MAX_PATH, 1)), np.tile(hi, (MAX_PATH, 1)))})
        self._arm_range = arm_range
        self.scene: SceneSpec | None = None
        self._built: SceneModel | None = None
        self._renderer: SceneRenderer | None = None
        self._viewer_renderer: mujoco.Renderer | None = None

    @property
    def built(self) -> SceneModel:
        """The compiled scene of the current episode (ground truth: evaluation only)."""
        if self._built is None:
            raise RuntimeError("call reset() first")
        return self._built

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg = self.config
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
        for attempt in range(10):
            scene, _ = sample_scene(scene_seed + 7919 * attempt, "shelf", cfg.num_objects, cfg.num_views, cfg.split,
                                    objects=cfg.objects)
            self._load(scene)
            problem = self._sample_problem(np.random.default_rng([scene_seed, attempt, 2]))
            if problem is not None:
                break
        else:
            raise InvalidSceneError(f"no start/goal pair found for seed {scene_seed}")
        self.start, self.goal = problem
        self._set_arm(self.start)
        return self._observation(), self._info(None)

    def step(self, action):
        if self._built is None:
            raise RuntimeError("call reset() before step()")
        report = self.check_path(self._validate(action))
        self._set_arm(self.start)
        return self._observation(), float(report.success), True, False, self._info(report)

    def check_path(self, path: np.ndarray) -> PathReport:
        """Score a (K, 7) path from the start on the true geometry (``check_nodes`` nodes)."""
        nodes = densify(np.concatenate([self.start[None], path]), self.config.check_nodes)
        contacts = [robot_contacts(self._built, self.data, q) for q in nodes]
        hits = sum(c.scene for c in contacts)
        reached = bool(np.abs(path[-1] - self.goal).max() <= self.config.goal_tolerance)
        return PathReport(success=reached and hits == 0, reached_goal=reached, nodes_in_collision=int(hits),
                          max_penetration=max(c.penetration for c in contacts),
                          self_collision_nodes=int(sum(c.self_collision for c in contacts)))

    # ------------------------------------------------------------------ internals
    def _load(self, scene: SceneSpec) -> None:
        self.close()
        cfg = self.config
        self.scene = scene
        self._built = build_scene(scene, include_robot=True, render_size=(cfg.height, cfg.width))
        self.data = mujoco.MjData(self._built.model)
        self.data.qpos[self._built.finger_qpos] = robot.FINGER_OPEN
        self._set_arm(robot.HOME_QPOS)
        self._renderer = SceneRenderer(self._built.model, cfg.height, cfg.width, self._built.geom_instance)
        self._reacher = Reacher(scene.robot_base)

    def _set_arm(self, q: np.ndarray) -> None:
        self.data.qpos[self._built.arm_qpos] = q
        mujoco.mj_forward(self._built.model, self.data)

    def _sample_problem(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
        """Start and goal configurations in two different compartments, clear of everything."""
        cfg, scene = self.config, self.scene
        front = min(b.pos[0] - b.half[0] for b in scene.boxes if b.name.startswith("shelf_board"))
        half_w = min(b.half[1] for b in scene.boxes if b.name.startswith("shelf_board"))
        spaces_ = compartments(scene)
        found: dict[int, np.ndarray] = {}
        for _ in range(cfg.max_problem_tries):
            k = int(rng.integers(len(spaces_)))
            if k in found:
                continue
            bottom, top = spaces_[k]
            position = np.array([front + rng.uniform(*cfg.insert_depth), rng.uniform(-0.5, 0.5) * half_w,
                                 rng.uniform(bottom + 0.35 * (top - bottom), top - 0.35 * (top - bottom))])
            rotation = forward_rotation(rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.2, 0.2))
            q = self._reacher.solve(rotation, position, robot.HOME_QPOS)
            if q is None or robot_contacts(self._built, self.data, q, margin=cfg.clearance).scene:
                continue
            found[k] = q
            if len(found) == 2:
                a, b = found.values()
                return a, b
        return None

    def _validate(self, action) -> np.ndarray:
        if not isinstance(action, dict) or set(action) != {"path"}:
            raise InvalidActionError("action must be a dict with the key 'path' (K, 7)")
        return validate_arm_path(action["path"], self._arm_range, MAX_PATH)

    def _qpos(self) -> np.ndarray:
        qpos = self.data.qpos
        return np.concatenate([qpos[self._built.arm_qpos], qpos[self._built.finger_qpos]]).astype(np.float32)

    def _observation(self) -> dict:
        views = self._renderer.render(self.data, list(self._built.camera_names))
        return {
            C.OBS_IMAGES: views.rgb,
            C.OBS_INTRINSICS: views.intrinsics,
            C.OBS_EXTRINSICS: views.extrinsics,
            C.OBS_QPOS: self._qpos(),
            OBS_GOAL_QPOS: self.goal.astype(np.float32),
            OBS_BOXES: box_array(self.scene),
            C.OBS_ROBOT_BASE: np.asarray(self.scene.robot_base, np.float32),
        }

    def _info(self, report: PathReport | None) -> dict:
        positions, quats = self._built.object_poses(self.data)
        return {
            "success": bool(report.success) if report else False,
            "report": report.to_dict() if report else None,
            "start_qpos": self.start.astype(np.float32),
            "object_specs": [p.object.to_dict() for p in self.scene.objects],
            "object_poses": np.concatenate([positions, quats], axis=1).astype(np.float32),  # (K, 7)
            "scene": self.scene.to_dict(),
        }
