"""`defcorn-datagen`: generate the oriCORN pair set or the estimator's scene set into sharded folders.

    defcorn-datagen pairs  --out data/pairs  --shards 64 --shard-size 4096 [--minutes 10]
    defcorn-datagen scenes --out data/scenes --shards 16 --shard-size 64 --workers 8
    defcorn-datagen report data/pairs

Every run resumes: shards already in --out are kept, the missing ones are written. Several processes
or hosts share the work with --rank R --world-size W (one command per rank, the same folder):
rank R writes shards R, R + W, ..., and each shard is the same whatever the world size.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from defcorn_env.datagen.storage import (
    GenerationReport, Manifest, generate_shards, load_manifest, rank_shards, read_shard, shard_complete, shard_path,
)


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 64x112, got {text!r}") from None
    if h < 8 or w < 8:
        raise argparse.ArgumentTypeError(f"image size must be at least 8x8, got {text!r}")
    return h, w


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="defcorn-datagen", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, shard_size in (("pairs", 4096), ("scenes", 64)):
        p = sub.add_parser(name, help=f"generate the {name} dataset")
        p.add_argument("--out", type=Path, required=True, help="dataset folder (created, or resumed)")
        p.add_argument("--shards", type=_positive, required=True, help="number of shards in the dataset")
        p.add_argument("--shard-size", type=_positive, default=shard_size, help="items per shard")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--split", choices=("train", "test"), default="train", help="object library split")
        p.add_argument("--minutes", type=float, default=None, help="stop after the shard in which this runs out")
        p.add_argument("--rank", type=int, default=0, help="this process's rank: writes shards rank, rank + W, ...")
        p.add_argument("--world-size", type=_positive, default=1, help="W, the number of generator processes")
        p.add_argument("--no-progress", action="store_true")
    pairs = sub.choices["pairs"]
    pairs.add_argument("--batch-size", type=_positive, default=None, help="pairs per jitted batch")
    pairs.add_argument("--object-chunk", type=_positive, default=None,
                       help="objects labelled at once (GPU: 256; memory ~ chunk * 17 MB)")
    pairs.add_argument("--shapes-per-category", type=_positive, default=None,
                       help="use only this many library shapes per category (small runs)")
    scenes = sub.choices["scenes"]
    scenes.add_argument("--image-size", type=_image_size, default=None, help="HxW, default 64x112")
    scenes.add_argument("--hand-camera", action="store_true", help="also render the Panda's hand camera")
    scenes.add_argument("--workers", type=_positive, default=1, help="scene-generating processes")
    report = sub.add_parser("report", help="summarise a dataset folder")
    report.add_argument("folder", type=Path)
    return parser


def _pair_job(args) -> tuple[Manifest, object, object]:
    from defcorn_env.datagen.pairs import default_pair_config, generate_pair_shard
    from defcorn_env.datagen.pool import build_shape_pool

    config = default_pair_config()
    if args.batch_size:
        config = dataclasses.replace(config, batch_size=args.batch_size)
    if args.object_chunk:
        config = dataclasses.replace(config, object_chunk=args.object_chunk, query_chunk=128)
    if args.shard_size % config.batch_size:
        raise SystemExit(f"--shard-size {args.shard_size} must be a multiple of the batch size {config.batch_size}")
    manifest = Manifest("pairs", args.seed, args.shards, args.shard_size,
                        {"split": args.split, "shapes_per_category": args.shapes_per_category,
                         **dataclasses.asdict(config)})
    pool = build_shape_pool(split=args.split, max_library_shapes_per_category=args.shapes_per_category)
    return manifest, lambda i: generate_pair_shard(pool, config, args.seed, i, args.shard_size), None


def _scene_job(args) -> tuple[Manifest, object, object]:
    from defcorn_env.datagen.scenes import SceneGenerator, default_scene_config

    config = dataclasses.replace(default_scene_config(), split=args.split, hand_camera=args.hand_camera,
                                 **({"image_size": args.image_size} if args.image_size else {}))
    manifest = Manifest("scenes", args.seed, args.shards, args.shard_size, dataclasses.asdict(config))
    generator = SceneGenerator(config, workers=args.workers)
    return manifest, lambda i: generator.shard(args.seed, i, args.shard_size), generator.close


def summarise(folder: Path) -> dict:
    """Counts and label balance over the complete shards of a dataset folder."""
    manifest = load_manifest(folder)
    done = [i for i in range(manifest.num_shards) if shard_complete(shard_path(folder, i))]
    summary = {"kind": manifest.kind, "shards_complete": len(done), "shards_total": manifest.num_shards,
               "items": len(done) * manifest.shard_size}
    if manifest.kind == "pairs" and done:
        from defcorn_env.datagen.pairs import BALANCE_KEYS, label_balance

        shards = [read_shard(shard_path(folder, i), BALANCE_KEYS) for i in done]
        summary["balance"] = label_balance({k: np.concatenate([s[k] for s in shards]) for k in BALANCE_KEYS})
    if manifest.kind == "scenes" and done:
        from defcorn_env.datagen.scenes import scene_statistics

        summary["statistics"] = scene_statistics([read_shard(shard_path(folder, i)) for i in done])
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "report":
        print(json.dumps(summarise(args.folder), indent=2))
        return 0
    if not 0 <= args.rank < args.world_size:
        parser.error(f"--rank must be in [0, --world-size), got {args.rank} of {args.world_size}")
    manifest, make_shard, close = (_pair_job if args.command == "pairs" else _scene_job)(args)
    try:
        report: GenerationReport = generate_shards(
            args.out, manifest, make_shard, minutes=args.minutes, unit=args.command, progress=not args.no_progress,
            shards=rank_shards(range(args.shards), args.rank, args.world_size))
    finally:
        if close is not None:
            close()
    summary = {**summarise(args.out), "this_run": dataclasses.asdict(report)}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
