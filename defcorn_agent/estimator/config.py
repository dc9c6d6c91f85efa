"""Hyper-parameters of the DEF estimator, the normalisation of the diffusion state, input errors.

The diffusion runs on a flat, normalised state per slot, x = [c_n (3), p_n (3M), z_n (8D)] with

    c_n = (c - centre) / scene_scale,  p_n = (p - centre) / scene_scale,  z_n = z / z_scale,

where ``centre`` (3,) is the scene centre the caller gives (``model.make_cameras``; by default the
point nearest to the cameras' optical axes, which aim at the workspace centre) and ``scene_scale``
(0.3 m, about the workspace's half extent) and ``z_scale`` (set it to the spread of the target z
over the training data) are config constants, so that x ~ unit range, like the N(0, I) noise.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from defcorn_agent.errors import DefcornAgentError
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.config import default_config as oricorn_default_config
from defcorn_agent.oricorn.config import small_config as oricorn_small_config
from defcorn_agent.oricorn.state import ObjectState

VARIANTS = ("def", "nondm", "detr3d")
"""def: the diffusion estimator; nondm: one regression pass from learned queries, no time input;
detr3d: diffusion, but image features gathered at the slot's c only instead of at its M points p."""

FEATURE_GROUPS = 8
"""GroupNorm groups of the U-Net: every width must be a multiple of it."""

CONFIDENCE_TARGETS = ("matched", "quality")
"""matched: the paper's BCE target, 1 for Hungarian-matched slots, 0 otherwise. quality: the soft
target exp(−dist(slot, its nearest true object) / τ), matched or not (a duplicate of an object is
confident too, so inference removes duplicates by ``diffusion.suppress_duplicates``)."""


class EstimatorInputError(DefcornAgentError, ValueError):
    """Images or cameras given to the estimator are malformed (shapes, dtypes, counts, NaN/inf)."""


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Sizes of f_den / f_seg and of the diffusion (hashable: a static argument of jitted functions).

    ``z_channels`` and ``num_rep_points`` must match the oriCORN config that made the target states.
    ``conf_threshold`` (epsilon) is a probability: a slot is kept / not renewed iff sigmoid(logit) > it.
    The paper trains the confidence on Hungarian matches (``confidence_target="matched"``,
    ``nms_radius=0``); the default here trains it on the slot's distance to the nearest object, which
    a short training run learns far sooner, and removes the duplicates that allows at the end.
    """

    variant: str = "def"
    image_size: tuple[int, int] = (64, 112)   # H, W; multiples of 2 ** (len(unet_widths) - 1)
    num_slots: int = 16                       # N >= the most objects in a scene
    num_rep_points: int = 32                  # M
    z_channels: int = 32                      # D
    unet_widths: tuple[int, ...] = (32, 64, 128)
    feature_dim: int = 64                     # per-pixel features and token width
    pe_frequencies: int = 4                   # sinusoidal octaves of ray and point encodings
    num_heads: int = 4
    qkv_size: int = 32                        # total over the heads
    num_blocks: int = 2                       # L
    ffn_width: int = 128
    head_width: int = 128                     # the (c, p, z, conf) heads: MLPs of head_depth layers
    head_depth: int = 2
    train_timesteps: int = 100                # cosine schedule over t = 0 .. train_timesteps - 1
    cosine_offset: float = 0.008              # s of the cosine schedule (Nichol & Dhariwal)
    diffusion_steps: int = 5                  # T: DDIM steps at inference
    conf_threshold: float = 0.5               # epsilon
    confidence_target: str = "quality"        # the confidence head's training target (CONFIDENCE_TARGETS):
    quality_tau: float = 1.0                  #   "quality" exp(-dist / tau) to the nearest object, or the paper's
    nms_radius: float = 0.03                  #   "matched"; kept slots whose c lies within nms_radius (m) of a more
                                              #   confident kept slot are dropped (0: off, the paper's behaviour)
    scene_scale: float = 0.3                  # metres
    z_scale: float = 1.0
    near: float = 1e-2                        # metres: points nearer to a camera plane are not seen

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        factor = 2 ** (len(self.unet_widths) - 1)
        if any(s % factor for s in self.image_size):
            raise ValueError(f"image_size {self.image_size} must be multiples of {factor} for the U-Net")
        if any(w % FEATURE_GROUPS for w in self.unet_widths):
            raise ValueError(f"unet_widths {self.unet_widths} must be multiples of {FEATURE_GROUPS}")
        if self.qkv_size % self.num_heads:
            raise ValueError(f"qkv_size {self.qkv_size} must be a multiple of num_heads {self.num_heads}")
        if self.confidence_target not in CONFIDENCE_TARGETS:
            raise ValueError(f"confidence_target must be one of {CONFIDENCE_TARGETS}, got {self.confidence_target!r}")
        if not 1 <= self.diffusion_steps <= self.train_timesteps:
            raise ValueError("need 1 <= diffusion_steps <= train_timesteps")
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        object.__setattr__(self, "unet_widths", tuple(int(w) for w in self.unet_widths))

    @property
    def state_dim(self) -> int:
        """K = 3 + 3M + 8D, the length of one slot's flat state."""
        return 3 + 3 * self.num_rep_points + 8 * self.z_channels


def default_config(oricorn: OricornConfig | None = None, **overrides) -> EstimatorConfig:
    """The paper's estimator (64x112 images, N = 16, L = 2, 4 heads, qkv 32, T = 5), D and M from ``oricorn``."""
    oricorn = oricorn or oricorn_default_config()
    return EstimatorConfig(num_rep_points=oricorn.num_rep_points, z_channels=oricorn.z_channels, **overrides)


def small_config(oricorn: OricornConfig | None = None, **overrides) -> EstimatorConfig:
    """A tiny estimator for CPU tests: 16x28 images, 4 slots, narrow layers (targets of oriCORN's small config)."""
    fields = dict(image_size=(16, 28), num_slots=4, unet_widths=(8, 16, 32), feature_dim=16, pe_frequencies=2,
                  num_heads=2, qkv_size=8, ffn_width=32, head_width=32, train_timesteps=20)
    return default_config(oricorn or oricorn_small_config(), **{**fields, **overrides})


def to_scene_frame(points: jax.Array, center: jax.Array, config: EstimatorConfig) -> jax.Array:
    """World points (..., 3) -> normalised positions (points - center) / scene_scale."""
    return (points - center) / config.scene_scale


def split_state(x: jax.Array, config: EstimatorConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Flat states (..., K) -> their normalised parts c_n (..., 3), p_n (..., M, 3), z_n (..., 8, D)."""
    lead, m = x.shape[:-1], config.num_rep_points
    c, p, z = jnp.split(x, [3, 3 + 3 * m], axis=-1)
    return c, p.reshape(*lead, m, 3), z.reshape(*lead, 8, config.z_channels)


def flatten_state(state: ObjectState, center: jax.Array, config: EstimatorConfig) -> jax.Array:
    """ObjectState with leading axes (...) in the world -> normalised flat state (..., K); center (3,)."""
    lead = state.c.shape[:-1]
    return jnp.concatenate([
        to_scene_frame(state.c, center, config),
        to_scene_frame(state.p, center, config).reshape(*lead, -1),
        (state.z / config.z_scale).reshape(*lead, -1),
    ], axis=-1)


def unflatten_state(x: jax.Array, center: jax.Array, config: EstimatorConfig) -> ObjectState:
    """Inverse of :func:`flatten_state`: (..., K) -> ObjectState in the world frame."""
    c, p, z = split_state(x, config)
    return ObjectState(z=z * config.z_scale, c=c * config.scene_scale + center, p=p * config.scene_scale + center)
