"""defcorn-eval pickplace: oracle episodes in an AsyncVectorEnv, the summary's counts, bad settings as typed errors."""
from defcorn_agent.agent import STAGES  # first: loads open_clip (torch)

import pytest

from defcorn_agent.pickplace_eval import (PickPlaceEvalConfig, PickPlaceEvalError, evaluate_pickplace,
                                          execution_failure, summarize)
from defcorn_agent.tables import TABLES, markdown


@pytest.mark.parametrize("bad", [dict(episodes=0), dict(workers=0), dict(templates=()), dict(templates=("dance",)),
                                 dict(scene="kitchen")])
def test_bad_settings_are_typed_errors(bad):
    with pytest.raises(PickPlaceEvalError):
        PickPlaceEvalConfig(**bad)


def test_templates_cycle_over_the_episodes():
    config = PickPlaceEvalConfig(templates=("fetch", "give", "place_up"))
    assert config.template_order(0) == ("fetch", "give", "place_up")
    assert config.template_order(4) == ("give", "place_up", "fetch")


def test_execution_failures_follow_the_held_flags():
    assert execution_failure((False, False), place=False) == "missed"
    assert execution_failure((False, True, False), place=True) == "dropped"
    assert execution_failure((False, True, True), place=False) == "not lifted"
    assert execution_failure((False, True, True, False), place=True) == "misplaced"


def test_summary_counts():
    def row(template, relation, success, failure=None, **times):
        return {"template": template, "relation": relation, "success": success, "failure": failure,
                "times_s": times, "plan_s": sum(times.values()), "execution_s": None if failure else 2.0}

    rows = [row("fetch", None, True, grounding=1.0), row("give", None, False, "grasp: NoGraspError", grounding=3.0),
            row("place_left", "left", False, "grasp: NoGraspError", grounding=2.0)]
    out = summarize(rows)
    assert (out["episodes"], out["successes"]) == (3, 1) and out["success"] == pytest.approx(1 / 3)
    assert list(out["per_template"]) == ["fetch", "give", "place_left"]
    assert out["per_relation"] == {"none": {"episodes": 2, "successes": 1, "success": 0.5},
                                   "left": {"episodes": 1, "successes": 0, "success": 0.0}}
    assert out["stage_median_s"] == {"grounding": 2.0, "plan": 2.0, "execution": 2.0}
    assert out["failures"] == {"grasp: NoGraspError": 2}


def test_oracle_episodes_on_two_workers(small_agent_config):
    config = PickPlaceEvalConfig(episodes=2, seed=6, views=2, size=(48, 84), templates=("fetch", "give"), oracle=True,
                                 workers=2, agent=small_agent_config)
    result = evaluate_pickplace(config, progress=False)
    rows = result["rows"]
    assert result["seeds"] == [6, 7] and [r["seed"] for r in rows] == [6, 7] and result["workers"] == 2
    assert [r["template"] for r in rows] == ["fetch", "give"] and not result["skipped"]
    assert result["episodes"] == 2 and result["successes"] == sum(r["success"] for r in rows)
    assert result["success"] == result["successes"] / result["episodes"]
    assert sum(result["failures"].values()) == result["episodes"] - result["successes"]
    assert {k: v["episodes"] for k, v in result["per_template"].items()} == {"fetch": 1, "give": 1}
    assert result["per_relation"]["none"]["episodes"] == 2
    assert set(result["stage_median_s"]) >= {"estimation", "grounding", "grasp", "plan"}
    assert set(result["stage_median_s"]) <= set(STAGES) | {"plan", "execution"}
    assert result["perception"] == "oracle" and result["paper"]["success"] == 0.75
    for r in rows:
        assert r["success"] == (r["failure"] is None) and r["command"].startswith(("Fetch", "Give me"))
        assert len(r["actions"]) == len(r["held"]) and [a["held_end"] for a in r["actions"]] == r["held"]
        assert r["target_index"] == r["grounded_target"]  # oracle states: slot k is object k
    table = markdown(result, TABLES["pickplace"])
    assert f"| success, all commands (paper: real robot) | {result['successes']} / 2 " in table
    assert "| success, fetch | " in table and "| grounding (s, median; paper: GPU) | " in table


def test_every_round_of_the_vector_env_steps_its_episodes():
    from defcorn_agent.pickplace_eval import vector_env

    config = PickPlaceEvalConfig(episodes=2, views=2, size=(32, 32), templates=("fetch",), workers=2)
    envs = vector_env(config)
    try:
        for first in (0, 2):  # the second round steps envs that the first one finished
            envs.reset(seed=[first, first + 1], options={"episodes": {first: ("fetch",), first + 1: ("fetch",)}})
            _, _, terminated, truncated, info = envs.step([[], []])
            assert [o.success for o in info["outcome"]] == [False, False] and all(truncated) and not any(terminated)
    finally:
        envs.close()
