"""DefCornAgent reads and grounds every one of the eight command templates (oracle states, shipped CLIP)."""
from defcorn_agent.agent import DefCornAgent  # first: loads open_clip (torch)

import pytest

from defcorn_agent.perception import oracle_hypotheses
from defcorn_env.tasks.commands import TEMPLATES, template_relation


@pytest.fixture(scope="module")
def agent(small_agent_config):
    return DefCornAgent(small_agent_config)  # the estimator is loaded only when used: not here


def test_every_template_parses_and_grounds(agent, agent_env):
    correct = 0
    for template in TEMPLATES:
        obs, info = next(found for seed in range(30) if (found := _reset(agent_env, seed, template)) is not None)
        plan = agent.plan(obs, oracle_hypotheses(agent.params, agent.oricorn_config, info["object_specs"],
                                                 info["object_poses"]), until="grounding")
        command, g = info["command"], plan.grounding
        assert plan.ok and plan.command.relation == template_relation(template), obs["command"]
        assert plan.hypotheses.mask[0, g.target]
        if plan.command.relation is not None:
            assert g.goal != g.target and plan.goal_slots.shape == (1,)
        correct += g.target == command["target_index"] and g.goal == command["goal_index"]
    assert correct >= 6, f"{correct} of {len(TEMPLATES)} commands grounded to the right objects"


def _reset(env, seed, template):
    try:
        return env.reset(seed=seed, options={"template": template})
    except Exception:  # no such command fits this scene
        return None


