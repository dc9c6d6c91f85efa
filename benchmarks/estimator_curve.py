"""DEF learning curves on the CPU: how fast each loss recipe brings the matched centre error down.

    MUJOCO_GL=egl nice -n 19 python benchmarks/estimator_curve.py --minutes 3 --eval-every 25 --train-scenes 192 \\
        --test-scenes 32 --cache /tmp/estimator_curve_data --out benchmarks/results/cpu_2026-12-21/estimator_curve.json
    python benchmarks/estimator_curve.py --retable that.json --thresholds 17 16 15   # the table at other thresholds
    MUJOCO_GL=egl python benchmarks/estimator_curve.py --smoke   # for the test: ~40-50 s on the shared 2-core CPU

Every recipe trains the same small DEF (``small_config`` at --image-size, N = --objects-max + 1
slots) from the same initial parameters, on the same in-memory TRAIN scenes in the same batch
order, for the same step budget (--steps, or --minutes of training time per recipe), in this one
process. Scenes are generated here (``SceneGenerator``, 1 to --objects-max objects) unless --data /
--test-data name ``defcorn-datagen scenes`` folders; targets are f_enc (--oricorn-weights, default
the shipped oriCORN) of the true clouds, encoded once. Every --eval-every steps the estimator runs
its full inference (``diffusion.sample``: --samples 1 set, the config's DDIM steps, a fixed key) on
the held-out TEST-split scenes; each true object is matched (Hungarian, on centre distance) to one
of the N slots, kept or not, and the table reports the mean matched centre error, the squared
Chamfer of the matched slots' p (cm²), and how many slots the confidence keeps per scene.

Per recipe: the steps (and training seconds, compile and evaluations excluded) at which the centre
error first falls to each of --thresholds, the final numbers, and steps-to-threshold as a ratio
of the first recipe's ("current"). Writes the JSON (--out) and a markdown table next to it (.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment

RECIPES = {  # name -> (EstimatorTrainConfig overrides, batch multiple of --batch-size)
    "current": ({}, 1),
    "huber1cm": ({"distance_form": "huber", "huber_delta": 0.01}, 1),
    "l1": ({"distance_form": "l1"}, 1),
    "huber1cm_z0.1": ({"distance_form": "huber", "huber_delta": 0.01, "loss_weights": (90.0, 200.0, 0.1)}, 1),
    "squared_x2batch": ({}, 2),
    "huber2cm": ({"distance_form": "huber", "huber_delta": 0.02}, 1),
}
DEFAULT_RECIPES = ("current", "huber1cm", "l1", "huber1cm_z0.1")
RECORD_KEYS = ("rgb", "masks", "intrinsics", "extrinsics", "view_mask", "points", "centroid", "rep_points",
               "object_mask")


def machine() -> dict:
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": model, "cores": os.cpu_count(), "jax": jax.__version__, "device": str(jax.devices()[0]),
            "load_average_at_start": load}


# ------------------------------------------------------------------------------------------- data
def generate(split: str, count: int, seed: int, image_size, objects_max: int, points: int) -> dict:
    from defcorn_env.datagen.scenes import SceneDataConfig, SceneGenerator, shard_seeds, stack_records

    config = SceneDataConfig(image_size=image_size, objects=(1, objects_max), max_objects=objects_max, split=split,
                             num_surface_points=points)
    with SceneGenerator(config, workers=1) as generator:
        records = generator.records(shard_seeds(seed, 0, count))
    return {k: v for k, v in stack_records(records).items() if k in RECORD_KEYS}


def load_folder(folder: Path, count: int | None) -> dict:
    from defcorn_env.datagen import ShardLoader

    loader = ShardLoader(folder, 1, keys=RECORD_KEYS, shuffle=False, repeat=False, device_put=False)
    rows = []
    for i, batch in enumerate(loader):
        if count is not None and i >= count:
            break
        rows.append(batch)
    return {k: np.concatenate([r[k] for r in rows]) for k in RECORD_KEYS}


def scenes(args, split: str, folder: Path | None, count: int, seed: int) -> tuple[dict, float]:
    start = time.perf_counter()
    if folder is not None:
        return load_folder(folder, count), time.perf_counter() - start
    name = f"{split}_{count}_{seed}_{args.image_size[0]}x{args.image_size[1]}_{args.objects_max}_{args.points}.npz"
    cached = args.cache / name if args.cache else None
    if cached is not None and cached.exists():
        with np.load(cached) as f:
            return dict(f), time.perf_counter() - start
    data = generate(split, count, seed, args.image_size, args.objects_max, args.points)
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cached, **data)
    return data, time.perf_counter() - start


def encode(records: dict, oricorn_params, oricorn_config, chunk: int = 16) -> dict:
    """Training arrays (``data.training_batch``) of all records, on the host; encoded ``chunk`` at a time."""
    from defcorn_agent.estimator.data import training_batch

    parts = []
    for i in range(0, len(records["rgb"]), chunk):
        part = training_batch({k: v[i:i + chunk] for k, v in records.items()}, oricorn_params, oricorn_config)
        parts.append(jax.device_get(part))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ------------------------------------------------------------------------------------- evaluation
def make_evaluator(config, test: dict, seed: int, num_samples: int):
    """evaluate(params) -> numbers on the test scenes (module docstring)."""
    from defcorn_agent.estimator.diffusion import sample
    from defcorn_agent.estimator.losses import chamfer

    def one(params, key, rgb, intrinsics, extrinsics, view_mask):
        est = sample(params, key, rgb, intrinsics, extrinsics, view_mask, config, num_samples=num_samples)
        best = jnp.argmax(jnp.sum(est.confidence * est.keep, 1) / jnp.maximum(jnp.sum(est.keep, 1), 1))
        return jax.tree.map(lambda x: x[best], est)

    run = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0)))
    cd = jax.jit(jax.vmap(chamfer))
    n = len(test["rgb"])
    keys = jax.random.split(jax.random.PRNGKey(seed + 12345), n)
    inputs = tuple(jnp.asarray(test[k]) for k in ("rgb", "intrinsics", "extrinsics", "view_mask"))
    true_c, true_p, mask = test["centroid"], test["rep_points"], test["object_mask"]

    def evaluate(params) -> dict:
        est = jax.device_get(run(params, keys, *inputs))
        errors, pairs_p, pairs_q, kept_diff, kept_exact = [], [], [], [], 0
        for i in range(n):
            valid = np.flatnonzero(mask[i])
            cost = np.linalg.norm(true_c[i][valid][:, None] - est.states.c[i][None], axis=-1)
            rows, cols = linear_sum_assignment(cost)
            errors += cost[rows, cols].tolist()
            pairs_p.append(est.states.p[i][cols])
            pairs_q.append(true_p[i][valid][rows])
            kept = int(est.keep[i].sum())
            kept_diff.append(kept - len(valid))
            kept_exact += kept == len(valid)
        chamfers = np.asarray(cd(jnp.asarray(np.concatenate(pairs_p)), jnp.asarray(np.concatenate(pairs_q))))
        errors = np.asarray(errors)
        return {"centre_error_cm": 100 * float(errors.mean()), "centre_error_median_cm": 100 * float(np.median(errors)),
                "within_2cm": float((errors <= 0.02).mean()), "chamfer_cm2": 1e4 * float(chamfers.mean()),
                "kept_minus_true": float(np.mean(kept_diff)), "kept_exact": kept_exact / n}

    return evaluate


# --------------------------------------------------------------------------------------- training
def train_recipe(name: str, args, config, train_data: dict, evaluate) -> dict:
    from defcorn_agent.estimator import model
    from defcorn_agent.estimator.losses import create_train_state
    from defcorn_agent.estimator.train import EstimatorTrainConfig, build_train_step

    overrides, batch_multiple = RECIPES[name]
    batch_size = args.batch_size * batch_multiple
    train = EstimatorTrainConfig(batch_size=batch_size, seed=args.seed, learning_rate=args.learning_rate,
                                 **overrides)
    step_fn = build_train_step(config, train)
    state = create_train_state(model.init_params(jax.random.PRNGKey(args.seed), config), train.learning_rate)
    order = np.random.default_rng(args.seed)  # the same batch order for every recipe of one batch size
    num = len(train_data["rgb"])
    key = jax.random.PRNGKey(args.seed + 1)
    curve, train_s, compile_s, step = [], 0.0, 0.0, 0
    start_eval = evaluate(state.params)
    curve.append({"step": 0, "seconds": 0.0, **start_eval})
    while True:
        if args.steps is not None and step >= args.steps:
            break
        if args.minutes is not None and train_s >= 60 * args.minutes:
            break
        idx = order.choice(num, batch_size, replace=False)
        batch = {k: jnp.asarray(v[idx]) for k, v in train_data.items()}
        t0 = time.perf_counter()
        state, metrics = step_fn(state, batch, jax.random.fold_in(key, step))
        jax.block_until_ready(metrics)
        elapsed = time.perf_counter() - t0
        if step == 0:
            compile_s = elapsed
        else:
            train_s += elapsed
        step += 1
        if step % args.eval_every == 0:
            row = {"step": step, "seconds": train_s, "loss": float(metrics["loss"]),
                   "train_centre_error_cm": 100 * float(np.mean(metrics["centre_error"])), **evaluate(state.params)}
            curve.append(row)
            if args.progress:
                print(f"  {name:>16} step {step:5d} {train_s:6.0f}s  loss {row['loss']:8.3f}  train c "
                      f"{row['train_centre_error_cm']:5.2f} cm  test c {row['centre_error_cm']:5.2f} cm  "
                      f"CD {row['chamfer_cm2']:6.2f} cm²  kept-true {row['kept_minus_true']:+.2f}", flush=True)
    if curve[-1]["step"] != step:
        curve.append({"step": step, "seconds": train_s, "loss": float(metrics["loss"]),
                      "train_centre_error_cm": 100 * float(np.mean(metrics["centre_error"])), **evaluate(state.params)})
    reached = reached_at(curve, args.thresholds)
    last = curve[-1]
    tail = curve[-3:]  # the mean of the last three evaluations: less noisy than the last one alone
    return {"recipe": name, "train_config": {k: v for k, v in dataclasses.asdict(train).items()
                                             if k in ("batch_size", "distance_form", "huber_delta", "loss_weights",
                                                      "learning_rate")},
            "steps": step, "train_seconds": train_s, "compile_seconds": compile_s,
            "seconds_per_step": train_s / max(step - 1, 1), "reached": reached,
            "final": {k: last[k] for k in ("centre_error_cm", "centre_error_median_cm", "within_2cm", "chamfer_cm2",
                                           "kept_minus_true", "kept_exact")},
            "final_mean_last3": {k: float(np.mean([r[k] for r in tail])) for k in ("centre_error_cm", "chamfer_cm2")},
            "curve": curve}


def reached_at(curve: list[dict], thresholds) -> dict:
    """{"8cm": {"step", "seconds"} of the first evaluation at or below 8 cm, or None; ...}."""
    reached = {}
    for th in thresholds:
        hit = next((r for r in curve if r["centre_error_cm"] <= th), None)
        reached[f"{th:g}cm"] = None if hit is None else {"step": hit["step"], "seconds": hit["seconds"]}
    return reached


def ratio_vs(base: dict, row: dict, key: str):
    b, r = base["reached"][key], row["reached"][key]
    if b is None or r is None or b["step"] == 0:
        return None
    return r["step"] / b["step"]


def markdown(result: dict) -> str:
    keys = [f"{th:g}cm" for th in result["args"]["thresholds"]]
    base = result["recipes"][0]
    lines = [f"| recipe | batch | {' | '.join(f'steps (s) to {k}' for k in keys)} | "
             f"{' | '.join(f'ratio {k}' for k in keys)} | final c err (cm) | mean last 3 (cm) | "
             "median (cm) | within 2 cm | CD (cm²) | kept − true | s/step |",
             "|" + "---|" * (7 + 2 * len(keys) + 2)]
    for row in result["recipes"]:
        reach = [("—" if row["reached"][k] is None else f"{row['reached'][k]['step']} ({row['reached'][k]['seconds']:.0f})")
                 for k in keys]
        ratios = [("—" if ratio_vs(base, row, k) is None else f"{ratio_vs(base, row, k):.2f}") for k in keys]
        f = row["final"]
        lines.append(f"| {row['recipe']} | {row['train_config']['batch_size']} | {' | '.join(reach)} | "
                     f"{' | '.join(ratios)} | {f['centre_error_cm']:.2f} | "
                     f"{row['final_mean_last3']['centre_error_cm']:.2f} | {f['centre_error_median_cm']:.2f} | "
                     f"{f['within_2cm']:.2f} | {f['chamfer_cm2']:.2f} | {f['kept_minus_true']:+.2f} | "
                     f"{row['seconds_per_step']:.2f} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- main
def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--recipes", nargs="+", default=list(DEFAULT_RECIPES), choices=list(RECIPES))
    p.add_argument("--steps", type=int, default=None, help="steps per recipe (default 400 unless --minutes)")
    p.add_argument("--minutes", type=float, default=None, help="training minutes per recipe (evaluations excluded)")
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--learning-rate", type=float, default=4e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-scenes", type=int, default=256)
    p.add_argument("--test-scenes", type=int, default=48)
    p.add_argument("--data", type=Path, default=None, help="a defcorn-datagen scenes folder (train split)")
    p.add_argument("--test-data", type=Path, default=None, help="a defcorn-datagen scenes folder (--split test)")
    p.add_argument("--cache", type=Path, default=None, help="keep the generated scenes here (npz) for the next run")
    p.add_argument("--image-size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(32, 56))
    p.add_argument("--objects-max", type=int, default=3)
    p.add_argument("--points", type=int, default=512, help="surface points per object (targets' f_enc input)")
    p.add_argument("--samples", type=int, default=1, help="sample sets at evaluation (the most confident is scored)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[8.0, 5.0, 3.0], help="centre errors, cm")
    p.add_argument("--oricorn-weights", type=Path, default=None)
    p.add_argument("--smoke", action="store_true", help="tiny everything (< 60 s): for the test")
    p.add_argument("--out", type=Path, default=None, help="JSON here, the markdown table beside it (.md)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--retable", type=Path, default=None,
                   help="train nothing: print the table of this result JSON at --thresholds")
    args = p.parse_args(argv)
    if args.smoke:
        args.steps, args.eval_every, args.batch_size = 4, 2, 2
        args.train_scenes, args.test_scenes, args.image_size, args.objects_max, args.points = 4, 2, (16, 28), 2, 128
        args.recipes = args.recipes if argv and "--recipes" in argv else ["current", "huber1cm"]
    if args.steps is None and args.minutes is None:
        args.steps = 400
    return args


def main(argv=None) -> dict:
    from defcorn_agent.estimator.config import small_config
    from defcorn_agent.oricorn.weights import load_weights

    args = parse(argv)
    if args.retable is not None:
        result = json.loads(args.retable.read_text())
        result["args"]["thresholds"] = args.thresholds
        for row in result["recipes"]:
            row["reached"] = reached_at(row["curve"], args.thresholds)
        print(markdown(result))
        return result
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_average_at_start']}, jax {info['jax']}",
          flush=True)
    wall = time.perf_counter()
    if args.smoke:  # random small oriCORN weights: fast to encode; the targets' values do not matter here
        from defcorn_agent.oricorn import config as oricorn_configs
        from defcorn_agent.oricorn.model import Oricorn

        oricorn_config = oricorn_configs.small_config()
        pts = jax.random.normal(jax.random.PRNGKey(0), (args.points, 3)) * 0.1
        init = jax.jit(lambda k: Oricorn(oricorn_config).init(k, pts, jnp.zeros(3), pts[:oricorn_config.num_rep_points],
                                                               method="encode"))  # f_enc alone: compiles faster
        oricorn_params, oricorn_sha = init(jax.random.PRNGKey(0))["params"], "random small f_enc (smoke)"
    else:
        oricorn_params, oricorn_config, meta = load_weights(args.oricorn_weights)
        oricorn_sha = meta["sha256"]
    train_records, train_gen_s = scenes(args, "train", args.data, args.train_scenes, args.seed)
    test_records, test_gen_s = scenes(args, "test", args.test_data, args.test_scenes, args.seed + 1)
    t0 = time.perf_counter()
    train_data = encode(train_records, oricorn_params, oricorn_config)
    encode_s = time.perf_counter() - t0
    print(f"data: {len(train_records['rgb'])} train scenes ({train_gen_s:.0f} s), {len(test_records['rgb'])} test "
          f"scenes ({test_gen_s:.0f} s), targets encoded in {encode_s:.0f} s", flush=True)
    objects_max = int(train_records["object_mask"].shape[1])
    tiny = dict(unet_widths=(8, 16), num_blocks=1, head_depth=1) if args.smoke else {}  # compiles faster
    config = small_config(oricorn_config, image_size=tuple(train_records["rgb"].shape[2:4]),
                          num_slots=objects_max + 1, **tiny)
    z = train_data["target_z"][train_data["target_mask"]]
    evaluate = make_evaluator(config, test_records, args.seed, args.samples)
    rows = []
    result = {"machine": info, "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "estimator_config": dataclasses.asdict(config), "oricorn_sha256": oricorn_sha,
              "target_z_std": float(z.std()) if z.size else None, "recipes": rows}
    for name in args.recipes:
        print(f"recipe {name}", flush=True)
        rows.append(train_recipe(name, args, config, train_data, evaluate))
        result["wall_seconds"] = time.perf_counter() - wall
        if args.out:  # after each recipe: a cut-off run keeps what it finished
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=1))
    table = markdown(result)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        args.out.with_suffix(".md").write_text(table + "\n")
    return result


if __name__ == "__main__":
    main()
