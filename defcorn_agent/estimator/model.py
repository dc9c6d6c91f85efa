"""DEF networks: the U-Net image features with the segmentation head f_seg, and the slot denoiser f_den.

Flow for one image set (V views, padded views marked False in the view mask and ignored everywhere):

1. ``make_cameras`` bundles the cameras with the scene centre that normalises positions; padded
   views get a harmless placeholder camera, so garbage there cannot leak into the outputs.
2. ``image_features``: per view, rgb in [-1, 1] concatenated with a sinusoidal encoding of the
   pixel's ray (world direction, and camera origin relative to the centre in ``scene_scale``
   units) -> a 3-level U-Net with shared weights -> (V, H, W, F) maps (padded views zeroed).
   Computed once, reused by every diffusion step and sample set.
3. ``segment``: a per-pixel linear head on those maps -> (V, H, W) foreground logits.
4. ``denoise``: each slot's M points p (DETR3D variant: its centroid c only) are projected into
   every view, features are sampled bilinearly and max-pooled over the views that see the point;
   a token = features + encoding of the point + embedding of the slot's whole noisy state. L blocks
   of [object-level attention over a slot's tokens, scene-level attention over the slots' mean
   tokens, FFN], pre-norm residual, each norm an AdaNorm on the diffusion-time embedding (NonDM:
   no time input, plain affine norms). Heads give the x0-prediction (normalised c, p, z; p per
   token) and a confidence logit per slot.

Camera helpers are jnp twins of ``defcorn_env.conventions.project`` / ``pixel_rays`` (OpenCV axes,
extrinsics camera-to-world, pixel (i, j) centred at (j + 0.5, i + 0.5)). ``params`` is the
``'params'`` collection; a ``config`` of None means ``default_config()``.
"""
from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from defcorn_agent.estimator.config import (
    FEATURE_GROUPS, EstimatorConfig, default_config, flatten_state, split_state, to_scene_frame, unflatten_state,
)
from defcorn_agent.oricorn.model import MLP
from defcorn_agent.oricorn.state import ObjectState

_TINY_DEPTH = 1e-6    # |depth| below this is clamped in the division (such points are masked anyway)
_AIM_DISTANCE = 1.0   # metres in front of a camera that the default scene centre is weakly pulled to
_AIM_WEIGHT = 1e-2    # weight of that pull, relative to the optical-axis distances


# ------------------------------------------------------------------------------------ cameras
@struct.dataclass
class Cameras:
    """V camera slots and the scene frame of one image set.

    intrinsics (V, 4) (fx, fy, cx, cy); extrinsics (V, 4, 4) camera-to-world; mask (V,) bool (False =
    padded view); center (3,) world point that ``flatten_state`` subtracts from c and p.
    """

    intrinsics: jax.Array
    extrinsics: jax.Array
    mask: jax.Array
    center: jax.Array


def scene_center_from_cameras(extrinsics: jax.Array, mask: jax.Array) -> jax.Array:
    """(3,) least-squares point nearest to the optical axes of the valid views (extrinsics (V, 4, 4)).

    Scene cameras aim at the workspace centre, so this finds it from the observation alone. A weak
    pull to ``_AIM_DISTANCE`` in front of each camera keeps one view or parallel axes well posed.
    """
    origins, axes = extrinsics[:, :3, 3], extrinsics[:, :3, 2]
    w = mask.astype(jnp.float32)[:, None, None]
    perp = jnp.eye(3) - axes[:, :, None] * axes[:, None, :]                        # (V, 3, 3)
    a = jnp.sum(w * (perp + _AIM_WEIGHT * jnp.eye(3)), axis=0)
    b = jnp.sum(w[..., 0] * (jnp.einsum("vij,vj->vi", perp, origins)
                             + _AIM_WEIGHT * (origins + _AIM_DISTANCE * axes)), axis=0)
    return jnp.linalg.solve(a, b)


def make_cameras(intrinsics, extrinsics, view_mask=None, center=None) -> Cameras:
    """Cameras from (V, 4), (V, 4, 4), an optional (V,) bool mask (None: all valid) and centre (3,).

    Padded views get intrinsics (1, 1, 0, 0) and the identity pose; ``center`` None means
    :func:`scene_center_from_cameras`. Jittable.
    """
    intrinsics = jnp.asarray(intrinsics, jnp.float32)
    extrinsics = jnp.asarray(extrinsics, jnp.float32)
    mask = jnp.ones(intrinsics.shape[0], bool) if view_mask is None else jnp.asarray(view_mask, bool)
    intrinsics = jnp.where(mask[:, None], intrinsics, jnp.array([1.0, 1.0, 0.0, 0.0]))
    extrinsics = jnp.where(mask[:, None, None], extrinsics, jnp.eye(4))
    center = scene_center_from_cameras(extrinsics, mask) if center is None else jnp.asarray(center, jnp.float32)
    return Cameras(intrinsics, extrinsics, mask, center)


def project_points(points: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World points (..., 3) -> pixel (u, v) (..., 2) and depth along the optical axis (...,), one camera.

    As ``conventions.project``, except that uv stays finite where |depth| < 1e-6.
    """
    in_cam = (points - extrinsics[:3, 3]) @ extrinsics[:3, :3]
    depth = in_cam[..., 2]
    safe = jnp.where(jnp.abs(depth) < _TINY_DEPTH, _TINY_DEPTH, depth)
    uv = in_cam[..., :2] / safe[..., None] * intrinsics[:2] + intrinsics[2:]
    return uv, depth


def pixel_rays(intrinsics: jax.Array, extrinsics: jax.Array, height: int, width: int) -> tuple[jax.Array, jax.Array]:
    """Ray origin (3,) and unit world directions (H, W, 3) through every pixel centre, one camera."""
    u = jnp.arange(width, dtype=jnp.float32) + 0.5
    v = jnp.arange(height, dtype=jnp.float32) + 0.5
    fx, fy, cx, cy = intrinsics
    x = jnp.broadcast_to((u - cx) / fx, (height, width))
    y = jnp.broadcast_to(((v - cy) / fy)[:, None], (height, width))
    dirs = jnp.stack([x, y, jnp.ones_like(x)], axis=-1) @ extrinsics[:3, :3].T
    return extrinsics[:3, 3], dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)


def bilinear(feature_map: jax.Array, uv: jax.Array) -> jax.Array:
    """Features (H, W, F) at continuous pixel coordinates uv (P, 2) -> (P, F); borders replicate."""
    h, w = feature_map.shape[:2]
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5                                          # pixel-centre grid
    x0, y0 = jnp.floor(x), jnp.floor(y)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    xi = [jnp.clip(x0 + d, 0, w - 1).astype(jnp.int32) for d in (0, 1)]
    yi = [jnp.clip(y0 + d, 0, h - 1).astype(jnp.int32) for d in (0, 1)]
    top = feature_map[yi[0], xi[0]] * (1 - wx) + feature_map[yi[0], xi[1]] * wx
    bottom = feature_map[yi[1], xi[0]] * (1 - wx) + feature_map[yi[1], xi[1]] * wx
    return top * (1 - wy) + bottom * wy


def gather_features(maps: jax.Array, cameras: Cameras, points: jax.Array, near: float) -> jax.Array:
    """Max over the views that see each point of its bilinear features, and a seen flag.

    maps (V, H, W, F), points (..., 3) world -> (..., F + 1); unseen points get zero features, flag 0.
    A view sees a point iff it is valid, depth > ``near`` and the pixel lies inside the image.
    """
    lead, (h, w) = points.shape[:-1], maps.shape[1:3]
    flat = points.reshape(-1, 3)

    def one_view(feature_map, intrinsics, extrinsics, valid):
        uv, depth = project_points(flat, intrinsics, extrinsics)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        return bilinear(feature_map, uv), valid & (depth > near) & inside

    feats, seen = jax.vmap(one_view)(maps, cameras.intrinsics, cameras.extrinsics, cameras.mask)
    pooled = jnp.max(jnp.where(seen[..., None], feats, -jnp.inf), axis=0)
    any_seen = jnp.any(seen, axis=0)
    pooled = jnp.where(any_seen[:, None], pooled, 0.0)
    return jnp.concatenate([pooled, any_seen[:, None].astype(pooled.dtype)], axis=-1).reshape(*lead, -1)


def sinusoidal(x: jax.Array, num_frequencies: int) -> jax.Array:
    """(..., d) -> (..., d (1 + 2 num_frequencies)): x, sin(2^k x), cos(2^k x) for k < num_frequencies."""
    scaled = x[..., None, :] * (2.0 ** jnp.arange(num_frequencies))[:, None]
    parts = [x, jnp.sin(scaled).reshape(*x.shape[:-1], -1), jnp.cos(scaled).reshape(*x.shape[:-1], -1)]
    return jnp.concatenate(parts, axis=-1)


# ------------------------------------------------------------------------------------ modules
class ConvBlock(nn.Module):
    """Two (3x3 conv, GroupNorm per view, SiLU) layers on (V, H, W, C)."""

    width: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(2):
            x = nn.Conv(self.width, (3, 3))(x)
            x = nn.silu(nn.GroupNorm(num_groups=FEATURE_GROUPS, reduction_axes=(-3, -2, -1))(x))
        return x


class UNet(nn.Module):
    """(V, H, W, C) -> (V, H, W, out): one ConvBlock per level, 2x average-pool down, nearest up + skip."""

    widths: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        skips = []
        for width in self.widths[:-1]:
            x = ConvBlock(width)(x)
            skips.append(x)
            x = nn.avg_pool(x, (2, 2), strides=(2, 2))
        x = ConvBlock(self.widths[-1])(x)
        for width, skip in zip(reversed(self.widths[:-1]), reversed(skips)):
            x = jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)
            x = ConvBlock(width)(jnp.concatenate([x, skip], axis=-1))
        return nn.Dense(self.out)(x)


class AdaNorm(nn.Module):
    """LayerNorm without affine, then x (1 + scale) + shift with (scale, shift) = Dense(cond) (init 0)."""

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        scale, shift = jnp.split(nn.Dense(2 * x.shape[-1], kernel_init=nn.initializers.zeros)(cond), 2, axis=-1)
        return nn.LayerNorm(use_bias=False, use_scale=False)(x) * (1 + scale) + shift


class Block(nn.Module):
    """Object-level attention, scene-level attention, FFN on tokens (N, P, F); cond (F,)."""

    config: EstimatorConfig

    @nn.compact
    def __call__(self, h: jax.Array, cond: jax.Array) -> jax.Array:
        cfg = self.config
        attention = functools.partial(nn.MultiHeadDotProductAttention, num_heads=cfg.num_heads,
                                      qkv_features=cfg.qkv_size, out_features=cfg.feature_dim)
        h = h + attention(name="object_attention")(AdaNorm()(h, cond))               # within each slot
        slots = AdaNorm()(jnp.mean(h, axis=1), cond)                                 # (N, F)
        h = h + attention(name="scene_attention")(slots)[:, None, :]                 # across slots
        return h + MLP(cfg.ffn_width, 1, cfg.feature_dim, name="ffn")(AdaNorm()(h, cond))


class Denoiser(nn.Module):
    """f_den: maps (V, H, W, F), Cameras, x_t (N, K) normalised, t () -> x0_hat (N, K), logits (N,)."""

    config: EstimatorConfig

    @nn.compact
    def __call__(self, maps, cameras: Cameras, x, t):
        cfg = self.config
        n, m, width = x.shape[0], cfg.num_rep_points, cfg.feature_dim
        (c_n, p_n, _), state = split_state(x, cfg), unflatten_state(x, cameras.center, cfg)
        if cfg.variant == "detr3d":
            points, world = c_n[:, None], state.c[:, None]                           # (N, 1, 3): c only
        else:
            points, world = p_n, state.p                                             # (N, M, 3)
        h = (nn.Dense(width, name="embed_features")(gather_features(maps, cameras, world, cfg.near))
             + nn.Dense(width, name="embed_points")(sinusoidal(points, cfg.pe_frequencies))
             + nn.Dense(width, name="embed_state")(x)[:, None, :])
        if cfg.variant == "nondm":
            cond = jnp.zeros(width)
        else:
            freqs = jnp.exp(-jnp.log(1e4) * jnp.arange(width // 2) / (width // 2))
            angles = jnp.asarray(t, jnp.float32) * freqs
            cond = MLP(width, 1, width, name="time_embedding")(jnp.concatenate([jnp.sin(angles), jnp.cos(angles)]))
        for _ in range(cfg.num_blocks):
            h = Block(cfg)(h, cond)
        h = AdaNorm()(h, cond)
        slot = jnp.mean(h, axis=1)
        head = functools.partial(MLP, cfg.head_width, cfg.head_depth)
        c = head(3, name="c_head")(slot)
        z = head(8 * cfg.z_channels, name="z_head")(slot)
        if cfg.variant == "detr3d":
            p = head(3 * m, name="p_head")(slot)
        else:
            p = head(3, name="p_head")(h).reshape(n, 3 * m)                          # one point per token
        return jnp.concatenate([c, p, z], axis=-1), head(1, name="conf_head")(slot)[:, 0]


class Estimator(nn.Module):
    """The U-Net, the segmentation head, the denoiser and (NonDM) the learned queries; see the functions below."""

    config: EstimatorConfig

    def setup(self):
        cfg = self.config
        self.unet = UNet(cfg.unet_widths, cfg.feature_dim)
        self.seg_head = nn.Dense(1)
        self.denoiser = Denoiser(cfg)
        if cfg.variant == "nondm":
            self.queries = self.param("queries", nn.initializers.normal(1.0), (cfg.num_slots, cfg.state_dim))

    def features(self, rgb, cameras: Cameras):
        cfg = self.config
        v, h, w = rgb.shape[:3]
        image = rgb / 255.0 if jnp.issubdtype(rgb.dtype, jnp.integer) else rgb
        image = jnp.where(cameras.mask[:, None, None, None], image.astype(jnp.float32) * 2.0 - 1.0, 0.0)
        origins, dirs = jax.vmap(pixel_rays, in_axes=(0, 0, None, None))(cameras.intrinsics, cameras.extrinsics, h, w)
        origins = jnp.broadcast_to(to_scene_frame(origins, cameras.center, cfg)[:, None, None, :], (v, h, w, 3))
        rays = sinusoidal(jnp.concatenate([dirs, origins], axis=-1), cfg.pe_frequencies)
        maps = self.unet(jnp.concatenate([image, rays], axis=-1))
        return jnp.where(cameras.mask[:, None, None, None], maps, 0.0)

    def segment(self, maps):
        return self.seg_head(maps)[..., 0]

    def denoise(self, maps, cameras: Cameras, x, t):
        return self.denoiser(maps, cameras, x, t)

    def learned_queries(self):
        return self.queries

    def __call__(self, rgb, cameras: Cameras, x, t):
        """Touches every parameter once (used by ``init_params``)."""
        maps = self.features(rgb, cameras)
        return self.segment(maps), self.denoise(maps, cameras, x, t)


# ------------------------------------------------------------------------------------ functions
@functools.lru_cache(maxsize=None)
def _module(config: EstimatorConfig) -> Estimator:
    return Estimator(config)


def _apply(params, method: str, *args, config: EstimatorConfig | None):
    return _module(config or default_config()).apply({"params": params}, *args, method=getattr(Estimator, method))


@functools.lru_cache(maxsize=None)
def _jitted_init(config: EstimatorConfig):
    return jax.jit(_module(config).init)


def init_params(rng: jax.Array, config: EstimatorConfig | None = None):
    """Random parameters (the ``'params'`` collection) for ``config``; deterministic in ``rng``.

    The initialisers draw from an 'rbg' key made from ``rng``: XLA:CPU compiles this init ~6x
    faster than with threefry keys (15 s -> 2.5 s for the small U-Net).
    """
    config = config or default_config()
    rng = jax.random.wrap_key_data(jax.random.bits(rng, (4,), jnp.uint32), impl="rbg")
    cameras = make_cameras(jnp.array([[1.0, 1.0, 0.0, 0.0]]), jnp.eye(4)[None], center=jnp.zeros(3))
    rgb = jnp.zeros((1, *config.image_size, 3), jnp.float32)
    x = jnp.zeros((config.num_slots, config.state_dim))
    return _jitted_init(config)(rng, rgb, cameras, x, jnp.zeros(()))["params"]


def image_features(params, rgb, cameras: Cameras, config: EstimatorConfig | None = None) -> jax.Array:
    """rgb (V, H, W, 3) uint8 (or float in [0, 1]) -> per-pixel features (V, H, W, F), zero on padded views."""
    return _apply(params, "features", jnp.asarray(rgb), cameras, config=config)


def segment(params, features: jax.Array, config: EstimatorConfig | None = None) -> jax.Array:
    """f_seg: features (V, H, W, F) -> foreground logits (V, H, W) (train with BCE against masks > 0)."""
    return _apply(params, "segment", features, config=config)


@functools.partial(jax.jit, static_argnames="config")
def foreground_probability(params, rgb, intrinsics, extrinsics, view_mask=None, config: EstimatorConfig | None = None):
    """sigmoid(f_seg) (V, H, W) of views rgb (V, H, W, 3) with intrinsics (V, 4), extrinsics (V, 4, 4) and an
    optional view_mask (V,) bool (jitted): the masks the refinement of DEF's samples matches."""
    cameras = make_cameras(intrinsics, extrinsics, view_mask)
    return jax.nn.sigmoid(segment(params, image_features(params, rgb, cameras, config), config))


def denoise_flat(params, features, cameras: Cameras, x_t, t, config: EstimatorConfig | None = None):
    """f_den on normalised flat states: x_t (N, K), t () -> x0_hat (N, K), confidence logits (N,)."""
    return _apply(params, "denoise", features, cameras, x_t, t, config=config)


def denoise(params, features, cameras: Cameras, noisy_state, t, config: EstimatorConfig | None = None):
    """f_den: noisy slots (N, K) normalised, or an ObjectState with leading (N,) in the world -> (x0_hat, logits).

    x0_hat is an ObjectState with leading (N,) in the world frame; logits (N,).
    """
    config = config or default_config()
    x_t = flatten_state(noisy_state, cameras.center, config) if isinstance(noisy_state, ObjectState) else noisy_state
    x0, logits = denoise_flat(params, features, cameras, x_t, t, config)
    return unflatten_state(x0, cameras.center, config), logits


def learned_queries(params, config: EstimatorConfig) -> jax.Array:
    """NonDM's learned initial slots (N, K), normalised; ValueError for the diffusion variants."""
    if config.variant != "nondm":
        raise ValueError(f"variant {config.variant!r} has no learned queries (only 'nondm')")
    return _apply(params, "learned_queries", config=config)
