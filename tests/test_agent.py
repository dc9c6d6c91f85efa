"""DefCornAgent: acts on a real PickPlace-v0 observation alone, reports every stage, fails clearly on bad input.
(Grounding of the eight command templates: test_agent_templates.py.)"""
import dataclasses

from defcorn_agent.agent import DefCornAgent, STAGES, hold_action  # first: loads open_clip (torch)

import jax
import numpy as np
import pytest

from defcorn_agent.checkpoint import save
from defcorn_agent.estimator import config as estimator_configs
from defcorn_agent.estimator import model as estimator_model
from defcorn_agent.grounding.commands import CommandError, UnknownPhraseError
from defcorn_agent.perception import EstimatorWeightsError, Perception, PerceptionConfig, oracle_hypotheses

@pytest.fixture(scope="module")
def estimator_weights(tmp_path_factory):
    """A throwaway estimator: the small network on the shipped oriCORN's state size with all-zero weights (every
    slot's confidence is then 0.5, not above epsilon: nothing is kept). Never shipped."""
    from defcorn_agent.oricorn.weights import load_weights

    _, oricorn_config, oricorn_meta = load_weights()
    config = estimator_configs.small_config(oricorn_config, num_slots=16)  # N as the oracle pads to
    shapes = jax.eval_shape(lambda: estimator_model.init_params(jax.random.PRNGKey(0), config))
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    return save(tmp_path_factory.mktemp("estimator") / "weights", params,
                {"estimator": json_ready(dataclasses.asdict(config)), "oricorn_encoder_sha256": oricorn_meta["encoder_sha256"]}, step=0)


def json_ready(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


@pytest.fixture(scope="module")
def agent(small_agent_config):
    return DefCornAgent(small_agent_config)


@pytest.fixture(scope="module")
def def_agent(estimator_weights, small_agent_config):
    """The agent with DEF's perception on the all-zero estimator."""
    perception = dataclasses.replace(small_agent_config.perception, method="def")
    return DefCornAgent(dataclasses.replace(small_agent_config, estimator_weights=estimator_weights,
                                            perception=perception))


def test_acts_on_the_observation_alone(agent, agent_env):
    obs, info = agent_env.reset(seed=6, options={"template": "fetch"})  # the info is withheld from the agent
    agent.reset()
    action = agent.act(obs)
    assert agent_env.action_space.contains({"path": np.pad(action["path"], ((0, 64 - len(action["path"])), (0, 0)),
                                                           mode="edge"), "gripper": action["gripper"]})
    agent_env.step(action)  # the env accepts it
    plan = agent.last_plan
    hyp = plan.hypotheses
    assert hyp.source == "hull" and hyp.states.c.shape[:2] == (2, 16) and plan.times["estimation"] > 0
    # the target the command names was estimated from the images, near its true centroid
    from defcorn_agent.planning.scene import true_objects

    target = true_objects(info["object_specs"], info["object_poses"]).centroids[info["command"]["target_index"]]
    centres = np.asarray(hyp.states.c[0])[hyp.mask[0]]
    assert np.linalg.norm(centres - target, axis=1).min() < 0.03
    assert plan.ok, plan.failure
    np.testing.assert_allclose(plan.reach.path[0], obs["qpos"][:7], atol=1e-5)   # the reach starts where the arm is
    np.testing.assert_allclose(action["path"][-1], plan.grasp.configurations["grasp"], atol=1e-5)  # and ends at the grasp
    assert action["gripper"] == 0


def test_the_zero_estimator_keeps_nothing_and_grounding_fails(def_agent, agent_env):
    obs, _ = agent_env.reset(seed=6, options={"template": "fetch"})
    plan = def_agent.plan(obs)
    assert plan.hypotheses.source == "def" and plan.hypotheses.states.c.shape[:2] == (2, 16)
    assert plan.failure.startswith("grounding")
    def_agent.reset()
    with pytest.warns(UserWarning, match="planning failed"):   # act() holds still where planning fails
        action = def_agent.act(obs)
    np.testing.assert_allclose(action["path"], hold_action(obs)["path"])
    assert action["gripper"] == 0


def test_plan_reports_every_stage_with_oracle_states(agent, agent_env):
    obs, info = agent_env.reset(seed=6, options={"template": "fetch"})
    hyp = oracle_hypotheses(agent.params, agent.oricorn_config, info["object_specs"], info["object_poses"])
    plan = agent.plan(obs, hyp)
    summary = plan.summary()
    assert summary["perception"]["source"] == "oracle"
    assert plan.grounding.target == info["command"]["target_index"]
    assert set(plan.times) >= {"estimation", "grounding", "grasp"}
    if plan.ok:
        assert set(plan.times) >= {"motion"} and [a["gripper"] for a in plan.actions] == [0, 1, 1]
        assert summary["grasp"]["score"] > 0 and summary["reach"]["waypoints"] >= 2
    else:  # a failed stage is named, and act() then holds still
        assert plan.failure.split(":")[0] in STAGES


def test_unknown_phrases_and_forms_are_clear_errors(agent, agent_env):
    obs, _ = agent_env.reset(seed=6)
    with pytest.raises(UnknownPhraseError, match="elephant") as err:
        agent.plan({**obs, "command": "Fetch the purple elephant."})
    assert "mug" in str(err.value) and "--oracle" not in str(err.value)
    with pytest.raises(CommandError, match="Supported forms"):
        agent.act({**obs, "command": "Dance with the red mug."})


def test_missing_estimator_weights_name_the_oracle_option(agent, tmp_path):
    with pytest.raises(EstimatorWeightsError, match="--oracle"):
        Perception(agent.params, agent.oricorn_config, PerceptionConfig(method="def"), estimator=tmp_path / "none")


def test_estimator_of_other_oricorn_weights_is_refused(agent):
    with pytest.raises(EstimatorWeightsError, match="other oriCORN weights"):
        Perception(agent.params, agent.oricorn_config, PerceptionConfig(method="hull+def"),
                   oricorn_encoder_sha256="0" * 64)


def test_missing_segmentation_weights_are_a_typed_error(agent, tmp_path):
    from defcorn_agent.segmentation import SegmentationWeightsError

    with pytest.raises(SegmentationWeightsError):
        Perception(agent.params, agent.oricorn_config, PerceptionConfig(), segmenter=tmp_path / "none")


def test_hold_action_stays_put(agent_env):
    obs, _ = agent_env.reset(seed=6)
    action = hold_action(obs)
    np.testing.assert_allclose(action["path"][0], obs["qpos"][:7])
    assert action["gripper"] == 0 and action["path"].shape == (1, 7)


def test_with_estimator_replaces_only_what_is_given(tmp_path):
    from defcorn_agent.agent import AgentConfig

    base = AgentConfig()
    assert base.with_estimator() == base
    changed = base.with_estimator(tmp_path, threshold=0.3)
    assert changed.estimator_weights == tmp_path and changed.perception.threshold == 0.3
    assert dataclasses.replace(changed.perception, threshold=base.perception.threshold) == base.perception
