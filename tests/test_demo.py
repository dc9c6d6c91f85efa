"""defcorn-demo: an episode from the images and an oracle one write their report folders; a failure says why and
exits non-zero; bad options are refused before any model loads; commands are matched to the scene."""
import json
import shlex
import subprocess
import sys
from types import SimpleNamespace

import gymnasium as gym
import pytest

from defcorn_agent.demo import (DemoConfig, DemoError, build_parser, check_config, failure_reason, main, run_demo,
                                scene_command)

REPORT = ("report.md", "summary.json", "views.png", "estimate.png", "grounding.png", "outcome.png")


def test_oracle_demo_writes_the_report(tmp_path, small_agent_config):
    out = tmp_path / "demo"
    summary = run_demo(DemoConfig(out=out, seed=6, scene="table", views=2, command="Fetch the can.", oracle=True,
                                  size=(48, 84), cache_dir=None, progress=False, agent=small_agent_config))
    assert all((out / name).exists() for name in REPORT)
    report = (out / "report.md").read_text()
    assert "ORACLE" in report and "Fetch the can." in report
    assert summary["episode"]["success"] is True, summary["why"]
    assert "**Result: SUCCEEDED**" in report and "**Why:**" not in report
    stored = json.loads((out / "summary.json").read_text())
    assert stored["oracle"] and stored["plan"]["command"] == "Fetch the can." and stored["plan"]["ok"]
    assert set(stored["plan"]["times_s"]) >= {"estimation", "grounding", "grasp"}
    assert summary["total_wall_s"] > 0
    assert (out / "grasp.png").exists() and (out / "path.png").exists()


def test_a_failed_episode_says_why_and_exits_non_zero(tmp_path, small_agent_config, monkeypatch, capsys):
    from dataclasses import replace

    from defcorn_agent.planning.grasp import GraspConfig

    # 8 sampled grasps: none is free, the grasp stage fails
    hopeless = replace(small_agent_config, grasp=GraspConfig(num_samples=8, chunk=8, keep=8, check_chunk=8, ik_tries=1))
    out = tmp_path / "failed"
    summary = run_demo(DemoConfig(out=out, seed=6, scene="table", views=2, command="Fetch the can.", oracle=True,
                                  size=(48, 84), cache_dir=None, progress=False, agent=hopeless))
    report = (out / "report.md").read_text()
    assert summary["episode"]["success"] is False and summary["why"].startswith("planning failed at grasp")
    assert "**Result: FAILED**" in report and f"**Why:** {summary['why']}" in report
    # and the command line says so with its exit status
    import defcorn_agent.demo as demo

    monkeypatch.setattr(demo, "run_demo", lambda config: summary)
    assert main(["--oracle", "--out", str(tmp_path / "cli"), "--no-progress"]) == 1
    assert "FAILED (planning failed at grasp" in capsys.readouterr().out


def test_a_command_must_name_objects_of_the_scene():
    env = gym.make("defcorn/PickPlace-v0", num_views=2, height=32, width=32, scene_kind="table").unwrapped
    _, info = env.reset(seed=2, options={"template": "fetch"})
    target = info["command"]["target_index"]
    phrase = info["phrases"][target].removeprefix("the ")
    command = scene_command(f"Give me the {phrase}.", info)
    assert command.target_index == target and command.template == "give"
    obs, info = env.reset(seed=2, options={"scene": env.scene, "command": command})
    assert obs["command"] == f"Give me the {phrase}." and info["command"]["target_index"] == target
    with pytest.raises(DemoError, match="holds"):
        scene_command("Fetch the green elephant.", info)
    env.close()


def test_module_entry_point_prints_its_options():
    out = subprocess.run([sys.executable, "-m", "defcorn_agent.demo", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "--oracle" in out.stdout and "--perception" in out.stdout


def test_demo_from_the_images_estimates_the_objects(tmp_path, small_agent_config):
    out = tmp_path / "images"
    summary = run_demo(DemoConfig(out=out, seed=6, scene="table", views=2, command="Fetch the can.", size=(48, 84),
                                  cache_dir=None, progress=False, agent=small_agent_config))
    assert not summary["oracle"] and summary["mode"].startswith("estimated from the 2 views: hull")
    perception = summary["plan"]["perception"]
    assert perception["source"] == "hull" and perception["objects_per_hypothesis"][0] >= 1
    report = (out / "report.md").read_text()
    assert "ORACLE" not in report


class _Plan:
    def __init__(self, failure=None, actions=4):
        self.failure, self.ok, self.actions = failure, failure is None, [None] * actions


def test_failure_reasons_come_from_the_stage_or_the_held_flags():
    steps = lambda *held: [{"held": h} for h in held]  # noqa: E731
    assert failure_reason(_Plan(), {"success": True, "steps": steps(False, True, True, False)}) is None
    assert "grasp: no free grasp" in failure_reason(_Plan("grasp: no free grasp"), {"success": False, "steps": []})
    assert "held nothing" in failure_reason(_Plan(), {"success": False, "steps": steps(False, False)})
    assert "dropped during the carry" in failure_reason(_Plan(), {"success": False, "steps": steps(False, True, False)})
    assert "dropped during the lift" in failure_reason(_Plan(actions=3), {"success": False,
                                                                          "steps": steps(False, True, False)})
    assert "misplaced" in failure_reason(_Plan(), {"success": False, "steps": steps(False, True, True, False)})


def test_bad_options_are_refused_before_any_model_loads(capsys):
    for argv, message in ((["--views", "9"], "argument --views: must lie in 2..5"), (["--objects", "0"], "--objects"),
                          (["--estimator", "/nonexistent"], "is not a folder"),
                          (["--command", "Fetch the purple elephant."], "'elephant', which the grounding model")):
        with pytest.raises(SystemExit) as exit_info:
            main(argv + ["--no-progress"])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(DemoError, match="--perception"):
        check_config(DemoConfig(perception="magic"))


def test_the_command_is_parsed_and_its_words_checked_before_any_model_loads():
    check_config(DemoConfig(command="Could you hand me the shiny red mug?"))
    check_config(DemoConfig(command="Place the can to the left of the bowl."))
    for command, message in (("", "empty command"), ("Fetch the elephant.", "'elephant'"),
                             ("Move the can next to the mug.", "'next to' is not a supported relation"),
                             ("Dance with the mug.", "none of the supported verbs")):
        with pytest.raises(DemoError, match=message):
            check_config(DemoConfig(command=command))
    check_config(DemoConfig(command="Fetch the elephant.", agent=SimpleNamespace(vocabulary=None)))  # open vocabulary
    with pytest.raises(DemoError, match="--template"):
        check_config(DemoConfig(template="dance"))


def test_the_help_examples_commands_fit_their_scenes():
    """Each example of ``defcorn-demo --help`` with --command or --template runs on its scene (no model needed)."""
    parser = build_parser()
    examples = [shlex.split(line)[1:] for line in parser.description.splitlines() if line.startswith("  defcorn-demo")]
    checked = 0
    for argv in examples:
        args = parser.parse_args(argv)
        check_config(DemoConfig(command=args.command, template=args.template, views=args.views, scene=args.scene))
        if args.command is None and args.template is None:
            continue
        env = gym.make("defcorn/PickPlace-v0", num_views=args.views, num_objects=args.objects, height=32, width=32,
                       scene_kind=args.scene).unwrapped
        _, info = env.reset(seed=args.seed, options={"template": args.template} if args.template else None)
        if args.command is not None:
            scene_command(args.command, info)
        else:
            assert info["command"]["template"] == args.template
        env.close()
        checked += 1
    assert checked >= 2


@pytest.mark.slow
def test_the_default_episode_succeeds_with_oracle_states(tmp_path):
    """The README's headline case, with the default agent: seed 0, "Move the bottle to the right of the pink
    camera.", ground-truth states. A change that breaks it fails here."""
    summary = run_demo(DemoConfig(out=tmp_path / "demo", oracle=True, cache_dir=None, progress=False))
    assert summary["plan"]["command"] == "Move the bottle to the right of the pink camera."
    assert summary["plan"]["ok"], summary["plan"]["failure"]
    assert summary["episode"]["success"], summary["why"]


@pytest.mark.slow
def test_the_default_episode_succeeds_from_the_images(tmp_path):
    """The README's main command as a user runs it: the same episode, estimated from the three views."""
    summary = run_demo(DemoConfig(out=tmp_path / "demo", cache_dir=None, progress=False))
    assert not summary["oracle"] and summary["plan"]["perception"]["source"] == "hull"
    assert summary["plan"]["ok"], summary["plan"]["failure"]
    assert summary["episode"]["success"], summary["why"]
