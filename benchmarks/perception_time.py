"""Seconds per scene of the hull perception with the shape fit (the default) against without it, same run.

    python benchmarks/perception_time.py --data runs/data/test_final --scenes 32 --repeats 3

Each of the first ``--scenes`` scenes goes through both ``Perception``s once to compile (every voxel bucket
and crop size either meets), then ``--repeats`` more times each, alternating; the JSON printed holds the
median seconds per scene (``Hypotheses.seconds``: segmentation to states) of each and their ratio, and the
median seconds of each stage (``Hypotheses.stage_seconds``).
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder")
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    import jax

    from defcorn_agent.oricorn.weights import load_weights
    from defcorn_agent.perception import Perception, PerceptionConfig
    from defcorn_env.datagen import ShardLoader
    from defcorn_env.scenes.spec import SceneSpec
    from defcorn_env.tasks.motion import box_array

    params, config, _ = load_weights()
    variants = {"shape fit (default)": Perception(params, config, PerceptionConfig()),
                "hull shape (--no-shape-fit)": Perception(params, config, replace(PerceptionConfig(), shape_fit=False))}
    scenes = []
    for _, batch in zip(range(args.scenes), ShardLoader(args.data, 1, shuffle=False, device_put=False)):
        record = {k: v[0] for k, v in batch.items()}
        views = np.flatnonzero(record["view_mask"])
        scenes.append((record["rgb"][views], record["intrinsics"][views], record["extrinsics"][views],
                       box_array(SceneSpec.from_json(str(record["scene_json"])))))
    seconds = {name: [] for name in variants}
    stages = {name: {} for name in variants}
    for repeat in range(args.repeats + 1):
        for scene in scenes:
            for name, perception in variants.items():
                hyp = perception(*scene)
                if repeat:  # the first pass compiles
                    seconds[name].append(hyp.seconds)
                    for stage, took in hyp.stage_seconds.items():
                        stages[name].setdefault(stage, []).append(took)
    medians = {name: float(np.median(s)) for name, s in seconds.items()}
    fit, hull = medians.values()
    result = {"scenes": len(scenes), "repeats": args.repeats, "median_s": medians, "ratio_fit_to_hull": fit / hull,
              "median_stage_s": {name: {stage: round(float(np.median(t)), 4) for stage, t in per.items()}
                                 for name, per in stages.items()},
              "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"}
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
