"""``defcorn/PickPlace-v0``: carry out a language pick-and-place command seen through 2-5 cameras.

One action is a joint-space path for the 7 arm joints followed by a gripper command; an episode
is a few such actions (e.g. reach + close, then carry + open). The observation carries only what
a robot would have: images, camera parameters, the command, joint positions, and what a robot's
setup is calibrated to know -- where its base stands and the static furniture's boxes (as in
Grasp-v0 and MotionPlan-v0; the objects are not given). Ground truth is in ``info`` for evaluation
and data generation. ``reset(options={"command": Command})`` replaces the sampled command.

``gym.make("defcorn/PickPlace-v0", objects=load_mesh_folder("my_meshes/"))`` runs the task on your
own objects (ObjectAssets or ObjectSpecs) instead of the procedural library: each episode's scene
holds ``num_objects`` of them (None: all, at most 7), placed at random and settled, and the commands
name them as ``info["phrases"]`` does, by their file stems ("milk_carton.obj": "the milk carton").
"""
from __future__ import annotations

import string
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from defcorn_env import conventions as C
from defcorn_env import robot
from defcorn_env.errors import InvalidActionError, InvalidSceneError
from defcorn_env.render import RenderedViews, SceneRenderer
from defcorn_env.scenes import SceneModel, SceneSpec, build_scene, sample_scene
from defcorn_env.tasks.actions import GRIPPER_SPACE, validate_arm_path, validate_gripper
from defcorn_env.tasks.commands import TEMPLATES, Command, sample_command
from defcorn_env.tasks.motion import MAX_BOXES, box_array
from defcorn_env.objects import ObjectSpec, build_object
from defcorn_env.tasks.options import (
    check_choice, check_flag, check_images, check_int, check_object_list, check_objects, check_real,
    check_scene_kind, configure,
)
from defcorn_env.tasks.predicates import Placement, feasible_relations, fetch_succeeded, relation_holds
from defcorn_env.tasks.viewer import SceneViewerMixin

FORWARD = np.array([1.0, 0.0])  # the robot base faces world +x
COMMAND_CHARSET = string.ascii_letters + string.digits + " .,'-!?"
MAX_COMMAND_LENGTH = 256
PLACE_HEADROOM = 0.06  # m of free height a carried object needs above itself on a shelf board


@dataclass(frozen=True)
class PickPlaceConfig:
    """Settings of the pick-and-place task (data, not code)."""

    scene_kind: str | None = None  # "table", "shelf", or None for either
    num_objects: int | None = None  # 1-7, or None to draw it
    num_views: int = 3  # fixed cameras, 2-5
    hand_camera: bool = False  # append the hand camera as the last view
    height: int = 128  # pixels, >= 16
    width: int = 128  # pixels, >= 16
    split: str = "train"  # object shapes: "train" or "test" (novel shapes)
    template: str | None = None  # force one command template, e.g. "place_left"
    max_waypoints: int = 64
    max_actions: int = 4
    joint_speed: float = 0.6  # rad/s of the fastest joint along a path (at most robot.arm_max_speed())
    waypoint_tolerance: float = 0.005  # rad: the arm settles at each waypoint to within this ...
    waypoint_seconds: float = 1.0  # ... or for at most this long
    gripper_seconds: float = 0.6  # time given to the fingers after a path
    lift_height: float = 0.10  # fetch / give: lift the target this much while holding it
    # your own objects instead of the procedural library: ObjectAssets (load_mesh_folder's) or ObjectSpecs,
    # held as ObjectSpecs; each scene holds num_objects of them (None: all, at most 7), each at most once
    objects: tuple[ObjectSpec, ...] | None = None

    def __post_init__(self):
        """Every option checked (InvalidSceneError naming it), so a bad one fails at ``gym.make``."""
        check_scene_kind(self.scene_kind)
        check_objects(self.num_objects, self.split)
        object.__setattr__(self, "objects", check_object_list(self.objects, self.num_objects))
        check_images(self.height, self.width, self.num_views)
        check_flag("hand_camera", self.hand_camera)
        check_choice("template", self.template, (None, *TEMPLATES))
        check_int("max_waypoints", self.max_waypoints, 1)
        check_int("max_actions", self.max_actions, 1)
        # the servos follow at most robot.arm_max_speed() rad/s
        check_real("joint_speed", self.joint_speed, 0.0, robot.arm_max_speed())
        for name in ("waypoint_tolerance", "waypoint_seconds", "gripper_seconds", "lift_height"):
            check_real(name, getattr(self, name))

    @property
    def total_views(self) -> int:
        return self.num_views + int(self.hand_camera)


def default_config() -> PickPlaceConfig:
    return PickPlaceConfig()


def object_placements(built: SceneModel, data: mujoco.MjData) -> list[Placement]:
    """World AABB and centroid of every object at the current ``data``."""
    return [
        Placement(verts.min(0), verts.max(0), centroid, asset.category)
        for asset, verts, centroid in zip(built.assets, built.world_vertices(data), built.world_centroids(data))
    ]


class PickPlaceEnv(SceneViewerMixin, gym.Env):
    """Language-directed pick-and-place with a Franka Panda on a table or shelf."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: PickPlaceConfig | None = None, render_mode: str | None = None, **overrides):
        self.config = configure(config or default_config(), overrides)
        for spec in self.config.objects or ():
            build_object(spec)  # a user mesh that cannot be read fails here (InvalidMeshError), not at reset
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        cfg, views = self.config, self.config.total_views
        arm_range = robot.arm_joint_ranges()
        self.observation_space = spaces.Dict({
            C.OBS_IMAGES: spaces.Box(0, 255, (views, cfg.height, cfg.width, 3), np.uint8),
            C.OBS_INTRINSICS: spaces.Box(-np.inf, np.inf, (views, 4), np.float32),
            C.OBS_EXTRINSICS: spaces.Box(-np.inf, np.inf, (views, 4, 4), np.float32),
            C.OBS_COMMAND: spaces.Text(MAX_COMMAND_LENGTH, min_length=1, charset=COMMAND_CHARSET),
            C.OBS_QPOS: spaces.Box(-np.inf, np.inf, (9,), np.float32),
            C.OBS_BOXES: spaces.Box(-np.inf, np.inf, (MAX_BOXES, 6), np.float32),
            C.OBS_ROBOT_BASE: spaces.Box(-np.inf, np.inf, (3,), np.float32),
        })
        self.action_space = spaces.Dict({
            "path": spaces.Box(
                np.tile(arm_range[:, 0], (cfg.max_waypoints, 1)).astype(np.float32),
                np.tile(arm_range[:, 1], (cfg.max_waypoints, 1)).astype(np.float32),
                dtype=np.float32,
            ),
            "gripper": GRIPPER_SPACE,  # 0 = open, 1 = close
        })
        self._arm_range = arm_range
        self.scene: SceneSpec | None = None
        self._built: SceneModel | None = None
        self._renderer: SceneRenderer | None = None
        self._viewer_renderer: mujoco.Renderer | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        cfg = self.config
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
        if "scene" in options:
            scene = options["scene"]
            if not isinstance(scene, SceneSpec):
                raise InvalidSceneError("options['scene'] must be a SceneSpec")
        else:
            scene, _ = sample_scene(scene_seed, cfg.scene_kind, cfg.num_objects, cfg.num_views, cfg.split,
                                    objects=cfg.objects)
        self._load(scene)
        self._start = object_placements(self._built, self.data)
        if "command" in options:
            self.command = self._given_command(options["command"])
        else:
            self.command = sample_command(
                self._built.assets,
                np.random.default_rng([scene.seed, 1]),
                self._feasible,
                template=options.get("template", cfg.template),
            )
        self._actions_taken = 0
        return self._observe(success=False)

    def step(self, action):
        if self._built is None:
            raise RuntimeError("call reset() before step()")
        path, close = self._validate(action)
        self._follow(path)
        self._actuate_gripper(close)
        self._actions_taken += 1
        success = self.success()
        terminated = success
        truncated = not success and self._actions_taken >= self.config.max_actions
        obs, info = self._observe(success)
        return obs, float(success), terminated, truncated, info

    def success(self) -> bool:
        """Whether the command holds now, on the true object poses."""
        cmd, now = self.command, object_placements(self._built, self.data)
        held = self.is_held(cmd.target_index)
        if cmd.relation is None:
            return fetch_succeeded(now[cmd.target_index], self._start[cmd.target_index], held, self.config.lift_height)
        resting = not held and self._object_speed(cmd.target_index) < 0.05
        return resting and relation_holds(cmd.relation, now[cmd.target_index], now[cmd.goal_index], FORWARD)

    @property
    def model(self) -> mujoco.MjModel:
        """The current scene's MuJoCo model (after ``reset``); ``self.data`` is its state."""
        if self._built is None:
            raise RuntimeError("call reset() before reading the model")
        return self._built.model

    def object_body(self, index: int) -> int:
        """Body id in ``model`` of object ``index`` (the order of ``info["object_specs"]``)."""
        return int(self._built.object_bodies[index])

    def is_held(self, index: int) -> bool:
        """True when both fingers touch object ``index``."""
        model, data = self._built.model, self.data
        body = self._built.object_bodies[index]
        touched = set()
        for i in range(data.ncon):
            c = data.contact[i]
            b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
            if body in (b1, b2):
                touched.add(b2 if b1 == body else b1)
        return all(model.body(name).id in touched for name in robot.FINGER_BODIES)

    # ------------------------------------------------------------------ internals
    def _load(self, scene: SceneSpec) -> None:
        self.close()
        cfg = self.config
        self.scene = scene
        self._built = build_scene(scene, include_robot=True, render_size=(cfg.height, cfg.width))
        model = self._built.model
        self.data = mujoco.MjData(model)
        self.data.qpos[self._built.arm_qpos] = robot.HOME_QPOS
        self.data.qpos[self._built.finger_qpos] = robot.FINGER_OPEN
        self.data.ctrl[self._built.arm_actuators] = robot.HOME_QPOS
        self.data.ctrl[self._built.finger_actuators] = robot.FINGER_OPEN
        mujoco.mj_forward(model, self.data)
        self._renderer = SceneRenderer(model, cfg.height, cfg.width, self._built.geom_instance)
        self._cameras = list(self._built.camera_names) + ([robot.HAND_CAMERA] if cfg.hand_camera else [])

    def _feasible(self, target: int, goal: int) -> tuple[str, ...]:
        """Relations the target can be brought into with the goal, on the goal's support."""
        surface = self.scene.surfaces[self.scene.objects[goal].surface]
        target_height = self._start[target].aabb_max[2] - self._start[target].aabb_min[2]
        if target_height + PLACE_HEADROOM > surface.clearance:
            return ()  # the target does not fit under the board above the goal
        return feasible_relations(
            self._start[target], self._start[goal], np.array(surface.min_xy), np.array(surface.max_xy), FORWARD
        )

    def _given_command(self, command: Command | dict) -> Command:
        """``options["command"]``: a Command (or its dict) naming objects of this scene by index."""
        command = Command.from_dict(command) if isinstance(command, dict) else command
        if not isinstance(command, Command):
            raise InvalidSceneError("options['command'] must be a Command or its dict")
        count = len(self._built.assets)
        for index in (command.target_index, command.goal_index):
            if index is not None and not 0 <= index < count:
                raise InvalidSceneError(f"command names object {index}, the scene has {count}")
        if len(command.text) > MAX_COMMAND_LENGTH or set(command.text) - set(COMMAND_CHARSET):
            raise InvalidSceneError(f"command text must be at most {MAX_COMMAND_LENGTH} characters of "
                                    f"{COMMAND_CHARSET!r}, got {command.text!r}")
        return command

    def _validate(self, action) -> tuple[np.ndarray, bool]:
        if not isinstance(action, dict) or set(action) != {"path", "gripper"}:
            raise InvalidActionError("action must be a dict with keys 'path' (K, 7) and 'gripper' (0 open, 1 close)")
        path = validate_arm_path(action["path"], self._arm_range, self.config.max_waypoints)
        return path, validate_gripper(action["gripper"])

    def _follow(self, path: np.ndarray) -> None:
        """Ramp the arm's servo targets along the path (K, 7) at ``joint_speed``, settling at each waypoint.

        The servos lag a moving target (joint damping over stiffness: ~0.1 s), so without the stop
        at each waypoint the arm would cut the path's corners.
        """
        model, data, dt, cfg = self._built.model, self.data, self._built.model.opt.timestep, self.config
        current = data.ctrl[self._built.arm_actuators].copy()
        for waypoint in path:
            steps = max(1, int(np.ceil(np.abs(waypoint - current).max() / cfg.joint_speed / dt)))
            for alpha in np.arange(1, steps + 1) / steps:
                data.ctrl[self._built.arm_actuators] = current + alpha * (waypoint - current)
                mujoco.mj_step(model, data)
            for _ in range(int(cfg.waypoint_seconds / dt)):
                if np.abs(data.qpos[self._built.arm_qpos] - waypoint).max() < cfg.waypoint_tolerance:
                    break
                mujoco.mj_step(model, data)
            current = waypoint
        for _ in range(int(0.2 / dt)):  # let the arm come to rest at the last waypoint
            mujoco.mj_step(model, data)

    def _actuate_gripper(self, close: bool) -> None:
        model, data = self._built.model, self.data
        data.ctrl[self._built.finger_actuators] = 0.0 if close else robot.FINGER_OPEN
        for _ in range(int(self.config.gripper_seconds / model.opt.timestep)):
            mujoco.mj_step(model, data)

    def _object_speed(self, index: int) -> float:
        model = self._built.model
        dof = model.jnt_dofadr[model.body_jntadr[self._built.object_bodies[index]]]
        return float(np.linalg.norm(self.data.qvel[dof:dof + 3]))

    def _qpos(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._built.arm_qpos], self.data.qpos[self._built.finger_qpos]]).astype(np.float32)

    def _observe(self, success: bool) -> tuple[dict, dict]:
        """The observation and the ground-truth info, from one render of every camera."""
        views = self._renderer.render(self.data, self._cameras, depth=True, masks=True)
        return self._observation(views), self._info(views, success)

    def _observation(self, views: RenderedViews) -> dict:
        return {
            C.OBS_IMAGES: views.rgb,
            C.OBS_INTRINSICS: views.intrinsics,
            C.OBS_EXTRINSICS: views.extrinsics,
            C.OBS_COMMAND: self.command.text,
            C.OBS_QPOS: self._qpos(),
            C.OBS_BOXES: box_array(self.scene),
            C.OBS_ROBOT_BASE: np.asarray(self.scene.robot_base, np.float32),
        }

    def _info(self, views: RenderedViews, success: bool) -> dict:
        positions, quats = self._built.object_poses(self.data)
        assets = self._built.assets
        return {
            "success": success,
            "command": self.command.to_dict(),
            "object_ids": [f"obj{k}" for k in range(len(assets))],
            "categories": [a.category for a in assets],
            "phrases": [a.phrase for a in assets],
            "object_specs": [p.object.to_dict() for p in self.scene.objects],
            "object_poses": np.concatenate([positions, quats], axis=1).astype(np.float32),  # (K, 7)
            "masks": views.masks,
            "depth": views.depth,
            "scene": self.scene.to_dict(),
            "held": self.is_held(self.command.target_index),
            "actions_taken": self._actions_taken,
        }

