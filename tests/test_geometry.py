"""JAX geometry kernels against independent references: MuJoCo's own distance, and trimesh."""
from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from defcorn_env.errors import InvalidMeshError
from defcorn_env.geometry import (
    convex_collision, convex_distance, object_below_plane, pad_parts, parts_collide, parts_distance,
    points_inside_mesh, ray_mesh,
)
from defcorn_env.objects import ObjectSpec, build_object

MIN_AGREEMENT = 0.995
MARGIN = 1e-3  # metres: cases MuJoCo finds this close to touching are ambiguous and left out.
DIST_TOL = 1e-4  # metres


@pytest.fixture(scope="module")
def objects():
    return {c: build_object(ObjectSpec(c, 0, "train", 1.0, "red", "matte")) for c in ("mug", "bowl")}


def _mocap_model(point_sets):
    """One mocap body with one collision-free mesh geom per point set (geom i on body i)."""
    spec = mujoco.MjSpec()
    for i, verts in enumerate(point_sets):
        spec.add_mesh(name=f"m{i}", uservert=np.asarray(verts, float).ravel().tolist())
        body = spec.worldbody.add_body(name=f"b{i}", mocap=True)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m{i}", contype=0, conaffinity=0)
    model = spec.compile()
    return model, mujoco.MjData(model)


def _wxyz(rot):
    return np.roll(rot.as_quat(), 1)


def _pose(rng, max_offset):
    rot = Rotation.random(random_state=rng)
    off = rng.normal(size=3)
    return rot, off / np.linalg.norm(off) * rng.uniform(0, max_offset)


def _agreement(name, ours, ref, keep):
    rate = float(np.mean(ours[keep] == ref[keep]))
    print(f"{name}: agreement {rate:.4f} on {keep.sum()} of {len(keep)} cases (positive rate {ref[keep].mean():.2f})")
    return rate


def test_gjk_matches_mujoco_geom_distance(objects):
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(rng.integers(5, 33), 3)) * rng.uniform(0.005, 0.03, 3) for _ in range(24)]
    sets = clouds + [p - p.mean(0) for o in objects.values() for p in o.parts]
    model, data = _mocap_model(sets)
    n_pairs, width = 400, max(len(s) for s in sets)
    verts_a, verts_b, ref = [], [], []
    for _ in range(n_pairs):
        i, j = rng.choice(len(sets), 2, replace=False)
        (ra, pa), (rb, pb) = _pose(rng, 0.0), _pose(rng, 0.08)
        data.mocap_pos[i], data.mocap_quat[i] = pa, _wxyz(ra)
        data.mocap_pos[j], data.mocap_quat[j] = pb, _wxyz(rb)
        mujoco.mj_kinematics(model, data)
        ref.append(mujoco.mj_geomDistance(model, data, i, j, 1.0, None))
        verts_a.append(np.pad(ra.apply(sets[i]) + pa, ((0, width - len(sets[i])), (0, 0)), mode="edge"))
        verts_b.append(np.pad(rb.apply(sets[j]) + pb, ((0, width - len(sets[j])), (0, 0)), mode="edge"))
    ref = np.array(ref)
    verts_a, verts_b = np.array(verts_a, np.float32), np.array(verts_b, np.float32)
    dist = np.asarray(jax.jit(jax.vmap(convex_distance))(verts_a, verts_b))
    col = np.asarray(jax.jit(jax.vmap(convex_collision))(verts_a, verts_b))
    keep = np.abs(ref) > MARGIN
    assert 0.3 < (ref < 0).mean() < 0.7
    assert _agreement("GJK collision vs mj_geomDistance", col, ref < 0, keep) >= MIN_AGREEMENT
    np.testing.assert_array_equal(col, dist <= 1e-6)
    sep = ref > MARGIN
    close = np.abs(dist[sep] - ref[sep]) < DIST_TOL
    print(f"GJK distance within {DIST_TOL} m of MuJoCo: {close.mean():.4f} of {sep.sum()} separated pairs")
    assert close.mean() >= MIN_AGREEMENT


def test_parts_collide_matches_mujoco(objects):
    rng = np.random.default_rng(1)
    parts_a, parts_b = objects["mug"].parts, objects["bowl"].parts
    na = len(parts_a)
    model, data = _mocap_model(parts_a + parts_b)  # world-frame parts: one pose moves all of an object
    width = max(len(p) for p in parts_a + parts_b)
    pa_pad, ma = pad_parts(parts_a, na + 2, width)
    pb_pad, mb = pad_parts(parts_b, len(parts_b) + 1, width)
    pa_pad[~ma] = 0.05 * rng.normal(size=(width, 3))  # masked parts must be ignored however they lie
    cases, ref = [], []
    for _ in range(60):
        (ra, ta), (rb, tb) = _pose(rng, 0.0), _pose(rng, 0.2)
        data.mocap_pos[:na], data.mocap_quat[:na] = ta, _wxyz(ra)
        data.mocap_pos[na:], data.mocap_quat[na:] = tb, _wxyz(rb)
        mujoco.mj_kinematics(model, data)
        ref.append(min(mujoco.mj_geomDistance(model, data, i, na + j, 1.0, None)
                       for i in range(na) for j in range(len(parts_b))))
        cases.append((ra.apply(pa_pad.reshape(-1, 3)).reshape(pa_pad.shape) + ta,
                      rb.apply(pb_pad.reshape(-1, 3)).reshape(pb_pad.shape) + tb))
    ref = np.array(ref)
    a, b = (np.array(x, np.float32) for x in zip(*cases))
    batched = jax.jit(jax.vmap(parts_collide, in_axes=(0, None, 0, None)))
    col = np.asarray(batched(a, ma, b, mb))
    dist = np.asarray(jax.jit(jax.vmap(parts_distance, in_axes=(0, None, 0, None)))(a, ma, b, mb))
    keep = np.abs(ref) > MARGIN
    assert 0.2 < (ref < 0).mean() < 0.8
    assert _agreement("parts_collide (mug vs bowl) vs MuJoCo", col, ref < 0, keep) >= MIN_AGREEMENT
    sep = ref > MARGIN
    assert np.mean(np.abs(dist[sep] - ref[sep]) < DIST_TOL) >= MIN_AGREEMENT
    assert not np.asarray(batched(a[:1], np.zeros_like(ma), b[:1], mb)).any()


def test_occupancy_matches_trimesh_contains(objects):
    rng = np.random.default_rng(2)
    for name, obj in objects.items():
        mesh = obj.mesh
        surface, _ = trimesh.sample.sample_surface(mesh, 600, seed=3)
        queries = np.concatenate([surface + rng.normal(scale=0.004, size=surface.shape),
                                  rng.uniform(mesh.bounds[0] - 0.01, mesh.bounds[1] + 0.01, (400, 3))])
        ours = np.asarray(jax.jit(points_inside_mesh)(mesh.vertices, mesh.faces, queries))
        ref = mesh.contains(queries)
        _, gap, _ = trimesh.proximity.closest_point(mesh, queries)
        keep = gap > 1e-4
        assert 0.1 < ref.mean() < 0.9
        assert _agreement(f"occupancy ({name}) vs trimesh.contains", ours, ref, keep) >= MIN_AGREEMENT


def test_ray_mesh_matches_trimesh(objects):
    rng = np.random.default_rng(4)
    n = 250
    for name, obj in objects.items():
        mesh = obj.mesh
        aim, _ = trimesh.sample.sample_surface(mesh, n, seed=5)
        aim = aim + rng.normal(scale=0.01, size=aim.shape)
        dirs = rng.normal(size=(n, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = aim - 0.5 * dirs
        hit, dist, normal = (np.asarray(x) for x in jax.jit(ray_mesh)(mesh.vertices, mesh.faces, origins, 2.0 * dirs))
        locs, rays, tris = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        ref_dist, ref_face = np.full(n, np.inf), np.full(n, -1)
        for loc, r, t in zip(locs, rays, tris):
            d = np.dot(loc - origins[r], dirs[r])
            if d < ref_dist[r]:
                ref_dist[r], ref_face[r] = d, t
        ref_hit = ref_face >= 0
        grazing = ref_hit & (np.abs(np.sum(mesh.face_normals[ref_face] * dirs, 1)) < 0.05)
        keep = ~grazing
        assert 0.2 < ref_hit.mean() < 0.95
        assert _agreement(f"ray hit ({name}) vs trimesh", hit, ref_hit, keep) >= MIN_AGREEMENT
        both = hit & ref_hit & keep
        assert np.mean(np.abs(dist[both] - ref_dist[both]) < DIST_TOL) >= MIN_AGREEMENT
        assert np.mean(np.sum(normal[both] * mesh.face_normals[ref_face[both]], 1) > 0.999) >= MIN_AGREEMENT
        assert np.all(np.isinf(dist[~hit])) and np.all(normal[~hit] == 0)


def test_object_below_plane(objects):
    rng = np.random.default_rng(6)
    points = np.concatenate(objects["mug"].parts).astype(np.float32)
    heights = rng.uniform(-0.12, 0.02, 200)
    normals = rng.normal(size=(200, 3)) * 0.2 + [0, 0, 1]
    planes = np.array([0.0, 0.0, 1.0]) * heights[:, None]
    ours = np.asarray(jax.jit(jax.vmap(object_below_plane, (None, 0, 0)))(points, planes, normals))
    ref = np.array([np.any((points - p) @ nv < 0) for p, nv in zip(planes, normals)])
    assert 0.2 < ref.mean() < 0.8
    np.testing.assert_array_equal(ours, ref)
    assert not bool(object_below_plane(points, jnp.array([0, 0, -0.01]), jnp.array([0, 0, 1.0])))


def test_jit_vmap_smoke(objects):
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32) * 0.02
    shifts = np.array([[0.01, 0, 0], [0.05, 0, 0], [0.02, 0.02, 0.02]], np.float32)
    col = jax.jit(jax.vmap(convex_collision, (None, 0)))(cube, cube[None] + shifts[:, None])
    np.testing.assert_array_equal(np.asarray(col), [True, False, True])
    dist = jax.jit(jax.vmap(convex_distance, (None, 0)))(cube, cube[None] + shifts[:, None])
    np.testing.assert_allclose(np.asarray(dist), [0.0, 0.03, 0.0], atol=1e-6)
    mesh = objects["bowl"].mesh
    queries = np.stack([mesh.vertices[:5] * 0.5, mesh.vertices[5:10] * 0.5]).astype(np.float32)
    occ = jax.jit(jax.vmap(points_inside_mesh, (None, None, 0)))(mesh.vertices, mesh.faces, queries)
    assert occ.shape == (2, 5) and occ.dtype == jnp.bool_


def test_pad_parts_validates():
    parts, mask = pad_parts([np.zeros((3, 3)), np.ones((5, 3))], 4, 6)
    assert parts.shape == (4, 6, 3) and parts.dtype == np.float32 and mask.tolist() == [True, True, False, False]
    np.testing.assert_array_equal(parts[1, 5], [1, 1, 1])
    for bad in ([], [np.zeros((0, 3))], [np.zeros((4, 2))]):
        with pytest.raises(InvalidMeshError):
            pad_parts(bad)
    with pytest.raises(InvalidMeshError):
        pad_parts([np.zeros((5, 3))], num_verts=4)


def test_importing_defcorn_env_does_not_import_jax():
    code = "import sys, defcorn_env; assert 'jax' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_gjk_degenerate_simplices():
    sq = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32) * 0.02
    pt = np.zeros((4, 3), np.float32)
    seg = np.array([[0, 0, -0.01], [0, 0, 0.01]] * 2, np.float32)
    seg_x = np.array([[-0.01, 0, 0], [0.01, 0, 0]] * 2, np.float32)
    cases = [(sq, sq, 0), (sq, sq + [0.01, 0.01, 0], 0), (sq, sq + [0.005, 0.005, 0.003], 0.003),
             (sq, sq + [0.03, 0, 0], 0.01), (pt + [0.01, 0.01, 0], sq, 0), (pt + [0.01, 0.01, 0.004], sq, 0.004),
             (pt, pt + [0.003, 0.004, 0], 0.005), (seg + [0.01, 0.01, 0], sq, 0), (seg, seg_x, 0),
             (seg, seg_x + [0, 0.002, 0], 0.002)]
    a, b, want = (np.array(x, np.float32) for x in zip(*cases))
    dist = np.asarray(jax.jit(jax.vmap(convex_distance))(a, b))
    np.testing.assert_allclose(dist, want, atol=1e-6)
