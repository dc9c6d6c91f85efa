import gymnasium as gym
import numpy as np
import pytest

import defcorn_env  # noqa: F401
from defcorn_agent.grip_trace import GripTrace, traced


def test_closing_on_nothing_holds_nothing_and_samples_every_fourth_step():
    env = gym.make("defcorn/PickPlace-v0", num_views=2, height=32, width=32).unwrapped
    obs, info = env.reset(seed=6)
    target = env.object_body(info["command"]["target_index"])
    with traced(GripTrace(env.model, target, every=4)) as trace:
        env.step({"path": obs["qpos"][None, :7], "gripper": 1})
    summary = trace.summary()
    steps = round(env.config.gripper_seconds / env.model.opt.timestep)
    assert summary["samples"] >= steps // 4  # the gripper's steps at least; the arm's hold adds more
    assert summary["held_share"] == 0.0 and summary["held_end"] is False and "median_grip_N" not in summary
    assert summary["max_hand_accel"] < 1.0  # the arm stays where it is
    env.close()


def test_summary_of_a_slipping_grip():
    trace = GripTrace.__new__(GripTrace)  # samples only: no model needed
    trace.held, trace.force, trace.accel = [False, True, True, True], [0.0, 100.0, 140.0, 120.0], [0.5, 9.0, 2.0]
    trace.in_hand = [np.zeros(3), np.zeros(3), np.array([0.0, 0.0, -0.01]), np.array([0.0, 0.0, -0.03])]
    s = GripTrace.summary(trace)
    assert s["samples"] == 4 and s["held_share"] == 0.75 and s["held_end"] is True
    assert s["median_grip_N"] == 120.0 and s["p05_grip_N"] == pytest.approx(102.0)
    assert s["slip_m"] == pytest.approx(0.03) and s["max_hand_accel"] == 9.0
