"""StepClock: the first step (the compile) is timed apart from the steady steps after it."""
import time

import jax.numpy as jnp
import pytest

from defcorn_agent.throughput import StepClock


def test_rate_leaves_out_the_first_step():
    clock = StepClock()
    assert clock.rate(8) is None
    time.sleep(0.2)  # the first step, compiling
    clock.tick(jnp.ones(3))
    assert clock.rate(8) is None  # one step: no steady state yet
    for _ in range(4):
        time.sleep(0.05)
        clock.tick(jnp.ones(3))
    summary = clock.summary(8, "pairs", jnp.ones(3))
    assert summary["first_step_s"] >= 0.2 and summary["seconds"] >= summary["first_step_s"] + 0.2
    # 4 steps of 8 in ~0.2 s: ~160/s; counting the first step it would be under 5 * 8 / 0.4 = 100/s
    assert 100 < summary["pairs_per_s"] <= 4 * 8 / 0.2 + 1e-6
    assert set(summary) == {"seconds", "first_step_s", "pairs_per_s"}


def test_a_run_without_steps_has_no_rate():
    assert StepClock().summary(8, "scenes") == pytest.approx({"seconds": 0.0, "first_step_s": None,
                                                              "scenes_per_s": None}, abs=0.1)
