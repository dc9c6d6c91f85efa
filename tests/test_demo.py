"""defcorn-demo: an oracle episode end to end writes its report folder; commands are matched to the scene."""
import json
import subprocess
import sys

import gymnasium as gym
import pytest

from defcorn_agent.demo import DemoConfig, DemoError, run_demo, scene_command

REPORT = ("report.md", "summary.json", "views.png", "estimate.png", "grounding.png", "outcome.png")


def test_oracle_demo_writes_the_report(tmp_path, small_agent_config):
    out = tmp_path / "demo"
    summary = run_demo(DemoConfig(out=out, seed=6, scene="table", views=2, command="Fetch the can.", oracle=True,
                                  size=(48, 84), cache_dir=None, progress=False, agent=small_agent_config))
    assert all((out / name).exists() for name in REPORT)
    report = (out / "report.md").read_text()
    assert "ORACLE" in report and "Fetch the can." in report and ("SUCCEEDED" in report or "FAILED" in report)
    stored = json.loads((out / "summary.json").read_text())
    assert stored["oracle"] and stored["plan"]["command"] == "Fetch the can."
    assert set(stored["plan"]["times_s"]) >= {"estimation", "grounding", "grasp"}
    assert isinstance(summary["episode"]["success"], bool) and summary["total_wall_s"] > 0
    if stored["plan"]["ok"]:
        assert (out / "grasp.png").exists() and (out / "path.png").exists()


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
    assert out.returncode == 0 and "--oracle" in out.stdout and "--command" in out.stdout
