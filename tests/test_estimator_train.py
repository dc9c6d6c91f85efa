"""DEF training driver: the real network learns on a tiny scene set, resumes, refuses mismatches."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from defcorn_agent.checkpoint import CheckpointError, save
from defcorn_agent.estimator.config import small_config
from defcorn_agent.estimator.train import EstimatorTrainConfig, train_estimator
from defcorn_agent.oricorn import config as oricorn_configs
from defcorn_agent.oricorn.model import init_params
from defcorn_env.datagen import cli

TRAIN = EstimatorTrainConfig(batch_size=2, log_every=1, learning_rate=3e-3)


def tiny_scene_data(root, scenes: int = 4):
    """``root/oricorn``: random (untrained) small oriCORN weights, enough to make targets for a driver
    test, never shipped; ``root/scenes``: one shard of ``scenes`` 16x28 scenes. Returns the weights folder."""
    oricorn = oricorn_configs.small_config()
    weights = save(root / "oricorn", init_params(jax.random.PRNGKey(0), oricorn),
                   {"model": dataclasses.asdict(oricorn)}, step=0)
    assert cli.main(["scenes", "--out", str(root / "scenes"), "--shards", "1", "--shard-size", str(scenes),
                     "--image-size", "16x28", "--no-progress"]) == 0
    return weights


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("def")
    weights = tiny_scene_data(root)
    config = small_config(oricorn_configs.small_config())
    first = train_estimator(root / "run", root / "scenes", minutes=5, max_steps=30, config=config, train=TRAIN,
                            oricorn_weights=weights, progress=False)
    return root, weights, config, first


def test_loss_falls_on_a_tiny_scene_set(setup):
    root, _, _, first = setup
    rows = [json.loads(line) for line in (root / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = np.array([r["loss"] for r in rows])
    assert first["step"] == 30 and len(losses) == 30 and np.all(np.isfinite(losses))
    assert losses[-5:].mean() < 0.8 * losses[:5].mean()


def test_resumes_and_refuses_other_settings(setup):
    root, weights, config, _ = setup
    again = train_estimator(root / "run", root / "scenes", minutes=5, max_steps=31, config=config, train=TRAIN,
                            oricorn_weights=weights, progress=False)
    assert again["step"] == 31 and again["steps_this_run"] == 1
    with pytest.raises(CheckpointError, match="another estimator config"):
        train_estimator(root / "run", root / "scenes", minutes=5, max_steps=32,
                        config=dataclasses.replace(config, num_slots=5), train=TRAIN, oricorn_weights=weights)


def test_nondm_baseline_trains_by_regression_from_its_queries(setup):
    root, weights, config, _ = setup
    run = train_estimator(root / "nondm", root / "scenes", minutes=5, max_steps=3,
                          config=dataclasses.replace(config, variant="nondm"), train=TRAIN, oricorn_weights=weights,
                          progress=False)
    rows = [json.loads(line) for line in (root / "nondm" / "metrics.jsonl").read_text().splitlines()]
    assert run["step"] == 3 and np.all(np.isfinite([r["loss"] for r in rows]))
    assert np.shape(rows[-1]["centre_error"]) == (1,)  # one round: no recurrent denoising


def test_exported_weights_run_the_estimation_benchmark(setup, tmp_path, capsys):
    from defcorn_agent import cli as agent_cli

    root, weights, config, _ = setup
    assert agent_cli.train_main(["estimator", "--workdir", str(root / "run"), "--data", str(root / "scenes"),
                                 "--export", str(tmp_path / "def")]) == 0
    capsys.readouterr()
    def_weights = ["--method", "def", "--weights", str(tmp_path / "def"), "--oricorn-weights", str(weights)]
    assert agent_cli.eval_main(["estimation", *def_weights,
                                "--data", str(root / "scenes"), "--samples", "2", "--max-scenes", "2",
                                "--refine-steps", "2", "--out", str(tmp_path / "eval.json")]) == 0
    result = json.loads((tmp_path / "eval.json").read_text())
    assert result["num_scenes"] == 2 and result["num_ground_truth"] >= 2
    assert 0.0 <= result["AP25"] <= 1.0 and result["inference_s"] > 0 and result["paper"]["AP25"] == 0.528
    assert result["refinement_s"] > 0 and result["total_s"] == result["inference_s"] + result["refinement_s"]
    assert agent_cli.eval_main(["estimation", *def_weights,
                                "--data", str(root / "scenes"), "--samples", "2", "--minutes", "0",
                                "--out", str(tmp_path / "budget.json")]) == 0
    assert json.loads((tmp_path / "budget.json").read_text())["num_scenes"] == 1  # the budget ran out in scene 1


def test_starts_from_exported_weights_with_a_fresh_optimiser(setup, tmp_path):
    from defcorn_agent.checkpoint import load_meta
    from defcorn_agent.estimator.train import export_estimator
    from defcorn_agent.estimator.weights import load_estimator

    root, weights, config, _ = setup
    exported = export_estimator(root / "run" / "checkpoint", tmp_path / "def")
    run = train_estimator(tmp_path / "warm", root / "scenes", minutes=5, max_steps=0, config=config, train=TRAIN,
                          oricorn_weights=weights, progress=False, init_weights=exported)
    assert run["step"] == 0  # step counts restart: only the parameters come from the weights
    started = export_estimator(tmp_path / "warm" / "checkpoint", tmp_path / "started")
    trained, fresh = load_estimator(exported)[0], load_estimator(started)[0]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), trained, fresh))
    assert load_meta(tmp_path / "warm" / "checkpoint")["config"]["init"]["step"] == load_meta(exported)["step"]
    other = save(tmp_path / "other_oricorn", init_params(jax.random.PRNGKey(1), oricorn_configs.small_config()),
                 {"model": dataclasses.asdict(oricorn_configs.small_config())}, step=0)
    with pytest.raises(CheckpointError, match="other oriCORN weights"):
        train_estimator(tmp_path / "mismatch", root / "scenes", minutes=5, max_steps=1, config=config, train=TRAIN,
                        oricorn_weights=other, progress=False, init_weights=exported)


def test_oracle_estimation_scores_the_training_targets(setup, tmp_path, capsys):
    from defcorn_agent import cli as agent_cli

    root, weights, _, _ = setup
    assert agent_cli.eval_main(["estimation", "--oracle", "--oricorn-weights", str(weights), "--data",
                                str(root / "scenes"), "--max-scenes", "2", "--out", str(tmp_path / "oracle.json")]) == 0
    result = json.loads((tmp_path / "oracle.json").read_text())
    assert result["variant"] == "oracle targets" and result["num_scenes"] == 2
    assert result["num_predictions"] == result["num_ground_truth"] >= 2  # every true object, once
    with pytest.raises(SystemExit, match="--true-masks is for the hull methods"):
        agent_cli.eval_main(["estimation", "--method", "def", "--true-masks", "--data", str(root / "scenes")])
