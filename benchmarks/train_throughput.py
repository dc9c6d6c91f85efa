"""Training throughput: oriCORN pre-training pairs/s and DEF estimator scenes/s, data parallel over the local devices.

    python benchmarks/train_throughput.py --model small --seconds 5 --out /tmp/train_throughput.json   # this CPU
    python benchmarks/train_throughput.py --seconds 60 --object-chunk 256 --out $OUT/train_throughput.json   # GPU(s)

Both use the pieces of ``defcorn-train`` (``defcorn_agent.parallel.DataParallel`` over the first
--devices local devices, the replicated train state, the batch split over the mesh). The batch sizes
are per device (global = per device x devices). Each model is compiled and warmed up (2 steps, not
counted), then trained for --seconds, one step in flight (the host waits for step i - 1 before it
dispatches step i + 1). Counted as a row:

- oriCORN "online": a fresh pair batch generated on the device every step, as ``defcorn-train
  oricorn`` trains; "step only": the train step on one fixed batch (the ceiling without generation).
- estimator "loader": batches streamed from a scene folder with their targets encoded by oriCORN
  each step, as ``defcorn-train estimator`` trains (the folder is generated first unless
  --scene-data names one); "step only": the train step on one fixed batch.

Writes the JSON (--out) and prints it.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax

from defcorn_agent.parallel import DataParallel

SIZES = {  # per-device batches and scene images of each --model
    "small": {"oricorn_batch": 8, "estimator_batch": 2, "image_size": "16x28", "shapes_per_category": 2},
    "default": {"oricorn_batch": 256, "estimator_batch": 16, "image_size": "64x112", "shapes_per_category": None},
}


def measure(step: Callable, state, batches: Iterator, seconds: float, samples_per_step: int) -> tuple[dict, object]:
    """Warm up 2 steps (compile included, not counted), then step for ``seconds``; returns (row, state)."""
    start = time.perf_counter()
    for _ in range(2):
        state, metrics = step(state, next(batches))
        jax.block_until_ready(metrics)
    warmup_s, steps = time.perf_counter() - start, 0
    start = time.perf_counter()
    previous = metrics
    while time.perf_counter() - start < seconds:
        state, metrics = step(state, next(batches))
        jax.block_until_ready(previous)
        previous, steps = metrics, steps + 1
    jax.block_until_ready((state, metrics))
    elapsed = time.perf_counter() - start
    return {"compile_and_warmup_s": warmup_s, "steps": steps, "seconds": elapsed,
            "samples_per_s": steps * samples_per_step / elapsed}, state


def _repeat(batch) -> Iterator:
    while True:
        yield batch


def bench_oricorn(dp: DataParallel, args, sizes: dict) -> dict:
    from defcorn_agent.oricorn import config as model_configs
    from defcorn_agent.oricorn.losses import create_train_state, train_step
    from defcorn_agent.oricorn.pretrain import PretrainConfig, online_batches

    global_batch = args.oricorn_batch or sizes["oricorn_batch"] * dp.num_devices
    model_config = model_configs.small_config() if args.model == "small" else model_configs.default_config()
    chunks = (("object_chunk", args.object_chunk), ("query_chunk", 128)) if args.object_chunk else ()
    config = PretrainConfig(batch_size=global_batch, shapes_per_category=sizes["shapes_per_category"],
                            pair_overrides=chunks)
    step = dp.jit_replicated(train_step)
    state = dp.replicate(create_train_state(jax.random.PRNGKey(0), model_config))
    batches = online_batches(config, 0, dp=dp)
    online, state = measure(step, state, batches, args.seconds, global_batch)
    fixed, _ = measure(step, state, _repeat(next(batches)), args.seconds, global_batch)
    return {"global_batch": global_batch, "pairs_per_s": online["samples_per_s"],
            "step_only_pairs_per_s": fixed["samples_per_s"], "online": online, "step_only": fixed,
            "pair_overrides": dict(chunks), "parameters": _count(state.params)}


def bench_estimator(dp: DataParallel, args, sizes: dict, scratch: Path) -> dict:
    from defcorn_agent.checkpoint import save
    from defcorn_agent.estimator import config as estimator_configs
    from defcorn_agent.estimator import model
    from defcorn_agent.estimator.data import estimator_batches
    from defcorn_agent.estimator.losses import create_train_state
    from defcorn_agent.estimator.train import EstimatorTrainConfig, build_train_step
    from defcorn_agent.oricorn import config as oricorn_configs
    from defcorn_agent.oricorn.model import init_params
    from defcorn_agent.oricorn.weights import load_weights
    from defcorn_env.datagen import cli as datagen

    global_batch = args.estimator_batch or sizes["estimator_batch"] * dp.num_devices
    if args.model == "small":  # random small oriCORN weights: the targets' values do not matter for timing
        small = oricorn_configs.small_config()
        weights = save(scratch / "oricorn", init_params(jax.random.PRNGKey(0), small),
                       {"model": dataclasses.asdict(small)}, step=0)
    else:
        weights = args.oricorn_weights
    oricorn_params, oricorn_config, _ = load_weights(weights)
    data = args.scene_data
    if data is None:
        data, start = scratch / "scenes", time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):  # its summary is not this benchmark's output
            datagen.main(["scenes", "--out", str(data), "--shards", "1", "--shard-size", str(2 * global_batch),
                          "--image-size", args.image_size or sizes["image_size"], "--workers", str(args.workers),
                          "--no-progress"])
        scene_s = time.perf_counter() - start
    make = estimator_configs.small_config if args.model == "small" else estimator_configs.default_config
    size = tuple(int(v) for v in (args.image_size or sizes["image_size"]).split("x"))
    config = make(oricorn_config, variant=args.variant, image_size=size)
    train = EstimatorTrainConfig(batch_size=global_batch)
    base_step = build_train_step(config, train)
    key = dp.replicate(jax.random.PRNGKey(1))
    step = dp.jit_replicated(lambda state, batch: base_step(state, batch, key))
    state = dp.replicate(create_train_state(model.init_params(jax.random.PRNGKey(0), config), train.learning_rate))
    batches = estimator_batches(data, dp.local_batch_size(global_batch), dp.replicate(oricorn_params), oricorn_config,
                                dp=dp)
    loader, state = measure(step, state, batches, args.seconds, global_batch)
    fixed, _ = measure(step, state, _repeat(next(batches)), args.seconds, global_batch)
    return {"global_batch": global_batch, "variant": args.variant, "image_size": list(size),
            "scenes_per_s": loader["samples_per_s"], "step_only_scenes_per_s": fixed["samples_per_s"],
            "loader": loader, "step_only": fixed, "parameters": _count(state.params),
            **({"scene_generation_s": scene_s} if args.scene_data is None else {})}


def _count(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=tuple(SIZES), default="default")
    parser.add_argument("--seconds", type=float, default=30.0, help="timed training per row, after compilation")
    parser.add_argument("--devices", type=int, default=None, help="use the first N local devices (default: all)")
    parser.add_argument("--only", choices=("oricorn", "estimator"), default=None)
    parser.add_argument("--oricorn-batch", type=int, default=None, help="global pair batch (default: per device x N)")
    parser.add_argument("--estimator-batch", type=int, default=None, help="global scene batch (default: per device x N)")
    parser.add_argument("--object-chunk", type=int, default=None, help="pairs: objects labelled at once (GPU: 256)")
    parser.add_argument("--variant", choices=("def", "detr3d", "nondm"), default="def")
    parser.add_argument("--oricorn-weights", type=Path, default=None, help="--model default: targets' encoder")
    parser.add_argument("--scene-data", type=Path, default=None, help="a scenes folder (default: generate 2 batches)")
    parser.add_argument("--image-size", default=None, help="HxW of generated scenes (small: 16x28, default: 64x112)")
    parser.add_argument("--workers", type=int, default=2, help="scene-generating processes")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    devices = jax.local_devices()[:args.devices] if args.devices else jax.local_devices()
    dp, sizes = DataParallel.create(devices), SIZES[args.model]
    result = {"device": devices[0].device_kind, "platform": devices[0].platform, "num_devices": len(devices),
              "model": args.model, "seconds_per_row": args.seconds, "jax": jax.__version__}
    with tempfile.TemporaryDirectory() as scratch:
        if args.only in (None, "oricorn"):
            result["oricorn"] = bench_oricorn(dp, args, sizes)
        if args.only in (None, "estimator"):
            result["estimator"] = bench_estimator(dp, args, sizes, Path(scratch))
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return result


if __name__ == "__main__":
    main()
