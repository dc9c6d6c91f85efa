"""The estimator's scene dataset: settled table / shelf scenes seen from 2-5 cameras, with ground truth.

One record is a dict of numpy arrays (N = ``config.max_objects`` object slots, V = 5 view slots,
6 with the hand camera, P = ``config.num_surface_points``, M = 32 representative points)::

    seed        ()             int64   the scene seed (``sample_scene``)
    kind        ()             int8    index into ``scenes.SCENE_KINDS``
    num_views   ()             int64   valid views = view_mask.sum()
    rgb         (V, H, W, 3)   uint8   views 0..num_views-1 valid, the hand camera (if any) last of them
    masks       (V, H, W)      uint8   0 background / support / robot, k + 1 = object k
    intrinsics  (V, 4)         float32 (fx, fy, cx, cy), as in the env's observation
    extrinsics  (V, 4, 4)      float32 camera-to-world, OpenCV axes (``conventions``)
    view_mask   (V,)           bool    padded views: zero images, the cameras of view 0 (finite, unused)
    object_mask (N,)           bool    object k is slot k; padded slots are all zero
    category    (N,)           int8    index into ``objects.CATEGORIES``
    material    (N,)           int8    index into ``objects.MATERIALS``
    colour      (N,)           int8    index into ``tuple(objects.COLOURS)``
    phrase      (N,)           <U48    "the shiny blue bowl"
    pose        (N, 7)         float32 object frame in the world: position, quaternion (w, x, y, z)
    centroid    (N, 3)         float32 volumetric centroid c, world frame
    rep_points  (N, M, 3)      float32 representative points p, world frame
    points      (N, P, 3)      float32 area-weighted surface samples, world frame
    scene_json  ()             <U...   ``SceneSpec.from_json(str(record["scene_json"]))`` rebuilds the scene

Settling runs without the robot (``sample_scene``); the robot is built into the render model, at
``robot.HOME_QPOS``, only for the hand camera. Every GL-using process keeps one GL context and makes
only a ``MjrContext`` per scene: on the 2-core CPU a fresh ``mujoco.Renderer`` per scene (new
context, then shaders compiled on its first draw) cost ~0.1 s more per scene than that.
"""
from __future__ import annotations

import functools
import json
import multiprocessing
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import mujoco
import numpy as np

from defcorn_env import robot
from defcorn_env.conventions import quat_to_matrix
from defcorn_env.errors import InvalidSceneError
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS, NUM_REP_POINTS
from defcorn_env.render import MAX_VIEWS, MIN_VIEWS, SceneRenderer
from defcorn_env.scenes import MAX_OBJECTS, SCENE_KINDS, SceneModel, build_scene, sample_scene

COLOUR_NAMES = tuple(COLOURS)
PHRASE_DTYPE = "<U48"
STAGES = ("sample_settle", "build", "renderer", "render", "ground_truth")
"""Keys of the ``timings`` dict that :func:`generate_scene_record` fills (seconds)."""


@dataclass(frozen=True)
class SceneDataConfig:
    """What the scene generator draws and renders (data, not code; ``dataclasses.asdict`` is JSON-safe)."""

    image_size: tuple[int, int] = (64, 112)  # H, W
    views: tuple[int, int] = (MIN_VIEWS, MAX_VIEWS)  # fixed cameras per scene, drawn uniformly in [lo, hi]
    hand_camera: bool = False  # add the Panda's hand camera (robot at its home pose) as one more view
    kinds: tuple[str, ...] = SCENE_KINDS
    objects: tuple[int, int] = (1, MAX_OBJECTS)  # objects per scene, drawn uniformly in [lo, hi]
    split: str = "train"  # object library split
    num_surface_points: int = 512
    max_objects: int = MAX_OBJECTS  # object slots (padding)

    def __post_init__(self):
        h, w = self.image_size
        if h < 1 or w < 1:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        if not MIN_VIEWS <= self.views[0] <= self.views[1] <= MAX_VIEWS:
            raise ValueError(f"views must satisfy {MIN_VIEWS} <= lo <= hi <= {MAX_VIEWS}, got {self.views}")
        if not self.kinds or set(self.kinds) - set(SCENE_KINDS):
            raise ValueError(f"kinds must be a non-empty subset of {SCENE_KINDS}, got {self.kinds}")
        if not 1 <= self.objects[0] <= self.objects[1] <= min(self.max_objects, MAX_OBJECTS):
            raise ValueError(f"objects must satisfy 1 <= lo <= hi <= min(max_objects, {MAX_OBJECTS}), got {self.objects}")
        if self.max_objects > 254:
            raise ValueError("masks are uint8: at most 254 object slots")
        if self.split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {self.split!r}")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "views", tuple(int(v) for v in self.views))
        object.__setattr__(self, "objects", tuple(int(v) for v in self.objects))
        object.__setattr__(self, "kinds", tuple(self.kinds))

    @property
    def view_slots(self) -> int:
        return MAX_VIEWS + int(self.hand_camera)


def default_scene_config() -> SceneDataConfig:
    return SceneDataConfig()


# ---------------------------------------------------------------------------------------- rendering
@functools.lru_cache(maxsize=1)
def _process_gl_context(width: int, height: int):
    """This process's GL context (the size matters only to OSMesa; EGL renders into MuJoCo's FBO)."""
    return mujoco.GLContext(width, height)


def _renderer(built: SceneModel, height: int, width: int, reuse_gl_context: bool) -> SceneRenderer:
    if not reuse_gl_context:
        return SceneRenderer(built.model, height, width, built.geom_instance)
    built.model.vis.quality.shadowsize = 0  # shadows are off; allocating the 4096^2 map took 27 ms
    vis = built.model.vis.global_
    return SceneRenderer(built.model, height, width, built.geom_instance,
                         gl_context=_process_gl_context(int(vis.offwidth), int(vis.offheight)))


# ------------------------------------------------------------------------------------------ records
def _subseed(*entropy: int) -> int:
    """A 63-bit seed derived deterministically from integers."""
    return int(np.random.SeedSequence([int(e) for e in entropy]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def _sample(config: SceneDataConfig, seed: int):
    """Draw kind, object and view counts for ``seed`` and settle the scene; a count that never settles
    cleanly (e.g. 7 objects on a small shelf) is lowered by one, down to ``config.objects[0]``."""
    rng = np.random.default_rng([seed, 0x5CE9E])
    kind = config.kinds[int(rng.integers(len(config.kinds)))]
    count = int(rng.integers(config.objects[0], config.objects[1] + 1))
    views = int(rng.integers(config.views[0], config.views[1] + 1))
    for n in range(count, config.objects[0] - 1, -1):
        try:
            return sample_scene(seed, kind, n, views, config.split)
        except InvalidSceneError as err:
            if n == config.objects[0]:
                raise InvalidSceneError(f"seed {seed}: no {kind} scene with {config.objects[0]}-{count} objects settled") from err


def _pad(arrays: Sequence[np.ndarray], n: int, shape: tuple[int, ...], dtype) -> np.ndarray:
    out = np.zeros((n, *shape), dtype)
    if len(arrays):
        out[: len(arrays)] = np.stack(arrays)
    return out


def _ground_truth(config: SceneDataConfig, built: SceneModel, data: mujoco.MjData, seed: int) -> dict[str, np.ndarray]:
    """Per-object arrays padded to ``config.max_objects`` slots (see the module docstring)."""
    n, p = config.max_objects, config.num_surface_points
    positions, quats = built.object_poses(data)
    rot = [quat_to_matrix(q) for q in quats]
    assets = built.assets

    def world(local, k):  # (..., 3) object frame -> world
        return np.asarray(local, np.float64) @ rot[k].T + positions[k]

    phrases = [a.phrase for a in assets]
    if any(len(s) > int(PHRASE_DTYPE[2:]) for s in phrases):
        raise ValueError(f"a phrase is longer than {PHRASE_DTYPE}: {phrases}")
    return {
        "object_mask": np.arange(n) < len(assets),
        "category": _pad([np.int8(CATEGORIES.index(a.category)) for a in assets], n, (), np.int8),
        "material": _pad([np.int8(MATERIALS.index(a.material)) for a in assets], n, (), np.int8),
        "colour": _pad([np.int8(COLOUR_NAMES.index(a.colour_name)) for a in assets], n, (), np.int8),
        "phrase": _pad(phrases, n, (), PHRASE_DTYPE),
        "pose": _pad([np.concatenate([x, q / np.linalg.norm(q)]) for x, q in zip(positions, quats)], n, (7,), np.float32),
        "centroid": _pad([world(a.centroid, k) for k, a in enumerate(assets)], n, (3,), np.float32),
        "rep_points": _pad([world(a.rep_points, k) for k, a in enumerate(assets)], n, (NUM_REP_POINTS, 3), np.float32),
        "points": _pad([world(a.sample_surface(p, _subseed(seed, 2, k)), k) for k, a in enumerate(assets)],
                       n, (p, 3), np.float32),
    }


def generate_scene_record(config: SceneDataConfig, seed: int, *, timings: dict[str, float] | None = None,
                          reuse_gl_context: bool = True) -> dict[str, np.ndarray]:
    """One settled, rendered scene with ground truth, deterministic for ``seed`` (keys: module docstring).

    ``timings``, if given, receives the seconds of each of :data:`STAGES`. ``reuse_gl_context=False``
    renders with a fresh :class:`SceneRenderer` (the env's path; same pixels, slower).
    """
    clock = [time.perf_counter()]

    def lap(stage):
        now = time.perf_counter()
        if timings is not None:
            timings[stage] = timings.get(stage, 0.0) + now - clock[0]
        clock[0] = now

    scene, _ = _sample(config, seed)
    lap("sample_settle")
    h, w = config.image_size
    built = build_scene(scene, include_robot=config.hand_camera, render_size=(h, w))
    data = mujoco.MjData(built.model)
    cameras = list(built.camera_names)
    if config.hand_camera:
        data.qpos[built.arm_qpos] = robot.HOME_QPOS
        data.qpos[built.finger_qpos] = robot.FINGER_OPEN
        cameras.append(robot.HAND_CAMERA)
    mujoco.mj_forward(built.model, data)
    lap("build")
    renderer = _renderer(built, h, w, reuse_gl_context)
    lap("renderer")
    try:
        views = renderer.render(data, cameras, masks=True)
    finally:
        renderer.close()
    lap("render")

    v, slots = len(cameras), config.view_slots
    record = {
        "seed": np.asarray(seed, np.int64),
        "kind": np.asarray(SCENE_KINDS.index(scene.kind), np.int8),
        "num_views": np.asarray(v, np.int64),
        "rgb": _pad(views.rgb, slots, (h, w, 3), np.uint8),
        "masks": _pad(views.masks.astype(np.uint8), slots, (h, w), np.uint8),
        "intrinsics": np.concatenate([views.intrinsics, np.repeat(views.intrinsics[:1], slots - v, 0)]).astype(np.float32),
        "extrinsics": np.concatenate([views.extrinsics, np.repeat(views.extrinsics[:1], slots - v, 0)]).astype(np.float32),
        "view_mask": np.arange(slots) < v,
        **_ground_truth(config, built, data, seed),
        "scene_json": np.asarray(json.dumps(scene.to_dict(), separators=(",", ":"))),
    }
    lap("ground_truth")
    return record


def stack_records(records: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Records stacked on a new leading axis (string widths promote to the widest)."""
    return {key: np.stack([r[key] for r in records]) for key in records[0]}


def shard_seeds(seed: int, shard_index: int, shard_size: int) -> list[int]:
    """The scene seeds of one shard: a pure function of (seed, shard_index, i)."""
    return [_subseed(seed, shard_index, i) for i in range(shard_size)]


# ------------------------------------------------------------------------------------------- shards
def _worker_init() -> None:
    import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco, in a spawned process)


@dataclass
class SceneGenerator:
    """Writes shards with ``workers`` processes kept alive across shards (``spawn``: a forked child of
    a parent that holds an EGL context hangs); each process keeps one GL context and its object cache."""

    config: SceneDataConfig = field(default_factory=default_scene_config)
    workers: int = 1
    _pool: ProcessPoolExecutor | None = field(default=None, init=False, repr=False)

    def records(self, seeds: Sequence[int]) -> list[dict[str, np.ndarray]]:
        """One record per seed, in order."""
        fn = functools.partial(generate_scene_record, self.config)
        if self.workers <= 1:
            return [fn(s) for s in seeds]
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init)
        try:
            return list(self._pool.map(fn, seeds))
        except BaseException:
            self.close()  # a broken or interrupted pool is not reused
            raise

    def shard(self, seed: int, shard_index: int, shard_size: int) -> dict[str, np.ndarray]:
        """``shard_size`` records of :func:`shard_seeds` stacked on a new leading axis."""
        return stack_records(self.records(shard_seeds(seed, shard_index, shard_size)))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> "SceneGenerator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def generate_scene_shard(config: SceneDataConfig, seed: int, shard_index: int, shard_size: int,
                         workers: int = 1) -> dict[str, np.ndarray]:
    """One shard (arrays with leading axis ``shard_size``); identical for any ``workers``."""
    with SceneGenerator(config, workers) as generator:
        return generator.shard(seed, shard_index, shard_size)


def scene_statistics(shards: Sequence[dict[str, np.ndarray]]) -> dict:
    """JSON-safe counts over shards: scenes, kinds, objects and views per scene, categories, and how
    many objects no view shows (an empty instance mask everywhere)."""
    cat = lambda key: np.concatenate([s[key] for s in shards])  # noqa: E731
    objects, views, kinds, categories = cat("object_mask"), cat("num_views"), cat("kind"), cat("category")
    n = objects.shape[1]
    seen = np.concatenate([[np.bincount(m.ravel(), minlength=n + 1)[1:n + 1] > 0 for m in s["masks"]] for s in shards])
    tally = lambda values, names=None: {  # noqa: E731
        (names[k] if names else str(k)): int(c) for k, c in sorted(Counter(np.asarray(values).tolist()).items())}
    return {
        "scenes": int(len(objects)),
        "kinds": tally(kinds, SCENE_KINDS),
        "objects_per_scene": tally(objects.sum(1)),
        "views_per_scene": tally(views),
        "categories": tally(categories[objects], CATEGORIES),
        "objects": int(objects.sum()),
        "objects_unseen": int((objects & ~seen).sum()),
    }
