"""A small stand-alone U-Net for foreground and instance-boundary masks (inference only).

The visual hull of the agent's perception needs good foreground masks of the objects in 2-5
calibrated views. The DEF estimator's own segmentation head (``defcorn_agent.estimator.model``) is
trained jointly with its diffusion model and stays weak; this network is trained on its own
(``defcorn_agent.segmentation.train``), fast on a CPU, and can be improved independently.

Per view, rgb (H, W, 3) uint8 -> a U-Net with ``len(widths)`` levels (two 3x3 conv + GroupNorm + ReLU
per level, 2x max-pool down, nearest up + skip) -> two per-pixel logits:

- foreground: the pixel belongs to some object (masks > 0; background, supports and robot are 0);
- boundary: the pixel is foreground and one of its 4-neighbours holds a different non-zero object
  id (``boundary_target``). Connected components of ``foreground & ~boundary`` split touching
  objects into instances.

H and W must be multiples of ``SegmentationConfig.factor`` (2 ** (levels - 1)); the network is
fully convolutional, so any such size runs (it is trained at 64 x 112, the estimator's size).
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.checkpoint import CheckpointError, load_meta, restore_params
from defcorn_agent.errors import DefcornAgentError
from defcorn_env.paths import ASSETS_DIR

SHIPPED_WEIGHTS = ASSETS_DIR / "segmentation"


class SegmentationInputError(DefcornAgentError, ValueError):
    """The rgb given to the segmenter is malformed (ndim, dtype, channels, or a size not a multiple of the factor)."""


class SegmentationWeightsError(FileNotFoundError, CheckpointError):
    """Segmentation weights are missing, unreadable, corrupted, or of another model."""


@dataclasses.dataclass(frozen=True)
class SegmentationConfig:
    """Sizes of the segmentation U-Net (hashable: a static argument of jitted functions)."""

    widths: tuple[int, ...] = (16, 32, 64, 96, 96)  # channels per level, full resolution first (factor 16)
    groups: int = 8                             # GroupNorm groups (each width must be a multiple)
    foreground_bias: float = -1.0               # initial bias of the foreground logit (objects are a minority)
    boundary_bias: float = -4.0                 # initial bias of the boundary logit (boundaries are rare)

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if len(self.widths) < 1 or any(w < 1 or w % self.groups for w in self.widths):
            raise ValueError(f"widths must be positive multiples of groups={self.groups}, got {self.widths}")

    @property
    def factor(self) -> int:
        """H and W must be multiples of this (the U-Net's total downsampling)."""
        return 2 ** (len(self.widths) - 1)


class _ConvBlock(nn.Module):
    width: int
    groups: int

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.Conv(self.width, (3, 3), use_bias=False)(x)
            x = nn.relu(nn.GroupNorm(num_groups=self.groups, reduction_axes=(-3, -2, -1))(x))
        return x


class SegmentationUNet(nn.Module):
    """(V, H, W, 3) float in [0, 1] -> (V, H, W, 2) logits (foreground, boundary)."""

    config: SegmentationConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        x = (x - 0.5) * 2.0
        skips = []
        for width in cfg.widths[:-1]:
            x = _ConvBlock(width, cfg.groups)(x)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = _ConvBlock(cfg.widths[-1], cfg.groups)(x)
        for width, skip in zip(reversed(cfg.widths[:-1]), reversed(skips)):
            x = jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)
            x = _ConvBlock(width, cfg.groups)(jnp.concatenate([x, skip], axis=-1))
        bias = np.array([cfg.foreground_bias, cfg.boundary_bias], np.float32)
        return nn.Conv(2, (1, 1), bias_init=lambda *_: jnp.asarray(bias))(x)


def check_rgb(rgb, config: SegmentationConfig) -> None:
    """SegmentationInputError unless ``rgb`` is (V, H, W, 3) uint8 with H, W multiples of ``config.factor``."""
    shape, dtype = np.shape(rgb), getattr(rgb, "dtype", None)
    if len(shape) != 4:
        raise SegmentationInputError(f"rgb must be (V, H, W, 3), got shape {shape}")
    if dtype != np.uint8:
        raise SegmentationInputError(f"rgb must be uint8, got {dtype}")
    if shape[-1] != 3:
        raise SegmentationInputError(f"rgb must have 3 channels, got {shape[-1]} (shape {shape})")
    if shape[0] < 1 or shape[1] < 1 or shape[2] < 1 or shape[1] % config.factor or shape[2] % config.factor:
        raise SegmentationInputError(f"rgb needs V >= 1 and H, W positive multiples of {config.factor} "
                                     f"(the U-Net factor of {len(config.widths)} levels), got shape {shape}")


def apply_float(params, images: jax.Array, config: SegmentationConfig) -> tuple[jax.Array, jax.Array]:
    """The network on float images (V, H, W, 3) in [0, 1] (no input checks; training's path)."""
    logits = SegmentationUNet(config).apply({"params": params}, images)
    return logits[..., 0], logits[..., 1]


def init_params(rng: jax.Array, config: SegmentationConfig | None = None):
    """Random parameters (the ``'params'`` collection) for ``config``; deterministic in ``rng``."""
    config = config or SegmentationConfig()
    x = jnp.zeros((1, config.factor, config.factor, 3), jnp.float32)
    return _jitted_init(config)(rng, x)["params"]


@functools.lru_cache(maxsize=None)
def _jitted_init(config: SegmentationConfig):
    return jax.jit(SegmentationUNet(config).init)


def segment(params, rgb, config: SegmentationConfig | None = None) -> tuple[jax.Array, jax.Array]:
    """rgb (V, H, W, 3) uint8 -> (foreground_logits, boundary_logits), each (V, H, W) float32.

    Jittable (``config`` static); raises SegmentationInputError on malformed rgb before anything runs.
    """
    config = config or SegmentationConfig()
    check_rgb(rgb, config)
    return apply_float(params, jnp.asarray(rgb).astype(jnp.float32) / 255.0, config)


@functools.partial(jax.jit, static_argnames="config")
def _segment_jit(params, rgb, config):
    return segment(params, rgb, config)


def foreground_probability(params, rgb, config: SegmentationConfig | None = None) -> jax.Array:
    """sigmoid of the foreground logits: (V, H, W) in [0, 1] for rgb (V, H, W, 3) uint8 (jitted inside)."""
    config = config or SegmentationConfig()
    check_rgb(rgb, config)
    return jax.nn.sigmoid(_segment_jit(params, jnp.asarray(rgb), config)[0])


def boundary_target(masks) -> jax.Array:
    """(..., H, W) integer instance masks -> bool boundary: foreground pixels with a 4-neighbour holding a
    different non-zero object id (works on numpy or jax arrays; jittable)."""
    m = jnp.asarray(masks).astype(jnp.int32)
    pad = jnp.pad(m, [(0, 0)] * (m.ndim - 2) + [(1, 1), (1, 1)])
    h, w = m.shape[-2:]
    out = jnp.zeros(m.shape, bool)
    for di, dj in ((0, 1), (2, 1), (1, 0), (1, 2)):
        n = pad[..., di:di + h, dj:dj + w]
        out = out | ((n > 0) & (n != m))
    return out & (m > 0)


def config_from_meta(meta: dict, folder: str | Path) -> SegmentationConfig:
    try:
        return SegmentationConfig(**meta["config"]["segmentation"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SegmentationWeightsError(f"{folder} does not record a segmentation config: {exc}") from exc


def load_segmenter(folder: str | Path | None = None) -> tuple[dict, SegmentationConfig, dict]:
    """(params, config, meta) of a segmentation weights folder (default: the shipped ``assets/segmentation``).

    Raises SegmentationWeightsError (a FileNotFoundError) when the folder is missing, incomplete,
    corrupted or of another model.
    """
    folder = Path(folder) if folder is not None else SHIPPED_WEIGHTS
    hint = ("train and export them with `defcorn-train segmentation --workdir W --data D --minutes M "
            f"--export {folder}`")
    try:
        meta = load_meta(folder)
        config = config_from_meta(meta, folder)
        params, meta = restore_params(folder, lambda: init_params(jax.random.PRNGKey(0), config))
    except SegmentationWeightsError as exc:
        raise SegmentationWeightsError(f"{exc}; {hint}") from exc
    except (CheckpointError, OSError) as exc:
        raise SegmentationWeightsError(f"no usable segmentation weights at {folder}: {exc}; {hint}") from exc
    return params, config, meta
