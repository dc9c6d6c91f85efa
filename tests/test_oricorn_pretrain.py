"""oriCORN pre-training driver: resumes from its checkpoint, exports weights, evaluates them."""
import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from defcorn_agent import cli
from defcorn_agent.checkpoint import CheckpointError, load_meta
from defcorn_agent.oricorn.config import default_config, small_config
from defcorn_agent.oricorn.pretrain import PretrainConfig, pretrain, restore_or_create
from defcorn_agent.oricorn.pretrain import export_weights
from defcorn_agent.oricorn.weights import load_weights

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


def _workdir_state(workdir, train_encoder=True):
    from defcorn_agent.checkpoint import restore
    from defcorn_agent.oricorn.losses import create_train_state

    return restore(workdir / "checkpoint", create_train_state(jax.random.PRNGKey(0), MODEL, train_encoder))[0]


def test_weights_exported_with_the_optimiser_resume_its_moments_and_step(trained, tmp_path, capsys):
    from defcorn_agent.checkpoint import OPTIMIZER_DIR
    from defcorn_agent.oricorn.training_log import read_log

    workdir, _ = trained
    assert cli.train_main(["oricorn", "--workdir", str(workdir), "--export", str(tmp_path / "weights")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {"state.msgpack", "meta.json", "training_log.json", "optimizer/state.msgpack",
            "optimizer/meta.json"} <= set(printed["files"])
    weights, saved = tmp_path / "weights", _workdir_state(workdir)
    stored_step = int(saved.step)
    assert stored_step >= 2 and load_meta(weights / OPTIMIZER_DIR)["params_sha256"] == load_meta(weights)["sha256"]

    state, step, init = restore_or_create(tmp_path / "new" / "checkpoint", MODEL, seed=5, init_weights=weights)
    assert step == stored_step == int(state.step) and init["optimizer"] == f"resumed at step {stored_step}"
    leaves, saved_leaves = jax.tree.leaves(state.opt_state), jax.tree.leaves(saved.opt_state)
    assert len(leaves) == len(saved_leaves) and any(np.any(np.asarray(x) != 0) for x in leaves)  # the Adam moments
    for ours, theirs in zip(leaves, saved_leaves):
        np.testing.assert_array_equal(ours, theirs)
    # A fresh optimiser would not do: its moments are zero and its count is 0.
    fresh = restore_or_create(tmp_path / "other" / "checkpoint", MODEL, seed=5)[0]
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(fresh.opt_state))

    # The run goes on from that step, and its training log adds this run to the ones behind the weights.
    pretrain(tmp_path / "new", minutes=5, max_steps=stored_step + 1, config=TINY, model_config=MODEL, progress=False,
             init_weights=weights)
    assert load_meta(tmp_path / "new" / "checkpoint")["step"] == stored_step + 1
    before, after = read_log(weights), read_log(tmp_path / "new" / "checkpoint")
    assert after["runs"][:-1] == before["runs"] and after["runs"][-1]["first_step"] == stored_step
    assert after["total"]["steps"] == stored_step + 1 == before["total"]["steps"] + 1
    assert after["total"]["pairs"] == TINY.batch_size * (stored_step + 1)
    assert after["total"]["gpu_minutes"] == 0.0 and after["total"]["gpu_minutes_complete"]  # CPU runs
    assert after["runs"][-1]["init"]["optimizer"].startswith("resumed")


def test_an_optimiser_state_that_does_not_fit_gives_a_fresh_one(trained, tmp_path):
    from defcorn_agent.checkpoint import OPTIMIZER_DIR

    workdir, _ = trained
    weights = export_weights(workdir / "checkpoint", tmp_path / "weights", optimizer=True)
    # The encoder frozen: another optimiser (no moments for f_enc), so it starts fresh, at step 0.
    state, step, init = restore_or_create(tmp_path / "a" / "checkpoint", MODEL, 0, weights, train_encoder=False)
    assert step == 0 and int(state.step) == 0
    assert init["optimizer"].startswith("fresh") and "train_encoder" in init["optimizer"]
    # Params changed under the stored state (here: a frozen run's export, with the first run's optimiser copied in).
    frozen = dataclasses.replace(TINY, train_encoder=False)
    pretrain(tmp_path / "tuned", minutes=5, max_steps=1, config=frozen, model_config=MODEL, progress=False,
             init_weights=weights)
    tuned = export_weights(tmp_path / "tuned" / "checkpoint", tmp_path / "tuned_weights")
    assert not (tuned / OPTIMIZER_DIR).exists()  # not asked for
    shutil.copytree(weights / OPTIMIZER_DIR, tuned / OPTIMIZER_DIR)
    _, step, init = restore_or_create(tmp_path / "b" / "checkpoint", MODEL, 0, tuned)
    assert step == 0 and "other params" in init["optimizer"]
    # Weights without one (the shipped weights have none) start fresh too; an export without it removes a stale one.
    export_weights(workdir / "checkpoint", weights)
    assert not (weights / OPTIMIZER_DIR).exists()
    _, step, init = restore_or_create(tmp_path / "c" / "checkpoint", MODEL, 0, weights)
    assert step == 0 and init["optimizer"] == "fresh (the weights have no optimiser state)"


def test_training_log_accumulates_over_runs_and_reads_older_folders(tmp_path):
    from defcorn_agent.checkpoint import save
    from defcorn_agent.oricorn.training_log import read_log, run_record, start_log, with_run, write_log
    from defcorn_agent.oricorn.weights import SHIPPED_WEIGHTS

    # A folder trained before the log: one run from its meta.json, GPU minutes unknown.
    save(tmp_path / "old", {"w": np.zeros(3)}, {"pretrain": {"batch_size": 256}}, 792)
    log = start_log(tmp_path / "old")
    assert log["total"] == {"steps": 792, "pairs": 202_752, "gpu_minutes": 0.0, "gpu_minutes_complete": False}
    log = with_run(log, {**run_record(792, 1792, 256, 420.0), "gpu_minutes": 7.0})
    log = with_run(log, {**run_record(1792, 1800, 256, 60.0), "gpu_minutes": 1.0})
    assert log["total"] == {"steps": 1800, "pairs": 460_800, "gpu_minutes": 8.0, "gpu_minutes_complete": False}
    write_log(tmp_path / "new", log)
    assert read_log(tmp_path / "new") == log and read_log(tmp_path / "old") is None
    assert start_log(None)["runs"] == []
    # The shipped weights carry the log of their two runs (MODEL_CARD.md): 4.5 + 6.0 GPU minutes, 792 + 3,121
    # steps of 256 pairs; the second began with a fresh optimiser, whose step the weights' meta holds.
    shipped = start_log(SHIPPED_WEIGHTS)
    assert [run["steps"] for run in shipped["runs"]] == [792, 3121]
    assert shipped["total"] == {"steps": 3913, "pairs": 1_001_728, "gpu_minutes": 10.503, "gpu_minutes_complete": True}
    assert shipped["runs"][-1]["last_step"] == load_meta(SHIPPED_WEIGHTS)["step"]


def test_warmup_scales_the_first_updates(trained, tmp_path):
    workdir, _ = trained
    weights = export_weights(workdir / "checkpoint", tmp_path / "weights")
    start, _, _ = load_weights(weights)
    moved = {}
    for warmup in (0, 3):
        run = tmp_path / f"warmup{warmup}"
        pretrain(run, minutes=5, max_steps=1, config=dataclasses.replace(TINY, warmup_steps=warmup), model_config=MODEL,
                 progress=False, init_weights=weights)
        params = load_weights(export_weights(run / "checkpoint", run / "weights"))[0]
        moved[warmup] = jax.tree.map(lambda a, b: np.asarray(b, np.float64) - np.asarray(a, np.float64), start, params)
        assert load_meta(run / "checkpoint")["config"]["pretrain"]["warmup_steps"] == warmup
    # The same batch and gradient: the first step moves every parameter by 1 / (3 + 1) of the full Adam update.
    full, warm = (np.concatenate([x.ravel() for x in jax.tree.leaves(moved[w])]) for w in (0, 3))
    assert np.abs(full).max() > 1e-4
    np.testing.assert_allclose(warm, full / 4, atol=1e-6)
