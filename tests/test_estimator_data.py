"""DEF training data: oriCORN target states of scene records, and batches streamed from scene shards."""
from __future__ import annotations

import dataclasses
import itertools

import jax
import numpy as np
import pytest

from defcorn_agent.estimator.data import estimator_batches, ground_truth_states, training_batch
from defcorn_agent.oricorn import init_params, small_config
from defcorn_env.datagen import Manifest, open_dataset, shard_path, write_shard
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record, stack_records

CONFIG = dataclasses.replace(default_scene_config(), image_size=(16, 28), objects=(1, 2), num_surface_points=64)
ORICORN = small_config()
B, H, W = 3, 16, 28
V, N, M, D = CONFIG.view_slots, CONFIG.max_objects, 32, ORICORN.z_channels
SHAPES = {
    "rgb": ((B, V, H, W, 3), np.uint8), "masks": ((B, V, H, W), np.uint8), "intrinsics": ((B, V, 4), np.float32),
    "extrinsics": ((B, V, 4, 4), np.float32), "view_mask": ((B, V), np.bool_), "target_z": ((B, N, 8, D), np.float32),
    "target_c": ((B, N, 3), np.float32), "target_p": ((B, N, M, 3), np.float32), "target_mask": ((B, N), np.bool_),
}


@pytest.fixture(scope="module")
def records():
    return stack_records([generate_scene_record(CONFIG, seed) for seed in (3, 4, 5)])


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(0), ORICORN)


def test_ground_truth_states_encode_each_object(records, params):
    states = jax.device_get(ground_truth_states(params, ORICORN, records))
    valid = records["object_mask"]
    assert states.z.shape == (B, N, 8, D) and np.isfinite(states.z).all()
    np.testing.assert_array_equal(states.c, records["centroid"])
    np.testing.assert_array_equal(states.p, records["rep_points"])
    assert not states.z[~valid].any() and (np.abs(states.z[valid]).sum(axis=(1, 2)) > 0).all()
    # z follows its object when scenes and slots are reordered, ignores p, and is invariant to moving the cloud
    # and c together but not the cloud alone (same shapes each time: no recompile)
    moved = {k: np.roll(records[k][::-1], 3, axis=1) for k in ("points", "centroid", "rep_points", "object_mask")}
    offset = np.array([0.1, -0.2, 0.05], np.float32)
    moved = {**moved, "points": moved["points"] + offset, "centroid": moved["centroid"] + offset,
             "rep_points": moved["rep_points"] * 0.5}
    np.testing.assert_allclose(ground_truth_states(params, ORICORN, moved).z, np.roll(states.z[::-1], 3, axis=1),
                               rtol=1e-3, atol=1e-5)
    shifted_cloud = ground_truth_states(params, ORICORN, {**records, "points": records["points"] + offset}).z
    assert not np.allclose(np.asarray(shifted_cloud)[valid], states.z[valid], atol=1e-4)


def test_training_batch_keys_shapes_dtypes(records, params):
    batch = training_batch(records, params, ORICORN)
    assert set(batch) == set(SHAPES)
    for key, (shape, dtype) in SHAPES.items():
        assert batch[key].shape == shape and batch[key].dtype == dtype, (key, batch[key].shape, batch[key].dtype)
    np.testing.assert_array_equal(batch["target_mask"], records["object_mask"])
    np.testing.assert_array_equal(batch["rgb"], records["rgb"])


def test_estimator_batches_stream_scene_shards(tmp_path, records, params):
    root = open_dataset(tmp_path / "scenes", Manifest("scenes", 0, 1, B, dataclasses.asdict(CONFIG)))
    write_shard(shard_path(root, 0), records)
    once = list(estimator_batches(root, B, params, ORICORN, shuffle=False, repeat=False))
    assert len(once) == 1
    expected = training_batch(records, params, ORICORN)
    for key in SHAPES:
        np.testing.assert_allclose(np.asarray(once[0][key]), np.asarray(expected[key]), rtol=1e-5, atol=1e-6)
    cycled = list(itertools.islice(estimator_batches(root, B, params, ORICORN, seed=1, repeat=True), 3))
    assert len(cycled) == 3  # repeat: more batches than the one shard holds, of its scenes in shuffled order
    orders = []
    for batch in cycled:
        order = [int(np.flatnonzero((records["centroid"][:, 0] == c).all(-1))[0])
                 for c in np.asarray(batch["target_c"])[:, 0]]
        orders.append(order)
        np.testing.assert_allclose(np.asarray(batch["target_z"]), np.asarray(expected["target_z"])[order], atol=1e-6)
    assert any(order != list(range(B)) for order in orders)
