"""Time of each stage of the agent (estimation, grounding, grasp, motion) per episode, beside the paper's.

    python benchmarks/pipeline.py --oracle --scenes 4 --out benchmarks/results/pipeline_cpu   # .json + .md
    python benchmarks/pipeline.py --estimator runs/def/weights --orion --scenes 6 --out pipeline_gpu

Each scene is a ``defcorn/PickPlace-v0`` reset (seeds ``--seed`` on, the template cycling through
``--templates``); ``DefCornAgent.plan`` runs on it and its per-stage wall times are kept (placement is
counted with the grasp, as the paper's grasp time covers choosing the grasp). The first scene also
pays for JAX compilation: it is reported apart and left out of the medians. ``--orion`` adds the
DEF-oriON row: grounding by sampled f_occ along the rays and the DEF-oriON collision checker (f_occ
at surface points) in the motion planner, on the same scenes and hypotheses. ``--oracle`` uses
ground-truth states (f_enc of the true clouds) instead of DEF's estimate, whose time is then not
measured. The device is whatever JAX runs on (``JAX_PLATFORMS=cpu`` to force the CPU).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from defcorn_agent.agent import AgentConfig, DefCornAgent  # noqa: E402  (before any renderer: loads open_clip)

import defcorn_env  # noqa: E402,F401
import gymnasium as gym  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from defcorn_agent.grounding.ground import GroundingConfig  # noqa: E402
from defcorn_agent.perception import oracle_hypotheses  # noqa: E402

PAPER = {"estimation": 0.349, "grounding": 0.088, "grasp": 0.604, "motion": 2.6}
"""The paper's times (s, one GPU): estimation table, grounding-time table, grasp chart, motion table."""
PAPER_ORION = {"grounding": 0.250, "motion": 154.0}
STAGES = ("estimation", "grounding", "grasp", "motion")


def stage_times(plan) -> dict:
    """The four benchmark stages of a plan's times (placement folded into grasp); None where not run."""
    t = plan.times
    grasp = t.get("grasp", 0.0) + t.get("placement", 0.0) if "grasp" in t else None
    return {"estimation": t.get("estimation"), "grounding": t.get("grounding"), "grasp": grasp,
            "motion": t.get("motion")}


def run(args) -> dict:
    if args.cache_dir:
        from defcorn_agent.demo import enable_compilation_cache

        enable_compilation_cache(Path(args.cache_dir))
    base = AgentConfig(estimator_weights=args.estimator)
    base = replace(base, perception=replace(base.perception, threshold=args.threshold,
                                            num_samples=args.samples or base.perception.num_samples,
                                            refine_steps=args.refine_steps, refine_stride=args.refine_stride,
                                            refine_sets=args.refine_sets))
    variants = {"DEF-oriCORN": base}
    if args.orion:
        variants["DEF-oriON"] = replace(base, checker="orion", grounding=GroundingConfig(method="occ"))
    agents = {name: DefCornAgent(config) for name, config in variants.items()}
    first = next(iter(agents.values()))
    size = first.perception.image_size if not args.oracle else tuple(args.size)
    env = gym.make("defcorn/PickPlace-v0", scene_kind=args.scene, num_views=args.views, height=size[0],
                   width=size[1]).unwrapped
    rows: dict[str, list[dict]] = {name: [] for name in agents}
    for i in range(args.scenes):
        template = args.templates[i % len(args.templates)]
        obs, info = _reset(env, args.seed + i, template)
        hypotheses = (oracle_hypotheses(first.params, first.oricorn_config, info["object_specs"], info["object_poses"])
                      if args.oracle else first.perception(obs["images"], obs["intrinsics"], obs["extrinsics"]))
        for name, agent in agents.items():
            start = time.perf_counter()
            plan = agent.plan(obs, hypotheses)
            times = stage_times(plan)
            if args.oracle:
                times["estimation"] = None
            rows[name].append({"seed": args.seed + i, "command": obs["command"], "ok": plan.ok,
                               "failure": plan.failure, "plan_s": time.perf_counter() - start, **times})
            print(f"{name:12s} scene {i}: " + ", ".join(f"{k} {v:.3f}" for k, v in times.items() if v is not None)
                  + ("" if plan.ok else f"  [{plan.failure[:60]}]"), flush=True)
    env.close()
    device = jax.devices()[0]
    return {"device": f"{device.platform}:{device.device_kind}", "host": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "oracle": args.oracle, "scenes": args.scenes, "scene_kind": args.scene,
            "views": args.views, "image_size": list(size), "config": _config_summary(base),
            "results": {name: summarise(r) for name, r in rows.items()}, "rows": rows,
            "paper": PAPER, "paper_orion": PAPER_ORION}


def _reset(env, seed: int, template: str):
    for attempt in range(20):  # a scene where the template fits
        try:
            return env.reset(seed=seed + 1000 * attempt, options={"template": template})
        except Exception:  # noqa: BLE001  (InfeasibleCommandError: no such command in this scene)
            continue
    raise RuntimeError(f"no scene fits template {template!r} near seed {seed}")


def summarise(rows: list[dict]) -> dict:
    """Median per stage over the scenes after the first (compilation), the first scene's own times."""
    timed = rows[1:] or rows
    out = {"first_scene": {k: rows[0][k] for k in STAGES} if rows else {}, "ok": sum(r["ok"] for r in rows)}
    for k in STAGES:
        vals = [r[k] for r in timed if r[k] is not None]
        out[k] = float(np.median(vals)) if vals else None
    return out


def _config_summary(config: AgentConfig) -> dict:
    return {"diffusion_sets": config.perception.num_samples, "hypotheses": config.perception.hypotheses,
            "refine_steps": config.perception.refine_steps, "refine_stride": config.perception.refine_stride,
            "refine_sets": config.perception.refine_sets, "threshold": config.perception.threshold,
            "grasp_samples": config.grasp.num_samples, "rrt_max_iters": config.motion.max_iters}


def markdown(result: dict) -> str:
    res = result["results"]
    names = list(res)
    head = "| stage | " + " | ".join(f"{n} (median)" for n in names) + " | paper DEF-oriCORN | paper DEF-oriON |"
    lines = [f"Pipeline stage times (s) on {result['device']} ({result['cpu_count']} host cores), "
             f"{result['scenes']} {result['scene_kind']} scenes, {result['views']} views of "
             f"{result['image_size'][0]}x{result['image_size'][1]}, "
             + ("oracle states" if result["oracle"] else "DEF estimates") + "; medians without the first scene "
             "(compilation), whose times follow in brackets.", "", head, "|---" * (len(names) + 3) + "|"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for k in STAGES:
        cells = [f"{fmt(res[n][k])} ({fmt(res[n]['first_scene'].get(k))})" for n in names]
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {PAPER[k]} | {fmt(PAPER_ORION.get(k))} |")
    lines.append("")
    lines.append("Plans that succeeded: " + ", ".join(f"{n} {res[n]['ok']} of {result['scenes']}" for n in names))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene", choices=("table", "shelf"), default="table")
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--templates", nargs="+", default=["fetch", "place_left"])
    parser.add_argument("--oracle", action="store_true", help="ground-truth states (no estimation timed)")
    parser.add_argument("--estimator", type=Path, default=None, help="estimator weights (default assets/estimator)")
    parser.add_argument("--threshold", type=float, default=None, help="estimator slot confidence (default its own)")
    parser.add_argument("--samples", type=int, default=None, help="diffusion sample sets B (default the agent's)")
    parser.add_argument("--refine-steps", type=int, default=0, help="silhouette refinement steps (0: none)")
    parser.add_argument("--refine-stride", type=int, default=4)
    parser.add_argument("--refine-sets", type=int, default=None, help="refine only this many best sets")
    parser.add_argument("--orion", action="store_true", help="also the DEF-oriON baseline (f_occ grounding / checker)")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 112), help="image size with --oracle")
    parser.add_argument("--cache-dir", default=None, help="JAX compilation cache (default: none, so compile is seen)")
    parser.add_argument("--out", type=Path, default=None, help="write OUT.json and OUT.md")
    args = parser.parse_args(argv)
    result = run(args)
    text = markdown(result)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(result, indent=1))
        args.out.with_suffix(".md").write_text(text)
    return result


if __name__ == "__main__":
    main()
