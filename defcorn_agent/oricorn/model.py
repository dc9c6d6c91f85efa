"""oriCORN networks: the FER-VN encoder f_enc and the decoders f_occ, f_ray, f_col, f_plane.

Every module works on ONE object (or one pair) without batch axes; batch with ``jax.vmap`` (the
pure functions at the bottom do, for the common cases). The encoder is SO(3)-equivariant and
translation-invariant in z; every decoder is invariant to a rigid motion applied to all of its
inputs (the ray normal rotates with it). ``params`` below is the ``'params'`` collection; a
``config`` of None means ``default_config()`` (pass the one the params were made with).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from defcorn_agent.oricorn.config import OricornConfig, default_config
from defcorn_agent.oricorn.equivariant import (
    EXACT, L2_BASIS, FERLift, VNGate, VNPool, VNResBlock, block_inner, canonicalize, frame_from_vectors, safe_norm,
    safe_normalize, spherical_harmonics, vn_linear,
)
from defcorn_agent.oricorn.state import ObjectState


class MLP(nn.Module):
    """``depth`` hidden SiLU layers of ``width``, then a linear layer to ``out`` features."""

    width: int
    depth: int
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(self.depth):
            x = nn.silu(nn.Dense(self.width)(x))
        return nn.Dense(self.out)(x)


class Encoder(nn.Module):
    """f_enc: surface cloud (N, 3), N > knn_k, and centroid (3,) -> z (8, D).

    kNN graph on the cloud centred at c; the mean FER lift of each point's neighbour offsets and
    the lift of its own offset from c; equivariant ResNet blocks; pooling over the points.
    """

    config: OricornConfig

    @nn.compact
    def __call__(self, points: jax.Array, centroid: jax.Array) -> jax.Array:
        cfg = self.config
        x = points - centroid                                              # (N, 3)
        sq = jnp.sum(x * x, axis=-1)
        d2 = sq[:, None] + sq[None, :] - 2.0 * jnp.matmul(x, x.T, precision=EXACT)
        # k + 1 nearest, the point itself among them: its zero offset lifts to zero. (Slicing it off
        # the top_k result made XLA on the CPU fall back to a full sort, 10x slower.)
        _, idx = jax.lax.top_k(-d2, cfg.knn_k + 1)
        rel = x[idx] - x[:, None, :]                                       # (N, k + 1, 3)
        lift = functools.partial(FERLift, cfg.enc_width, cfg.radial_hidden, cfg.length_scale)
        local = lift(name="edge_lift")(rel, neighbour_mean=True)           # (N, 8, C)
        position = lift(name="point_lift")(x)                              # (N, 8, C)
        h = vn_linear(cfg.enc_width)(jnp.concatenate([local, position], axis=-1))
        for _ in range(cfg.enc_blocks):
            h = VNResBlock()(h)
        return vn_linear(cfg.z_channels)(VNGate()(VNPool()(h)))            # (8, D)


class ZFeatures(nn.Module):
    """The decoders' equivariant map of z, (8, D) -> (8, H), and its invariants (2H,)."""

    width: int

    @nn.compact
    def __call__(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = vn_linear(self.width)(z)
        h = h + vn_linear(self.width)(VNGate()(h))
        return h, block_inner(h, vn_linear(self.width)(h)).reshape(-1)


class OccDecoder(nn.Module):
    """f_occ: state and queries (Q, 3) -> (Q,) logits (positive = inside)."""

    config: OricornConfig

    @nn.compact
    def __call__(self, s: ObjectState, queries: jax.Array) -> jax.Array:
        cfg = self.config
        zf, z_inv = ZFeatures(cfg.dec_width)(s.z)
        u = queries - s.c                                                  # (Q, 3)
        lifted = FERLift(cfg.dec_width, cfg.radial_hidden, cfg.length_scale)(u)
        probe = block_inner(lifted, zf).reshape(u.shape[0], -1)           # (Q, 2H)
        near = jnp.min(safe_norm(queries[:, None, :] - s.p[None]), axis=-1)
        scalars = jnp.stack([safe_norm(u), near], axis=-1) / cfg.length_scale
        feats = jnp.concatenate([probe, jnp.broadcast_to(z_inv, probe.shape), scalars], axis=-1)
        return MLP(cfg.mlp_width, cfg.mlp_depth, 1)(feats)[:, 0]


class RayPrediction(NamedTuple):
    """f_ray outputs for R rays: hit logits (R,), depth along the ray (R,), outward normal (R, 3)."""

    hit: jax.Array
    depth: jax.Array
    normal: jax.Array


class RayDecoder(nn.Module):
    """f_ray: state, ray origins (R, 3) and directions (R, 3) -> RayPrediction.

    Each ray gets the frame (d, r^, d x r^) with r the offset from c to the ray's closest point;
    the equivariant map of z is expressed in it (a complete invariant; as r -> 0 the r-axes
    shrink to zero continuously), next to z's invariants, |r|, t* (the ray parameter of that
    closest point) and the rep points' least distance to the ray line. Depth = t* + a predicted
    offset; the normal is predicted in the frame and rotated back, so it is equivariant.
    """

    config: OricornConfig

    @nn.compact
    def __call__(self, s: ObjectState, origins: jax.Array, directions: jax.Array) -> RayPrediction:
        cfg = self.config
        d = safe_normalize(directions)
        t_star = jnp.sum((s.c - origins) * d, axis=-1)                    # (R,)
        r = origins + t_star[:, None] * d - s.c                            # (R, 3)
        frame = frame_from_vectors(d, r, cfg.frame_eps)                    # (R, 3, 3)
        zf, z_inv = ZFeatures(cfg.dec_width)(s.z)
        zc = canonicalize(zf, frame).reshape(d.shape[0], -1)              # (R, 8H)
        rel_p = s.p[None] - origins[:, None, :]                           # (R, M, 3)
        line_dist = safe_norm(rel_p - jnp.sum(rel_p * d[:, None], axis=-1, keepdims=True) * d[:, None])
        scalars = jnp.stack([safe_norm(r), t_star, jnp.min(line_dist, axis=-1)], axis=-1) / cfg.length_scale
        feats = jnp.concatenate([zc, jnp.broadcast_to(z_inv, (d.shape[0], z_inv.shape[0])), scalars], axis=-1)
        out = MLP(cfg.mlp_width, cfg.mlp_depth, 5)(feats)
        normal = safe_normalize(jnp.einsum("rij,rj->ri", frame, out[:, 2:], precision=EXACT))
        return RayPrediction(hit=out[:, 0], depth=t_star + cfg.length_scale * out[:, 1], normal=normal)


def pair_frame(a: ObjectState, b: ObjectState, z_axes: jax.Array, config: OricornConfig):
    """Canonical frame of the ordered pair (A, B): origin (3,) at the centroids' midpoint, axes (3, 3).

    Primary axis: c_B - c_A. Secondary axis: towards the representative point (of either object)
    farthest from the line through the centroids. ``z_axes`` (8, 2) are two equivariant features
    learned from z; each axis also gets a unit vector from them with weight ``fallback_eps``
    (metres), which only matters where the geometric one is shorter: the l=1 part of column 0
    when c_A ~ c_B, and for the secondary the l=1 part of column 1 plus the l=2 part of column 1
    (a symmetric matrix S) applied to the primary axis, S u1, which stays non-zero for centrally
    symmetric shapes (boxes, cylinders: no l=1 content) whose parts all sit at c.
    """
    origin = 0.5 * (a.c + b.c)
    u1 = safe_normalize(b.c - a.c + config.fallback_eps * safe_normalize(z_axes[:3, 0]), config.frame_eps)
    cand = jnp.concatenate([a.p, b.p], axis=0) - origin                  # (2M, 3)
    perp = cand - jnp.sum(cand * u1, axis=-1, keepdims=True) * u1
    farthest = cand[jnp.argmax(jnp.sum(perp * perp, axis=-1))]
    s1 = jnp.einsum("i,iab->ab", z_axes[3:, 1], L2_BASIS, precision=EXACT)
    fallback = safe_normalize(z_axes[:3, 1] + jnp.matmul(s1, u1, precision=EXACT))
    return origin, frame_from_vectors(u1, farthest + config.fallback_eps * fallback, config.frame_eps)


class ColDecoder(nn.Module):
    """f_col: two states -> collision logit; invariant to a common rigid motion, symmetric in A, B.

    For each order of the pair both states are moved into ``pair_frame``; each becomes a token
    from its canonical z (flattened), centroid and max-pooled representative points; an MLP maps
    the two tokens to a logit, and the logits of both orders are averaged.
    """

    config: OricornConfig

    @nn.compact
    def __call__(self, a: ObjectState, b: ObjectState) -> jax.Array:
        cfg = self.config
        axes = vn_linear(2, name="frame_axes")
        point_mlp = MLP(cfg.mlp_width // 2, 1, cfg.mlp_width // 2)
        token_mlp = MLP(cfg.mlp_width, 2, cfg.mlp_width)
        stack = lambda x, y: jnp.stack([x, y])
        firsts, seconds = jax.tree_util.tree_map(stack, a, b), jax.tree_util.tree_map(stack, b, a)  # both orders
        frame_of = functools.partial(pair_frame, z_axes=axes(a.z) + axes(b.z), config=cfg)
        origin, frame = jax.vmap(frame_of)(firsts, seconds)               # (2, 3), (2, 3, 3)
        to_pair = jnp.swapaxes(frame, -1, -2)

        def token(s: ObjectState) -> jax.Array:                            # (2, width), one per order
            local = s.transform(to_pair, -jnp.einsum("oij,oj->oi", to_pair, origin, precision=EXACT))
            points = jnp.max(point_mlp(local.p / cfg.length_scale), axis=-2)
            return token_mlp(jnp.concatenate([local.z.reshape(2, -1), local.c / cfg.length_scale, points], axis=-1))

        logits = MLP(cfg.mlp_width, cfg.mlp_depth, 1)(jnp.concatenate([token(firsts), token(seconds)], axis=-1))
        return jnp.mean(logits)


class PlaneDecoder(nn.Module):
    """f_plane: state, plane point (3,), normal (3,) -> logit that the object reaches the solid side.

    The solid half-space is {x : (x - plane_point) . n < 0} (n points out of the solid), the label
    of ``defcorn_env.geometry.object_below_plane``. Invariants: z probed along n, the height of c,
    and the heights of the representative points.
    """

    config: OricornConfig

    @nn.compact
    def __call__(self, s: ObjectState, plane_point: jax.Array, plane_normal: jax.Array) -> jax.Array:
        cfg = self.config
        n = safe_normalize(plane_normal)
        zf, z_inv = ZFeatures(cfg.dec_width)(s.z)
        probe = block_inner(spherical_harmonics(n)[:, None], zf).reshape(-1)
        heights = jnp.sum((s.p - s.c) * n, axis=-1)
        scalars = jnp.stack([jnp.sum((s.c - plane_point) * n), jnp.min(heights), jnp.mean(heights), jnp.max(heights)])
        feats = jnp.concatenate([probe, z_inv, scalars / cfg.length_scale])
        return MLP(cfg.mlp_width, cfg.mlp_depth, 1)(feats)[0]


class Oricorn(nn.Module):
    """All five networks under one parameter tree; call a method with ``apply(..., method=...)``."""

    config: OricornConfig

    def setup(self):
        self.encoder = Encoder(self.config)
        self.occ_decoder = OccDecoder(self.config)
        self.ray_decoder = RayDecoder(self.config)
        self.col_decoder = ColDecoder(self.config)
        self.plane_decoder = PlaneDecoder(self.config)

    def encode(self, points, centroid, rep_points) -> ObjectState:
        return ObjectState(z=self.encoder(points, centroid), c=centroid, p=rep_points)

    def occupancy(self, s, queries):
        return self.occ_decoder(s, queries)

    def ray(self, s, origins, directions):
        return self.ray_decoder(s, origins, directions)

    def collision(self, a, b):
        return self.col_decoder(a, b)

    def plane(self, s, plane_point, plane_normal):
        return self.plane_decoder(s, plane_point, plane_normal)

    def __call__(self, points, centroid, rep_points):
        """Touches every network once (used by ``init_params``)."""
        s = self.encode(points, centroid, rep_points)
        q = points[:2]
        return (self.occupancy(s, q), self.ray(s, q, q), self.collision(s, s), self.plane(s, q[0], q[1]))


@functools.lru_cache(maxsize=None)
def _module(config: OricornConfig) -> Oricorn:
    return Oricorn(config)


def _apply(params, method: str, *args, config: OricornConfig | None):
    module = _module(config or default_config())
    return module.apply({"params": params}, *args, method=getattr(Oricorn, method))


@functools.lru_cache(maxsize=None)
def _jitted_init(config: OricornConfig):
    return jax.jit(_module(config).init)


def init_params(rng: jax.Array, config: OricornConfig | None = None):
    """Random parameters (the ``'params'`` collection) for ``config``."""
    config = config or default_config()
    points = jax.random.normal(rng, (config.knn_k + 2, 3)) * config.length_scale
    return _jitted_init(config)(rng, points, jnp.zeros(3), points[:2])["params"]


def encode(params, points, centroid, rep_points, config=None) -> ObjectState:
    """f_enc for one object: points (N, 3), centroid (3,), rep_points (M, 3) -> ObjectState."""
    return _apply(params, "encode", points, centroid, rep_points, config=config)


def occupancy(params, s: ObjectState, queries, config=None) -> jax.Array:
    """f_occ for one object: queries (Q, 3) -> (Q,) logits (positive = inside)."""
    return _apply(params, "occupancy", s, queries, config=config)


def ray(params, s: ObjectState, origins, directions, config=None) -> RayPrediction:
    """f_ray for one object: origins (R, 3), directions (R, 3) -> RayPrediction."""
    return _apply(params, "ray", s, origins, directions, config=config)


def collision(params, a: ObjectState, b: ObjectState, config=None) -> jax.Array:
    """f_col for one pair -> () logit (positive = in collision)."""
    return _apply(params, "collision", a, b, config=config)


def plane(params, s: ObjectState, plane_point, plane_normal, config=None) -> jax.Array:
    """f_plane for one object and plane -> () logit (positive = reaches the solid side)."""
    return _apply(params, "plane", s, plane_point, plane_normal, config=config)


def encode_batch(params, points, centroids, rep_points, config=None) -> ObjectState:
    """f_enc over a leading axis: (B, N, 3), (B, 3), (B, M, 3) -> ObjectState with leading (B,)."""
    return jax.vmap(lambda x, c, p: encode(params, x, c, p, config))(points, centroids, rep_points)


encode_batch_jit = jax.jit(encode_batch, static_argnames="config")
"""``encode_batch`` compiled once per input shape and config (``config`` static), for use outside a jit."""


def pairwise_collision(params, states_a: ObjectState, states_b: ObjectState, config=None) -> jax.Array:
    """f_col for every pair of two state sets with leading axes (N,) and (M,) -> (N, M) logits."""
    col = lambda a, b: collision(params, a, b, config)
    return jax.vmap(jax.vmap(col, in_axes=(None, 0)), in_axes=(0, None))(states_a, states_b)


def plane_batch(params, states: ObjectState, plane_points, plane_normals, config=None) -> jax.Array:
    """f_plane of every state (leading (N,)) against every plane (L, 3), (L, 3) -> (N, L) logits."""
    pln = lambda s, q, n: plane(params, s, q, n, config)
    return jax.vmap(jax.vmap(pln, in_axes=(None, 0, 0)), in_axes=(0, None, None))(states, plane_points, plane_normals)
