"""Triangle-mesh queries: occupancy by generalised winding number, first ray hit by Möller–Trumbore.

Queries are processed in chunks (all triangles at once per chunk) to bound memory at
chunk * F floats per intermediate.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

RAY_EPS = 1e-7  # minimum hit distance (metres) and barycentric slack of a ray hit.


def _chunked(fn: Callable, xs: tuple[jax.Array, ...], chunk: int):
    """Apply `fn` (vmapped over the leading axis) to `xs` in chunks of `chunk` rows."""
    n = xs[0].shape[0]
    chunk = max(1, min(chunk, n))
    pad = (-n) % chunk
    xs = [jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1)) for x in xs]
    xs = [x.reshape((-1, chunk) + x.shape[1:]) for x in xs]
    out = jax.lax.map(lambda c: jax.vmap(fn)(*c), xs)
    return jax.tree.map(lambda y: y.reshape((-1,) + y.shape[2:])[:n], out)


def winding_number(vertices: jax.Array, faces: jax.Array, queries: jax.Array, chunk: int = 512) -> jax.Array:
    """Generalised winding number of a triangle mesh at each query point.

    Args: vertices (V, 3), faces (F, 3) int, queries (Q, 3). Returns (Q,) float: ~1 inside and ~0
    outside a closed, outward-oriented mesh.
    """
    tri = jnp.asarray(vertices, jnp.float32)[jnp.asarray(faces)]  # (F, 3, 3)

    def one(q):
        a, b, c = (tri[:, k] - q for k in range(3))
        la, lb, lc = (jnp.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = jnp.sum(a * jnp.cross(b, c), -1)
        den = la * lb * lc + jnp.sum(a * b, -1) * lc + jnp.sum(b * c, -1) * la + jnp.sum(c * a, -1) * lb
        return jnp.sum(jnp.arctan2(num, den)) / (2 * jnp.pi)

    return _chunked(one, (jnp.asarray(queries, jnp.float32),), chunk)


def points_inside_mesh(vertices: jax.Array, faces: jax.Array, queries: jax.Array, chunk: int = 512) -> jax.Array:
    """Occupancy of a watertight, consistently oriented mesh (either orientation).

    Args: vertices (V, 3), faces (F, 3) int, queries (Q, 3). Returns (Q,) bool.
    """
    return jnp.abs(winding_number(vertices, faces, queries, chunk)) > 0.5


def ray_mesh(vertices: jax.Array, faces: jax.Array, origins: jax.Array, dirs: jax.Array,
             chunk: int = 512) -> tuple[jax.Array, jax.Array, jax.Array]:
    """First hit of each ray on a triangle mesh (both triangle sides count).

    Args: vertices (V, 3), faces (F, 3) int, origins (R, 3), dirs (R, 3) (any non-zero length).
    Returns: hit (R,) bool; distance (R,) along the unit direction (inf where missed); normal (R, 3)
    unit normal of the hit triangle by its winding (outward on an outward-oriented mesh; 0 where missed).
    """
    tri = jnp.asarray(vertices, jnp.float32)[jnp.asarray(faces)]
    p0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = jnp.cross(e1, e2)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-30)

    def one(o, d):
        d = d / jnp.linalg.norm(d)
        pv = jnp.cross(d, e2)
        det = jnp.sum(e1 * pv, -1)
        ok = jnp.abs(det) > 1e-12
        inv = 1.0 / jnp.where(ok, det, 1.0)
        tv = o - p0
        u = jnp.sum(tv * pv, -1) * inv
        qv = jnp.cross(tv, e1)
        v = (qv @ d) * inv
        t = jnp.sum(e2 * qv, -1) * inv
        ok &= (u >= -RAY_EPS) & (v >= -RAY_EPS) & (u + v <= 1 + RAY_EPS) & (t > RAY_EPS)
        t = jnp.where(ok, t, jnp.inf)
        k = jnp.argmin(t)
        hit = jnp.isfinite(t[k])
        return hit, t[k], jnp.where(hit, n[k], 0.0)

    return _chunked(one, (jnp.asarray(origins, jnp.float32), jnp.asarray(dirs, jnp.float32)), chunk)
