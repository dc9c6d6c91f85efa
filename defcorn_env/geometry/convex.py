"""GJK distance and collision between convex hulls of point sets, and between sets of convex parts.

Every point set stands for its convex hull. The simplex sub-problem is solved without branches:
the origin is projected onto each of the 15 faces of the (up to) tetrahedral simplex, and the
nearest projection that falls inside its face wins, so degenerate faces only drop out.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_env.errors import InvalidMeshError

COLLISION_TOL = 1e-6  # metres: hulls closer than this count as touching, i.e. colliding.

_EDGES = np.array(list(itertools.combinations(range(4), 2)))
_TRIS = np.array(list(itertools.combinations(range(4), 3)))


def _support(verts: jax.Array, d: jax.Array) -> jax.Array:
    """Vertex of `verts` (N, 3) furthest along `d` (3,)."""
    return verts[jnp.argmax(verts @ d)]


def _closest_on_simplex(s: jax.Array, active: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Point of the hull of the active simplex vertices nearest the origin.

    Args: s (4, 3) vertices, active (4,) bool. Returns (point (3,), weights (4,)), the weights being
    barycentric over the 4 slots (zero off the supporting face).
    """
    tiny = jnp.finfo(s.dtype).eps
    cands, weights, ok = [], [], []
    # Vertices.
    cands.append(s)
    weights.append(jnp.eye(4, dtype=s.dtype))
    ok.append(active)
    # Edges.
    p0, p1 = s[_EDGES[:, 0]], s[_EDGES[:, 1]]
    d = p1 - p0
    dd = jnp.sum(d * d, -1)
    t = -jnp.sum(p0 * d, -1) / jnp.where(dd > 0, dd, 1.0)
    lam = jnp.stack([1 - t, t], -1)
    cands.append(p0 + t[:, None] * d)
    weights.append(jnp.einsum("ek,ekj->ej", lam, jax.nn.one_hot(_EDGES, 4, dtype=s.dtype)))
    ok.append(active[_EDGES].all(-1) & (dd > tiny * jnp.sum(p0 * p0 + p1 * p1, -1)) & (lam > 0).all(-1))
    # Triangles, by the 2x2 normal equations of the affine hull.
    p0, e1, e2 = s[_TRIS[:, 0]], s[_TRIS[:, 1]] - s[_TRIS[:, 0]], s[_TRIS[:, 2]] - s[_TRIS[:, 0]]
    g11, g12, g22 = jnp.sum(e1 * e1, -1), jnp.sum(e1 * e2, -1), jnp.sum(e2 * e2, -1)
    r1, r2 = -jnp.sum(p0 * e1, -1), -jnp.sum(p0 * e2, -1)
    det = g11 * g22 - g12 * g12
    good = det > 1e-5 * g11 * g22
    det = jnp.where(good, det, 1.0)
    u, v = (r1 * g22 - r2 * g12) / det, (r2 * g11 - r1 * g12) / det
    lam = jnp.stack([1 - u - v, u, v], -1)
    cands.append(p0 + u[:, None] * e1 + v[:, None] * e2)
    weights.append(jnp.einsum("tk,tkj->tj", lam, jax.nn.one_hot(_TRIS, 4, dtype=s.dtype)))
    ok.append(active[_TRIS].all(-1) & good & (lam > 0).all(-1))
    # Tetrahedron: the origin itself when it lies inside.
    e = s[1:] - s[0]
    vol = jnp.linalg.det(e)
    scale = jnp.prod(jnp.linalg.norm(e, axis=-1))
    good = jnp.abs(vol) > 1e-5 * scale
    bary = jnp.linalg.solve(jnp.where(good, e.T, jnp.eye(3, dtype=s.dtype)), -s[0])
    lam = jnp.concatenate([1 - bary.sum(keepdims=True), bary])
    cands.append(jnp.zeros((1, 3), s.dtype))
    weights.append(lam[None])
    ok.append((active.all() & good & (lam > 0).all())[None])

    cands, weights, ok = (jnp.concatenate(x) for x in (cands, weights, ok))
    norm2 = jnp.where(ok, jnp.sum(cands * cands, -1), jnp.inf)
    best = jnp.argmin(norm2)
    return cands[best], weights[best]


def convex_distance(verts_a: jax.Array, verts_b: jax.Array, max_iters: int = 32, rel_tol: float = 1e-5) -> jax.Array:
    """Euclidean distance between the convex hulls of two point sets (0 where they overlap).

    Args:
        verts_a: (Na, 3) points; verts_b: (Nb, 3) points, in one frame. Padding by repeating a
            point leaves a hull unchanged.
        max_iters: fixed bound on GJK iterations; rel_tol: relative duality gap that stops them.
    Returns: () float, an upper bound that is tight to `rel_tol` once GJK converges.
    """
    verts_a = jnp.asarray(verts_a, jnp.float32)
    verts_b = jnp.asarray(verts_b, jnp.float32)

    def support(d):
        return _support(verts_a, d) - _support(verts_b, -d)

    w0 = support(jnp.mean(verts_b, 0) - jnp.mean(verts_a, 0) + jnp.array([1e-9, 0, 0], jnp.float32))
    simplex = jnp.zeros((4, 3), jnp.float32).at[0].set(w0)
    active = jnp.array([True, False, False, False])

    def cond(state):
        it, _, _, _, done = state
        return (it < max_iters) & ~done

    def body(state):
        it, simplex, active, _, _ = state
        v, lam = _closest_on_simplex(simplex, active)
        active = lam > 0
        vv = v @ v
        w = support(-v)
        done = (vv <= COLLISION_TOL**2) | (vv - v @ w <= rel_tol * vv)
        slot = jnp.argmin(active)  # a free slot: at most 3 slots support a non-zero v
        simplex = jnp.where(done, simplex, simplex.at[slot].set(w))
        active = jnp.where(done, active, active.at[slot].set(True))
        return it + 1, simplex, active, v, done

    state = (0, simplex, active, w0, False)
    _, simplex, active, v, done = jax.lax.while_loop(cond, body, state)
    v = jnp.where(done, v, _closest_on_simplex(simplex, active)[0])
    return jnp.linalg.norm(v)


def convex_collision(verts_a: jax.Array, verts_b: jax.Array, max_iters: int = 32) -> jax.Array:
    """Whether the convex hulls of `verts_a` (Na, 3) and `verts_b` (Nb, 3) touch. Returns () bool."""
    return convex_distance(verts_a, verts_b, max_iters) <= COLLISION_TOL


def parts_distance(parts_a: jax.Array, mask_a: jax.Array, parts_b: jax.Array, mask_b: jax.Array,
                   max_iters: int = 32) -> jax.Array:
    """Smallest hull distance over all pairs of valid convex parts (inf if either set is empty).

    Args: parts_a (Pa, Na, 3), mask_a (Pa,) bool, parts_b (Pb, Nb, 3), mask_b (Pb,) bool; padded parts
    (mask False) are ignored. Returns () float.
    """
    pa, pb = parts_a.shape[0], parts_b.shape[0]
    ia, ib = jnp.repeat(jnp.arange(pa), pb), jnp.tile(jnp.arange(pb), pa)
    dist = jax.vmap(lambda a, b: convex_distance(a, b, max_iters))(parts_a[ia], parts_b[ib])
    valid = jnp.asarray(mask_a)[ia] & jnp.asarray(mask_b)[ib]
    return jnp.min(jnp.where(valid, dist, jnp.inf))


def parts_collide(parts_a: jax.Array, mask_a: jax.Array, parts_b: jax.Array, mask_b: jax.Array,
                  max_iters: int = 32) -> jax.Array:
    """Whether any valid part of set A touches any valid part of set B (shapes as `parts_distance`)."""
    return parts_distance(parts_a, mask_a, parts_b, mask_b, max_iters) <= COLLISION_TOL


def pad_parts(parts, num_parts: int | None = None, num_verts: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stack convex parts of unequal sizes into fixed shapes for batching (numpy, outside jit).

    Args: parts, a sequence of (Ni, 3) arrays; num_parts >= len(parts) and num_verts >= max Ni
    (default: the actual sizes). Each part is padded by repeating its first vertex, and missing
    parts are copies of the first part with mask False.
    Returns: (parts (P, N, 3) float32, mask (P,) bool).
    Raises: InvalidMeshError on an empty part list or part, a non-(N, 3) part, or sizes too small.
    """
    parts = [np.asarray(p, np.float32) for p in parts]
    if not parts or any(p.ndim != 2 or p.shape[0] == 0 or p.shape[1] != 3 for p in parts):
        raise InvalidMeshError("convex parts must be a non-empty list of non-empty (N, 3) arrays")
    num_parts = len(parts) if num_parts is None else num_parts
    num_verts = max(len(p) for p in parts) if num_verts is None else num_verts
    if num_parts < len(parts) or num_verts < max(len(p) for p in parts):
        raise InvalidMeshError(f"{len(parts)} parts of up to {max(len(p) for p in parts)} vertices "
                               f"do not fit ({num_parts}, {num_verts})")
    out = np.empty((num_parts, num_verts, 3), np.float32)
    for i in range(num_parts):
        p = parts[i] if i < len(parts) else parts[0]
        out[i, :len(p)] = p
        out[i, len(p):] = p[0]
    return out, np.arange(num_parts) < len(parts)
