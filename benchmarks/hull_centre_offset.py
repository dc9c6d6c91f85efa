"""The visual hull's mean centre offset on TRAIN scenes: what ``PerceptionConfig.hull_centre_offset`` corrects.

    python benchmarks/hull_centre_offset.py --data runs/data/seg_train3k --scenes 64

Each scene goes through ``Perception`` (method "hull", the shipped segmentation net, no offset); every kept
slot's c is matched (Hungarian, within 5 cm) to a true centroid, and the mean and median of c - c_true
over the matched pairs are printed, overall and per category, as JSON. A visual hull of silhouettes from
cameras above the objects reaches above them, and it fills the hollows of cups, bowls and mugs, whose
true centroid lies low: its centres sit high.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder (TRAIN split)")
    parser.add_argument("--scenes", type=int, default=64)
    args = parser.parse_args(argv)

    from dataclasses import replace

    from defcorn_agent.oricorn.weights import load_weights
    from defcorn_agent.perception import NothingSeenError, Perception, PerceptionConfig
    from defcorn_env.datagen import ShardLoader
    from defcorn_env.objects import CATEGORIES
    from defcorn_env.scenes.spec import SceneSpec
    from defcorn_env.tasks.motion import box_array

    params, config, _ = load_weights()
    perception = Perception(params, config, replace(PerceptionConfig(), hull_centre_offset=(0.0, 0.0, 0.0)))
    offsets, categories = [], []
    for i, batch in zip(range(args.scenes), ShardLoader(args.data, 1, shuffle=False, device_put=False)):
        record = {k: v[0] for k, v in batch.items()}
        views = np.flatnonzero(record["view_mask"])
        try:
            hyp = perception(record["rgb"][views], record["intrinsics"][views], record["extrinsics"][views],
                             box_array(SceneSpec.from_json(str(record["scene_json"]))))
        except NothingSeenError:
            continue
        pred = np.asarray(hyp.states.c[0])[hyp.mask[0]]
        valid = np.flatnonzero(record["object_mask"])
        true = record["centroid"][valid]
        cost = np.linalg.norm(true[:, None] - pred[None], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols):
            if cost[r, c] <= 0.05:
                offsets.append(pred[c] - true[r])
                categories.append(CATEGORIES[int(record["category"][valid[r]])])
    offsets, categories = np.asarray(offsets), np.asarray(categories)
    out = {"matched": len(offsets), "mean_m": offsets.mean(0).round(4).tolist(),
           "median_m": np.median(offsets, 0).round(4).tolist(),
           "per_category_mean_m": {c: offsets[categories == c].mean(0).round(4).tolist()
                                   for c in sorted(set(categories))}}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
