"""`defcorn-datagen`: generate the oriCORN pair set or the estimator's scene set into sharded folders.

The parser's texts are ``DESCRIPTION`` and ``_DESCRIPTIONS`` (with examples); arguments are checked while
parsing, and mistakes found after it (a shard size that is no multiple of the batch, a folder holding
another dataset: ``DefcornEnvError``) exit with status 2 and one line ``defcorn-datagen ...: error: ...``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import NoReturn

import numpy as np

from defcorn_env.datagen.storage import (
    GenerationReport, Manifest, generate_shards, load_manifest, rank_shards, read_shard, shard_complete, shard_path,
)
from defcorn_env.errors import DefcornEnvError


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 64x112, got {text!r}") from None
    if h < 8 or w < 8:
        raise argparse.ArgumentTypeError(f"image size must be at least 8x8, got {text!r}")
    return h, w


def _integer(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be >= {least}, got {value}")
    return value


def _positive(text: str) -> int:
    return _integer(text, 1)


def _non_negative(text: str) -> int:
    return _integer(text, 0)


def _minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


DESCRIPTION = """\
Generate the training and test data of the agent's learned components into sharded dataset folders:
object pairs with occupancy, ray, collision and plane labels (oriCORN: defcorn-train oricorn --data) or
rendered scenes with their cameras, masks and object states (the DEF estimator, the segmentation net,
defcorn-eval estimation / segmentation). Every run resumes: shards already in --out are kept, the
missing ones are written. Several processes or hosts share the work with --rank R --world-size W (one
command per rank, the same folder): rank R writes shards R, R + W, ..., and each shard is the same
whatever the world size.

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-datagen scenes --out data/scenes_test --split test --shards 1 --shard-size 16
  defcorn-datagen pairs --out data/pairs --shards 2 --minutes 10
  defcorn-datagen report data/pairs

Run "defcorn-datagen COMMAND --help" for the options of each command.
"""

_DESCRIPTIONS = {
    "pairs": """\
Generate oriCORN's training pairs: two library objects in random poses per item, with occupancy, ray,
collision and plane labels, in jitted batches of --batch-size (--shard-size must be a multiple of it).

examples (on a fresh clone, in order):
  defcorn-datagen pairs --out data/pairs --shards 2 --minutes 10
  defcorn-datagen pairs --out data/pairs_small --shards 2 --shard-size 64 --shapes-per-category 2
  defcorn-datagen pairs --out data/pairs_shared --shards 4 --rank 0 --world-size 2
  defcorn-datagen pairs --out data/pairs_shared --shards 4 --rank 1 --world-size 2
""",
    "scenes": """\
Generate rendered scenes of library objects on the table or shelf: the fixed cameras' images, masks and
parameters and the objects' states, for the DEF estimator and the segmentation net (--split test: the
held-out shapes that defcorn-eval estimation / segmentation score on).

examples (on a fresh clone):
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-datagen scenes --out data/scenes_test --split test --shards 1 --shard-size 16
  defcorn-datagen scenes --out data/scenes_big --shards 16 --image-size 96x168 --workers 2
""",
    "report": """\
Summarise a dataset folder: complete shards and items, and the label balance (pairs) or the scene
statistics (scenes) over them.

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-datagen report data/scenes
""",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="defcorn-datagen", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands (each has its own --help)", help="one of:")
    for name, shard_size in (("pairs", 4096), ("scenes", 64)):
        p = sub.add_parser(name, help=f"generate the {name} dataset", description=_DESCRIPTIONS[name],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--out", type=Path, required=True, help="dataset folder (created, or resumed)")
        p.add_argument("--shards", type=_positive, required=True, help="number of shards in the dataset")
        p.add_argument("--shard-size", type=_positive, default=shard_size, help=f"items per shard (default: {shard_size})")
        p.add_argument("--seed", type=_non_negative, default=0, help="seed of the dataset (shard i: its own stream)")
        p.add_argument("--split", choices=("train", "test"), default="train", help="object library split")
        p.add_argument("--minutes", type=_minutes, default=None,
                       help="stop after the shard in which this runs out (0: one shard)")
        p.add_argument("--rank", type=_non_negative, default=0,
                       help="this process's rank, 0 .. W - 1: writes shards rank, rank + W, ...")
        p.add_argument("--world-size", type=_positive, default=1, help="W, the number of generator processes")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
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
    report = sub.add_parser("report", help="summarise a dataset folder", description=_DESCRIPTIONS["report"],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    report.add_argument("folder", type=Path, help="a folder written by defcorn-datagen pairs or scenes")
    return parser


def _pair_config(args):
    """The PairConfig of ``args``; an error message if --shard-size does not fit its batch size."""
    from defcorn_env.datagen.pairs import default_pair_config

    config = default_pair_config()
    if args.batch_size:
        config = dataclasses.replace(config, batch_size=args.batch_size)
    if args.object_chunk:
        config = dataclasses.replace(config, object_chunk=args.object_chunk, query_chunk=128)
    if args.shard_size % config.batch_size:
        return config, f"--shard-size {args.shard_size} must be a multiple of the batch size {config.batch_size}"
    return config, None


def _pair_job(args) -> tuple[Manifest, object, object]:
    from defcorn_env.datagen.pairs import generate_pair_shard
    from defcorn_env.datagen.pool import build_shape_pool

    config, problem = _pair_config(args)
    if problem:
        raise SystemExit(problem)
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


def _fail(prog: str, message: str) -> NoReturn:
    """argparse's one-line error for a mistake found after parsing: ``prog: error: message``, exit status 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"{parser.prog} {args.command}"
    try:
        return _main(args, prog)
    except DefcornEnvError as exc:  # bad input (e.g. a folder of another dataset); anything else is a bug
        _fail(prog, str(exc))


def _main(args, prog: str) -> int:
    if args.command == "report":
        print(json.dumps(summarise(args.folder), indent=2))
        return 0
    if not 0 <= args.rank < args.world_size:
        _fail(prog, f"--rank must lie in 0..{args.world_size - 1} (--world-size {args.world_size}), got {args.rank}")
    if args.command == "pairs" and (problem := _pair_config(args)[1]):
        _fail(prog, problem)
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
