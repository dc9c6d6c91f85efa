"""What the agent knows of the objects: H hypotheses of N oriCORN slots, from the views or an oracle.

``Perception(config)(images, intrinsics, extrinsics, boxes) -> Hypotheses``, by ``PerceptionConfig.method``:

- ``"hull"`` (the default): the segmentation net's foreground masks -> the visual hull over the
  furniture (``estimator.hull``) -> per object the TRAIN library shape that matches its silhouettes
  (``estimator.shape_fit``; the hull's own voxels where none does) -> one seed state per object
  (``estimator.seeds``: z = f_enc of that surface, c and p its centroid and parts) -> B sample sets,
  the seeds and perturbed copies, each refined by silhouette matching (Adam on the soft IoU between the
  foreground masks and the masks f_ray renders, ``estimator.refine``) -> the top H by refined IoU. The
  defaults (B = H = 1, no refinement) are what measured best: refinement against the shipped f_ray moved
  the seeds away from the objects.
- ``"def"`` (the paper): B diffusion sample sets from pure noise, refined the same way against the
  estimator's own f_seg masks, top H by IoU (without refinement by mean confidence).
- ``"hull+def"``: DEF started from the hull's seeds (SDEdit: noised to an intermediate DDIM step,
  then denoised), then refined and ranked as the hull's.

Images of another size are resized (``fit_views``) with their intrinsics. The oracle (evaluation's
upper bound, the demo's ``--oracle``) encodes each true object's surface cloud with f_enc, H = 1; it
needs the env's ground truth and is labelled as such.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.errors import DefcornAgentError
from defcorn_agent.estimator.config import EstimatorInputError
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.scene import MAX_SLOTS, oracle_states, state_radius, true_objects
from defcorn_env.conventions import validate_camera
from defcorn_env.errors import InvalidCameraError
from defcorn_env.paths import ASSETS_DIR

SHIPPED_ESTIMATOR = ASSETS_DIR / "estimator"
METHODS = ("hull", "def", "hull+def")
SOURCES = METHODS + ("oracle",)


class EstimatorWeightsError(DefcornAgentError, FileNotFoundError):
    """The estimator weights folder is missing or unreadable (the message says how to run without it)."""


class PerceptionInputError(EstimatorInputError):
    """Images, cameras or furniture boxes given to perception are malformed (the message names which)."""


class NothingSeenError(PerceptionInputError):
    """The views show no object: no foreground, or no object in the visual hull (the message says which)."""


@dataclass(frozen=True)
class Hypotheses:
    """H hypotheses of the scene, N object slots each.

    states: ObjectState with leading (H, N), world frame; radius (H, N) bounding radii (m) about c;
    mask (H, N) bool, True where a slot holds an object; scores (H,) what ranked them (refined IoU or
    mean confidence; 1 for the oracle); source one of SOURCES; seconds the estimation took;
    confidence (H, N) per slot in [0, 1] (DEF's confidence head; the hull's from the object's volume;
    1 for the oracle); foreground (V, H', W') the foreground probabilities it matched, None for the oracle;
    stage_seconds: wall seconds of each stage of the estimation, in order (they add up to ``seconds``).
    """

    states: ObjectState
    radius: np.ndarray
    mask: np.ndarray
    scores: np.ndarray
    source: str
    seconds: float
    confidence: np.ndarray | None = None
    foreground: np.ndarray | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)

    @property
    def count(self) -> int:
        """H."""
        return int(self.mask.shape[0])

    def slot(self, h: int, n: int) -> ObjectState:
        """The state of slot n of hypothesis h (no leading axes)."""
        return jax.tree.map(lambda x: x[h, n], self.states)


@dataclass(frozen=True)
class PerceptionConfig:
    """How objects are estimated (module docstring). B = num_samples sample sets, the top H = hypotheses kept.

    refine_steps Adam steps of silhouette matching (0: none) on every refine_stride-th pixel; refine_sets
    refines only the first that many sets (DEF: the most confident; None: all). threshold: DEF's slot
    confidence to keep it (None: the estimator's epsilon). The hull: voxel edge (m), the foreground
    probability a voxel must exceed in every view that sees it, min_views, the least volume (m³) of an object,
    hull_shrink (m) how far inside the hull's surface the clouds f_enc encodes are drawn, hull_centre_offset
    (m, world) what is subtracted from each hull centre (``benchmarks/hull_centre_offset.py`` measures it);
    perturbed sets move each seed by N(0, seed_shift) m and turn it by N(0, seed_turn) rad about z.
    hull+def: def_first_step, the DDIM step the seeds are noised to. image_size (H, W): the masks' size.
    shape_fit: each hull object is replaced by the TRAIN library shape whose silhouettes match it best
    (``estimator.shape_fit``), where one matches.
    """

    method: str = "hull"
    num_samples: int = 1
    hypotheses: int = 1
    refine_steps: int = 0
    refine_stride: int = 4
    refine_sets: int | None = None
    threshold: float | None = None
    seed: int = 0
    voxel: float = 0.01
    hull_threshold: float = 0.5
    min_views: int = 2
    min_volume: float = 2e-5
    hull_shrink: float = 0.0075
    hull_centre_offset: tuple[float, float, float] = (0.0, 0.0, 0.011)
    seed_shift: float = 0.01
    seed_turn: float = 0.3
    def_first_step: int = 2
    image_size: tuple[int, int] = (64, 112)
    shape_fit: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.num_samples < 1 or not 1 <= self.hypotheses <= self.num_samples or self.refine_steps < 0:
            raise ValueError(f"need num_samples >= 1, 1 <= hypotheses <= num_samples, refine_steps >= 0: {self}")
        if self.voxel <= 0 or not 0 < self.hull_threshold < 1 or self.min_views < 1 or self.min_volume < 0:
            raise ValueError(f"need voxel > 0, 0 < hull_threshold < 1, min_views >= 1, min_volume >= 0: {self}")

    @property
    def min_voxels(self) -> int:
        """The least voxel count of an object (``min_volume`` in voxels, at least 1)."""
        return max(1, round(self.min_volume / self.voxel ** 3))

    @classmethod
    def paper(cls) -> "PerceptionConfig":
        """The paper's estimation: DEF, B = 32 sample sets, 100 refinement steps, top H = 2."""
        return cls(method="def", num_samples=32, hypotheses=2, refine_steps=100, refine_stride=2)


def validate_views(images, intrinsics, extrinsics, boxes=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numpy images (V, H, W, 3) uint8, intrinsics (V, 4), extrinsics (V, 4, 4) of one V >= 1 with sane
    cameras, and (if given) boxes (P, 6) finite; PerceptionInputError naming the problem otherwise."""
    images, intrinsics, extrinsics = np.asarray(images), np.asarray(intrinsics), np.asarray(extrinsics)
    if images.ndim != 4 or images.shape[-1] != 3 or min(images.shape[:3], default=0) < 1:
        raise PerceptionInputError(f"images must be (V, H, W, 3) with V, H, W >= 1, got shape {images.shape}")
    if images.dtype != np.uint8:
        raise PerceptionInputError(f"images must be uint8, got dtype {images.dtype}")
    if intrinsics.shape != (len(images), 4) or extrinsics.shape != (len(images), 4, 4):
        raise PerceptionInputError(f"{len(images)} images need intrinsics ({len(images)}, 4) and extrinsics "
                                   f"({len(images)}, 4, 4), got {intrinsics.shape} and {extrinsics.shape}")
    try:
        validate_camera(intrinsics, extrinsics)
    except InvalidCameraError as exc:
        raise PerceptionInputError(f"bad camera: {exc}") from exc
    if boxes is not None:
        boxes = np.asarray(boxes)
        if boxes.ndim != 2 or boxes.shape[1] != 6 or not np.all(np.isfinite(boxes)):
            raise PerceptionInputError(f"boxes must be finite (P, 6) centre + half-sizes, got shape {boxes.shape}")
    return images, intrinsics.astype(np.float32), extrinsics.astype(np.float32)


def fit_views(images: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Images (V, H, W, 3) uint8 resized (bilinear) to ``size`` (H', W') and intrinsics (V, 4) scaled to
    match (pixel (i, j) covers [j, j + 1) x [i, i + 1), so u' = u W' / W exactly)."""
    from PIL import Image

    images, intrinsics = np.asarray(images), np.asarray(intrinsics, np.float32)
    h, w = images.shape[1:3]
    if (h, w) == tuple(size):
        return images, intrinsics
    out = np.stack([np.asarray(Image.fromarray(im).resize((size[1], size[0]), Image.BILINEAR)) for im in images])
    scale = np.array([size[1] / w, size[0] / h, size[1] / w, size[0] / h], np.float32)
    return out, intrinsics * scale


@functools.partial(jax.jit, static_argnames="count")
def perturbed_sets(key: jax.Array, states: ObjectState, count: int, shift: float, turn: float) -> ObjectState:
    """(count, N, ...) sample sets from states (N, ...): the states themselves, then copies each slot of
    which is moved by N(0, shift) m and turned by N(0, turn) rad about the vertical through its c."""
    from defcorn_agent.estimator.refine import rigid_correction

    n = states.c.shape[0]
    k_shift, k_turn = jax.random.split(key)
    motion = jnp.concatenate([shift * jax.random.normal(k_shift, (count, n, 3)),
                              jnp.zeros((count, n, 2)), turn * jax.random.normal(k_turn, (count, n, 1))], axis=-1)
    motion = motion.at[0].set(0.0)
    return jax.vmap(rigid_correction, in_axes=(None, 0))(states, motion)


class _Laps:
    """Wall seconds per stage: ``lap(name, *arrays)`` waits for the arrays and closes the stage ``name``."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str, *arrays) -> None:
        jax.block_until_ready(arrays)
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._last
        self._last = now


class Perception:
    """``perception(images, intrinsics, extrinsics, boxes) -> Hypotheses`` (module docstring).

    Models load at construction: the segmentation net (hull methods; ``segmenter`` folder, None = the
    shipped one, False = none: every call must then give its foreground) and the DEF estimator (def
    methods; ``estimator`` folder, None = the shipped one).
    """

    def __init__(self, oricorn_params, oricorn_config: OricornConfig, config: PerceptionConfig = PerceptionConfig(),
                 estimator: str | Path | None = None, segmenter: str | Path | None | bool = None,
                 oricorn_encoder_sha256: str | None = None, slots: int = MAX_SLOTS):
        from defcorn_agent.oricorn.model import ray

        self.config, self.slots = config, slots
        self.oricorn_params, self.oricorn_config = oricorn_params, oricorn_config
        self._ray_fn = functools.partial(ray, oricorn_params, config=oricorn_config)  # refine's jit keys on it
        self.folders: dict[str, Path] = {}
        self._segmenter = None
        if config.method in ("hull", "hull+def") and segmenter is not False:
            self._load_segmenter(segmenter)
        if config.method in ("def", "hull+def"):
            self._load_estimator(estimator, oricorn_encoder_sha256)

    def _load_segmenter(self, folder) -> None:
        from defcorn_agent.segmentation import SHIPPED_WEIGHTS, load_segmenter

        params, config, _ = load_segmenter(folder)
        self._segmenter = (params, config)
        self.folders["segmenter"] = Path(folder) if folder is not None else SHIPPED_WEIGHTS

    def _load_estimator(self, weights, oricorn_encoder_sha256) -> None:
        from defcorn_agent.checkpoint import CheckpointError
        from defcorn_agent.estimator.weights import load_estimator

        folder = Path(weights) if weights is not None else SHIPPED_ESTIMATOR
        try:
            self.estimator_params, self.estimator_config, _ = load_estimator(folder, oricorn_encoder_sha256)
        except CheckpointError as exc:
            raise EstimatorWeightsError(
                f"no usable estimator weights at {folder} ({exc}). Give a weights folder (AgentConfig."
                f"estimator_weights, or --estimator), or run with ground-truth states instead: --oracle") from exc
        est, ori = self.estimator_config, self.oricorn_config
        if (est.z_channels, est.num_rep_points) != (ori.z_channels, ori.num_rep_points):
            raise EstimatorWeightsError(f"the estimator at {folder} predicts states of another oriCORN model "
                                        "(z_channels / num_rep_points differ from the oriCORN weights')")
        if self.config.method == "def" and est.num_slots != self.slots:
            self.slots = est.num_slots
        self.folders["estimator"] = folder

    @property
    def label(self) -> str:
        """What the estimate is made from, for reports."""
        return f"{self.config.method} ({', '.join(f'{k} {v}' for k, v in self.folders.items())})"

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the views are resized to."""
        if self.config.method == "def":
            return tuple(self.estimator_config.image_size)
        return tuple(self.config.image_size)

    def __call__(self, images, intrinsics, extrinsics, boxes=None, key: jax.Array | None = None,
                 foreground: np.ndarray | None = None, boundary: np.ndarray | None = None,
                 exclude: tuple[np.ndarray, np.ndarray] | None = None) -> Hypotheses:
        """Hypotheses (H, N) from views (V, H, W, 3) uint8 with intrinsics (V, 4), extrinsics (V, 4, 4) and the
        furniture boxes (P, 6) (``obs["boxes"]``; the hull methods need them). ``foreground`` / ``boundary``
        (V, H', W') probabilities at ``image_size`` replace the segmentation net's (e.g. true masks).
        ``exclude``: capsules (segments (S, 2, 3), radii (S,), m) that hold no object, e.g. the robot's links
        (``planning.latent_robot.robot_capsules``): the hull methods carve nothing there."""
        start, laps = time.perf_counter(), _Laps()
        cfg = self.config
        images, intrinsics, extrinsics = validate_views(images, intrinsics, extrinsics, boxes)
        if cfg.method != "def" and boxes is None:
            raise PerceptionInputError(f"method {cfg.method!r} needs the furniture boxes (P, 6) (obs['boxes'])")
        rgb, intr = fit_views(images, intrinsics, self.image_size)
        key = jax.random.PRNGKey(cfg.seed) if key is None else key
        if foreground is not None and np.shape(foreground) != rgb.shape[:3]:
            raise PerceptionInputError(f"foreground masks are {np.shape(foreground)}, the views {rgb.shape[:3]}")
        laps.lap("inputs")
        if cfg.method == "def":
            states, mask, scores, confidence, target = self._def(rgb, intr, extrinsics, key, laps)
        else:
            states, mask, scores, confidence, target = self._from_seeds(
                rgb, intr, extrinsics, np.asarray(boxes, np.float32), key, foreground, boundary, exclude, laps)
        radius = state_radius(states)
        laps.lap("ranking", states)
        return Hypotheses(states, radius, np.asarray(mask), np.asarray(scores), cfg.method,
                          time.perf_counter() - start, np.asarray(confidence),
                          None if target is None else np.asarray(target), laps.seconds)

    # ------------------------------------------------------------------ methods
    @functools.cached_property
    def _shape_space(self):
        """The shape fit's candidates over the shipped library, built at the first fit (``shape_fit.search_space``)."""
        from defcorn_agent.estimator.shape_fit import search_space, shape_library

        return search_space(shape_library())

    def segment(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Foreground and boundary probabilities (V, H, W) of the segmentation net for rgb (V, H, W, 3) uint8."""
        if self._segmenter is None:
            raise PerceptionInputError("this Perception has no segmentation net (segmenter=False): give foreground")
        params, config = self._segmenter
        fg, boundary = _segment(params, jnp.asarray(rgb), config)
        return np.asarray(fg), np.asarray(boundary)

    def _from_seeds(self, rgb, intrinsics, extrinsics, boxes, key, foreground, boundary, exclude, laps):
        from defcorn_agent.estimator.hull import blobs, hull_objects, visual_hull
        from defcorn_agent.estimator.seeds import seed_states

        cfg = self.config
        if foreground is None:
            foreground, predicted_boundary = self.segment(rgb)
            boundary = predicted_boundary if boundary is None else boundary
            laps.lap("segmentation")
        if not np.any(foreground > cfg.hull_threshold):
            raise NothingSeenError(f"no foreground above {cfg.hull_threshold} in any view: nothing to estimate "
                                   "(are objects in sight?)")
        view_mask = np.ones(len(rgb), bool)
        hull = visual_hull(foreground, intrinsics, extrinsics, view_mask, boxes, cfg.voxel, cfg.hull_threshold,
                           cfg.min_views, exclude=exclude)
        laps.lap("hull")
        objects = hull_objects(hull, blobs(foreground, boundary, cfg.hull_threshold), extrinsics[:, :3, 3],
                               cfg.min_voxels)
        laps.lap("objects")
        if not objects:
            raise NothingSeenError(f"the visual hull holds no object of >= {cfg.min_volume * 1e6:g} cm³: the views' "
                                   "foreground does not meet above the furniture")
        fits = None
        if cfg.shape_fit:
            from defcorn_agent.estimator.shape_fit import fit_shapes, fitted_geometry

            space = self._shape_space
            fits = [None if f is None else fitted_geometry(space.library, f)
                    for f in fit_shapes(space, objects[:self.slots], cfg.voxel, foreground > cfg.hull_threshold,
                                        intrinsics, extrinsics, boxes)]
            laps.lap("shape fit")
        seeds, mask, confidence = seed_states(self.oricorn_params, self.oricorn_config, objects, cfg.voxel,
                                              self.slots, seed=cfg.seed, shrink=cfg.hull_shrink,
                                              centre_offset=cfg.hull_centre_offset, fits=fits)
        laps.lap("seeds", seeds)
        set_key, def_key = jax.random.split(key)
        sets = perturbed_sets(set_key, seeds, cfg.num_samples, cfg.seed_shift, cfg.seed_turn)
        if cfg.method == "hull+def":
            from defcorn_agent.estimator.diffusion import sample_from_seeds

            est_rgb, est_intr = fit_views(rgb, intrinsics, tuple(self.estimator_config.image_size))
            first = jax.tree.map(lambda x: x[0], sets)
            estimate = sample_from_seeds(self.estimator_params, def_key, est_rgb, est_intr, extrinsics, first,
                                         jnp.asarray(mask), self.estimator_config, cfg.num_samples,
                                         cfg.def_first_step)
            sets = estimate.states
            laps.lap("diffusion", sets)
        masks = np.broadcast_to(mask, (cfg.num_samples, self.slots))
        confidence = np.broadcast_to(confidence, masks.shape)
        return self._refine_and_rank(sets, masks, confidence, foreground, intrinsics, extrinsics, None, laps)

    def _def(self, rgb, intrinsics, extrinsics, key, laps):
        from defcorn_agent.estimator.diffusion import estimate

        cfg, est = self.config, self.estimator_config
        result = estimate(self.estimator_params, rgb, intrinsics, extrinsics, config=est, key=key,
                          num_samples=cfg.num_samples, threshold=cfg.threshold)
        result = result.ranked(cfg.refine_sets)
        laps.lap("diffusion", result.states)
        foreground = None
        if cfg.refine_steps:
            from defcorn_agent.estimator.model import foreground_probability

            foreground = np.asarray(foreground_probability(self.estimator_params, rgb, intrinsics, extrinsics,
                                                           config=est))
            laps.lap("segmentation")
        return self._refine_and_rank(result.states, np.asarray(result.keep), np.asarray(result.confidence),
                                     foreground, intrinsics, extrinsics, result.set_scores(), laps)

    def _refine_and_rank(self, sets: ObjectState, masks: np.ndarray, confidence: np.ndarray, foreground, intrinsics,
                         extrinsics, unrefined_scores, laps: _Laps):
        """The top H of B sets (B, N) by refined soft IoU against ``foreground`` (or, without refinement steps,
        by ``unrefined_scores``, None meaning set order); returns states (H, N), masks (H, N), scores (H,),
        slot confidences (H, N) and the foreground."""
        from defcorn_agent.estimator.refine import refine

        cfg = self.config
        top = min(cfg.hypotheses, masks.shape[0])
        if cfg.refine_steps and foreground is not None:
            # only the slots in use (rounded up to 4, 8, 16, ...: few compilations) are rendered
            live = min(masks.shape[1], max(4, 1 << int(np.ceil(np.log2(max(masks.sum(1).max(), 1))))))
            head = jax.tree.map(lambda x: x[:, :live], sets)
            out = refine(self._ray_fn, head, jnp.asarray(masks[:, :live]), jnp.asarray(foreground),
                         jnp.asarray(intrinsics), jnp.asarray(extrinsics), steps=cfg.refine_steps,
                         stride=cfg.refine_stride, top_h=top)
            order, scores = np.asarray(out.top), np.asarray(out.iou)[np.asarray(out.top)]
            sets = jax.tree.map(lambda a, b: jnp.concatenate([a, b[:, live:]], axis=1), out.states, sets)
            laps.lap("refinement", sets)
        else:
            base = np.arange(masks.shape[0], 0, -1, dtype=np.float32) if unrefined_scores is None else unrefined_scores
            order = np.argsort(-np.asarray(base), kind="stable")[:top]
            scores = np.asarray(base)[order]
        if np.array_equal(order, np.arange(len(order))):  # in set order: a slice, no gather (cheap on a GPU)
            picked = jax.tree.map(lambda x: x[:len(order)], sets)
        else:
            picked = jax.tree.map(lambda x: x[order], sets)
        return picked, masks[order], scores, confidence[order], foreground


@functools.partial(jax.jit, static_argnames="config")
def _segment(params, rgb, config):
    from defcorn_agent.segmentation import segment

    fg, boundary = segment(params, rgb, config)
    return jax.nn.sigmoid(fg), jax.nn.sigmoid(boundary)


def placeholder_states(config: OricornConfig) -> ObjectState:
    """One all-zero state with leading (1, 1): a scene in which nothing was seen, as one masked slot."""
    return ObjectState(z=np.zeros((1, 1, 8, config.z_channels), np.float32), c=np.zeros((1, 1, 3), np.float32),
                       p=np.zeros((1, 1, config.num_rep_points, 3), np.float32))


def oracle_hypotheses(params, config: OricornConfig, object_specs: list[dict], object_poses,
                      slots: int = MAX_SLOTS) -> Hypotheses:
    """H = 1 hypothesis from the ground truth (an env's ``info["object_specs"]`` and ``info["object_poses"]``):
    f_enc of the true surface clouds, radii from the meshes; slot k is object k, padded with masked slots
    to ``slots`` (the estimator's N: every scene then shares the compiled grounding)."""
    start = time.perf_counter()
    objects = true_objects(object_specs, object_poses)
    states = oracle_states(params, config, objects)
    count = len(objects.radius)
    if count > slots:
        raise ValueError(f"{count} objects do not fit {slots} slots")
    pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], slots - count, 0)])[None]  # noqa: E731
    states = jax.block_until_ready(jax.tree.map(pad, states))
    radius = np.concatenate([objects.radius, np.zeros(slots - count, np.float32)])[None]
    mask = (np.arange(slots) < count)[None]
    return Hypotheses(states, radius, mask, np.ones(1), "oracle", time.perf_counter() - start, mask.astype(np.float32))


__all__ = ["EstimatorWeightsError", "Hypotheses", "METHODS", "NothingSeenError", "Perception", "PerceptionConfig", "PerceptionInputError",
           "SOURCES", "fit_views", "oracle_hypotheses", "perturbed_sets", "placeholder_states", "validate_views"]
