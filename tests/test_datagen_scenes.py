import dataclasses

import defcorn_env  # noqa: F401

import numpy as np
import pytest
import trimesh

from defcorn_env.conventions import project, quat_to_matrix
from defcorn_env.datagen.scenes import (
    SceneDataConfig, default_scene_config, generate_scene_record, generate_scene_shard, scene_statistics,
    shard_seeds,
)
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS, build_object
from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
from defcorn_env.scenes import SCENE_KINDS, SceneSpec

CONFIG = default_scene_config()
H, W = CONFIG.image_size
N, P = CONFIG.max_objects, CONFIG.num_surface_points
SHAPES = {
    "seed": ((), np.int64), "kind": ((), np.int8), "num_views": ((), np.int64),
    "rgb": ((MAX_VIEWS, H, W, 3), np.uint8), "masks": ((MAX_VIEWS, H, W), np.uint8),
    "intrinsics": ((MAX_VIEWS, 4), np.float32), "extrinsics": ((MAX_VIEWS, 4, 4), np.float32),
    "view_mask": ((MAX_VIEWS,), np.bool_), "object_mask": ((N,), np.bool_),
    "category": ((N,), np.int8), "material": ((N,), np.int8), "colour": ((N,), np.int8), "phrase": ((N,), np.dtype("<U48")),
    "pose": ((N, 7), np.float32), "centroid": ((N, 3), np.float32), "rep_points": ((N, 32, 3), np.float32),
    "points": ((N, P, 3), np.float32),
}


@pytest.fixture(scope="module")
def records():
    """Four scenes of the default config, tables and shelves among them."""
    out = [generate_scene_record(CONFIG, seed) for seed in (3, 4, 5, 6)]
    assert {SCENE_KINDS[int(r["kind"])] for r in out} == set(SCENE_KINDS)
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key


def test_keys_shapes_dtypes(records):
    for r in records:
        assert set(r) == set(SHAPES) | {"scene_json"}
        for key, (shape, dtype) in SHAPES.items():
            assert r[key].shape == shape and r[key].dtype == dtype, (key, r[key].shape, r[key].dtype)
        assert r["scene_json"].shape == () and r["scene_json"].dtype.kind == "U"


def test_same_seed_same_record(records):
    _assert_same(records[0], generate_scene_record(CONFIG, 3))


def test_shared_gl_context_renders_the_env_pixels(records):
    """The per-process GL context path gives the same images as a fresh SceneRenderer (the env's)."""
    _assert_same(records[1], generate_scene_record(CONFIG, 4, reuse_gl_context=False))


def test_npz_round_trip_without_pickle(records, tmp_path):
    path = tmp_path / "record.npz"
    np.savez(path, **records[0])
    with np.load(path, allow_pickle=False) as loaded:
        _assert_same(records[0], {k: loaded[k] for k in loaded.files})


def test_views_and_scene_json_agree(records):
    for r in records:
        v = int(r["num_views"])
        scene = SceneSpec.from_json(str(r["scene_json"]))
        assert MIN_VIEWS <= v <= MAX_VIEWS and len(scene.cameras) == v and r["view_mask"].sum() == v
        assert scene.settled and len(scene.objects) == r["object_mask"].sum()
        assert r["rgb"][:v].reshape(v, -1).std(1).min() > 5  # a real image in every valid view
        assert not r["rgb"][v:].any() and not r["masks"][v:].any()
        assert np.isfinite(r["intrinsics"]).all() and np.isfinite(r["extrinsics"]).all()
        assert r["masks"].max() <= len(scene.objects)
        for k, placed in enumerate(scene.objects):
            spec = placed.object
            assert CATEGORIES[r["category"][k]] == spec.category and MATERIALS[r["material"][k]] == spec.material
            assert tuple(COLOURS)[r["colour"][k]] == spec.colour and r["phrase"][k] == build_object(spec).phrase
            np.testing.assert_allclose(r["pose"][k], np.r_[placed.pos, placed.quat], atol=1e-6)


def test_padded_object_slots_are_zero(records):
    for r in records:
        k = int(r["object_mask"].sum())
        assert r["object_mask"][:k].all() and not r["object_mask"][k:].any()
        for key in ("category", "material", "colour", "pose", "centroid", "rep_points", "points"):
            assert not r[key][k:].any(), key
        assert (r["phrase"][k:] == "").all() and (r["phrase"][:k] != "").all()


def test_centroids_project_into_their_masks(records):
    distances = []
    for r in records:
        for v in range(int(r["num_views"])):
            for k in np.flatnonzero(r["object_mask"]):
                ii, jj = np.nonzero(r["masks"][v] == k + 1)
                if not len(ii):
                    continue
                uv, depth = project(r["centroid"][k][None], r["intrinsics"][v], r["extrinsics"][v])
                assert depth[0] > 0
                distances.append(np.hypot(jj + 0.5 - uv[0, 0], ii + 0.5 - uv[0, 1]).min())
    distances = np.array(distances)
    assert len(distances) >= 20
    # A support or another object can hide the centroid's own pixel; nearly always it is on the mask.
    assert np.quantile(distances, 0.95) <= 2.0 and distances.max() <= 8.0, np.sort(distances)[-5:]


def test_ground_truth_lies_on_the_posed_objects(records):
    for r in records:
        scene = SceneSpec.from_json(str(r["scene_json"]))
        for k, placed in enumerate(scene.objects):
            asset = build_object(placed.object)
            rot, pos = quat_to_matrix(r["pose"][k, 3:]), r["pose"][k, :3]
            np.testing.assert_allclose(r["centroid"][k], rot @ asset.centroid + pos, atol=1e-5)
            np.testing.assert_allclose(r["rep_points"][k], asset.rep_points @ rot.T + pos, atol=1e-5)
            local = (r["points"][k].astype(np.float64) - pos) @ rot
            _, dist, _ = trimesh.proximity.closest_point(asset.mesh, local)
            assert dist.max() < 1e-4, dist.max()
            assert np.ptp(local, axis=0).min() > 0.02  # spread over the object, not one spot


def test_hand_camera_adds_a_view_and_leaves_settling_alone(records):
    base = records[2]
    config = dataclasses.replace(CONFIG, hand_camera=True)
    r = generate_scene_record(config, 5)
    v = int(base["num_views"])
    assert r["rgb"].shape == (MAX_VIEWS + 1, H, W, 3) and r["view_mask"].shape == (MAX_VIEWS + 1,)
    assert int(r["num_views"]) == v + 1 and r["view_mask"][: v + 1].all() and not r["view_mask"][v + 1:].any()
    assert r["rgb"][v].std() > 5
    np.testing.assert_allclose(r["intrinsics"][:v], base["intrinsics"][:v])
    np.testing.assert_allclose(r["extrinsics"][:v], base["extrinsics"][:v], atol=1e-6)
    assert not np.allclose(r["extrinsics"][v], r["extrinsics"][:v])
    for key in ("pose", "points", "centroid", "scene_json"):
        assert np.array_equal(r[key], base[key]), key  # the robot stays out of settling


def test_view_counts_and_image_size_follow_the_config():
    config = SceneDataConfig(image_size=(24, 40), views=(3, 3), objects=(1, 2), kinds=("table",))
    r = generate_scene_record(config, 0)
    assert r["rgb"].shape == (MAX_VIEWS, 24, 40, 3) and r["masks"].shape == (MAX_VIEWS, 24, 40)
    assert int(r["num_views"]) == 3 and 1 <= r["object_mask"].sum() <= 2 and SCENE_KINDS[int(r["kind"])] == "table"
    np.testing.assert_allclose(r["intrinsics"][0, 2:], (20, 12))
    with pytest.raises(ValueError):
        SceneDataConfig(views=(1, 3))
    with pytest.raises(ValueError):
        SceneDataConfig(objects=(1, 8))


def test_views_drawn_within_bounds(records):
    assert all(MIN_VIEWS <= int(r["num_views"]) <= MAX_VIEWS for r in records)


def test_shard_is_the_same_with_two_workers():
    config = dataclasses.replace(CONFIG, image_size=(32, 56), objects=(1, 3))
    one = generate_scene_shard(config, 7, 2, 3, workers=1)
    two = generate_scene_shard(config, 7, 2, 3, workers=2)
    _assert_same(one, two)
    assert one["rgb"].shape[0] == 3 and one["seed"].tolist() == shard_seeds(7, 2, 3)
    assert len(set(one["seed"].tolist())) == 3 and shard_seeds(7, 3, 3) != shard_seeds(7, 2, 3)
    stats = scene_statistics([one])
    assert stats["scenes"] == 3 and stats["objects"] == int(one["object_mask"].sum())
