"""Geometric seeding: the visual hull of V foreground masks, split into objects.

1. ``workspace_grid``: a voxel grid over the free space above the support surfaces among the known
   furniture boxes (thin, wide boxes: the table top, the shelf boards), up to ``max_height`` or the
   next box above; voxels inside any box are not admissible (nothing below a support surface), nor
   voxels inside given capsules that hold no object (the robot's links).
2. ``carve`` (jitted): each admissible voxel centre is projected into every view. A view *sees* it if
   the view is valid, the centre lies in front of the camera and inside the image, and no furniture
   box is hit first along the ray (furniture occludes, it does not carve), and its pixel is not one of
   the robot's (its line of sight misses the given capsules: a segmentation that takes the robot for an
   object says nothing of what lies in front of it or behind it). A voxel is occupied iff at
   least ``min_views`` views see it and every view that sees it has foreground probability
   > ``threshold`` at its pixel. ``visual_hull`` carves coarse to fine.
3. ``hull_objects`` (host): 26-connected components of the occupied voxels; a component is split
   where a view separates it into connected foreground blobs (``blobs``, optionally cut along
   predicted instance boundaries), and a piece that rests on no support joins the piece it touches;
   phantoms are dropped: a component whose pixels, in every view
   that sees it, are covered by the other components' pixels explains no foreground of its own
   (the ghosts of a visual hull lie where the silhouette cones of different objects cross).

Units: metres; masks (V, H, W) in [0, 1]; intrinsics (V, 4) (fx, fy, cx, cy); extrinsics (V, 4, 4)
camera-to-world, OpenCV axes (``defcorn_env.conventions``).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from defcorn_agent.estimator.config import EstimatorInputError
from defcorn_agent.estimator.model import project_points

SUPPORT_MAX_HALF_THICKNESS = 0.03  # m: boxes at most this thick (half) and ...
SUPPORT_MIN_HALF_WIDTH = 0.08      # m: ... at least this wide (half, both ways) are support surfaces
_NEAR = 1e-2                       # m: voxel centres nearer to a camera plane are not seen by it
_FAR = 10.0                        # m: a line of sight ends here


class EmptyWorkspaceError(EstimatorInputError):
    """No voxel of the workspace is seen by enough views (cameras that do not look at it, or no support)."""


class VoxelGrid(NamedTuple):
    """A regular grid: voxel (i, j, k) has centre origin + (i, j, k) * voxel; admissible (X, Y, Z) bool."""

    origin: np.ndarray      # (3,) centre of voxel (0, 0, 0), metres
    voxel: float            # edge length, metres
    admissible: np.ndarray  # (X, Y, Z) bool: free space above a support surface

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.admissible.shape)

    def centres(self, index: np.ndarray) -> np.ndarray:
        """World centres (Q, 3) of voxel indices (Q, 3)."""
        return (self.origin + np.asarray(index) * self.voxel).astype(np.float32)


class HullObject(NamedTuple):
    """One object of the hull: its voxel centres (Q, 3) in the world and their grid indices (Q, 3)."""

    points: np.ndarray
    index: np.ndarray


def support_boxes(boxes: np.ndarray) -> np.ndarray:
    """The rows of boxes (P, 6) (centre + half-sizes, zero rows unused) that are support surfaces."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    half = boxes[:, 3:]
    used = np.any(half > 0, axis=1)
    thin = half[:, 2] <= SUPPORT_MAX_HALF_THICKNESS
    wide = np.min(half[:, :2], axis=1) >= SUPPORT_MIN_HALF_WIDTH
    return boxes[used & thin & wide]


def workspace_grid(boxes: np.ndarray, voxel: float = 0.01, max_height: float = 0.30) -> VoxelGrid:
    """The voxel grid of the free space above the support surfaces of ``boxes`` (P, 6), each up to
    ``max_height`` above its top or to the bottom of the nearest box above it that overlaps it.
    Cached by value: a scene's furniture gives the same grid every time (do not modify it)."""
    boxes = np.ascontiguousarray(boxes, np.float32).reshape(-1, 6)
    return _workspace_grid(boxes.tobytes(), float(voxel), float(max_height))


@functools.lru_cache(maxsize=16)
def _workspace_grid(box_bytes: bytes, voxel: float, max_height: float) -> VoxelGrid:
    boxes = np.frombuffer(box_bytes, np.float32).reshape(-1, 6)
    if not np.all(np.isfinite(boxes)):
        raise EstimatorInputError("furniture boxes hold NaN or inf")
    if voxel <= 0 or max_height <= 0:
        raise ValueError(f"need voxel > 0 and max_height > 0, got {voxel}, {max_height}")
    supports = support_boxes(boxes)
    if not len(supports):
        raise EmptyWorkspaceError("no support surface among the furniture boxes (a table top or shelf board: "
                                  f"half thickness <= {SUPPORT_MAX_HALF_THICKNESS} m, half width >= "
                                  f"{SUPPORT_MIN_HALF_WIDTH} m)")
    used = boxes[np.any(boxes[:, 3:] > 0, axis=1)]
    regions = []
    for centre, half in zip(supports[:, :3], supports[:, 3:]):
        lo, hi = centre - half, centre + half
        top = hi[2] + max_height
        for c2, h2 in zip(used[:, :3], used[:, 3:]):
            bottom = c2[2] - h2[2]
            overlaps = np.all(np.abs(c2[:2] - centre[:2]) < h2[:2] + half[:2])
            if overlaps and hi[2] + 1e-6 < bottom < top:
                top = bottom
        regions.append((np.array([lo[0], lo[1], hi[2]]), np.array([hi[0], hi[1], top])))
    lo = np.min([r[0] for r in regions], axis=0)
    hi = np.max([r[1] for r in regions], axis=0)
    origin = lo + voxel / 2
    shape = np.maximum(np.floor((hi - lo) / voxel).astype(int), 1)
    axes = [origin[d] + voxel * np.arange(shape[d]) for d in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    centres = np.stack([x, y, z], axis=-1)
    admissible = np.zeros(tuple(shape), bool)
    for r_lo, r_hi in regions:
        admissible |= np.all((centres >= r_lo) & (centres <= r_hi), axis=-1)
    for c2, h2 in zip(used[:, :3], used[:, 3:]):
        admissible &= ~np.all(np.abs(centres - c2) <= h2 + voxel / 2, axis=-1)
    return VoxelGrid(origin.astype(np.float32), float(voxel), admissible)


def _capsules(segments, radii) -> tuple[np.ndarray, np.ndarray]:
    """Capsules as float32 segments (S, 2, 3) and radii (S,); EstimatorInputError unless finite and matching."""
    segments = np.asarray(segments, np.float32).reshape(-1, 2, 3)
    radii = np.asarray(radii, np.float32).reshape(-1)
    if len(segments) != len(radii) or not (np.all(np.isfinite(segments)) and np.all(np.isfinite(radii))):
        raise EstimatorInputError(f"exclude needs finite segments (S, 2, 3) and radii (S,), got {segments.shape} "
                                  f"and {radii.shape}")
    return segments, radii


def in_capsules(grid: VoxelGrid, segments, radii) -> np.ndarray:
    """(X, Y, Z) bool: the admissible voxels of ``grid`` whose centres lie within radius + one voxel of any
    capsule (segments (S, 2, 3), radii (S,), metres)."""
    segments, radii = _capsules(segments, radii)
    reach = radii.max(initial=0.0) + grid.voxel
    index = np.argwhere(grid.admissible)
    points = grid.centres(index)
    ends = segments.reshape(-1, 3)
    box = np.all((points >= ends.min(0) - reach) & (points <= ends.max(0) + reach), axis=1)
    index, points = index[box], points[box]
    a, ab = segments[:, 0], segments[:, 1] - segments[:, 0]                            # (S, 3)
    out = np.zeros(grid.shape, bool)
    for lo in range(0, len(points), 65536):
        x = points[lo:lo + 65536, None]                                                # (n, 1, 3)
        t = np.clip(np.sum((x - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)                   # (n, S)
        near = np.any(dist <= radii + grid.voxel, axis=1)
        out[tuple(index[lo:lo + 65536][near].T)] = True
    return out


def _ray_box_entry(origin: jax.Array, dirs: jax.Array, centres: jax.Array, halves: jax.Array) -> jax.Array:
    """Distance (Q, P) along unit rays origin (3,) + s dirs (Q, 3) at which each box (P, 3), (P, 3) is first
    hit (slab test); inf where missed or behind the origin. Zero-size boxes (padding) are never hit."""
    inv = 1.0 / jnp.where(jnp.abs(dirs) < 1e-9, 1e-9, dirs)                              # (Q, 3)
    t0 = (centres[None] - halves[None] - origin) * inv[:, None]                           # (Q, P, 3)
    t1 = (centres[None] + halves[None] - origin) * inv[:, None]
    near = jnp.max(jnp.minimum(t0, t1), axis=-1)
    far = jnp.min(jnp.maximum(t0, t1), axis=-1)
    hit = (far >= jnp.maximum(near, 0.0)) & jnp.all(halves > 0, axis=-1)[None]
    return jnp.where(hit, jnp.maximum(near, 0.0), jnp.inf)


def segment_distances(p0: jax.Array, p1: jax.Array, q0: jax.Array, q1: jax.Array) -> jax.Array:
    """Shortest distances (Q, S) between the segments p0 -> p1 (Q, 3) and q0 -> q1 (S, 3) (Ericson's closest
    points of two segments, clamped; degenerate segments are points)."""
    d1, d2 = (p1 - p0)[:, None], (q1 - q0)[None]                                      # (Q, 1, 3), (1, S, 3)
    r = p0[:, None] - q0[None]
    a, e = jnp.sum(d1 * d1, -1), jnp.sum(d2 * d2, -1)
    b, c, f = jnp.sum(d1 * d2, -1), jnp.sum(d1 * r, -1), jnp.sum(d2 * r, -1)
    denom = a * e - b * b
    s = jnp.where(denom > 1e-12, jnp.clip((b * f - c * e) / jnp.maximum(denom, 1e-12), 0.0, 1.0), 0.0)
    t = (b * s + f) / jnp.maximum(e, 1e-12)
    s = jnp.where(t < 0, jnp.clip(-c / jnp.maximum(a, 1e-12), 0.0, 1.0),
                  jnp.where(t > 1, jnp.clip((b - c) / jnp.maximum(a, 1e-12), 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    return jnp.linalg.norm(p0[:, None] + s[..., None] * d1 - q0[None] - t[..., None] * d2, axis=-1)


class Carving(NamedTuple):
    """Per voxel (Q,): occupied; per voxel and view (Q, V): seen, and the flat pixel index i W + j (-1 if unseen)."""

    occupied: jax.Array
    seen: jax.Array
    pixel: jax.Array


class Hull(NamedTuple):
    """The carved voxels of a grid: their indices (Q, 3) and ``Carving`` rows (numpy, Q rows each), and the
    masks' (H, W)."""

    grid: VoxelGrid
    index: np.ndarray
    occupied: np.ndarray
    pixel: np.ndarray
    image_size: tuple[int, int]


@functools.partial(jax.jit, static_argnames=("min_views",))
def carve(foreground: jax.Array, intrinsics: jax.Array, extrinsics: jax.Array, view_mask: jax.Array,
          points: jax.Array, box_centres: jax.Array, box_halves: jax.Array, threshold: float = 0.5,
          min_views: int = 2, capsules: jax.Array | None = None, capsule_radii: jax.Array | None = None) -> Carving:
    """The visual hull at voxel centres ``points`` (Q, 3) (module docstring, step 2).

    foreground (V, H, W) probabilities; intrinsics (V, 4); extrinsics (V, 4, 4); view_mask (V,) bool;
    the furniture boxes that occlude: centres (P, 3), half-sizes (P, 3) (zero rows ignored); capsules
    (S, 2, 3) with radii (S,) hide the voxels on every line of sight through them, in front of them too.
    """
    height, width = foreground.shape[1:]

    def one_view(mask, intr, extr, valid):
        uv, depth = project_points(points, intr, extr)
        col, row = jnp.floor(uv[:, 0]).astype(jnp.int32), jnp.floor(uv[:, 1]).astype(jnp.int32)
        inside = (depth > _NEAR) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        origin = extr[:3, 3]
        offset = points - origin
        distance = jnp.linalg.norm(offset, axis=-1)
        entry = _ray_box_entry(origin, offset / distance[:, None], box_centres, box_halves)
        occluded = jnp.any(entry < distance[:, None] - 1e-3, axis=-1)
        if capsules is not None:  # the whole line of sight, beyond the voxel too (module docstring)
            far = origin + offset / distance[:, None] * _FAR
            sight = segment_distances(jnp.broadcast_to(origin, points.shape), far, capsules[:, 0], capsules[:, 1])
            occluded |= jnp.any(sight < capsule_radii[None], axis=-1)
        seen = valid & inside & ~occluded
        pixel = jnp.where(seen, row * width + col, -1)
        fg = mask.reshape(-1)[jnp.clip(pixel, 0)] > threshold
        return seen, pixel, seen & fg

    seen, pixel, fg = jax.vmap(one_view, out_axes=1)(foreground, intrinsics, extrinsics, view_mask)
    views, votes = jnp.sum(seen, axis=1), jnp.sum(fg, axis=1)
    occupied = (views >= min_views) & (votes == views)
    return Carving(occupied, seen, pixel)


def _bucket(count: int) -> int:
    """Padded row count for ``carve`` (a power of two >= 4096): few distinct shapes, few compilations."""
    return max(4096, 1 << int(np.ceil(np.log2(max(count, 1)))))


def _carve_rows(foreground, intrinsics, extrinsics, view_mask, points, boxes, threshold, min_views,
                exclude=None) -> Carving:
    """``carve`` of points (Q, 3) padded to a bucket (pad rows lie far below the world: never seen); ``exclude``
    None or occluding capsules (segments (S, 2, 3), radii (S,))."""
    count = len(points)
    padded = np.full((_bucket(count), 3), -1e3, np.float32)
    padded[:count] = points
    used = boxes[np.any(boxes[:, 3:] > 0, axis=1)]
    capsules, radii = (None, None) if exclude is None else exclude
    out = carve(foreground, intrinsics, extrinsics, view_mask, padded, used[:, :3], used[:, 3:], threshold, min_views,
                capsules, radii)
    return Carving(*(np.asarray(x)[:count] for x in out))


def visual_hull(foreground, intrinsics, extrinsics, view_mask, boxes, voxel: float = 0.01, threshold: float = 0.5,
                min_views: int = 2, max_height: float = 0.30, exclude=None) -> Hull:
    """The visual hull (module docstring) on a ``voxel`` grid over ``workspace_grid(boxes)``, coarse to fine:
    first on voxels twice the size against masks max-pooled over 3 x 3 pixels (conservative), then on
    the fine voxels within one coarse voxel of an occupied one.

    foreground (V, H, W) probabilities; intrinsics (V, 4); extrinsics (V, 4, 4); view_mask (V,) bool;
    boxes (P, 6) furniture centres + half-sizes; ``exclude``: None or capsules (segments (S, 2, 3),
    radii (S,)) known to hold no object (the robot): voxels within a voxel of them are not carved, and they
    occlude like the furniture.
    EmptyWorkspaceError if no voxel is seen by min_views views.
    """
    foreground = np.asarray(foreground, np.float32)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    grid = workspace_grid(boxes, voxel, max_height)
    if exclude is not None:
        exclude = _capsules(*exclude)
        grid = grid._replace(admissible=grid.admissible & ~in_capsules(grid, *exclude))
    shape = np.array(grid.shape)
    even = -(-shape // 2) * 2
    admissible = np.zeros(tuple(even), bool)
    admissible[:shape[0], :shape[1], :shape[2]] = grid.admissible
    coarse_admissible = admissible.reshape(even[0] // 2, 2, even[1] // 2, 2, even[2] // 2, 2).any(axis=(1, 3, 5))
    coarse = np.argwhere(coarse_admissible)
    coarse_points = (grid.origin + (coarse * 2 + 0.5) * voxel).astype(np.float32)
    pooled = ndimage.maximum_filter(foreground, size=(1, 3, 3))
    rough = _carve_rows(pooled, intrinsics, extrinsics, view_mask, coarse_points, boxes, threshold, min_views, exclude)
    if not rough.seen.sum(axis=1).max(initial=0) >= min_views:
        raise EmptyWorkspaceError(f"no voxel of the workspace is seen by {min_views} views: do the cameras look at "
                                  "the furniture?")
    volume = np.zeros(coarse_admissible.shape, bool)
    volume[tuple(coarse[rough.occupied].T)] = True
    volume = ndimage.binary_dilation(volume, structure=np.ones((3, 3, 3)))
    volume = volume.repeat(2, 0).repeat(2, 1).repeat(2, 2)[:shape[0], :shape[1], :shape[2]]
    index = np.argwhere(volume & grid.admissible)
    out = _carve_rows(foreground, intrinsics, extrinsics, view_mask, grid.centres(index), boxes, threshold, min_views,
                      exclude)
    return Hull(grid, index, out.occupied, out.pixel, foreground.shape[1:])


def blobs(foreground: np.ndarray, boundary: np.ndarray | None = None, threshold: float = 0.5) -> np.ndarray:
    """(V, H, W) int32 connected foreground blobs per view (0 = none, 1.. = blob), 8-connected; with
    ``boundary`` probabilities (V, H, W) the blobs are cut along pixels where it exceeds ``threshold``."""
    fg = np.asarray(foreground) > threshold
    if boundary is not None:
        fg &= ~(np.asarray(boundary) > threshold)
    out = np.zeros(fg.shape, np.int32)
    for v in range(len(fg)):
        out[v] = ndimage.label(fg[v], structure=np.ones((3, 3)))[0]
    return out


def hull_objects(hull: Hull, view_blobs: np.ndarray | None = None,
                 origins: np.ndarray | None = None, min_voxels: int = 8, phantom_cover: float = 0.9
                 ) -> list[HullObject]:
    """The objects of a carving (module docstring, step 3), largest first.

    view_blobs (V, H, W) from :func:`blobs` (None: no splitting); origins (V, 3) the camera centres:
    a component's voxels hidden behind another component in a view take no part in that view's split;
    components of fewer than ``min_voxels`` voxels are dropped; a component is a phantom if in every
    view that sees it at least ``phantom_cover`` of its pixels are pixels of other components.
    """
    grid, index, pixel = hull.grid, hull.index, hull.pixel
    rows = np.flatnonzero(hull.occupied)
    parts = _connected(index, [rows], min_voxels)
    if view_blobs is not None:
        if origins is None:
            raise ValueError("splitting by view blobs needs the camera origins (V, 3)")
        flat_blobs = np.asarray(view_blobs).reshape(len(view_blobs), -1)
        for v in range(flat_blobs.shape[0]):
            owner = _front_owner(grid, index, parts, pixel[:, v], np.asarray(origins[v]))
            split = []
            for k, part in enumerate(parts):
                pix = pixel[part, v]
                on = pix >= 0
                lab = np.where(on, flat_blobs[v][np.clip(pix, 0, None)], 0)
                hidden = on & (owner[np.clip(pix, 0, None)] != k)
                split += _split(index, part, lab, hidden, min_voxels)
            parts = split
        parts = _merge_floating(grid, index, parts)
    parts = _drop_phantoms(parts, pixel, hull.image_size, phantom_cover)
    parts.sort(key=len, reverse=True)
    return [HullObject(grid.centres(index[p]), index[p]) for p in parts]


def _front_owner(grid: VoxelGrid, index: np.ndarray, parts: list[np.ndarray], pixel: np.ndarray,
                 origin: np.ndarray) -> np.ndarray:
    """One view's z-buffer of the parts: over flat pixels (up to the largest one seen), the part whose
    voxel is nearest to the camera centre ``origin`` (3,) there, -1 where none; pixel (Q,) per carved voxel."""
    rows = np.concatenate(parts) if parts else np.zeros(0, int)
    part_id = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)]) if parts else rows
    pix = pixel[rows]
    on = pix >= 0
    rows, part_id, pix = rows[on], part_id[on], pix[on]
    owner = np.full(int(pix.max()) + 1 if len(pix) else 1, -1)
    dist = np.linalg.norm(grid.centres(index[rows]) - origin, axis=-1)
    order = np.lexsort((dist, pix))                           # by pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    owner[pix[order][first]] = part_id[order][first]
    return owner


def _split(index: np.ndarray, part: np.ndarray, labels: np.ndarray, hidden: np.ndarray,
           min_voxels: int) -> list[np.ndarray]:
    """One component (rows ``part``) split by one view's blob labels (Q',) (0 = unlabelled) of its voxels;
    ``hidden`` (Q',) marks voxels hidden there behind another component. Every blob holding >= min_voxels
    visible voxels becomes a piece; pieces joined through hidden voxels merge again (one object seen in
    two pieces past an occluder); the other voxels join the nearest piece."""
    labels = np.where(hidden, 0, labels)
    values, counts = np.unique(labels[labels > 0], return_counts=True)
    big = values[counts >= min_voxels]
    if len(big) < 2:
        return [part]
    piece_of = np.searchsorted(big, labels)
    piece_of = np.where(np.isin(labels, big), piece_of + 1, 0)                  # 1..P, 0 = none
    local, shape = _crop(index[part])
    volume = np.zeros(shape, np.int64)
    volume[tuple(local.T)] = piece_of
    if hidden.any():  # union the pieces that touch one 26-connected group of hidden voxels
        bridge = np.zeros(shape, bool)
        bridge[tuple(local[hidden].T)] = True
        groups, _ = ndimage.label(bridge, structure=np.ones((3, 3, 3)))
        parent = np.arange(len(big) + 1)

        def root(i):
            while parent[i] != i:
                i = parent[i]
            return i

        grown = ndimage.grey_dilation(groups, size=(3, 3, 3))
        touching = (volume > 0) & (grown > 0)
        for group in np.unique(grown[touching]):
            ids = np.unique(volume[touching & (grown == group)])
            for other in ids[1:]:
                parent[root(other)] = root(ids[0])
        roots = np.array([root(i) for i in range(len(big) + 1)])
        piece_of = np.where(piece_of > 0, roots[piece_of], 0)
        _, piece_of = np.unique(piece_of, return_inverse=True)                  # 0 stays 0 (smallest)
        if piece_of.max() < 2:
            return [part]
    pieces = [part[piece_of == k] for k in range(1, piece_of.max() + 1)]
    rest = piece_of == 0
    if rest.any():  # the rest goes to the nearest piece (grid distance)
        volume = np.zeros(shape, np.int32)
        volume[tuple(local.T)] = piece_of
        _, nearest = ndimage.distance_transform_edt(volume == 0, return_indices=True)
        owner = volume[tuple(nearest[(slice(None), *local[rest].T)])]
        rest = part[rest]
        pieces = [np.concatenate([p, rest[owner == k + 1]]) for k, p in enumerate(pieces)]
    return [q for piece in pieces for q in _connected(index, [piece], min_voxels)]


def _merge_floating(grid: VoxelGrid, index: np.ndarray, parts: list[np.ndarray]) -> list[np.ndarray]:
    """Pieces that rest on no support surface (none of their voxels lies on the grid's lowest admissible
    layer there) join the piece they touch most: objects stand on the furniture, so a floating piece that
    touches another is a part of it (a bottle's neck cut from its body along a predicted boundary)."""
    below = np.pad(grid.admissible, ((0, 0), (0, 0), (1, 0)))[:, :, :-1]     # admissible[i, j, k - 1]
    parts = list(parts)
    changed = True
    while changed and len(parts) > 1:
        changed = False
        everything = np.concatenate([index[p] for p in parts])
        local, shape = _crop(everything)
        labels = np.zeros(shape, np.int32)
        ids = np.concatenate([np.full(len(p), k + 1) for k, p in enumerate(parts)])
        labels[tuple(local.T)] = ids
        for k, part in enumerate(parts):
            if not np.all(below[tuple(index[part].T)]):
                continue                                                      # it rests on a support
            mine = local[ids == k + 1]                                        # its box, one voxel all round
            window = labels[tuple(slice(a - 1, b + 2) for a, b in zip(mine.min(0), mine.max(0)))]
            shell = ndimage.binary_dilation(window == k + 1, structure=np.ones((3, 3, 3)))
            touching = window[shell & (window > 0) & (window != k + 1)]
            if not len(touching):
                continue
            into = int(np.bincount(touching).argmax()) - 1
            parts[into] = np.concatenate([parts[into], part])
            del parts[k]
            changed = True
            break
    return parts


def _crop(voxels: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Voxel indices (Q, 3) in the box that holds them with one empty voxel all round: (local indices (Q, 3),
    the box's shape). Labelling, dilating and distances over that box equal those over the whole grid."""
    lo = voxels.min(0) - 1
    return voxels - lo, tuple(int(n) for n in voxels.max(0) - lo + 2)


def _connected(index: np.ndarray, parts: list[np.ndarray], min_voxels: int) -> list[np.ndarray]:
    """The 26-connected components (rows) of >= min_voxels voxels of each part (rows into ``index``)."""
    out = []
    for part in parts:
        local, shape = _crop(index[part])
        volume = np.zeros(shape, np.int32)
        volume[tuple(local.T)] = 1
        labels, count = ndimage.label(volume, structure=np.ones((3, 3, 3)))
        lab = labels[tuple(local.T)]
        sizes = np.bincount(lab, minlength=count + 1)
        out += [part[lab == k] for k in range(1, count + 1) if sizes[k] >= min_voxels]
    return out


def _drop_phantoms(parts: list[np.ndarray], pixel: np.ndarray, image_size: tuple[int, int], cover: float
                   ) -> list[np.ndarray]:
    """Greedily (smallest first) drop parts whose pixels, in every view that sees them, lie within one pixel
    of the other parts' pixels (``cover`` of them at least)."""
    views = pixel.shape[1]
    alive = list(range(len(parts)))
    for k in sorted(alive, key=lambda k: len(parts[k])):
        others = [j for j in alive if j != k]
        if not others:
            break
        covered, seen = True, False
        for v in range(views):
            own = pixel[parts[k], v]
            own = own[own >= 0]
            if not len(own):
                continue
            seen = True
            rest = np.concatenate([pixel[parts[j], v] for j in others])
            image = np.zeros(image_size[0] * image_size[1], bool)
            image[rest[rest >= 0]] = True
            image = ndimage.binary_dilation(image.reshape(image_size), structure=np.ones((3, 3))).reshape(-1)
            if image[own].mean() < cover:
                covered = False
                break
        if seen and covered:
            alive.remove(k)
    return [parts[k] for k in alive]


__all__ = ["Carving", "EmptyWorkspaceError", "Hull", "HullObject", "VoxelGrid", "blobs", "carve", "hull_objects",
           "in_capsules", "support_boxes", "visual_hull", "workspace_grid"]
