"""oriCORN pre-training driver: resumes from its checkpoint, exports weights, evaluates them."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from defcorn_agent import cli
from defcorn_agent.checkpoint import CheckpointError, load_meta
from defcorn_agent.oricorn.config import default_config, small_config
from defcorn_agent.oricorn.pretrain import PretrainConfig, pretrain, restore_or_create
from defcorn_agent.oricorn.weights import export_weights, load_weights

# Held-out pairs from the train pool here: the same code as the test split, without a second compile.
TINY = PretrainConfig(batch_size=4, log_every=1, eval_every=100, eval_pairs=4, eval_split="train", shapes_per_category=1,
                      pair_overrides=(("num_surface_points", 64), ("num_occ_queries", 16), ("num_rays", 8),
                                      ("num_planes", 4)))
MODEL = dataclasses.replace(small_config(), enc_blocks=1, mlp_depth=1)  # compiles faster


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("oricorn")
    first = pretrain(workdir, minutes=5, max_steps=2, config=TINY, model_config=MODEL, progress=False)
    return workdir, first


def test_run_stops_at_max_steps_and_logs(trained):
    workdir, first = trained
    assert first["step"] == 2 and first["steps_this_run"] == 2
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2]
    assert np.isfinite(rows[-1]["loss"]) and rows[-1]["kind"] == "eval"
    assert load_meta(workdir / "checkpoint")["step"] == 2


def test_second_run_resumes_from_the_checkpoint(trained):
    workdir, _ = trained
    second = pretrain(workdir, minutes=5, max_steps=3, config=TINY, model_config=MODEL, progress=False)
    assert second["step"] == 3 and second["steps_this_run"] == 1
    with pytest.raises(CheckpointError, match="another model config"):
        pretrain(workdir, minutes=5, max_steps=4, config=TINY, model_config=default_config(), progress=False)


def test_exported_weights_load_and_evaluate(trained, tmp_path, capsys):
    workdir, _ = trained
    out = export_weights(workdir / "checkpoint", tmp_path / "weights")
    params, config, meta = load_weights(out)
    assert config == MODEL and meta["step"] >= 2
    assert jax.tree.structure(params) == jax.tree.structure(load_weights(out)[0])
    assert cli.eval_main(["oricorn", "--weights", str(out), "--pairs", "4", "--split", "train", "--shapes-per-category", "1",
                          "--out", str(tmp_path / "eval.json")]) == 0
    result = json.loads((tmp_path / "eval.json").read_text())
    assert set(result["accuracy"]) == {"occ_acc", "ray_acc", "col_acc", "plane_acc"}
    assert all(0.0 <= v <= 1.0 for v in result["accuracy"].values())
    capsys.readouterr()


def test_training_can_start_from_exported_weights(trained, tmp_path):
    workdir, _ = trained
    weights = export_weights(workdir / "checkpoint", tmp_path / "weights")
    params, _, meta = load_weights(weights)
    state, step, init = restore_or_create(tmp_path / "new" / "checkpoint", MODEL, seed=5, init_weights=weights)
    assert step == 0 and init["sha256"] == meta["sha256"]
    for ours, theirs in zip(jax.tree.leaves(state.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(ours, theirs)
    pretrain(tmp_path / "new", minutes=5, max_steps=1, config=TINY, model_config=MODEL, progress=False,
             init_weights=weights)
    assert load_meta(tmp_path / "new" / "checkpoint")["config"]["init"] == init  # on record in the checkpoint
    with pytest.raises(CheckpointError, match="another model config"):
        restore_or_create(tmp_path / "other", default_config(), seed=0, init_weights=weights)


def test_a_frozen_encoder_keeps_the_states_and_trains_the_decoders(trained, tmp_path):
    workdir, _ = trained
    weights = export_weights(workdir / "checkpoint", tmp_path / "weights")
    params, _, meta = load_weights(weights)
    frozen = dataclasses.replace(TINY, train_encoder=False)
    pretrain(tmp_path / "tuned", minutes=5, max_steps=2, config=frozen, model_config=MODEL, progress=False,
             init_weights=weights)
    tuned_params, _, tuned = load_weights(export_weights(tmp_path / "tuned" / "checkpoint", tmp_path / "tuned_weights"))
    assert tuned["encoder_sha256"] == meta["encoder_sha256"] and tuned["sha256"] != meta["sha256"]
    for name in params:
        moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params[name]), jax.tree.leaves(tuned_params[name]))]
        assert (not any(moved)) if name == "encoder" else any(moved), name
    with pytest.raises(CheckpointError, match="train_encoder=False"):
        pretrain(tmp_path / "tuned", minutes=5, max_steps=3, config=TINY, model_config=MODEL, progress=False)
    with pytest.raises(ValueError, match="random encoder"):
        restore_or_create(tmp_path / "none" / "checkpoint", MODEL, seed=0, train_encoder=False)


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_weights(tmp_path / "nothing")
