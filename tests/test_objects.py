"""Procedural objects: watertightness, sizes, split disjointness, specs, caching, samplers."""
from __future__ import annotations

import json

import numpy as np
import pytest

import defcorn_env.objects as objects
from defcorn_env.objects import (
    CATEGORIES, COLOURS, MATERIALS, NUM_REP_POINTS, ObjectSpec, build_object, canonical_mesh,
    library_shape_ids, material_params, mesh_key, sample_object_spec, shape_params,
)
from defcorn_env.objects import decompose

SHAPE_IDS = (0, 5, 11)
# Realistic extents (metres) from the brief, independent of the module's own table.
HEIGHT = {"mug": (0.08, 0.12), "can": (0.10, 0.13), "bottle": (0.15, 0.25), "bowl": (0.05, 0.09),
          "cup": (0.07, 0.11), "camera": (0.06, 0.11)}
WIDTH = {"bowl": (0.12, 0.18), "camera": (0.09, 0.14)}


@pytest.fixture(autouse=True)
def _tmp_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DEFCORN_CACHE_DIR", str(tmp_path / "cache"))


def _spec(category="mug", shape_id=0, split="train", scale=1.0, colour="red", material="shiny"):
    return ObjectSpec(category=category, shape_id=shape_id, split=split, scale=scale, colour=colour, material=material)


@pytest.mark.parametrize("split", ["train", "test"])
@pytest.mark.parametrize("category", CATEGORIES)
def test_canonical_meshes_are_single_watertight_solids(category, split):
    for i in SHAPE_IDS:
        mesh = canonical_mesh(category, i, split)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0
        assert len(mesh.split(only_watertight=False)) == 1, "handle/lens must be fused to the body"
        assert len(mesh.faces) <= 3000
        assert abs(mesh.bounds[0, 2]) < 1e-9


@pytest.mark.parametrize("category", CATEGORIES)
def test_sizes_are_realistic_at_extreme_scales(category):
    for split in ("train", "test"):
        for i in library_shape_ids(category, split)[::4]:
            ext = canonical_mesh(category, i, split).extents
            for s in (0.9, 1.1):
                lo, hi = HEIGHT[category]
                assert lo <= s * ext[2] <= hi, (category, i, s * ext[2])
                if category in WIDTH:
                    lo, hi = WIDTH[category]
                    assert lo <= s * ext[:2].max() <= hi, (category, i, s * ext[:2])


def test_revolved_categories_are_centred_on_the_z_axis():
    for category in ("bowl", "bottle", "cup", "can"):
        lo, hi = canonical_mesh(category, 3, "test").bounds
        np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-3)


def test_hollow_vessels_are_open_at_the_top():
    for category in ("bowl", "cup", "mug"):
        mesh = canonical_mesh(category, 1, "train")
        top = mesh.bounds[1, 2]
        # a point just below the rim, on the axis, is in the cavity (outside the solid)
        assert not mesh.contains([[0.0, 0.0, top - 0.01]])[0]
        # the floor is solid
        assert mesh.contains([[0.0, 0.0, 0.002]])[0]


def test_mug_handle_is_a_loop_outside_the_cavity():
    for split in ("train", "test"):
        p, mesh = shape_params("mug", 2, split), canonical_mesh("mug", 2, split)
        zc = p["handle_centre"] * p["height"]
        hole = [p["rim_radius"] + 0.5 * p["handle_reach"], 0.0, zc]
        grip = [mesh.bounds[1, 0] - p["handle_radius"], 0.0, zc]
        cavity_by_wall = [p["rim_radius"] - p["wall"] - 0.002, 0.0, zc]
        assert mesh.contains([hole, grip, cavity_by_wall]).tolist() == [False, True, False]


def test_camera_lens_points_along_x():
    p, mesh = shape_params("camera", 0, "test"), canonical_mesh("camera", 0, "test")
    assert mesh.bounds[1, 0] > p["body_depth"] / 2 + p["lens_length"] - 1e-3
    assert mesh.contains([[p["body_depth"] / 2 + p["lens_length"] / 2, p["lens_offset"], p["body_height"] / 2]])[0]


@pytest.mark.parametrize("category", CATEGORIES)
def test_train_and_test_shape_parameters_are_disjoint(category):
    bands = objects.TEST_BANDS
    train = [shape_params(category, i, "train") for i in range(200)]
    test = [shape_params(category, i, "test") for i in range(200)]
    assert all(int(p["u"] * 10) not in bands for p in train)
    assert all(int(p["u"] * 10) in bands for p in test)
    train_keys = {tuple(sorted(p.items())) for p in train}
    assert not train_keys & {tuple(sorted(p.items())) for p in test}
    assert len(train_keys) == 200, "shape ids must give distinct shapes"
    assert shape_params(category, 7, "test") == shape_params(category, 7, "test")


def test_library_sizes():
    for c in CATEGORIES:
        assert len(library_shape_ids(c, "train")) >= 4 * len(library_shape_ids(c, "test")) > 0


def test_shipped_cache_covers_the_library():
    missing = [(c, s, i) for c in CATEGORIES for s in ("train", "test") for i in library_shape_ids(c, s)
               if not (objects.SHIPPED_CACHE_DIR / f"{mesh_key(canonical_mesh(c, i, s))}.npz").is_file()]
    assert not missing, f"{len(missing)} library shapes lack a shipped decomposition, e.g. {missing[:3]}"


def test_spec_json_round_trip_and_validation():
    spec = _spec(scale=1.0372918273645, material="transparent")
    back = ObjectSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and hash(back) == hash(spec)
    assert ObjectSpec(**{**spec.to_dict(), "shape_id": np.int64(3), "scale": np.float32(1.5)}).to_dict()["shape_id"] == 3
    for bad in ({"category": "teapot"}, {"colour": "mauve"}, {"material": "velvet"}, {"split": "val"},
                {"scale": -1.0}, {"scale": float("nan")}, {"shape_id": -2}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ObjectSpec(**{**spec.to_dict(), **bad})
    with pytest.raises(ValueError, match="mesh_path"):
        ObjectSpec(**{**spec.to_dict(), "split": "user"})
    with pytest.raises(ValueError, match="unknown ObjectSpec keys"):
        ObjectSpec.from_dict({**spec.to_dict(), "size": 2})


def test_a_per_axis_scale_is_a_tuple_that_survives_json():
    spec = _spec(scale=np.array([1.5, 1, 1]))
    assert spec.scale == (1.5, 1.0, 1.0) and all(type(v) is float for v in spec.scale)
    back = ObjectSpec.from_dict(json.loads(json.dumps(spec.to_dict())))   # the tuple comes back as a list
    assert back == spec and hash(back) == hash(spec) and back.scale == (1.5, 1.0, 1.0)
    for bad in ((1.5, 1.0), (1.5, 1.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, float("nan"), 1.0), ("1", 1, 1),
                (True, 1, 1), True, None, "1.5", np.ones((1, 3))):
        with pytest.raises(ValueError, match="scale must be a positive finite number or three of them"):
            _spec(scale=bad)


def test_parts_and_points_stretch_with_a_per_axis_scale():
    a, b = build_object(_spec("bottle", 3, scale=1.0)), build_object(_spec("bottle", 3, scale=(1.5, 1.0, 0.8)))
    stretch = np.array([1.5, 1.0, 0.8])
    np.testing.assert_allclose(b.mesh.extents, stretch * a.mesh.extents, rtol=1e-9)
    np.testing.assert_allclose(b.centroid, stretch * a.centroid, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(b.centroid, b.mesh.center_mass, atol=1e-6)
    np.testing.assert_allclose(b.rep_points, stretch * a.rep_points, rtol=1e-6, atol=1e-7)
    for pa, pb in zip(a.parts, b.parts, strict=True):
        np.testing.assert_allclose(pb, stretch * pa, rtol=1e-6, atol=1e-7)


def test_build_is_deterministic_and_sampler_is_seeded():
    spec = _spec("cup", 2, "test")
    a = build_object(spec)
    build_object.cache_clear()
    b = build_object(spec)
    assert a is not b
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.rep_points, b.rep_points)
    p1, p2, p3 = a.sample_surface(500, seed=3), b.sample_surface(500, seed=3), a.sample_surface(500, seed=4)
    assert p1.shape == (500, 3) and p1.dtype == np.float32
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(p1, p3)
    assert np.abs(a.mesh.nearest.signed_distance(p1[:100])).max() < 1e-5
    pts, normals = a.sample_surface(200, seed=0, return_normals=True)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    # outward normals: stepping along them leaves the solid
    assert not a.mesh.contains(pts + 2e-4 * normals).any()


def test_sampler_is_area_weighted():
    asset = build_object(_spec("can", 0))
    pts = asset.sample_surface(20000, seed=0)
    h = asset.mesh.extents[2]
    side = (np.abs(pts[:, 2] - h / 2) < h / 4).mean()  # middle half of the side wall
    r = asset.mesh.extents[0] / 2
    expected = (2 * np.pi * r * h / 2) / asset.mesh.area
    assert abs(side - expected) < 0.02


@pytest.mark.parametrize("category", CATEGORIES)
def test_asset_fields(category):
    for split, scale in (("train", 0.93), ("test", 1.08)):
        spec = _spec(category, 1, split, scale=scale)
        asset = build_object(spec)
        lo, hi = asset.mesh.bounds
        np.testing.assert_allclose(asset.mesh.extents, scale * canonical_mesh(category, 1, split).extents, rtol=1e-9)
        np.testing.assert_allclose(asset.centroid, asset.mesh.center_mass, atol=1e-6)
        assert asset.rep_points.shape == (NUM_REP_POINTS, 3)
        assert np.all(asset.rep_points >= lo - 1e-3) and np.all(asset.rep_points <= hi + 1e-3)
        k = len(asset.parts)
        assert 1 <= k <= 8
        np.testing.assert_array_equal(asset.rep_points, asset.rep_points[np.arange(NUM_REP_POINTS) % k])
        for part in asset.parts:
            assert part.ndim == 2 and part.shape[1] == 3 and 4 <= len(part) <= objects.COACD_PARAMS["max_ch_vertex"]
            assert np.all(part >= lo - 2e-3) and np.all(part <= hi + 2e-3)
        assert asset.rgba.shape == (4,)
        assert not asset.rep_points.flags.writeable


@pytest.mark.parametrize("category", ["mug", "bottle"])
def test_parts_cover_the_solid(category):
    from scipy.spatial import Delaunay

    asset = build_object(_spec(category, 4))
    lo, hi = asset.mesh.bounds
    pts = np.random.default_rng(0).uniform(lo, hi, size=(3000, 3))
    pts = pts[asset.mesh.contains(pts)]
    inside = np.zeros(len(pts), bool)
    for part in asset.parts:
        inside |= Delaunay(part).find_simplex(pts) >= 0
    # coacd's 32-vertex decimation shrinks hulls a little; most of the solid is still covered
    assert len(pts) > 100 and inside.mean() > 0.75


def test_parts_scale_with_the_spec():
    a, b = build_object(_spec("bottle", 3, scale=1.0)), build_object(_spec("bottle", 3, scale=1.1))
    for pa, pb in zip(a.parts, b.parts, strict=True):
        np.testing.assert_allclose(pb, 1.1 * pa, rtol=1e-6)


def test_second_build_hits_the_disk_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(decompose, "SHIPPED_CACHE_DIR", tmp_path / "shipped-empty")
    calls = []
    real = decompose.run_coacd
    monkeypatch.setattr(decompose, "run_coacd", lambda mesh: calls.append(1) or real(mesh))
    cache = tmp_path / "coacd"
    spec = _spec("can", 9, "test")
    build_object.cache_clear()
    first = build_object(spec, cache)
    assert len(calls) == 1 and len(list(cache.glob("*.npz"))) == 1
    build_object.cache_clear()
    second = build_object(_spec("can", 9, "test", scale=0.95, colour="blue"), cache)
    assert len(calls) == 1, "second build must read the cache, also at another scale"
    for pa, pb in zip(first.parts, second.parts, strict=True):
        np.testing.assert_allclose(0.95 * pa, pb, rtol=1e-6)


def test_coacd_failure_falls_back_to_the_hull(monkeypatch):
    import coacd

    def boom(*args, **kwargs):
        raise RuntimeError("synthetic failure")

    monkeypatch.setattr(coacd, "run_coacd", boom)
    mesh = canonical_mesh("bottle", 0, "train")
    with pytest.warns(decompose.DecompositionFallbackWarning, match="synthetic failure"):
        parts = decompose.run_coacd(mesh)
    assert len(parts) == 1
    np.testing.assert_allclose(parts[0], mesh.convex_hull.vertices, atol=1e-6)


def test_material_and_colour_tables():
    m, s, t = (material_params(x) for x in MATERIALS)
    assert 0.35 <= t["alpha"] <= 0.45 and m["alpha"] == s["alpha"] == 1.0
    assert s["specular"] >= 0.5 and s["shininess"] > 0 and s["reflectance"] > 0 and m["specular"] == m["shininess"] == m["reflectance"] == 0
    assert {"specular", "shininess", "reflectance", "alpha"} <= set(m)
    rgb = np.array([c[:3] for c in COLOURS.values()])
    d = np.linalg.norm(rgb[:, None] - rgb[None], axis=-1) + np.eye(len(rgb))
    assert len(COLOURS) >= 10 and d.min() > 0.15
    with pytest.raises(ValueError):
        material_params("velvet")
    glass = build_object(_spec("bowl", 0, colour="blue", material="transparent"))
    np.testing.assert_allclose(glass.rgba, [*COLOURS["blue"][:3], 0.4], atol=1e-6)


def test_phrase_names_material_colour_and_category():
    asset = build_object(_spec("mug", 2, colour="red", material="shiny"))
    assert asset.phrase == "the shiny red mug"
    assert build_object(_spec("can", 2, colour="grey", material="matte")).phrase == "the matte grey can"
    assert (asset.category, asset.colour_name, asset.material) == ("mug", "red", "shiny")


def test_sample_object_spec():
    a = [sample_object_spec(np.random.default_rng(5), "test") for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(0)
    specs = [sample_object_spec(rng, "test", categories=("cup", "bowl")) for _ in range(100)]
    assert {s.category for s in specs} == {"cup", "bowl"}
    assert all(0.9 <= s.scale <= 1.1 and s.split == "test" for s in specs)
    assert all(s.shape_id in library_shape_ids(s.category, "test") for s in specs)
    assert len({s.material for s in specs}) == 3 and len({s.colour for s in specs}) > 5
