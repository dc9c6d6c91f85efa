"""Coarse-to-fine edge checks in the motion planner: calls, configurations checked and time, per stride.

    python benchmarks/motion_checks.py                          # MotionPlan-v0 seeds 0-5, strides 1 and 8
    python benchmarks/motion_checks.py --seeds 0 20 --strides 1 4 8 --out motion_checks.json

Each scene is planned once per ``coarse_stride`` with the same latent checker (oracle states, the
shipped oriCORN, threshold -1 as in ``defcorn-eval motion``), after a warm-up call of each compiled
chunk size; stride 1 (every configuration in order) is the baseline. The answers of the checks do
not depend on the stride, so the paths must be identical: the script says whether they are. Prints
the totals and the ratios to the baseline, on the default JAX device.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import gymnasium as gym
import jax
import numpy as np

from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.planning.collision import CollisionChecker
from defcorn_agent.planning.errors import PlanningError
from defcorn_agent.planning.evaluate import oracle_fn
from defcorn_agent.planning.latent_robot import build_latent_robot
from defcorn_agent.planning.motion import MotionConfig, plan_motion
from defcorn_agent.planning.scene import scene_obstacles
from defcorn_env.tasks.motion import OBS_BOXES, OBS_GOAL_QPOS


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs=2, default=(0, 6), metavar=("FIRST", "END"))
    parser.add_argument("--strides", type=int, nargs="+", default=(1, 8), help="the first is the baseline")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    params, config, _ = load_weights(args.weights)
    env = gym.make("defcorn/MotionPlan-v0", height=64, width=112).unwrapped
    latent = build_latent_robot(params, config)
    oracle = oracle_fn(params, config)
    totals = {s: {"calls": 0, "configurations": 0, "seconds": 0.0, "planned": 0} for s in args.strides}
    rows, same = [], True
    for seed in range(*args.seeds):
        obs, info = env.reset(seed=seed)
        truth = oracle(obs, info)
        checker = CollisionChecker(params, config, latent.at(env.scene.robot_base),
                                   scene_obstacles(truth.states, truth.radius, truth.mask, obs[OBS_BOXES]), -1.0)
        for size in checker.chunks:  # compile every chunk size before timing
            checker(np.repeat(obs["qpos"][None, :7], size, 0))
        paths = {}
        for stride in args.strides:
            checker.calls = checker.configurations = 0
            start = time.perf_counter()
            try:
                paths[stride] = plan_motion(checker, obs["qpos"][:7], obs[OBS_GOAL_QPOS],
                                            MotionConfig(coarse_stride=stride)).path
            except PlanningError as exc:
                paths[stride] = type(exc).__name__
            seconds = time.perf_counter() - start
            row = {"seed": seed, "stride": stride, "calls": checker.calls, "configurations": checker.configurations,
                   "seconds": seconds, "planned": not isinstance(paths[stride], str)}
            rows.append(row)
            for key in ("calls", "configurations", "seconds", "planned"):
                totals[stride][key] += row[key]
            print(json.dumps(row), flush=True)
        base = paths[args.strides[0]]
        same &= all(type(p) is type(base) and np.array_equal(p, base) for p in paths.values())
    env.close()
    base = totals[args.strides[0]]
    ratios = {s: {k: base[k] / max(t[k], 1e-12) for k in ("calls", "configurations", "seconds")}
              for s, t in totals.items()}
    result = {"device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}", "seeds": list(args.seeds),
              "totals": totals, "baseline_over_stride": ratios, "identical_paths": bool(same), "rows": rows}
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=2))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
