"""Picture of how a command is grounded in one rendered test scene: per-object scores over the views.

    python examples/ground_command.py --command "Place the red mug to the left of the bowl." --out report/ground.png
    python examples/ground_command.py --untrained --threshold 0 --out report/ground_untrained.png   # smoke

Row 0: the views with the true instance masks. Then for each phrase of the command (target, goal):
the per-pixel cosine of the dense CLIP features with the phrase; every pixel that f_ray gives to an
object coloured by that object's score (the pooled e_i . t), the chosen object outlined; and the
scores of all objects as bars. States are the ground truth (f_enc of the true surface clouds).

``--untrained`` swaps in random small oriCORN and CLIP networks, so the picture runs anywhere (and
means nothing); without it the shipped CLIP model and oriCORN weights are used.
"""
from __future__ import annotations

import argparse
import dataclasses
import textwrap
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from defcorn_agent.grounding import clip  # noqa: E402
from defcorn_agent.grounding.evaluate import fetch_queries, record_states, valid_views  # noqa: E402
from defcorn_agent.grounding.ground import GroundingConfig, ground_command  # noqa: E402
from defcorn_agent.oricorn import config as oricorn_configs  # noqa: E402
from defcorn_agent.oricorn.model import init_params  # noqa: E402
from defcorn_agent.oricorn.weights import load_weights  # noqa: E402
from defcorn_agent.visualize import score_bars  # noqa: E402
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record  # noqa: E402


def _models(args):
    if args.untrained:
        config = oricorn_configs.small_config()
        clip.torch.manual_seed(args.seed)
        model = clip.create_clip(clip.small_model_cfg())
        tokenizer = clip.open_clip.get_tokenizer(clip.MODEL_NAME, context_length=model.context_length)
        return init_params(jax.random.PRNGKey(args.seed), config), config, clip.ClipModel(model, tokenizer)
    params, config, _ = load_weights(args.oricorn)
    return params, config, clip.load_clip(args.clip)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--command", default=None, help="default: the env's fetch command for the scene's first object")
    parser.add_argument("--oricorn", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--clip", default=None, help="CLIP model for load_clip (default: the shipped assets/clip)")
    parser.add_argument("--untrained", action="store_true", help="random small oriCORN and CLIP networks (smoke)")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 112), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=2, help="scene seed (TEST-split shapes)")
    parser.add_argument("--method", choices=("ray", "occ"), default="ray", help="ray test: f_ray or sampled f_occ")
    parser.add_argument("--threshold", type=float, default=0.5, help="hit probability (smoke runs: 0)")
    parser.add_argument("--out", type=Path, default=Path("report/ground_command.png"))
    args = parser.parse_args(argv)

    params, config, clip_model = _models(args)
    scene_config = dataclasses.replace(default_scene_config(), image_size=tuple(args.size), split="test")
    record = valid_views(generate_scene_record(scene_config, args.seed))
    command = args.command or f"Fetch the {fetch_queries(record)[0][0]}."
    states = record_states(params, config, record)
    grounded = ground_command(command, clip_model, record["rgb"], record["intrinsics"], record["extrinsics"], params,
                              states, record["object_mask"], config=config,
                              options=GroundingConfig(method=args.method, threshold=args.threshold))
    features = clip_model.dense_features(record["rgb"])
    text = clip_model.encode_text(list(grounded.command.phrases))
    chosen = (grounded.target, grounded.goal)
    names = [str(p).removeprefix("the ") for p in record["phrase"]]
    slots = np.flatnonzero(record["object_mask"])

    views, phrases = record["rgb"].shape[0], len(grounded.command.phrases)
    fig, axes = plt.subplots(1 + 2 * phrases, views + 1, figsize=(2.6 * (views + 1), 1.7 * (1 + 2 * phrases)),
                             squeeze=False)
    for v in range(views):
        axes[0, v].imshow(record["rgb"][v])
        axes[0, v].imshow(np.ma.masked_equal(record["masks"][v], 0), cmap="tab10", alpha=0.4, vmin=0, vmax=10)
        axes[0, v].set_title(f"view {v}: true masks", fontsize=7)
    axes[0, views].axis("off")
    axes[0, views].text(0, 0.5, textwrap.fill(command, 34) + f"\n-> target: slot {grounded.target}"
                        + ("" if grounded.goal is None else f"\n-> goal: slot {grounded.goal}"), fontsize=7)
    for t, phrase in enumerate(grounded.command.phrases):
        dense, pooled = axes[1 + 2 * t], axes[2 + 2 * t]
        scores = grounded.scores[t]
        owner_score = np.where(grounded.ownership > 0, scores[np.maximum(grounded.ownership - 1, 0)], np.nan)
        finite = scores[np.isfinite(scores)]
        lo, hi = (float(finite.min()), float(finite.max()) + 1e-6) if finite.size else (0.0, 1.0)
        for v in range(views):
            dense[v].imshow(features[v] @ text[t], cmap="viridis")
            dense[v].set_title(f"pixel cosine: {phrase!r}", fontsize=7)
            pooled[v].imshow(record["rgb"][v], alpha=0.35)
            pooled[v].imshow(np.where(np.isfinite(owner_score[v]), owner_score[v], np.nan), cmap="magma",
                             vmin=lo, vmax=hi, alpha=0.9)
            pooled[v].contour(grounded.ownership[v] == chosen[t] + 1, levels=[0.5], colors="cyan", linewidths=0.8)
            pooled[v].set_title(f"f_{args.method} owners, coloured by score", fontsize=7)
        pick = int(np.flatnonzero(slots == chosen[t])[0]) if chosen[t] in slots else None
        score_bars(pooled[views], scores[slots], [f"{k}: {names[k]}" for k in slots], pick, f"scores for {phrase!r}")
        dense[views].axis("off")
    for ax in axes[:, :views].ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    return args.out


if __name__ == "__main__":
    print(main())
