"""oriCORN pre-training pairs, generated and labelled in one jitted JAX function.

A pair is two shapes of a ``ShapePool`` posed as ``x_world = scale * rotation @ x_shape + translation``.
Per object it carries a surface cloud, the centroid c and representative points p (the encoder's
inputs), occupancy queries, rays and half-space planes with their labels; per pair, the GJK
collision label and distance of the convex parts. The first ``round(near_contact_fraction * B)``
pairs of every batch are placed near contact, the rest at a random offset.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.spatial.transform import Rotation

from defcorn_env.datagen.pool import ShapePool
from defcorn_env.geometry import COLLISION_TOL, object_below_plane, parts_distance, points_inside_mesh, ray_mesh

BALANCE_KEYS = ("collision", "distance", "near_contact", "occ_labels", "ray_hit", "plane_labels")


@dataclass(frozen=True)
class PairConfig:
    """Static generator settings (lengths in metres).

    source_weights: probability of drawing a library shape, Panda link, gripper or board; rows
        within a source are equally likely (sources absent from the pool are skipped).
    library_scale: uniform scale range of library shapes (Panda, gripper and boards keep 1.0).
    near_contact_fraction / contact_band / advance_iters: near-contact pairs aim at a distance drawn
        in [-band, band] (negative = penetration) by ``advance_iters`` conservative-advancement steps.
    placement_margin: gap between the bounding spheres where the advancement starts.
    random_offset_scale: other pairs offset B's centroid uniformly in the cube of half-width
        ``random_offset_scale * (r_A + r_B)`` about A's.
    workspace_half_extent: the pair is shifted uniformly within this cube.
    occ_sigmas / occ_uniform_fraction: occupancy queries are surface samples plus isotropic
        Gaussian noise (the sigmas in equal shares), then a fraction uniform in the bounding box.
    occ_inside_fraction / occ_inside_depths: that fraction of the queries (taken from the noisy
        share) are surface samples moved along the inward face normal by a depth uniform within
        +-50 % of one of the depths (query i of the share gets depth i % len(depths)), so that thin
        walls get inside samples. Labelled by the winding number like every query: one that crosses
        a wall thinner than its depth comes out outside. Layout of the Q queries: noisy, inward, uniform.
    ray_distance: ray origins lie this far (uniform) beyond the bounding sphere, on a uniformly
        random direction through a surface sample perturbed by ``ray_target_sigma``.
    plane_offset: plane points are c + n * offset, offset uniform within +-plane_offset * radius of the
        object's lowest extent along n, so that about half the planes cut the object.
    gjk_iters: GJK iteration bound; object_chunk: objects labelled at once (vmapped); query_chunk:
        queries per winding-number / ray chunk. Peak memory ~ object_chunk * query_chunk * Fmax * 60 B.
    """

    batch_size: int = 64
    num_surface_points: int = 512
    num_occ_queries: int = 256
    num_rays: int = 128
    num_planes: int = 16
    source_weights: tuple[float, float, float, float] = (0.7, 0.1, 0.1, 0.1)
    library_scale: tuple[float, float] = (0.8, 1.2)
    near_contact_fraction: float = 0.5
    contact_band: float = 0.005
    advance_iters: int = 12
    placement_margin: float = 0.01
    random_offset_scale: float = 0.6
    workspace_half_extent: float = 0.3
    occ_sigmas: tuple[float, ...] = (0.002, 0.01, 0.03)
    occ_uniform_fraction: float = 0.1
    occ_inside_fraction: float = 0.25
    occ_inside_depths: tuple[float, ...] = (0.001, 0.0025, 0.005)
    ray_distance: tuple[float, float] = (0.5, 1.0)
    ray_target_sigma: float = 0.02
    plane_offset: float = 0.5
    gjk_iters: int = 32
    object_chunk: int = 32
    query_chunk: int = 64


def default_pair_config(**overrides) -> PairConfig:
    """The default ``PairConfig`` with any fields replaced by ``overrides``."""
    return replace(PairConfig(), **overrides)


@functools.partial(jax.jit, static_argnames="config")
def make_pair_batch(key: jax.Array, pool: dict[str, jax.Array], config: PairConfig) -> dict[str, jax.Array]:
    """B = config.batch_size labelled pairs (objects on axis 1, Q/R/L queries, rays, planes).

    Args: key, a PRNG key; pool, ``ShapePool.arrays()``.
    Returns: points, normals (B, 2, N, 3); centroid (B, 2, 3); rep_points (B, 2, 32, 3);
    occ_queries (B, 2, Q, 3) (in the order of ``occ_query_counts``), occ_labels (B, 2, Q) bool;
    ray_origins, ray_dirs (unit) (B, 2, R, 3), ray_hit (B, 2, R) bool, ray_depth (B, 2, R) (0 where missed),
    ray_normal (B, 2, R, 3) outward (0 where missed); plane_points, plane_normals (B, 2, L, 3) (normal
    out of the solid half-space), plane_labels (B, 2, L) bool (some part vertex inside the half-space);
    collision (B,) bool, distance (B,) GJK distance of the parts (0 when colliding), near_contact (B,) bool;
    shape_index (B, 2) i32, source (B, 2) i8, scale (B, 2), rotation (B, 2, 3, 3), translation (B, 2, 3).
    """
    b = config.batch_size
    k_idx, k_scale, k_rot, k_place, k_shift, k_obj = jax.random.split(key, 6)
    idx = _draw_shapes(k_idx, pool["source"], (b, 2), config.source_weights)
    source = pool["source"][idx]
    scale = jnp.where(source == 0, jax.random.uniform(k_scale, (b, 2), minval=config.library_scale[0],
                                                      maxval=config.library_scale[1]), 1.0)
    quat = jax.random.normal(k_rot, (b * 2, 4))
    rotation = Rotation.from_quat(quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)).as_matrix().reshape(b, 2, 3, 3)
    # Pose each shape with its centroid at the origin, then place B relative to A.
    centred = -_pose(pool["centroid"][idx], scale, rotation, 0.0)
    parts = _pose(pool["parts"][idx], scale[..., None, None], rotation[:, :, None, None], centred[:, :, None, None])
    mask = pool["part_mask"][idx]
    offset, near = _place(k_place, parts, mask, scale * pool["radius"][idx], config)
    shift = jax.random.uniform(k_shift, (b, 1, 3), minval=-1.0, maxval=1.0) * config.workspace_half_extent
    translation = centred + shift + jnp.stack([jnp.zeros_like(offset), offset], 1)
    parts = parts + (translation - centred)[:, :, None, None]
    distance = jax.vmap(functools.partial(parts_distance, max_iters=config.gjk_iters))(
        parts[:, 0], mask[:, 0], parts[:, 1], mask[:, 1])

    flat = (jax.random.split(k_obj, b * 2), idx.reshape(-1), scale.reshape(-1), rotation.reshape(-1, 3, 3),
            translation.reshape(-1, 3))
    labels = jax.lax.map(lambda x: _object_labels(pool, *x, config), flat, batch_size=config.object_chunk)
    labels = {k: v.reshape((b, 2) + v.shape[1:]) for k, v in labels.items()}
    return {**labels, "collision": distance <= COLLISION_TOL, "distance": distance, "near_contact": near,
            "shape_index": idx.astype(jnp.int32), "source": source, "scale": scale, "rotation": rotation,
            "translation": translation}


def occ_query_counts(config: PairConfig) -> tuple[int, int, int]:
    """(noisy, inward, uniform) occupancy query counts: the queries' layout, in that order."""
    q = config.num_occ_queries
    n_uniform = round(config.occ_uniform_fraction * q)
    n_inside = min(round(config.occ_inside_fraction * q), q - n_uniform)
    return q - n_uniform - n_inside, n_inside, n_uniform


def generate_pair_shard(pool: ShapePool, config: PairConfig, seed: int, shard_index: int,
                        shard_size: int) -> dict[str, np.ndarray]:
    """``shard_size`` pairs (a multiple of the batch size) as numpy arrays, keyed as ``make_pair_batch``.

    Deterministic in (seed, shard_index): batch i uses fold_in(fold_in(PRNGKey(seed), shard_index), i).
    """
    if shard_size % config.batch_size:
        raise ValueError(f"shard_size {shard_size} is not a multiple of batch_size {config.batch_size}")
    arrays = pool.arrays()
    key = jax.random.fold_in(jax.random.PRNGKey(seed), shard_index)
    batches = [jax.device_get(make_pair_batch(jax.random.fold_in(key, i), arrays, config))
               for i in range(shard_size // config.batch_size)]
    return {k: np.concatenate([bt[k] for bt in batches]) for k in batches[0]}


def label_balance(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    """Fractions positive of the labels, and how the near-contact pairs came out (needs BALANCE_KEYS)."""
    near = np.asarray(arrays["near_contact"], bool)
    collision = np.asarray(arrays["collision"], bool)
    return {
        "collision": float(collision.mean()),
        "occupancy": float(np.mean(arrays["occ_labels"])),
        "ray_hit": float(np.mean(arrays["ray_hit"])),
        "plane": float(np.mean(arrays["plane_labels"])),
        "near_contact_fraction": float(near.mean()),
        "near_contact_collision": float(collision[near].mean()) if near.any() else float("nan"),
        "near_contact_mean_abs_distance": float(np.abs(arrays["distance"][near]).mean()) if near.any() else float("nan"),
        "random_collision": float(collision[~near].mean()) if (~near).any() else float("nan"),
    }


def _pose(x: jax.Array, scale, rotation: jax.Array, translation) -> jax.Array:
    """scale * rotation @ x + translation over the last axis (all broadcast against x (..., 3))."""
    return scale[..., None] * jnp.einsum("...ij,...j->...i", rotation, x) + translation


def _draw_shapes(key: jax.Array, source: jax.Array, shape: tuple[int, ...], weights) -> jax.Array:
    """Pool rows (shape) drawn with probability weights[source] / #rows of that source."""
    onehot = source[:, None] == jnp.arange(len(weights))
    per_row = (onehot * (jnp.asarray(weights, jnp.float32) / jnp.maximum(onehot.sum(0), 1))).sum(1)
    return jax.random.categorical(key, jnp.log(per_row), shape=shape).astype(jnp.int32)


def _unit(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniformly random unit vectors, shape + (3,)."""
    v = jax.random.normal(key, shape + (3,))
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _place(key: jax.Array, parts: jax.Array, mask: jax.Array, radius: jax.Array, config: PairConfig):
    """B's centroid offset from A's (B, 3) and the near-contact flags (B,).

    Args: parts (B, 2, P, N, 3) posed with centroids at the origin, mask (B, 2, P), radius (B, 2).
    Near-contact pairs start with bounding spheres ``placement_margin`` apart along a random u and
    advance B along -u by (distance - max(target, 0)) per step, never into contact; in the last
    step pairs with a negative target move |target| further. Targets are stratified over
    [-band, band]. Grazing approaches (flat faces nearly parallel to u) converge slowly and may
    end a little beyond the band; such pairs keep their exact labels.
    """
    b = config.batch_size
    n = round(config.near_contact_fraction * b)
    k_u, k_target, k_box = jax.random.split(key, 3)
    u = _unit(k_u, (n,))
    target = config.contact_band * (2 * (jnp.arange(n) + jax.random.uniform(k_target, (n,))) / max(n, 1) - 1)
    dist = jax.vmap(functools.partial(parts_distance, max_iters=config.gjk_iters))

    def advance(offset, last):
        d = dist(parts[:n, 0], mask[:n, 0], parts[:n, 1] + offset[:, None, None], mask[:n, 1])
        step = jnp.maximum(d - jnp.maximum(target, 0.0), 0.0) + jnp.where(last, jnp.maximum(-target, 0.0), 0.0)
        return offset - u * step[:, None], None

    start = u * (radius[:n].sum(1) + config.placement_margin)[:, None]
    near, _ = jax.lax.scan(advance, start, jnp.arange(config.advance_iters) == config.advance_iters - 1)
    far = jax.random.uniform(k_box, (b - n, 3), minval=-1.0, maxval=1.0) * (
        config.random_offset_scale * radius[n:].sum(1))[:, None]
    return jnp.concatenate([near, far]), jnp.arange(b) < n


def _sample_surface(key: jax.Array, tri: jax.Array, areas: jax.Array, normals: jax.Array, n: int):
    """n area-weighted surface samples of triangles tri (F, 3, 3): points (n, 3) and their normals (n, 3)."""
    u, r1, r2 = jax.random.uniform(key, (3, n, 1))
    cdf = jnp.cumsum(areas)
    face = jnp.minimum(jnp.searchsorted(cdf, u[:, 0] * cdf[-1], side="right"), len(areas) - 1)  # zero-area faces never
    r1 = jnp.sqrt(r1)
    t = tri[face]
    return (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2], normals[face]


def _object_labels(pool: dict[str, jax.Array], key: jax.Array, idx: jax.Array, scale: jax.Array, rotation: jax.Array,
                   translation: jax.Array, config: PairConfig) -> dict[str, jax.Array]:
    """Encoder inputs and query labels of one posed pool shape (shapes as in make_pair_batch, no (B, 2))."""
    k_surf, k_occ, k_occ_noise, k_ray, k_plane = jax.random.split(key, 5)
    verts = _pose(pool["vertices"][idx], scale, rotation, translation)
    faces = pool["faces"][idx]
    tri, areas = verts[faces], pool["face_areas"][idx]
    normals = pool["face_normals"][idx] @ rotation.T
    centroid = _pose(pool["centroid"][idx], scale, rotation, translation)
    radius = scale * pool["radius"][idx]
    points, point_normals = _sample_surface(k_surf, tri, areas, normals, config.num_surface_points)

    # Occupancy: noisy surface samples (sigmas in equal shares), surface samples moved inward by
    # stratified depths, and a uniform share in the AABB.
    n_near, n_inside, n_uniform = occ_query_counts(config)
    near_q, _ = _sample_surface(k_occ, tri, areas, normals, n_near)
    sigma = jnp.asarray(config.occ_sigmas, jnp.float32)[jnp.arange(n_near) % len(config.occ_sigmas)]
    k_noise, k_box = jax.random.split(k_occ_noise)
    near_q = near_q + sigma[:, None] * jax.random.normal(k_noise, near_q.shape)
    lo, hi = verts.min(0), verts.max(0)
    box_q = lo + (hi - lo) * jax.random.uniform(k_box, (n_uniform, 3))
    shares = [near_q, box_q]
    if n_inside:  # a key of its own: without the inward share the other queries are those of before
        k_in_surf, k_in_depth = jax.random.split(jax.random.fold_in(k_occ, 1))
        surf_q, surf_n = _sample_surface(k_in_surf, tri, areas, normals, n_inside)
        depth = jnp.asarray(config.occ_inside_depths, jnp.float32)[jnp.arange(n_inside) % len(config.occ_inside_depths)]
        depth = depth * jax.random.uniform(k_in_depth, (n_inside,), minval=0.5, maxval=1.5)
        shares.insert(1, surf_q - depth[:, None] * surf_n)
    occ_queries = jnp.concatenate(shares)
    occ_labels = points_inside_mesh(verts, faces, occ_queries, config.query_chunk)

    # Rays through perturbed surface samples, from beyond the bounding sphere.
    k_target, k_jitter, k_dir, k_far = jax.random.split(k_ray, 4)
    target, _ = _sample_surface(k_target, tri, areas, normals, config.num_rays)
    target = target + config.ray_target_sigma * jax.random.normal(k_jitter, target.shape)
    dirs = _unit(k_dir, (config.num_rays,))
    far = jax.random.uniform(k_far, (config.num_rays,), minval=config.ray_distance[0], maxval=config.ray_distance[1])
    origins = target - dirs * (jnp.linalg.norm(target - centroid, axis=-1) + radius + far)[:, None]
    hit, depth, ray_normal = ray_mesh(verts, faces, origins, dirs, config.query_chunk)

    # Half-space planes near the object, tested against the (padding-free) part vertices.
    k_normal, k_offset = jax.random.split(k_plane)
    plane_normals = _unit(k_normal, (config.num_planes,))
    part_verts = _pose(pool["parts"][idx].reshape(-1, 3), scale, rotation, translation)
    lowest = jnp.min((part_verts - centroid) @ plane_normals.T, axis=0)  # (L,) deepest extent along -n
    offset = lowest + jax.random.uniform(k_offset, (config.num_planes,), minval=-1.0, maxval=1.0) * config.plane_offset * radius
    plane_points = centroid + plane_normals * offset[:, None]
    plane_labels = jax.vmap(object_below_plane, (None, 0, 0))(part_verts, plane_points, plane_normals)

    return {"points": points, "normals": point_normals, "centroid": centroid,
            "rep_points": _pose(pool["rep_points"][idx], scale, rotation, translation),
            "occ_queries": occ_queries, "occ_labels": occ_labels, "ray_origins": origins, "ray_dirs": dirs,
            "ray_hit": hit, "ray_depth": jnp.where(hit, depth, 0.0), "ray_normal": ray_normal,
            "plane_points": plane_points, "plane_normals": plane_normals, "plane_labels": plane_labels}
