"""The latent collision checker: configurations (Q, 7) against H scene hypotheses in one jitted call.

Robot-object pairs go through f_col; static solids (shelf boards, walls, the table, the floor)
are given by supporting planes, and a link reaches a solid when f_plane says it reaches the inner
side of every plane. A box gets 26: its 6 faces and the planes touching it at its 12 edges and 8
corners (normals the sums of the adjacent face normals), so that a link beside an edge or corner
is separated too; what remains conservative is a link that only a skew axis would separate (with
exact per-plane answers, 2.6 % of sampled shelf configurations against 7.0 % with the faces alone).
Pairs the decoders were not trained on are decided exactly from bounds: each link is held by a
capsule and a sphere about its centroid, each object by a sphere; bounds that do not meet are free,
a link bound above some plane of a solid is free of it, one below every plane is inside it. f_col
only runs on the pairs left (a gather of the close pairs), f_plane once per link and solid, on its
most separating plane. A configuration is free only if it is free in every hypothesis.
"""
from __future__ import annotations

import functools
import itertools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import collision, plane
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_agent.planning.latent_robot import LINK_NAMES, LatentRobot, link_poses

_DIRECTIONS = np.array([d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)], np.float32)
BOX_NORMALS = _DIRECTIONS / np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)
"""(26, 3) unit normals of a box's supporting planes: 6 faces, 12 edges, 8 corners."""
MOVING_LINKS = tuple(name != "panda/link0" for name in LINK_NAMES)
"""Links checked by default: link0 is welded to its mount and never moves."""


@struct.dataclass
class Obstacles:
    """A scene's obstacles under H hypotheses: K latent objects and P static convex solids.

    objects: ObjectState with leading (H, K); object_radius (H, K) bounding radii (m) about c;
    object_mask (H, K) bool. face_point, face_normal (P, F, 3): the solids' supporting planes,
    normals pointing out of the solid; face_mask (P, F) bool (a half-space such as the floor uses one).
    """

    objects: ObjectState
    object_radius: jax.Array
    object_mask: jax.Array
    face_point: jax.Array
    face_normal: jax.Array
    face_mask: jax.Array

    def without(self, slots) -> "Obstacles":
        """The same obstacles with object slot ``slots[h]`` of every hypothesis h masked out (slots (H,))."""
        slots = np.asarray(slots).reshape(-1)
        h = self.object_mask.shape[0]
        if slots.shape != (h,):
            raise PlanningInputError(f"need one slot per hypothesis ({h}), got {slots.shape}")
        return self.replace(object_mask=self.object_mask.at[np.arange(h), slots].set(False))


def box_faces(centers, halves) -> tuple[np.ndarray, np.ndarray]:
    """Supporting planes of axis-aligned boxes: centers, halves (P, 3) -> points, outward normals (P, 26, 3).

    Each plane touches its box: point = centre + n (|n| . half), the box's support along n.
    """
    centers, halves = np.asarray(centers, np.float32).reshape(-1, 3), np.asarray(halves, np.float32).reshape(-1, 3)
    if np.any(halves <= 0):
        raise PlanningInputError("box half-sizes must be positive")
    faces = len(BOX_NORMALS)
    normals = np.broadcast_to(BOX_NORMALS, (len(centers), faces, 3))
    support = np.abs(BOX_NORMALS) @ halves.T                                   # (26, P)
    points = centers[:, None] + normals * support.T[..., None]
    return points.astype(np.float32), normals.astype(np.float32).copy()


def make_obstacles(objects: ObjectState, object_radius, object_mask=None, box_centers=(), box_halves=(),
                   floor_height: float | None = 0.0, max_objects: int | None = None,
                   max_solids: int | None = None) -> Obstacles:
    """Obstacles from object states (H, K) (or (K,) for one hypothesis) and axis-aligned boxes (P, 3).

    ``floor_height`` adds the half-space z < floor_height (None: no floor). ``max_objects`` /
    ``max_solids`` pad with masked entries, so that scenes of different sizes share one compiled checker.
    """
    if objects.c.ndim == 2:
        objects = jax.tree.map(lambda x: x[None], objects)
        object_radius = np.asarray(object_radius)[None]
        object_mask = None if object_mask is None else np.asarray(object_mask)[None]
    h, k = objects.c.shape[:2]
    radius = np.broadcast_to(np.asarray(object_radius, np.float32), (h, k))
    mask = np.ones((h, k), bool) if object_mask is None else np.broadcast_to(np.asarray(object_mask, bool), (h, k))
    if max_objects is not None:
        if not 1 <= k <= max_objects:
            raise PlanningInputError(f"padding needs 1 to max_objects = {max_objects} objects, got {k}")
        objects = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:, :1], max_objects - k, 1)], 1), objects)
        radius = np.concatenate([radius, np.zeros((h, max_objects - k), np.float32)], 1)
        mask = np.concatenate([mask, np.zeros((h, max_objects - k), bool)], 1)
    faces = len(BOX_NORMALS)
    empty = np.zeros((0, faces, 3), np.float32)
    points, normals = box_faces(box_centers, box_halves) if len(box_centers) else (empty, empty)
    masks = np.ones(points.shape[:2], bool)
    if floor_height is not None:
        floor_p = np.zeros((1, faces, 3), np.float32)
        floor_p[0, :, 2] = floor_height
        floor_n = np.broadcast_to(np.array([0, 0, 1], np.float32), (1, faces, 3))
        points, normals = np.concatenate([points, floor_p]), np.concatenate([normals, floor_n])
        masks = np.concatenate([masks, np.eye(faces, dtype=bool)[:1]])
    if max_solids is not None:
        extra = max_solids - len(points)
        if extra < 0:
            raise PlanningInputError(f"{len(points)} solids exceed max_solids = {max_solids}")
        points = np.concatenate([points, np.zeros((extra, faces, 3), np.float32)])
        normals = np.concatenate([normals, np.broadcast_to(BOX_NORMALS, (extra, faces, 3))])
        masks = np.concatenate([masks, np.zeros((extra, faces), bool)])
    return Obstacles(objects=objects, object_radius=jnp.asarray(radius), object_mask=jnp.asarray(mask),
                     face_point=jnp.asarray(points), face_normal=jnp.asarray(normals), face_mask=jnp.asarray(masks))


def sparse_pairs(fn, close: jax.Array, budget: int) -> jax.Array:
    """fn(rows, cols) -> (S,) logits evaluated only where ``close`` (R, C) holds; -inf elsewhere.

    The close pairs are gathered into the smallest of the sizes budget, 4 budget, R C that holds them
    (one compiled branch each), so that the cost follows the number of close pairs.
    """
    rows, cols = close.shape
    sizes = sorted({min(budget, rows * cols), min(4 * budget, rows * cols), rows * cols})
    count = jnp.sum(close)

    def gathered(size):
        def branch():
            idx = jnp.nonzero(close.ravel(), size=size, fill_value=0)[0]
            vals = jnp.where(jnp.arange(size) < count, fn(idx // cols, idx % cols), -jnp.inf)
            return jnp.full(rows * cols, -jnp.inf).at[idx].max(vals).reshape(rows, cols)
        return branch

    which = jnp.sum(count > jnp.asarray(sizes[:-1]))
    return jax.lax.switch(which, [gathered(size) for size in sizes])


def segment_distance(points: jax.Array, segments: jax.Array) -> jax.Array:
    """Distances (N, C) from points (C, 3) to segments (N, 2, 3)."""
    a, b = segments[:, None, 0], segments[:, None, 1]                         # (N, 1, 3)
    ab = b - a
    t = jnp.clip(jnp.sum((points[None] - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(points[None] - (a + t[..., None] * ab), axis=-1)


def sphere_bounds(states: ObjectState, radius) -> tuple[jax.Array, jax.Array]:
    """Bounds of states (leading (N,)) as degenerate capsules: segments (N, 2, 3) at c, radii (N,)."""
    radius = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), states.c.shape[:1])
    return jnp.stack([states.c, states.c], axis=1), radius


def pair_logits(params, config: OricornConfig, obstacles: Obstacles, links: ObjectState, segments: jax.Array,
                bound_radius: jax.Array, budget: int, sphere_radius: jax.Array | None = None):
    """Logits of N link states (leading (N,)) against every obstacle: objects (N, H, K), solids (N, P).

    Each link is bounded by a capsule (segments (N, 2, 3), radii (N,)) and, with ``sphere_radius``
    (N,), also by that sphere about its centroid. Positive = in collision; pairs the bounds decide get
    -inf (free) or +inf (colliding). f_col runs only on link-object pairs whose bounds meet
    (``sparse_pairs`` with ``budget``).
    """
    h, k = obstacles.object_mask.shape
    objects = jax.tree.map(lambda x: x.reshape((h * k,) + x.shape[2:]), obstacles.objects)
    object_radius = obstacles.object_radius.reshape(-1)[None]
    close = (segment_distance(objects.c, segments) <= bound_radius[:, None] + object_radius) \
        & obstacles.object_mask.reshape(-1)                                                 # (N, HK)
    if sphere_radius is not None:
        close &= jnp.linalg.norm(links.c[:, None] - objects.c[None], axis=-1) <= sphere_radius[:, None] + object_radius
    take = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    col_fn = jax.vmap(lambda a, b: collision(params, a, b, config))
    col = sparse_pairs(lambda i, j: col_fn(take(links, i), take(objects, j)), close, budget).reshape(-1, h, k)

    # Each (link, solid) pair goes through f_plane once, on its most separating face (the face the
    # link's capsule stands highest above): the solid's min over faces is at most that face's logit,
    # so this errs towards collision only where another face would separate.
    pts, nrm = obstacles.face_point, obstacles.face_normal                    # (P, F, 3)
    ends = jnp.einsum("nepfd,pfd->nepf", segments[:, :, None, None] - pts[None, None], nrm)  # (N, 2, P, F)
    low, high = jnp.min(ends, axis=1), jnp.max(ends, axis=1)
    low = jnp.where(obstacles.face_mask[None], low, -jnp.inf)                 # (N, P, F)
    best = jnp.argmax(low, axis=-1)                                          # (N, P)
    r = bound_radius[:, None]
    free = jnp.max(low, axis=-1) > r                                          # above some face: outside the solid
    buried = jnp.all((high < -r[..., None]) | ~obstacles.face_mask[None], axis=-1)  # below every face: inside
    if sphere_radius is not None:
        centre = jnp.einsum("npfd,pfd->npf", links.c[:, None, None] - pts[None], nrm)
        centre = jnp.where(obstacles.face_mask[None], centre, -jnp.inf)
        rs = sphere_radius[:, None]
        free |= jnp.max(centre, axis=-1) > rs
        buried |= jnp.all((centre < -rs[..., None]) | ~obstacles.face_mask[None], axis=-1)
    face = lambda x: jnp.take_along_axis(x[None], best[..., None, None], axis=2)[:, :, 0]  # noqa: E731
    one = lambda s, q, n: plane(params, s, q, n, config)  # noqa: E731
    pln = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)))(links, face(pts), face(nrm))  # (N, P)
    pln = jnp.where(free, -jnp.inf, jnp.where(buried, jnp.inf, pln))
    return col, jnp.where(jnp.any(obstacles.face_mask, axis=-1)[None], pln, -jnp.inf)


def points_in_solids(points: jax.Array, obstacles: Obstacles, margin: float = 0.0) -> jax.Array:
    """Whether any of the points (..., P, 3) lies inside a static solid dilated by ``margin`` (m): (...,) bool.

    A point is inside a solid when it is below all of its (masked-in) supporting planes, exactly.
    """
    offset = jnp.sum(obstacles.face_point * obstacles.face_normal, -1)                       # (S, F)
    side = jnp.einsum("...pd,sfd->...psf", points, obstacles.face_normal) - offset
    inside = jnp.all((side < margin) | ~obstacles.face_mask, axis=-1) & jnp.any(obstacles.face_mask, -1)
    return jnp.any(inside, axis=(-2, -1))


def worst_logit(col: jax.Array, pln: jax.Array) -> jax.Array:
    """Largest logit (N,) of pair_logits' objects (N, H, K) and solids (N, P)."""
    n = col.shape[0]
    return jnp.maximum(jnp.max(col.reshape(n, -1), axis=-1, initial=-jnp.inf), jnp.max(pln, axis=-1, initial=-jnp.inf))


def configuration_logits(params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles, qs: jax.Array,
                         link_mask: tuple[bool, ...] = MOVING_LINKS, pair_fraction: float = 0.0625) -> jax.Array:
    """The largest collision logit of each configuration qs (Q, 7) over the links in ``link_mask``,
    the obstacles and the hypotheses (Q,). ``pair_fraction``: the smallest share of link-object pairs
    gathered for f_col (``sparse_pairs``)."""
    q = qs.shape[0]
    keep = np.flatnonzero(link_mask)
    rots, poss = jax.vmap(lambda x: link_poses(latent, x))(qs)
    rots, poss = rots[:, keep].reshape(-1, 3, 3), poss[:, keep].reshape(-1, 3)
    index = np.tile(keep, q)
    flat = jax.tree.map(lambda x: x[index], latent.links).transform(rots, poss)      # (Q L',)
    segments = jnp.einsum("nij,nej->nei", rots, latent.segments[index]) + poss[:, None]
    n = len(index)
    budget = max(1, int(np.ceil(pair_fraction * n * obstacles.object_mask.size)))
    col, pln = pair_logits(params, config, obstacles, flat, segments, latent.capsule_radius[index], budget,
                           latent.radius[index])
    return jnp.max(worst_logit(col, pln).reshape(q, len(keep)), axis=-1)


@functools.partial(jax.jit, static_argnames=("config", "link_mask", "pair_fraction"))
def _jitted_logits(params, config, latent, obstacles, qs, link_mask, pair_fraction):
    return configuration_logits(params, config, latent, obstacles, qs, link_mask, pair_fraction)


def in_chunks(fn: Callable[[jax.Array], jax.Array], qs: np.ndarray, sizes: tuple[int, ...]) -> np.ndarray:
    """fn over configurations qs (Q, 7) in pieces of the compiled sizes (ascending): full pieces of the
    largest size, the rest in the smallest size that holds it (padded by repeating the last row)."""
    out, big = [], sizes[-1]
    for lo in range(0, len(qs), big):
        part = qs[lo:lo + big]
        size = next(s for s in sizes if s >= len(part))
        padded = np.concatenate([part, np.repeat(part[-1:], size - len(part), 0)])
        out.append(np.asarray(fn(jnp.asarray(padded)))[:len(part)])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def validated_configurations(qs) -> np.ndarray:
    """qs as float32 (Q, 7); PlanningInputError if not finite."""
    qs = np.asarray(qs, np.float32).reshape(-1, 7)
    if not np.all(np.isfinite(qs)):
        raise PlanningInputError("configurations contain NaN or inf")
    return qs


class CollisionChecker:
    """``checker(qs (Q, 7)) -> (Q,) bool`` (True = in collision for some hypothesis), jitted.

    Configurations go through a few compiled batch sizes (``chunks``, ascending); a collision is a
    largest logit above ``threshold`` (below 0: more cautious). ``link_mask`` (default: every link but
    link0, and any attached ones) says which links are checked.
    """

    def __init__(self, params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles,
                 threshold: float = 0.0, chunks: tuple[int, ...] = (16, 64), link_mask: tuple[bool, ...] | None = None,
                 pair_fraction: float = 0.0625):
        links = len(latent.body)
        link_mask = MOVING_LINKS + (True,) * (links - len(LINK_NAMES)) if link_mask is None else link_mask
        if len(link_mask) != links:
            raise PlanningInputError(f"link_mask needs {links} entries (one per link), got {len(link_mask)}")
        self.params, self.config, self.latent, self.obstacles = params, config, latent, obstacles
        self.threshold, self.chunks = float(threshold), tuple(sorted(int(c) for c in chunks))
        self.link_mask, self.pair_fraction = tuple(bool(m) for m in link_mask), float(pair_fraction)
        self.calls = self.configurations = 0

    def logits(self, qs) -> np.ndarray:
        """(Q,) largest collision logit of each configuration."""
        qs = validated_configurations(qs)
        self.calls += 1
        self.configurations += len(qs)
        fn = lambda x: _jitted_logits(self.params, self.config, self.latent, self.obstacles, x,  # noqa: E731
                                      self.link_mask, self.pair_fraction)
        return in_chunks(fn, qs, self.chunks)

    def __call__(self, qs) -> np.ndarray:
        return self.logits(qs) > self.threshold
