"""The stand-alone segmentation U-Net: shapes, input errors, boundary targets, the shipped weights on fresh
TEST-split scenes, a tiny resumable training run, export and load, missing weights."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.checkpoint import CheckpointError
from defcorn_agent.segmentation import (SegmentationConfig, SegmentationInputError, SegmentationWeightsError,
                                        boundary_target, foreground_probability, init_params, load_segmenter, segment)

TINY = SegmentationConfig(widths=(8, 16))


@pytest.fixture(scope="module")
def tiny_params():
    return init_params(jax.random.PRNGKey(0), TINY)


@pytest.fixture(scope="module")
def test_scenes():
    """Two freshly rendered TEST-split scenes (novel shapes) at 64 x 112, stacked."""
    from defcorn_env.datagen.scenes import SceneDataConfig, generate_scene_record, stack_records

    config = SceneDataConfig(split="test")
    return stack_records([generate_scene_record(config, seed) for seed in (424242, 515151)])


def test_shapes_and_dtypes(tiny_params):
    rgb = np.random.default_rng(0).integers(0, 256, (3, 16, 24, 3), dtype=np.uint8)
    fg, bd = segment(tiny_params, rgb, TINY)
    assert fg.shape == bd.shape == (3, 16, 24) and fg.dtype == bd.dtype == jnp.float32
    fg_jit, _ = jax.jit(segment, static_argnums=2)(tiny_params, rgb, TINY)
    np.testing.assert_allclose(fg_jit, fg, atol=1e-5)
    prob = foreground_probability(tiny_params, rgb, TINY)
    assert prob.shape == (3, 16, 24) and float(prob.min()) >= 0 and float(prob.max()) <= 1
    assert hash(TINY) == hash(SegmentationConfig(widths=[8, 16])) and TINY.factor == 2


@pytest.mark.parametrize("rgb, match", [
    (np.zeros((16, 24, 3), np.uint8), "shape"),
    (np.zeros((1, 16, 24, 3), np.float32), "uint8"),
    (np.zeros((1, 16, 24, 4), np.uint8), "channels"),
    (np.zeros((1, 15, 24, 3), np.uint8), "multiples of 2"),
    (np.zeros((0, 16, 24, 3), np.uint8), "multiples of 2"),
])
def test_bad_rgb_raises_typed_error(tiny_params, rgb, match):
    with pytest.raises(SegmentationInputError, match=match):
        segment(tiny_params, rgb, TINY)
    with pytest.raises(ValueError):
        foreground_probability(tiny_params, rgb, TINY)


def test_boundary_target():
    m = np.zeros((1, 4, 6), np.uint8)
    m[0, 1:3, 0:3] = 1
    m[0, 1:3, 3:5] = 2  # touches object 1 along columns 2 | 3; object 2 also touches background at column 5
    b = np.asarray(boundary_target(m))[0]
    expected = np.zeros((4, 6), bool)
    expected[1:3, 2:4] = True
    np.testing.assert_array_equal(b, expected)
    assert not np.asarray(boundary_target(np.where(m > 0, 1, 0))).any()  # one object: no boundary


def test_shipped_weights_on_fresh_test_scenes(test_scenes):
    from defcorn_agent.segmentation.train import evaluate_segmenter

    params, config, meta = load_segmenter()
    assert meta["step"] > 0 and config.factor <= 16
    result = evaluate_segmenter(params, config, test_scenes)
    assert result["scenes"] == 2 and result["views"] == int(test_scenes["view_mask"].sum())
    assert result["foreground_iou"] > 0.8, result
    assert set(result["per_material"]) == {"matte", "shiny", "transparent"}
    assert set(result["per_kind"]) == {"table", "shelf"}


def test_tiny_training_run_loss_falls_resumes_and_exports(tmp_path, test_scenes):
    from defcorn_agent.segmentation.train import (SegmentationTrainConfig, build_eval_step, export_segmenter,
                                                  train_segmenter, valid_views)

    train = SegmentationTrainConfig(log_every=1, learning_rate=1e-2)
    views = valid_views(test_scenes)
    eval_step = build_eval_step(TINY, train)
    before = float(eval_step(init_params(jax.random.PRNGKey(0), TINY), views)["loss"])
    summary = train_segmenter(tmp_path / "run", test_scenes, minutes=5, steps=12, batch_size=4, progress=False,
                              config=TINY, train=train)
    assert summary["step"] == 12
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 13))
    assert np.mean([r["loss"] for r in rows[-3:]]) < np.mean([r["loss"] for r in rows[:3]])
    out = export_segmenter(tmp_path / "run", tmp_path / "weights")
    params, config, meta = load_segmenter(out)
    assert config == TINY and meta["step"] == 12 and (out / "checkpoint" / "state.msgpack").exists()
    assert float(eval_step(params, views)["loss"]) < before
    # resuming continues from the stored step (with the optimiser state) rather than starting again
    again = train_segmenter(tmp_path / "run", test_scenes, minutes=5, steps=14, batch_size=4, progress=False,
                            train=train)
    assert (again["step"], again["steps_this_run"]) == (14, 2)
    with pytest.raises(CheckpointError, match="another segmentation config"):
        train_segmenter(tmp_path / "run", test_scenes, minutes=5, steps=15, batch_size=4, progress=False,
                        config=dataclasses.replace(TINY, widths=(8, 24)), train=train)


def test_missing_or_corrupted_weights(tmp_path):
    with pytest.raises(SegmentationWeightsError, match="no usable segmentation weights") as info:
        load_segmenter(tmp_path / "missing")
    assert isinstance(info.value, FileNotFoundError) and "defcorn-train segmentation" in str(info.value)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "meta.json").write_text("{not json")
    with pytest.raises(SegmentationWeightsError):
        load_segmenter(tmp_path / "bad")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "meta.json").write_text(json.dumps({"config": {"estimator": {}}, "step": 1, "sha256": ""}))
    with pytest.raises(SegmentationWeightsError, match="segmentation config"):
        load_segmenter(tmp_path / "other")
