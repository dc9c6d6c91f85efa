"""Picture of what DEF estimates for one rendered scene: several diffusion samples side by side.

    python examples/estimate_scene.py --estimator runs/def/weights --oricorn runs/oricorn/weights --out report/estimate.png
    python examples/estimate_scene.py --untrained --out report/estimate_untrained.png   # random small nets (smoke)

Row 0: the input views with the true instance masks. Rows 1..B: one sample set each, every kept
slot's representative points p (dots) and centroid c (cross) projected into the views, over the
foreground that f_ray renders from those states. The spread between rows is the estimator's
uncertainty.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from defcorn_agent.estimator import config as estimator_configs  # noqa: E402
from defcorn_agent.estimator import model  # noqa: E402
from defcorn_agent.estimator.diffusion import estimate  # noqa: E402
from defcorn_agent.estimator.weights import load_estimator  # noqa: E402
from defcorn_agent.oricorn import config as oricorn_configs  # noqa: E402
from defcorn_agent.oricorn.model import init_params  # noqa: E402
from defcorn_agent.oricorn.weights import load_weights  # noqa: E402
from defcorn_agent.visualize import draw_states, foregrounds, save_image_figure, slot_colours  # noqa: E402
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record  # noqa: E402


def _models(args):
    if args.untrained:
        oricorn_config = oricorn_configs.small_config()
        config = estimator_configs.small_config(oricorn_config, image_size=tuple(args.size))
        key = jax.random.PRNGKey(args.seed)
        return (model.init_params(key, config), config, init_params(key, oricorn_config), oricorn_config)
    params, config, _ = load_estimator(args.estimator)
    oricorn_params, oricorn_config, _ = load_weights(args.oricorn)
    return params, config, oricorn_params, oricorn_config


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--estimator", type=Path, help="estimator weights folder")
    parser.add_argument("--oricorn", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--untrained", action="store_true", help="random small networks, for a smoke run")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 112), metavar=("H", "W"), help="with --untrained")
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threshold", type=float, default=None, help="confidence to keep a slot (default: config's)")
    parser.add_argument("--split", choices=("train", "test"), default="test")
    parser.add_argument("--out", type=Path, default=Path("report/estimate.png"))
    args = parser.parse_args(argv)
    if not args.untrained and args.estimator is None:
        parser.error("give --estimator weights, or --untrained for a smoke run")

    params, config, oricorn_params, oricorn_config = _models(args)
    scene_config = dataclasses.replace(default_scene_config(), image_size=config.image_size, split=args.split)
    record = generate_scene_record(scene_config, args.seed)
    views = int(record["num_views"])
    rgb, intr, extr = record["rgb"][:views], record["intrinsics"][:views], record["extrinsics"][:views]
    result = estimate(params, rgb, intr, extr, config=config, key=jax.random.PRNGKey(args.seed),
                      num_samples=args.samples, threshold=args.threshold)
    h, w = config.image_size
    masks = foregrounds(oricorn_params, oricorn_config, result.states, result.keep, intr, extr, h, w)

    fig, axes = plt.subplots(args.samples + 1, views, figsize=(2.6 * views, 1.6 * (args.samples + 1)), squeeze=False)
    colours = slot_colours(config.num_slots)
    for v in range(views):
        axes[0, v].imshow(rgb[v])
        axes[0, v].imshow(np.ma.masked_equal(record["masks"][v], 0), cmap="tab10", alpha=0.4, vmin=0, vmax=10)
        axes[0, v].set_title(f"view {v}: true masks", fontsize=7)
        for b in range(args.samples):
            ax = axes[b + 1, v]
            ax.imshow(rgb[v])
            ax.imshow(np.asarray(masks[b, v]), cmap="magma", alpha=0.45, vmin=0, vmax=1)
            draw_states(ax, jax.tree.map(lambda x: x[b], result.states), result.keep[b], intr[v], extr[v], colours)
            ax.set_title(f"sample {b}: {int(result.keep[b].sum())} objects", fontsize=7)
    label = "UNTRAINED random networks (smoke run)" if args.untrained else f"weights {args.estimator}"
    fig.suptitle(f"DEF estimate, scene seed {args.seed} ({args.split} split), {label}", fontsize=8)
    return save_image_figure(fig, args.out, h, w, dpi=120)


if __name__ == "__main__":
    print(main())
