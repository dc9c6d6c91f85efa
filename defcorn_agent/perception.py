"""What the agent knows of the objects: H hypotheses of N oriCORN slots, from DEF's estimate or an oracle.

DEF (the paper's Algorithm "Estimation"): B diffusion sample sets from the views, optionally refined
by silhouette matching against f_seg's foreground (``refine_steps`` Adam steps, ``estimator.evaluate.
make_refiner``), and the top H sets kept -- by refined mask IoU, or without refinement by the mean
confidence of their kept slots (``Estimate.ranked``).
Images of another size than the estimator's are resized to it, with the intrinsics scaled to match.

The oracle (evaluation's upper bound, and the demo's ``--oracle``) encodes each true object's
surface cloud with f_enc, H = 1; it needs the env's ground truth and is labelled as such.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.scene import MAX_SLOTS, oracle_states, state_radius, true_objects
from defcorn_env.paths import ASSETS_DIR

SHIPPED_ESTIMATOR = ASSETS_DIR / "estimator"
SOURCES = ("estimator", "oracle")


class EstimatorWeightsError(FileNotFoundError):
    """The estimator weights folder is missing or unreadable (the message says how to run without it)."""


@dataclass(frozen=True)
class Hypotheses:
    """H hypotheses of the scene, N object slots each.

    states: ObjectState with leading (H, N), world frame; radius (H, N) bounding radii (m) about c;
    mask (H, N) bool, True where a slot holds an object; scores (H,) what ranked them (refined IoU or
    mean confidence; 1 for the oracle); source "estimator" | "oracle"; seconds the estimation took.
    """

    states: ObjectState
    radius: np.ndarray
    mask: np.ndarray
    scores: np.ndarray
    source: str
    seconds: float

    @property
    def count(self) -> int:
        """H."""
        return int(self.mask.shape[0])

    def slot(self, h: int, n: int) -> ObjectState:
        """The state of slot n of hypothesis h (no leading axes)."""
        return jax.tree.map(lambda x: x[h, n], self.states)


@dataclass(frozen=True)
class PerceptionConfig:
    """DEF's inference settings: B sample sets, top H, refinement (steps 0: none; stride in pixels)."""

    num_samples: int = 32
    hypotheses: int = 2
    refine_steps: int = 100
    refine_stride: int = 2
    refine_sets: int | None = None  # refine only the sets of highest mean confidence (None: all B)
    threshold: float | None = None  # slot confidence to keep it (default: the estimator's epsilon)
    seed: int = 0

    def __post_init__(self):
        if self.num_samples < 1 or not 1 <= self.hypotheses <= self.num_samples or self.refine_steps < 0:
            raise ValueError(f"need num_samples >= 1, 1 <= hypotheses <= num_samples, refine_steps >= 0: {self}")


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


class DefPerception:
    """DEF's estimate of a scene: ``perception(images, intrinsics, extrinsics) -> Hypotheses``."""

    def __init__(self, weights: str | Path | None, oricorn_params, oricorn_config: OricornConfig,
                 config: PerceptionConfig = PerceptionConfig(), oricorn_encoder_sha256: str | None = None):
        from defcorn_agent.checkpoint import CheckpointError
        from defcorn_agent.estimator.evaluate import make_refiner
        from defcorn_agent.estimator.train import load_estimator

        folder = Path(weights) if weights is not None else SHIPPED_ESTIMATOR
        try:
            self.params, self.estimator_config, _ = load_estimator(folder, oricorn_encoder_sha256)
        except CheckpointError as exc:
            raise EstimatorWeightsError(
                f"no usable estimator weights at {folder} ({exc}). Give a weights folder (AgentConfig."
                f"estimator_weights, or --estimator), or run with ground-truth states instead: --oracle") from exc
        est = self.estimator_config
        if (est.z_channels, est.num_rep_points) != (oricorn_config.z_channels, oricorn_config.num_rep_points):
            raise EstimatorWeightsError(f"the estimator at {folder} predicts states of another oriCORN model "
                                        "(z_channels / num_rep_points differ from the oriCORN weights')")
        self.config, self.folder = config, folder
        self._refine = (make_refiner(self.params, est, oricorn_params, oricorn_config, config.refine_steps,
                                     config.refine_stride, config.refine_sets) if config.refine_steps else None)

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the estimator was trained on."""
        return tuple(self.estimator_config.image_size)

    def __call__(self, images, intrinsics, extrinsics, key: jax.Array | None = None) -> Hypotheses:
        """Hypotheses (H, N) from views (V, H, W, 3) uint8 with intrinsics (V, 4), extrinsics (V, 4, 4)."""
        from defcorn_agent.estimator.diffusion import estimate

        start = time.perf_counter()
        cfg = self.config
        rgb, intr = fit_views(images, intrinsics, self.image_size)
        extr = np.asarray(extrinsics, np.float32)
        key = jax.random.PRNGKey(cfg.seed) if key is None else key
        result = estimate(self.params, rgb, intr, extr, config=self.estimator_config, key=key,
                          num_samples=cfg.num_samples, threshold=cfg.threshold)
        if self._refine is not None:
            record = {"rgb": rgb, "intrinsics": intr, "extrinsics": extr, "view_mask": np.ones(len(rgb), bool)}
            result, iou = self._refine(record, result)
            order = np.argsort(-iou, kind="stable")[:cfg.hypotheses]
            best, scores = jax.tree.map(lambda x: x[order], result), iou[order]
        else:
            best = result.ranked(cfg.hypotheses)
            scores = best.set_scores()
        states = jax.block_until_ready(best.states)
        return Hypotheses(states, state_radius(states), np.asarray(best.keep), np.asarray(scores), "estimator",
                          time.perf_counter() - start)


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
    return Hypotheses(states, radius, mask, np.ones(1), "oracle", time.perf_counter() - start)
