"""oriCORN pair generator: shapes, determinism, and labels against trimesh and MuJoCo."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from defcorn_env.datagen.pairs import default_pair_config, generate_pair_shard, label_balance
from defcorn_env.datagen.pool import BOARD_DIMS, SOURCES, build_shape_pool
from defcorn_env.geometry import ray_mesh, winding_number
from defcorn_env.geometry.reference import PartsModel

NUM_BOARDS = 4
MIN_AGREEMENT = 0.99
MARGIN = 1e-4  # metres: labels this close to a decision boundary are ambiguous and left out.
DIST_TOL = 1e-4  # metres
CONFIG = default_pair_config(batch_size=32, num_surface_points=128, num_occ_queries=64, num_rays=32, num_planes=8)


@pytest.fixture(scope="module")
def pool():
    return build_shape_pool(max_library_shapes_per_category=2, num_boards=NUM_BOARDS)


@pytest.fixture(scope="module")
def shard(pool):
    return generate_pair_shard(pool, CONFIG, seed=0, shard_index=0, shard_size=128)


def _posed_mesh(pool, shard, i, k) -> trimesh.Trimesh:
    mesh = pool.mesh(shard["shape_index"][i, k])
    mesh.vertices = shard["scale"][i, k] * mesh.vertices @ shard["rotation"][i, k].T + shard["translation"][i, k]
    return mesh


def _cases(n):
    return [(i, k) for i in range(n) for k in range(2)]


def test_pool_holds_every_source_with_inert_padding(pool):
    counts = np.bincount(pool.source, minlength=len(SOURCES))
    np.testing.assert_array_equal(counts, [12, 8, 1, NUM_BOARDS])
    assert pool.names[12:21] == tuple(f"panda/link{i}" for i in range(8)) + ("gripper",)
    assert np.all((pool.category >= 0) == (pool.source == 0))
    for i in range(len(pool)):
        mesh = pool.mesh(i)
        assert mesh.is_watertight and mesh.volume > 0, pool.names[i]
        nf = pool.num_faces[i]
        assert np.all(pool.faces[i, nf:] == 0) and np.all(pool.face_areas[i, nf:] == 0)
        np.testing.assert_allclose(pool.face_areas[i, :nf], mesh.area_faces, rtol=1e-4, atol=1e-10)
        np.testing.assert_allclose(pool.centroid[i], mesh.center_mass, atol=1e-5)
        reach = np.linalg.norm(pool.parts[i][pool.part_mask[i]] - pool.centroid[i], axis=-1)
        assert reach.max() <= pool.radius[i] + 1e-6
    for i in np.flatnonzero(pool.source == 3):
        extents = pool.mesh(i).extents
        assert all(lo <= e <= hi for e, (lo, hi) in zip(extents, BOARD_DIMS))
    # The gripper's fingers are open: its three parts are hand + two fingers, with a gap between them.
    g = pool.names.index("gripper")
    assert pool.part_mask[g].sum() == 3
    centres = pool.parts[g, :3].mean(1)
    fingers = centres[np.argsort(centres[:, 2])[1:]]  # beyond the hand along link7's z
    assert 0.06 < np.linalg.norm(fingers[0] - fingers[1]) < 0.12
    assert not pool.mesh(g).contains([fingers.mean(0)])[0] and pool.mesh(g).contains(fingers).all()

    # Degenerate padding faces change neither winding numbers nor rays.
    rng = np.random.default_rng(0)
    for i in (int(np.argmin(pool.num_faces)), pool.names.index("gripper")):
        v, f, nf = pool.vertices[i], pool.faces[i], pool.num_faces[i]
        queries = (pool.centroid[i] + rng.normal(size=(200, 3)) * pool.radius[i]).astype(np.float32)
        queries[:3] = v[0]  # at the vertex the padding faces collapse to
        w_pad, w = (np.asarray(winding_number(v, ff, queries)) for ff in (f, f[:nf]))
        np.testing.assert_allclose(w_pad, w, atol=1e-5)  # float32 sums over 12 vs Fmax terms
        dirs = (pool.centroid[i] - queries + rng.normal(size=queries.shape) * 0.02).astype(np.float32)
        for a, b in zip(ray_mesh(v, f, queries, dirs), ray_mesh(v, f[:nf], queries, dirs)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)  # jax 0.11: 1-ulp reorderings


def test_shapes_dtypes_and_poses(pool, shard):
    n, q, r, l, s = 128, CONFIG.num_occ_queries, CONFIG.num_rays, CONFIG.num_planes, CONFIG.num_surface_points
    f32, b = np.float32, np.bool_
    expected = {
        "points": ((n, 2, s, 3), f32), "normals": ((n, 2, s, 3), f32), "centroid": ((n, 2, 3), f32),
        "rep_points": ((n, 2, 32, 3), f32), "occ_queries": ((n, 2, q, 3), f32), "occ_labels": ((n, 2, q), b),
        "ray_origins": ((n, 2, r, 3), f32), "ray_dirs": ((n, 2, r, 3), f32), "ray_hit": ((n, 2, r), b),
        "ray_depth": ((n, 2, r), f32), "ray_normal": ((n, 2, r, 3), f32), "plane_points": ((n, 2, l, 3), f32),
        "plane_normals": ((n, 2, l, 3), f32), "plane_labels": ((n, 2, l), b), "collision": ((n,), b),
        "distance": ((n,), f32), "near_contact": ((n,), b), "shape_index": ((n, 2), np.int32),
        "source": ((n, 2), np.int8), "scale": ((n, 2), f32), "rotation": ((n, 2, 3, 3), f32),
        "translation": ((n, 2, 3), f32),
    }
    assert set(shard) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert shard[key].shape == shape and shard[key].dtype == dtype, key
        assert np.all(np.isfinite(shard[key])), key
    idx, rot, scale, t = shard["shape_index"], shard["rotation"], shard["scale"], shard["translation"]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    np.testing.assert_array_equal(shard["source"], pool.source[idx])
    library = shard["source"] == 0
    assert np.all((scale[library] >= 0.8) & (scale[library] <= 1.2)) and np.all(scale[~library] == 1.0)
    for key, field in (("centroid", pool.centroid[idx][..., None, :]), ("rep_points", pool.rep_points[idx])):
        posed = scale[..., None, None] * np.einsum("bkij,bknj->bkni", rot, field) + t[:, :, None]
        np.testing.assert_allclose(shard[key], posed.reshape(shard[key].shape), atol=1e-5)
    assert np.all(np.abs(shard["centroid"][:, 0]) <= CONFIG.workspace_half_extent + 1e-5)  # A: shifted from the origin
    assert (shard["source"] > 0).any()  # Panda links, gripper and boards are drawn too


def test_deterministic_per_seed_and_shard(pool, shard):
    again = generate_pair_shard(pool, CONFIG, seed=0, shard_index=0, shard_size=CONFIG.batch_size)
    for key, value in again.items():
        np.testing.assert_array_equal(value, shard[key][:CONFIG.batch_size], err_msg=key)
    other = generate_pair_shard(pool, CONFIG, seed=0, shard_index=1, shard_size=CONFIG.batch_size)
    assert not np.array_equal(other["points"], again["points"])
    assert not np.array_equal(other["shape_index"], again["shape_index"])
    with pytest.raises(ValueError):
        generate_pair_shard(pool, CONFIG, seed=0, shard_index=0, shard_size=CONFIG.batch_size + 1)


def test_surface_points_lie_on_the_posed_mesh(pool, shard):
    for i, k in _cases(6):
        mesh = _posed_mesh(pool, shard, i, k)
        _, gap, face = trimesh.proximity.closest_point(mesh, shard["points"][i, k])
        assert gap.max() < 1e-4, pool.names[shard["shape_index"][i, k]]
        agree = np.sum(shard["normals"][i, k] * mesh.face_normals[face], -1) > 0.999
        assert agree.mean() > 0.9  # points on an edge may report either neighbour


def test_occupancy_matches_trimesh_contains(pool, shard):
    ours, ref, keep = [], [], []
    for i, k in _cases(8):
        mesh, queries = _posed_mesh(pool, shard, i, k), shard["occ_queries"][i, k]
        _, gap, _ = trimesh.proximity.closest_point(mesh, queries)
        ours.append(shard["occ_labels"][i, k])
        ref.append(mesh.contains(queries))
        keep.append(gap > MARGIN)
    ours, ref, keep = (np.concatenate(x) for x in (ours, ref, keep))
    assert 0.1 < ref.mean() < 0.9
    assert np.mean(ours[keep] == ref[keep]) >= MIN_AGREEMENT


def test_rays_match_trimesh(pool, shard):
    for i, k in _cases(8):
        mesh = _posed_mesh(pool, shard, i, k)
        origins, dirs = shard["ray_origins"][i, k].astype(float), shard["ray_dirs"][i, k].astype(float)
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-5)
        assert np.all(np.linalg.norm(origins - shard["centroid"][i, k], axis=-1) > pool.radius[shard["shape_index"][i, k]] * shard["scale"][i, k])
        locs, rays, tris = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        ref_depth, ref_face = np.full(len(dirs), np.inf), np.full(len(dirs), -1)
        for loc, ray, tri in zip(locs, rays, tris):
            depth = np.dot(loc - origins[ray], dirs[ray])
            if depth < ref_depth[ray]:
                ref_depth[ray], ref_face[ray] = depth, tri
        ref_hit = ref_face >= 0
        keep = ~(ref_hit & (np.abs(np.sum(mesh.face_normals[ref_face] * dirs, 1)) < 0.05))  # grazing
        hit, depth, normal = shard["ray_hit"][i, k], shard["ray_depth"][i, k], shard["ray_normal"][i, k]
        assert np.mean(hit[keep] == ref_hit[keep]) >= 0.95  # 32 rays: at most one disagreement
        both = hit & ref_hit & keep
        np.testing.assert_allclose(depth[both], ref_depth[both], atol=DIST_TOL)
        assert np.mean(np.sum(normal[both] * mesh.face_normals[ref_face[both]], 1) > 0.999) >= 0.95
        assert np.all(depth[~hit] == 0) and np.all(normal[~hit] == 0)


def test_collision_matches_mujoco(pool, shard):
    n = 48
    objects = []
    for i in range(n):
        for k in range(2):
            row = shard["shape_index"][i, k]
            parts = pool.parts[row][pool.part_mask[row]]
            objects.append(shard["scale"][i, k] * parts @ shard["rotation"][i, k].T + shard["translation"][i, k])
    reference = PartsModel(objects)
    ref = np.array([reference.distance(2 * i, 2 * i + 1) for i in range(n)])
    keep = np.abs(ref) > MARGIN
    col, dist = shard["collision"][:n], shard["distance"][:n]
    assert 0.2 < (ref < 0).mean() < 0.8 and keep.mean() > 0.7
    assert np.mean(col[keep] == (ref[keep] < 0)) >= MIN_AGREEMENT
    sep = ref > MARGIN
    np.testing.assert_allclose(dist[sep], ref[sep], atol=DIST_TOL)
    assert np.all(dist[col] == 0) and np.all(dist[~col] > 0)


def test_planes_label_the_posed_parts(pool, shard):
    idx = shard["shape_index"]
    verts = np.einsum("bkij,bknj->bkni", shard["rotation"], pool.parts[idx].reshape(*idx.shape, -1, 3))
    verts = shard["scale"][..., None, None] * verts + shard["translation"][:, :, None]
    side = np.einsum("bkvlj,bklj->bkvl", verts[:, :, :, None] - shard["plane_points"][:, :, None], shard["plane_normals"])
    ref = (side < 0).any(2)
    ambiguous = (np.abs(side) < MARGIN).any(2)
    np.testing.assert_array_equal(shard["plane_labels"][~ambiguous], ref[~ambiguous])
    np.testing.assert_allclose(np.linalg.norm(shard["plane_normals"], axis=-1), 1.0, atol=1e-5)
    offset = np.linalg.norm(shard["plane_points"] - shard["centroid"][:, :, None], axis=-1)
    assert np.all(offset <= 1.5 * (shard["scale"] * pool.radius[idx])[..., None] + 1e-5)
    depth = side.min(2)  # planes sit about the object's deepest point along -n: half cut it
    assert np.all(np.abs(depth) <= 0.5 * (shard["scale"] * pool.radius[idx])[..., None] + 1e-5)


def test_near_contact_and_label_balance(shard):
    near, col, dist = shard["near_contact"], shard["collision"], shard["distance"]
    assert near.mean() == CONFIG.near_contact_fraction
    within = dist[near & ~col] <= CONFIG.contact_band + DIST_TOL
    assert within.mean() >= 0.9 and np.all(dist[near] < 4 * CONFIG.contact_band)  # grazing approaches lag
    assert np.all(dist[near] >= 0)
    assert dist[~near].max() > 4 * CONFIG.contact_band and col[~near].any()  # far and overlapping pairs
    balance = label_balance(shard)
    print(balance)
    assert 0.3 <= balance["near_contact_collision"] <= 0.7
    assert 0.3 <= balance["collision"] <= 0.7
    assert 0.2 <= balance["occupancy"] <= 0.8
    assert 0.3 <= balance["ray_hit"] <= 0.95
    assert 0.35 <= balance["plane"] <= 0.65
    assert balance["near_contact_mean_abs_distance"] <= CONFIG.contact_band


# A box cup: outer 6.6 x 6.6 x 8 cm, walls 3 mm, floor 5 mm, open at the top (in its shape frame).
CUP_HALF, CUP_HEIGHT, CUP_WALL, CUP_FLOOR = 0.033, 0.08, 0.003, 0.005


def _box_cup() -> trimesh.Trimesh:
    outer = trimesh.creation.box([2 * CUP_HALF, 2 * CUP_HALF, CUP_HEIGHT])
    outer.apply_translation([0.0, 0.0, CUP_HEIGHT / 2])
    cavity = trimesh.creation.box([2 * (CUP_HALF - CUP_WALL), 2 * (CUP_HALF - CUP_WALL), CUP_HEIGHT])
    cavity.apply_translation([0.0, 0.0, CUP_FLOOR + CUP_HEIGHT / 2])
    return trimesh.boolean.difference([outer, cavity], engine="manifold")


def _inside_box_cup(x: np.ndarray) -> np.ndarray:
    """Analytic occupancy of the box cup at shape-frame points (..., 3)."""
    a = np.abs(x[..., :2]).max(-1)
    in_outer = (a < CUP_HALF) & (x[..., 2] > 0) & (x[..., 2] < CUP_HEIGHT)
    in_cavity = (a < CUP_HALF - CUP_WALL) & (x[..., 2] > CUP_FLOOR)
    return in_outer & ~in_cavity


@pytest.fixture(scope="module")
def cup_pool():
    from defcorn_env.datagen.pool import _stack
    from defcorn_env.objects import representative_points

    cup = _box_cup()
    assert cup.is_watertight and cup.volume > 0
    parts = [np.asarray(trimesh.creation.box([2 * CUP_HALF] * 2 + [CUP_HEIGHT]).vertices + [0, 0, CUP_HEIGHT / 2],
                        np.float32)]
    return _stack([("cup/box", 0, 2, cup, parts, cup.center_mass, representative_points(parts))])


def test_inward_queries_label_thin_walls_inside(cup_pool):
    from defcorn_env.datagen.pairs import occ_query_counts

    config = default_pair_config(batch_size=8, num_surface_points=64, num_occ_queries=240, num_rays=8, num_planes=4,
                                 source_weights=(1.0, 0.0, 0.0, 0.0))
    assert config.occ_inside_fraction > 0  # the default, as training uses it
    before = generate_pair_shard(cup_pool, dataclasses.replace(config, occ_inside_fraction=0.0), seed=3,
                                 shard_index=0, shard_size=8)
    after = generate_pair_shard(cup_pool, config, seed=3, shard_index=0, shard_size=8)
    # Shapes unchanged: the inward share replaces part of the noisy one.
    assert after["occ_queries"].shape == before["occ_queries"].shape == (8, 2, 240, 3)
    n_near, n_inside, n_uniform = occ_query_counts(config)
    assert (n_near, n_inside, n_uniform) == (156, 60, 24) and occ_query_counts(
        default_pair_config(num_occ_queries=240, occ_inside_fraction=0.0)) == (216, 0, 24)

    # Every label agrees with the analytic occupancy of the posed cup.
    def shape_frame(arrays):
        rel = arrays["occ_queries"] - arrays["translation"][:, :, None]
        return np.einsum("bkji,bkqj->bkqi", arrays["rotation"], rel) / arrays["scale"][..., None, None]

    for arrays in (before, after):
        x = shape_frame(arrays)
        wall_gap = np.abs(np.abs(x[..., :2]).max(-1)[..., None] - [CUP_HALF, CUP_HALF - CUP_WALL]).min(-1)
        clear = np.minimum(wall_gap, np.abs(x[..., 2:] - [0.0, CUP_FLOOR, CUP_HEIGHT]).min(-1)) > MARGIN
        assert np.mean(arrays["occ_labels"][clear] == _inside_box_cup(x)[clear]) >= MIN_AGREEMENT

    # Thin walls get inside labels: the share of inside labels rises, mostly through the inward queries.
    inside_before, inside_after = before["occ_labels"].mean(), after["occ_labels"].mean()
    print(f"inside fraction {inside_before:.3f} -> {inside_after:.3f}")
    assert inside_after > inside_before + 0.1
    inward = after["occ_labels"][..., n_near:n_near + n_inside]
    depth_stratum = np.arange(n_inside) % len(config.occ_inside_depths)
    rate = [inward[..., depth_stratum == k].mean() for k in range(len(config.occ_inside_depths))]
    print("inside rate per depth stratum", rate)
    # Depths of 0.5-1.5 mm (scaled walls: 2.4-3.6 mm): all inside. 1.25-3.75 mm: the walls' share beyond
    # their thickness is in the cavity or outside; 2.5-7.5 mm: most cross the walls (the floor holds some).
    assert rate[0] == 1.0 and 0.5 < rate[1] < 0.95 and rate[2] < rate[1] - 0.2
    x = shape_frame(after)[..., n_near:n_near + n_inside, :]
    np.testing.assert_array_equal(inward[..., depth_stratum == 0], _inside_box_cup(x[..., depth_stratum == 0, :]))
    # The noisy queries keep their share, minus the inward queries' (the noisy ones' inside rate stays put).
    assert abs(after["occ_labels"][..., :n_near].mean() - before["occ_labels"][..., :216].mean()) < 0.05
