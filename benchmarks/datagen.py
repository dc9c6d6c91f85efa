"""Dataset generation throughput: labelled oriCORN pairs/s and rendered scenes/s, with baselines.

    python benchmarks/datagen.py --minutes 1 --out /tmp/datagen            # this CPU
    python benchmarks/datagen.py --minutes 2 --pair-batch 1024 --workers 14 --out $OUT/datagen   # GPU

Pairs: the jitted batch generator writing real shards (device -> host -> npz) for --minutes,
against the same generator run two pairs at a time (baseline, same run). Scenes: --workers
processes (settle with MuJoCo, render with EGL) writing shards for --minutes, against one
process. Prints a table and writes results.json (with the label balance) under --out.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax

from defcorn_env.datagen.cli import summarise
from defcorn_env.datagen.pairs import default_pair_config, generate_pair_shard, make_pair_batch
from defcorn_env.datagen.pool import build_shape_pool
from defcorn_env.datagen.scenes import SceneGenerator, default_scene_config
from defcorn_env.datagen.storage import Manifest, generate_shards


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def bench_pairs(out: Path, minutes: float, batch: int, baseline_pairs: int, object_chunk: int, query_chunk: int) -> dict:
    pool, pool_s = _timed(lambda: build_shape_pool("train"))
    arrays = pool.arrays()
    config = default_pair_config(batch_size=batch, object_chunk=object_chunk, query_chunk=query_chunk)
    _, compile_s = _timed(lambda: jax.block_until_ready(make_pair_batch(jax.random.PRNGKey(0), arrays, config)))
    shard_size = 4 * batch
    manifest = Manifest("pairs", 0, 10_000, shard_size, {"split": "train", **dataclasses.asdict(config)})
    report = generate_shards(out / "pairs", manifest, lambda i: generate_pair_shard(pool, config, 0, i, shard_size),
                             minutes=minutes, unit="pairs")
    two = default_pair_config(batch_size=2)  # the smallest batch with a near-contact and a random pair
    jax.block_until_ready(make_pair_batch(jax.random.PRNGKey(0), arrays, two))
    _, single_s = _timed(lambda: [jax.block_until_ready(make_pair_batch(jax.random.PRNGKey(i), arrays, two))
                                  for i in range(baseline_pairs // 2)])
    baseline = 2 * (baseline_pairs // 2) / single_s
    return {"pool_shapes": len(pool), "pool_build_s": pool_s, "compile_s": compile_s, "batch": batch,
            "pairs_written": report.written * shard_size, "pairs_per_s": report.items_per_second,
            "baseline_two_at_a_time_pairs_per_s": baseline, "speedup": report.items_per_second / baseline,
            "balance": summarise(out / "pairs")["balance"]}


def bench_scenes(out: Path, minutes: float, workers: int, baseline_scenes: int) -> dict:
    config = default_scene_config()
    shard_size = 2 * workers
    manifest = Manifest("scenes", 0, 10_000, shard_size, dataclasses.asdict(config))
    with SceneGenerator(config, workers) as generator:
        _, warmup_s = _timed(lambda: generator.records(list(range(10**6, 10**6 + workers))))
        report = generate_shards(out / "scenes", manifest, lambda i: generator.shard(0, i, shard_size),
                                 minutes=minutes, unit="scenes")
    with SceneGenerator(config, 1) as single:
        single.records([2 * 10**6])  # first-scene costs (GL context, imports) out of the baseline
        _, single_s = _timed(lambda: single.records(list(range(3 * 10**6, 3 * 10**6 + baseline_scenes))))
    baseline = baseline_scenes / single_s
    return {"workers": workers, "image_size": list(config.image_size), "warmup_s": warmup_s,
            "scenes_written": report.written * shard_size, "scenes_per_s": report.items_per_second,
            "baseline_one_process_scenes_per_s": baseline, "speedup": report.items_per_second / baseline,
            "statistics": summarise(out / "scenes")["statistics"]}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=1.0, help="per dataset kind")
    parser.add_argument("--pair-batch", type=int, default=64)
    parser.add_argument("--object-chunk", type=int, default=32, help="objects labelled at once (GPU: 256)")
    parser.add_argument("--query-chunk", type=int, default=64, help="queries per mesh-test chunk (GPU: 128)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--baseline-pairs", type=int, default=16)
    parser.add_argument("--baseline-scenes", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("out/datagen"))
    parser.add_argument("--skip", choices=("pairs", "scenes"), default=None)
    args = parser.parse_args(argv)
    for kind in ("pairs", "scenes"):
        shutil.rmtree(args.out / kind, ignore_errors=True)  # measure a fresh run, not a resume
    device = jax.devices()[0]
    results = {"device": f"{device.platform}:{device.device_kind}", "cpus": os.cpu_count()}
    args.out.mkdir(parents=True, exist_ok=True)
    save = lambda: (args.out / "results.json").write_text(json.dumps(results, indent=2))  # noqa: E731
    if args.skip != "pairs":
        results["pairs"] = bench_pairs(args.out, args.minutes, args.pair_batch, args.baseline_pairs,
                                       args.object_chunk, args.query_chunk)
        save()
    if args.skip != "scenes":
        results["scenes"] = bench_scenes(args.out, args.minutes, args.workers, args.baseline_scenes)
        save()
    print(f"\ndevice {results['device']}, {results['cpus']} CPUs")
    if "pairs" in results:
        p = results["pairs"]
        print(f"pairs : {p['pairs_per_s']:9.1f} pairs/s (batch {p['batch']}, compile {p['compile_s']:.1f} s) vs "
              f"{p['baseline_two_at_a_time_pairs_per_s']:.1f} two at a time: {p['speedup']:.1f}x; "
              f"balance {json.dumps({k: round(v, 3) for k, v in p['balance'].items()})}")
    if "scenes" in results:
        s = results["scenes"]
        print(f"scenes: {s['scenes_per_s']:9.2f} scenes/s ({s['workers']} workers, {s['image_size']}) vs "
              f"{s['baseline_one_process_scenes_per_s']:.2f} in one process: {s['speedup']:.1f}x")
    return results


if __name__ == "__main__":
    main()
