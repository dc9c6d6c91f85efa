"""The planning benchmarks run end to end (small untrained networks, one scene each) and report every stage."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import argparse

import jax
import pytest

from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.model import init_params
from defcorn_agent.planning.evaluate import PAPER, add_arguments, evaluate_grasp, evaluate_motion, perception_fn
from defcorn_agent.planning.grasp import GraspConfig
from defcorn_agent.planning.motion import MotionConfig
from defcorn_env.objects.spec import CATEGORIES

CONFIG = small_config()


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(0), CONFIG)


def test_motion_benchmark_reports_oracle_and_orion_rows(params):
    out = evaluate_motion(params, CONFIG, scenes=1, seed=3, motion=MotionConfig(max_seconds=5.0), orion_scenes=1,
                          image_size=(32, 32), progress=False)
    assert out["paper"] == PAPER["motion"] and "estimated" not in out
    for row in ("oracle", "orion"):
        assert out[row]["scenes"] == 1 and 0.0 <= out[row]["success"] <= 1.0
        planned = out[row]["plan_s"] is not None
        assert planned or sum(out[row]["failures"].values()) == 1
        assert not planned or (out[row]["nodes_in_collision"] >= 0 and out[row]["checked"] > 0)
    assert out["orion"]["setup_s"] > 0
    assert list(out["oracle"]["outcomes"]) == list(out["orion"]["outcomes"]) == ["3"]  # by seed


def test_grasp_benchmark_records_failures_by_kind(params):
    out = evaluate_grasp(params, CONFIG, scenes=1, grasp=GraspConfig(num_samples=256, chunk=256),
                         motion=MotionConfig(max_seconds=5.0), image_size=(32, 32), progress=False)
    row = out["oracle"]
    assert row["scenes"] == 1 and row["success"] in (0.0, 1.0)
    assert row["success"] == 1.0 or sum(row["failures"].values()) == 1
    (category, (successes, scenes)), = row["by_category"].items()
    assert scenes == 1 and successes == row["success"] and category in CATEGORIES
    assert row["outcomes"] == {"0": "success" if row["success"] else next(iter(row["failures"]))}
    assert row["categories"] == {"0": category}
    assert out["grasp_config"]["lift"] >= 0.5


def test_estimated_states_leave_out_the_robot(params):
    """perception_fn hands the perception the robot's link capsules at the observation's joints and base."""
    import gymnasium as gym
    import numpy as np

    from defcorn_agent.perception import Hypotheses, PerceptionConfig, placeholder_states
    from defcorn_env import conventions as C

    class Recorder:  # a Perception's interface, recording what it is given
        config, oricorn_params, oricorn_config = PerceptionConfig(), params, CONFIG
        excluded = None

        def __call__(self, images, intrinsics, extrinsics, boxes, key=None, exclude=None):
            Recorder.excluded = exclude
            return Hypotheses(placeholder_states(CONFIG), np.ones((1, 1)), np.ones((1, 1), bool), np.ones(1), "hull", 0.0)

    for task in ("defcorn/Grasp-v0", "defcorn/MotionPlan-v0"):
        env = gym.make(task, height=32, width=32)
        obs, info = env.reset(seed=0)
        env.close()
        perception_fn(Recorder())(obs, info)
        segments, radii = Recorder.excluded
        assert segments.shape == (len(radii), 2, 3) and np.all(radii > 0)
        base = obs[C.OBS_ROBOT_BASE]
        assert np.linalg.norm(segments[0].mean(0)[:2] - base[:2]) < 0.15  # link0 stands on the base


def test_arguments():
    parser = argparse.ArgumentParser()
    add_arguments(parser, "motion")
    args = parser.parse_args([])
    assert args.planning_task == "motion" and args.scenes == 200 and args.orion_scenes == 5 and args.estimator is None
    grasp = argparse.ArgumentParser()
    add_arguments(grasp, "grasp")
    assert grasp.parse_args(["--grasp-samples", "100"]).grasp_samples == 100
    with pytest.raises(ValueError):
        add_arguments(argparse.ArgumentParser(), "place")
