"""Surface clouds of oriCORN states, sampled from f_occ (the paper's appendix "point cloud sampling").

Used by DEF-oriON's collision checker (``planning.orion``) and by the estimation metrics' boxes.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from defcorn_agent.oricorn.state import ObjectState

# Sampling box half-size around c: max(_MIN_HALF_EXTENT, 2 * max|p - c| + _MARGIN), metres.
_MIN_HALF_EXTENT = 0.15
_MARGIN = 0.05


def occupancy_point_cloud(
    occ_fn: Callable[[ObjectState, jax.Array], jax.Array],
    state: ObjectState,
    key: jax.Array,
    num_points: int = 1024,
    grid_resolution: int = 32,
    projection_steps: int = 4,
    half_extent: float | None = None,
) -> jax.Array:
    """(num_points, 3) surface points of one object state, sampled from f_occ (paper's appendix).

    Hierarchical as in ShAPO: a coarse ``grid_resolution``^3 grid in a cube around c (half-size
    ``half_extent``, default from the spread of p: max(0.15, 2 max|p - c| + 0.05) m) is classified by
    occupancy probability > 0.5 (logit > 0); grid points with a 6-neighbour of the other label (cube
    outside = outside) are the near-surface cells. ``num_points`` of them are drawn (with
    replacement) and jittered uniformly within their cell (the finer resampling), then projected
    onto the 0.5 level set by ``projection_steps`` Newton steps along the logit's gradient (the
    surface normal), each clipped to one cell. If no surface cell exists every point is c.

    ``occ_fn(state, queries (Q, 3)) -> (Q,)`` logits, positive inside, each query independent of the
    others (true of f_occ), written in JAX; e.g. ``lambda s, q: model.occupancy(params, s, q, cfg)``.
    Pure JAX with static shapes: jit it with ``occ_fn`` and the integer arguments fixed, vmap it
    over states.
    """
    n = grid_resolution
    c = state.c
    if half_extent is None:
        spread = jnp.max(jnp.linalg.norm(state.p - c, axis=-1))
        half = jnp.maximum(_MIN_HALF_EXTENT, 2.0 * spread + _MARGIN)
    else:
        half = jnp.asarray(half_extent, dtype=c.dtype)
    axis = (jnp.arange(n, dtype=c.dtype) + 0.5) / n * 2.0 - 1.0
    grid = c + half * jnp.stack(jnp.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = (occ_fn(state, grid) > 0).reshape(n, n, n)
    padded = jnp.pad(inside, 1)
    surface = jnp.zeros_like(inside)
    for dim in range(3):
        for shift in (0, 2):
            index = [slice(1, n + 1)] * 3
            index[dim] = slice(shift, shift + n)
            surface = surface | (padded[tuple(index)] != inside)
    weights = surface.reshape(-1).astype(c.dtype)
    found = weights.sum() > 0
    weights = jnp.where(found, weights, 1.0)
    cell = 2.0 * half / n
    k_pick, k_jitter = jax.random.split(key)
    idx = jax.random.choice(k_pick, n**3, (num_points,), p=weights / weights.sum())
    points = grid[idx] + cell * jax.random.uniform(k_jitter, (num_points, 3), c.dtype, -0.5, 0.5)

    def newton(_, x):
        logits, pullback = jax.vjp(lambda q: occ_fn(state, q), x)
        (grad,) = pullback(jnp.ones_like(logits))
        step = -logits[:, None] * grad / (jnp.sum(grad**2, axis=-1, keepdims=True) + 1e-12)
        length = jnp.linalg.norm(step, axis=-1, keepdims=True)
        return x + step * jnp.minimum(1.0, cell / jnp.maximum(length, 1e-12))

    points = jax.lax.fori_loop(0, projection_steps, newton, points)
    return jnp.where(found, points, jnp.broadcast_to(c, points.shape))


__all__ = ["occupancy_point_cloud"]
