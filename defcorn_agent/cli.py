"""`defcorn-train` and `defcorn-eval`: train and evaluate the agent's learned components.

Each tool has its own description and each of its commands its own, with examples that run on a fresh
clone (``TRAIN_DESCRIPTION``, ``EVAL_DESCRIPTION`` and the ``Command`` entries of ``TRAIN_COMMANDS`` /
``EVAL_COMMANDS``). Arguments are checked while parsing (ranges by the small type functions below, which
``defcorn-demo`` shares), and only the options of the command given are built, so a mistake is refused and
``--help`` shown before JAX is imported. Mistakes found after parsing and the package's typed errors
(``DefcornAgentError``, ``DefcornEnvError``) end the command with argparse's one line ``prog: error: ...``
and exit status 2; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from defcorn_agent.errors import DefcornAgentError

# ------------------------------------------------------------------------------------ argument checks


def int_range(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``low``..``high`` (None: unbounded on that side)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (low is not None and value < low) or (high is not None and value > high):
            bounds = f"lie in {low}..{high}" if low is not None and high is not None else (
                f"be >= {low}" if low is not None else f"be <= {high}")
            raise argparse.ArgumentTypeError(f"must {bounds}, got {value}")
        return value
    return parse


def float_range(low: float | None = None, high: float | None = None, *, above: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in ``low``..``high`` (``above``: strictly greater than ``low``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if low is not None and (value <= low if above else value < low):
            raise argparse.ArgumentTypeError(f"must be {'>' if above else '>='} {low:g}, got {value:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {value:g}")
        return value
    return parse


positive_int = int_range(1)
non_negative_int = int_range(0)
seed_int = int_range(0)  # gymnasium and numpy refuse negative seeds
image_side = int_range(8)  # pixels of one side of a camera image
positive_float = float_range(0.0, above=True)
non_negative_float = float_range(0.0)
fraction = float_range(0.0, 1.0)


class UsageExit(SystemExit):
    """The exit of a user mistake found after parsing, as argparse's ``parser.error``: status 2, with
    ``str()`` the message (already printed as ``prog: error: message``)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.code = 2


def usage_error(prog: str, message: str) -> NoReturn:
    """Print ``prog: error: message`` to stderr and exit with status 2 (no traceback)."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise UsageExit(message)


def user_errors() -> tuple[type[Exception], ...]:
    """The typed errors of both packages: bad input, missing weights or data, not bugs."""
    from defcorn_env.errors import DefcornEnvError

    return DefcornAgentError, DefcornEnvError


def amend_arguments(parser: argparse.ArgumentParser, helps: dict[str, str] | None = None,
                    types: dict[str, Callable[[str], object]] | None = None) -> None:
    """Give the options of ``parser`` that other modules define the checks and help they lack: ``types``
    {dest: argparse type} replace their types, ``helps`` {dest: text} fill in missing help strings."""
    for action in parser._actions:
        if types and action.dest in types:
            action.type = types[action.dest]
        if helps and action.dest in helps and not action.help:
            action.help = helps[action.dest]


COMMON_HELP = {"no_progress": "no progress bar", "seed": "random seed", "out": "also write the result as JSON here"}


@dataclasses.dataclass(frozen=True)
class Command:
    """One command of a tool: its line in the tool's list, its own ``--help`` description (with examples),
    ``arguments(parser)`` adding its options, ``handler(args) -> dict`` (the JSON result) and an optional
    ``check(args) -> message | None`` run right after parsing, before anything heavy is imported."""

    help: str
    description: str
    arguments: Callable[[argparse.ArgumentParser], None]
    handler: Callable[[argparse.Namespace], dict]
    check: Callable[[argparse.Namespace], str | None] | None = None


# ------------------------------------------------------------------------------------ defcorn-train

TRAIN_DESCRIPTION = """\
Train the agent's learned components: oriCORN, the DEF estimator, the grounding CLIP and the segmentation
net. The shipped weights in assets/ need no training; train to improve or replace them. Every run keeps a
checkpoint in --workdir and resumes from it; it stops when --minutes run out (or at --steps), and --export
then writes the weights as a folder that the agent, defcorn-demo and defcorn-eval load.

examples (on a fresh clone, in order):
  defcorn-train oricorn --workdir runs/oricorn --model small --minutes 5
  defcorn-train oricorn --workdir runs/oricorn --export my_weights/oricorn
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-train estimator --workdir runs/def --data data/scenes --minutes 5
  defcorn-train segmentation --workdir runs/seg --data data/scenes --minutes 5
  defcorn-train clip --workdir runs/clip --data data/clip.npz --render 40 --minutes 5

Run "defcorn-train COMMAND --help" for the options and examples of each command.
"""

_ORICORN_TRAIN_DESCRIPTION = """\
Pre-train oriCORN (the object encoder f_enc and its occupancy, ray, collision and plane decoders) on pairs
of library objects, generated on the fly or read from a defcorn-datagen pairs folder (--data). The run
resumes from --workdir/checkpoint; --export writes the weights with the optimiser state (optimizer/) and
training_log.json, so that --init-weights can continue from them.

examples (on a fresh clone, in order):
  defcorn-train oricorn --workdir runs/oricorn --model small --minutes 5
  defcorn-train oricorn --workdir runs/oricorn --export my_weights/oricorn
  defcorn-train oricorn --workdir runs/tuned --init-weights assets/oricorn --freeze-encoder --minutes 5
  defcorn-datagen pairs --out data/pairs --shards 2 --minutes 10
  defcorn-train oricorn --workdir runs/pairs --data data/pairs --minutes 10
  defcorn-train oricorn --workdir runs/big --coordinator host0:1234 --num-processes 2 --process-id 0  # host 0 of 2
"""

_ESTIMATOR_TRAIN_DESCRIPTION = """\
Train the DEF estimator (the diffusion model from the camera images to oriCORN states) on a defcorn-datagen
scenes folder; its targets are f_enc of the true objects, from --oricorn-weights (the shipped ones by default).

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-train estimator --workdir runs/def --data data/scenes --model small --minutes 5
  defcorn-train estimator --workdir runs/def --data data/scenes --export my_weights/estimator
  defcorn-train estimator --workdir runs/def_tuned --data data/scenes --init-weights assets/estimator --minutes 5
"""

_CLIP_TRAIN_DESCRIPTION = """\
Train the grounding CLIP on object crops and whole views rendered by the env: --render first renders SCENES
train scenes into --data (and SCENES // 4 test scenes into --eval-data); --export writes an open_clip
local-dir folder that load_clip (and so the agent) reads.

examples (on a fresh clone, in order):
  defcorn-train clip --workdir runs/clip --data data/clip.npz --eval-data data/clip_test.npz --render 40 --minutes 5
  defcorn-train clip --workdir runs/clip --data data/clip.npz --eval-data data/clip_test.npz --minutes 5
  defcorn-train clip --workdir runs/clip --data data/clip.npz --export my_weights/clip
"""

_SEGMENTATION_TRAIN_DESCRIPTION = """\
Train the foreground + boundary segmentation U-Net, whose masks the visual hull carves, on a defcorn-datagen
scenes folder.

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes --shards 2 --shard-size 16
  defcorn-train segmentation --workdir runs/seg --data data/scenes --model small --minutes 5
  defcorn-train segmentation --workdir runs/seg --export my_weights/segmentation
"""


def _run_arguments(p: argparse.ArgumentParser, batch_size: int,
                   export_help: str = "write the trained weights (params only) here and stop") -> None:
    """What every resumable training run takes: work folder, budget, batch, seed, logging, export."""
    p.add_argument("--workdir", type=Path, required=True, help="checkpoint + metrics.jsonl (resumed if present)")
    p.add_argument("--minutes", type=positive_float, default=10.0, help="wall-time budget of this run")
    p.add_argument("--steps", type=positive_int, default=None, help="stop at this total step count")
    p.add_argument("--batch-size", type=positive_int, default=batch_size, help="examples per step (all devices)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the initial weights and of the data order")
    p.add_argument("--model", choices=("default", "small"), default="default", help="network size (small: CPU runs)")
    p.add_argument("--log-every", type=positive_int, default=50, help="steps between lines of metrics.jsonl")
    p.add_argument("--export", type=Path, default=None, help=export_help)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _distributed_arguments(p: argparse.ArgumentParser) -> None:
    """Data-parallel JAX training: all local devices always; these join several processes / hosts."""
    g = p.add_argument_group("several processes or hosts (jax.distributed; --batch-size is the global batch)")
    g.add_argument("--coordinator", default=None,
                   help="host:port of process 0 (or 'auto': SLURM / Open MPI detection; env DEFCORN_COORDINATOR)")
    g.add_argument("--num-processes", type=positive_int, default=None, help="env DEFCORN_NUM_PROCESSES")
    g.add_argument("--process-id", type=non_negative_int, default=None,
                   help="this process, 0 .. N - 1 (env DEFCORN_PROCESS_ID)")


def _check_distributed(args) -> str | None:
    if args.num_processes is not None and args.process_id is not None and args.process_id >= args.num_processes:
        return f"--process-id must lie in 0..{args.num_processes - 1} (--num-processes), got {args.process_id}"
    return None


def _initialize_distributed(args) -> None:
    from defcorn_agent.parallel import initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)


def _oricorn_train_arguments(p: argparse.ArgumentParser) -> None:
    _run_arguments(p, batch_size=128, export_help="write the trained weights here (with the optimiser state in "
                                                  "optimizer/ and training_log.json) and stop")
    p.add_argument("--no-optimizer-state", action="store_true",
                   help="--export: the params (and training log) alone, without the optimiser state")
    _distributed_arguments(p)
    p.add_argument("--data", type=Path, default=None, help="a defcorn-datagen pairs folder (default: generate on the fly)")
    p.add_argument("--shapes-per-category", type=positive_int, default=None, help="cap the library (small runs)")
    p.add_argument("--object-chunk", type=positive_int, default=None,
                   help="objects the pair generator labels at once (GPU: 256; memory ~ chunk * 17 MB)")
    p.add_argument("--init-weights", type=Path, default=None,
                   help="start from these oriCORN weights (e.g. assets/oricorn) instead of random ones, resuming "
                        "the optimiser state and step count stored beside them where they fit")
    p.add_argument("--freeze-encoder", action="store_true",
                   help="train the decoders alone: the states, and estimators trained on them, stay valid")
    p.add_argument("--warmup-steps", type=non_negative_int, default=0,
                   help="ramp the learning rate up linearly over this run's first N steps (a fresh optimiser on "
                        "trained weights, e.g. --init-weights without a stored optimiser state)")
    p.add_argument("--eval-every", type=positive_int, default=1000, help="steps between held-out evaluations")
    p.add_argument("--eval-pairs", type=positive_int, default=1024, help="held-out pairs of each evaluation")


def _estimator_train_arguments(p: argparse.ArgumentParser) -> None:
    from defcorn_agent.estimator.config import CONFIDENCE_TARGETS
    from defcorn_agent.estimator.losses import DISTANCE_FORMS
    from defcorn_agent.estimator.train import EstimatorTrainConfig

    _run_arguments(p, batch_size=16)
    _distributed_arguments(p)
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder")
    p.add_argument("--oricorn-weights", type=Path, default=None, help="targets' encoder (default: the shipped one)")
    p.add_argument("--variant", choices=("def", "detr3d", "nondm"), default="def",
                   help="def: the paper's diffusion estimator; detr3d and nondm: its ablations")
    p.add_argument("--confidence-target", choices=CONFIDENCE_TARGETS, default="quality",
                   help="confidence head target: distance to the nearest object, or the paper's Hungarian match")
    p.add_argument("--learning-rate", type=positive_float, default=4e-4, help="Adam's learning rate")
    p.add_argument("--distance-form", choices=DISTANCE_FORMS, default=EstimatorTrainConfig.distance_form,
                   help="matched-slot loss of the point and centre terms: squared metres, metres, or Huber")
    p.add_argument("--huber-delta", type=positive_float, default=EstimatorTrainConfig.huber_delta,
                   help="metres: delta of --distance-form huber")
    p.add_argument("--init-weights", type=Path, default=None,
                   help="start from these estimator weights (e.g. assets/estimator) instead of random ones")


def _train_estimator(args) -> dict:
    from defcorn_agent.estimator import config as estimator_configs
    from defcorn_agent.estimator.train import EstimatorTrainConfig, export_estimator, train_estimator
    from defcorn_agent.oricorn.weights import load_weights

    if args.export:
        return {"exported": str(export_estimator(args.workdir / "checkpoint", args.export))}
    _initialize_distributed(args)
    oricorn_config = load_weights(args.oricorn_weights)[1]
    make = estimator_configs.small_config if args.model == "small" else estimator_configs.default_config
    nms = {"nms_radius": 0.0} if args.confidence_target == "matched" else {}
    config = make(oricorn_config, variant=args.variant, confidence_target=args.confidence_target, **nms)
    train = EstimatorTrainConfig(batch_size=args.batch_size, seed=args.seed, log_every=args.log_every,
                                 learning_rate=args.learning_rate, distance_form=args.distance_form,
                                 huber_delta=args.huber_delta)
    return train_estimator(args.workdir, args.data, args.minutes, args.steps, config, train, args.oricorn_weights,
                           progress=not args.no_progress, init_weights=args.init_weights)


def _clip_train_arguments(p: argparse.ArgumentParser) -> None:
    _run_arguments(p, batch_size=256)
    p.add_argument("--data", type=Path, required=True, help="a clip_data .npz of TRAIN-split renders")
    p.add_argument("--eval-data", type=Path, default=None, help="a clip_data .npz of TEST-split renders")
    p.add_argument("--render", type=positive_int, default=None, metavar="SCENES",
                   help="first render SCENES train scenes into --data (and SCENES // 4 test ones into --eval-data)")
    p.add_argument("--workers", type=positive_int, default=1, help="rendering processes for --render")
    p.add_argument("--view-batch", type=positive_int, default=32, help="whole views per step (region loss)")
    p.add_argument("--eval-every", type=positive_int, default=1000, help="steps between evaluations on --eval-data")


def _train_clip(args) -> dict:
    from defcorn_agent.grounding import clip
    from defcorn_agent.grounding.clip_data import ClipDataConfig, generate_clip_data, save_clip_data
    from defcorn_agent.grounding.train_clip import ClipTrainConfig, export_clip, train_clip

    if args.export:
        return {"exported": str(export_clip(args.workdir, args.export))}
    if args.render:
        targets = [(args.data, ClipDataConfig(), args.render, args.seed)]
        if args.eval_data:
            targets.append((args.eval_data, ClipDataConfig(split="test"), max(1, args.render // 4), args.seed + 1))
        for path, data_config, scenes, seed in targets:
            save_clip_data(path, generate_clip_data(data_config, scenes=scenes, workers=args.workers, seed=seed,
                                                    progress=not args.no_progress), data_config)
    config = ClipTrainConfig(batch_size=args.batch_size, view_batch=args.view_batch, seed=args.seed,
                             log_every=args.log_every, eval_every=args.eval_every)
    model_cfg = clip.small_model_cfg() if args.model == "small" else clip.default_model_cfg()
    return train_clip(args.workdir, args.minutes, args.steps, config, model_cfg, data=args.data,
                      eval_data=args.eval_data, progress=not args.no_progress)


def _segmentation_train_arguments(p: argparse.ArgumentParser) -> None:
    _run_arguments(p, batch_size=16)
    p.add_argument("--data", type=Path, default=None, help="a defcorn-datagen scenes folder (required unless --export)")
    p.add_argument("--learning-rate", type=positive_float, default=2e-3, help="Adam's learning rate")
    p.add_argument("--init-weights", type=Path, default=None,
                   help="start from these segmentation weights (e.g. assets/segmentation) instead of random ones")


def _check_segmentation_train(args) -> str | None:
    return "--data is required (unless --export)" if args.data is None and args.export is None else None


def _train_segmentation(args) -> dict:
    from defcorn_agent.segmentation.model import SegmentationConfig
    from defcorn_agent.segmentation.train import SegmentationTrainConfig, export_segmenter, train_segmenter

    if args.export:
        return {"exported": str(export_segmenter(args.workdir, args.export))}
    config = SegmentationConfig(widths=(8, 16, 32, 64)) if args.model == "small" else None
    train = SegmentationTrainConfig(learning_rate=args.learning_rate, log_every=args.log_every)
    return train_segmenter(args.workdir, args.data, args.minutes, args.steps, args.batch_size, args.init_weights,
                           args.seed, progress=not args.no_progress, config=config, train=train)


def _train_oricorn(args) -> dict:
    from defcorn_agent.oricorn import config as model_configs
    from defcorn_agent.oricorn.pretrain import PretrainConfig, pretrain
    from defcorn_agent.oricorn.pretrain import export_weights

    if args.export:
        out = export_weights(args.workdir / "checkpoint", args.export, optimizer=not args.no_optimizer_state)
        return {"exported": str(out), "files": sorted(str(f.relative_to(out)) for f in out.rglob("*") if f.is_file())}
    _initialize_distributed(args)
    config = PretrainConfig(batch_size=args.batch_size, seed=args.seed, log_every=args.log_every,
                            eval_every=args.eval_every, eval_pairs=args.eval_pairs,
                            shapes_per_category=args.shapes_per_category, train_encoder=not args.freeze_encoder,
                            warmup_steps=args.warmup_steps,
                            pair_overrides=(("object_chunk", args.object_chunk), ("query_chunk", 128))
                            if args.object_chunk else ())
    model_config = model_configs.small_config() if args.model == "small" else model_configs.default_config()
    return pretrain(args.workdir, args.minutes, args.steps, config, model_config, data=args.data,
                    progress=not args.no_progress, init_weights=args.init_weights)


TRAIN_COMMANDS: dict[str, Command] = {
    "oricorn": Command("pre-train oriCORN on generated object pairs", _ORICORN_TRAIN_DESCRIPTION,
                       _oricorn_train_arguments, _train_oricorn, _check_distributed),
    "estimator": Command("train the DEF estimator on a defcorn-datagen scenes folder", _ESTIMATOR_TRAIN_DESCRIPTION,
                         _estimator_train_arguments, _train_estimator, _check_distributed),
    "clip": Command("train the grounding CLIP on object crops and views rendered by the env", _CLIP_TRAIN_DESCRIPTION,
                    _clip_train_arguments, _train_clip),
    "segmentation": Command("train the foreground + boundary segmentation U-Net on a scenes folder",
                            _SEGMENTATION_TRAIN_DESCRIPTION, _segmentation_train_arguments, _train_segmentation,
                            _check_segmentation_train),
}

# ------------------------------------------------------------------------------------ defcorn-eval

EVAL_DESCRIPTION = """\
Evaluate the agent's components, and the whole agent, on held-out data: with the shipped weights in assets/
unless told otherwise. Each command prints its result as JSON (--out also writes it to a file; where the
command takes --table, also a Markdown table beside the paper's numbers, and CSV).

examples (on a fresh clone, in order):
  defcorn-eval oricorn --pairs 256
  defcorn-eval grounding --scenes 5
  defcorn-eval grasp --scenes 20 --out results/grasp.json
  defcorn-eval pickplace --oracle --episodes 4 --table results/pickplace.md
  defcorn-datagen scenes --out data/scenes_test --split test --shards 1 --shard-size 16
  defcorn-eval estimation --data data/scenes_test
  defcorn-eval segmentation --data data/scenes_test

Run "defcorn-eval COMMAND --help" for the options and examples of each command.
"""

_ORICORN_EVAL_DESCRIPTION = """\
The accuracy of oriCORN's decoders (occupancy, ray hit, pair collision, plane) and its ray-depth error on
pairs of held-out (test split) library objects, beside the official reference accuracies.

examples (on a fresh clone):
  defcorn-eval oricorn --pairs 256
  defcorn-eval oricorn --weights assets/oricorn --pairs 2048 --table results/oricorn.md
"""

_ESTIMATION_EVAL_DESCRIPTION = """\
Perception on held-out scenes of a defcorn-datagen scenes folder (made with --split test): AP at 3D IoU 0.25
and 0.5, centre errors and Chamfer distance, by the visual hull of the segmentation masks (default), DEF's
diffusion, or DEF started from the hull; --oracle scores the training targets instead.

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes_test --split test --shards 1 --shard-size 16
  defcorn-eval estimation --data data/scenes_test
  defcorn-eval estimation --data data/scenes_test --method def --samples 8
  defcorn-eval estimation --data data/scenes_test --true-masks --max-scenes 8
  defcorn-eval estimation --data data/scenes_test --oracle
"""

_GROUNDING_EVAL_DESCRIPTION = """\
Top-1 grounding accuracy of fetch commands on test scenes (generated, or from a scenes folder), pixel ownership
against the true masks, and the time per grounding of the f_ray path against the f_occ path (DEF-oriON).

examples (on a fresh clone):
  defcorn-eval grounding --scenes 5
  defcorn-eval grounding --clip assets/clip --weights assets/oricorn --scenes 20 --table results/grounding.md
"""

_PLANNING_EVAL_DESCRIPTIONS = {
    "motion": """\
The motion planning benchmark (defcorn/MotionPlan-v0): RRT-Connect with the latent collision checker on oracle
states (and, with --perception, on states estimated from the images), scored by the env on the true geometry;
the first --orion-scenes scenes also with the DEF-oriON checker, for the time comparison.

examples (on a fresh clone):
  defcorn-eval motion --scenes 20
  defcorn-eval motion --scenes 20 --perception hull --table results/motion.md
""",
    "grasp": """\
The grasp benchmark (defcorn/Grasp-v0): the antipodal grasp planner and a motion plan to the pre-grasp on
oracle states (and, with --perception, on states estimated from the images); the env executes the approach,
the close and the 50 cm lift.

examples (on a fresh clone):
  defcorn-eval grasp --scenes 20
  defcorn-eval grasp --scenes 20 --perception hull --table results/grasp.md
""",
}

_PICKPLACE_EVAL_DESCRIPTION = """\
Language pick-and-place episodes of defcorn/PickPlace-v0 with the agent: episode i is the scene of seed
--seed + i with the command templates cycled; the agent plans once from the observation (or, with --oracle,
from the true object states) and the env executes the plan.

examples (on a fresh clone):
  defcorn-eval pickplace --oracle --episodes 4
  defcorn-eval pickplace --episodes 20 --templates fetch place_left --workers 2 --table results/pickplace.md
"""

_SEGMENTATION_EVAL_DESCRIPTION = """\
Foreground IoU and boundary precision / recall of the segmentation net on held-out scenes of a
defcorn-datagen scenes folder (made with --split test).

examples (on a fresh clone, in order):
  defcorn-datagen scenes --out data/scenes_test --split test --shards 1 --shard-size 16
  defcorn-eval segmentation --data data/scenes_test
  defcorn-eval segmentation --weights assets/segmentation --data data/scenes_test --max-scenes 8
"""


def _segmentation_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", type=Path, default=None, help="segmentation weights (default: the shipped ones)")
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder (--split test)")
    p.add_argument("--max-scenes", type=positive_int, default=None, help="evaluate the first N scenes only")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _eval_segmentation(args) -> dict:
    from defcorn_agent.segmentation.model import load_segmenter
    from defcorn_agent.segmentation.train import evaluate_segmenter

    params, config, meta = load_segmenter(args.weights)
    return {"weights_step": meta.get("step"), **evaluate_segmenter(params, config, args.data, args.max_scenes)}


def _oricorn_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", type=Path, default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--pairs", type=positive_int, default=2048, help="held-out object pairs to score")
    p.add_argument("--split", choices=("train", "test"), default="test", help="the object library split of the pairs")
    p.add_argument("--shapes-per-category", type=positive_int, default=None, help="cap the library (small runs)")
    p.add_argument("--occ-inside-fraction", type=fraction, default=0.0,
                   help="occupancy queries moved inward from the surface (PairConfig.occ_inside_fraction; training "
                        "draws them): 0, the default, gives the query mix of the reference accuracies")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _estimation_eval_arguments(p: argparse.ArgumentParser) -> None:
    from defcorn_agent.perception import METHODS, PerceptionConfig

    p.add_argument("--method", choices=METHODS, default="hull",
                   help="the visual hull of the segmentation masks (default), DEF's diffusion, or DEF from the hull")
    p.add_argument("--oracle", action="store_true",
                   help="score the training targets (f_enc of the true clouds) instead: the ceiling of any estimator")
    p.add_argument("--true-masks", action="store_true",
                   help="hull methods: carve the scenes' true foreground masks (the ceiling of the segmentation)")
    p.add_argument("--weights", type=Path, default=None, help="DEF weights (default: the shipped assets/estimator)")
    p.add_argument("--segmenter", type=Path, default=None, help="segmentation weights (default: the shipped ones)")
    p.add_argument("--oricorn-weights", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder (--split test)")
    p.add_argument("--samples", type=positive_int, default=None, help="B sample sets per scene (default: def 32, hull 1)")
    p.add_argument("--voxel", type=positive_float, default=PerceptionConfig.voxel, help="hull methods: voxel edge (m)")
    p.add_argument("--shrink", type=non_negative_float, default=PerceptionConfig.hull_shrink,
                   help="hull methods: draw the encoded surface this far (m) inside the hull's")
    p.add_argument("--shape-fit", action=argparse.BooleanOptionalAction, default=PerceptionConfig.shape_fit,
                   help="hull methods: replace each hull object by the best-fitting library shape")
    p.add_argument("--min-volume", type=non_negative_float, default=PerceptionConfig.min_volume,
                   help="hull methods: the least volume (m³) of an object")
    p.add_argument("--max-scenes", type=positive_int, default=None, help="evaluate the first N scenes only")
    p.add_argument("--refine-steps", type=non_negative_int, default=0,
                   help="Adam steps of mask refinement (paper: ~100; 0: off)")
    p.add_argument("--refine-stride", type=positive_int, default=2, help="render masks on every stride-th pixel")
    p.add_argument("--refine-sets", type=positive_int, default=None,
                   help="def: refine only the most confident sets (default: all)")
    p.add_argument("--threshold", type=fraction, default=None,
                   help="def: confidence threshold epsilon, a probability (default: the config's)")
    p.add_argument("--minutes", type=non_negative_float, default=None,
                   help="stop after the scene in which this budget runs out (0: one scene)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _check_estimation(args) -> str | None:
    if args.true_masks and args.method == "def":
        return "--true-masks is for the hull methods (--method hull / hull+def)"
    return None


def _eval_estimation(args) -> dict:
    from defcorn_agent.estimator.evaluate import evaluate_estimator, evaluate_perception, evaluate_targets, make_refiner
    from defcorn_agent.estimator.weights import load_estimator
    from defcorn_agent.oricorn.weights import load_weights

    oricorn_params, oricorn_config, oricorn_meta = load_weights(args.oricorn_weights)
    if args.oracle:
        return evaluate_targets(oricorn_params, oricorn_config, args.data, args.max_scenes, minutes=args.minutes,
                                progress=not args.no_progress)
    if args.method == "def":
        from defcorn_agent.perception import SHIPPED_ESTIMATOR

        params, config, _ = load_estimator(args.weights or SHIPPED_ESTIMATOR, oricorn_meta["encoder_sha256"])
        refine_fn = (make_refiner(params, config, oricorn_params, oricorn_config, args.refine_steps,
                                  args.refine_stride, args.refine_sets)
                     if args.refine_steps else None)
        return evaluate_estimator(params, config, oricorn_params, oricorn_config, args.data, args.samples or 32,
                                  args.max_scenes, refine_fn, minutes=args.minutes, threshold=args.threshold,
                                  progress=not args.no_progress)
    from defcorn_agent.perception import Perception, PerceptionConfig

    samples = args.samples or 1
    config = PerceptionConfig(method=args.method, num_samples=samples, hypotheses=min(2, samples),
                              refine_steps=args.refine_steps, refine_stride=args.refine_stride, voxel=args.voxel,
                              hull_shrink=args.shrink, min_volume=args.min_volume, shape_fit=args.shape_fit)
    perception = Perception(oricorn_params, oricorn_config, config, args.weights,
                            False if args.true_masks else args.segmenter, oricorn_meta["encoder_sha256"])
    return evaluate_perception(perception, oricorn_params, oricorn_config, args.data, args.max_scenes,
                               true_masks=args.true_masks, minutes=args.minutes, progress=not args.no_progress)


def _eval_oricorn(args) -> dict:
    from defcorn_agent.oricorn.pretrain import OFFICIAL_REFERENCE, TARGETS, PretrainConfig, evaluate, held_out_pairs
    from defcorn_agent.oricorn.weights import load_weights

    params, model_config, meta = load_weights(args.weights)
    trained_with = meta["config"].get("pretrain", {})  # held-out pairs of the training pairs' sizes
    sizes = tuple(tuple(kv) for kv in trained_with.get("pair_overrides", ())
                  if not kv[0].endswith("_chunk") and not kv[0].startswith("occ_inside"))
    config = PretrainConfig(shapes_per_category=args.shapes_per_category,
                            pair_overrides=sizes + (("occ_inside_fraction", args.occ_inside_fraction),))
    metrics = evaluate(params, model_config, held_out_pairs(config, args.pairs, split=args.split))
    return {"split": args.split, "pairs": args.pairs, "occ_inside_fraction": args.occ_inside_fraction,
            "weights_step": meta.get("step"),
            "accuracy": {k: metrics[k] for k in ("occ_acc", "ray_acc", "col_acc", "plane_acc")},
            "depth_mae_m": metrics["depth_mae"], "official_reference": OFFICIAL_REFERENCE, "targets": TARGETS,
            "model": dataclasses.asdict(model_config)}


def _grounding_eval_arguments(p: argparse.ArgumentParser) -> None:
    from defcorn_agent.grounding.evaluate import add_arguments

    add_arguments(p)
    amend_arguments(p, types={"scenes": positive_int, "seed": seed_int, "size": image_side, "stride": positive_int,
                              "occ_samples": positive_int, "timing_scenes": positive_int, "repeats": positive_int})


def _eval_grounding(args) -> dict:
    from defcorn_agent.grounding.evaluate import run

    return run(args)


def _planning_eval_arguments(task: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        from defcorn_agent.planning.evaluate import add_arguments

        add_arguments(p, task)
        amend_arguments(
            p, helps={"scenes": "scenes to plan in (seeds --seed, --seed + 1, ...)",
                      "grasp_samples": "grasp candidates sampled per scene"},
            types={"scenes": positive_int, "minutes": non_negative_float, "seed": seed_int,
                   "hypotheses": positive_int, "samples": positive_int, "resolution": positive_float,
                   "max_seconds": positive_float, "size": image_side, "orion_scenes": non_negative_int,
                   "solid_margin": non_negative_float, "grasp_samples": positive_int})
    return add


def _eval_planning(args) -> dict:
    from defcorn_agent.planning.evaluate import run

    return run(args)


def _pickplace_eval_arguments(p: argparse.ArgumentParser) -> None:
    from defcorn_agent.pickplace_eval import add_arguments
    from defcorn_env.render import MAX_VIEWS, MIN_VIEWS

    add_arguments(p)
    amend_arguments(p, helps={"episodes": "episodes to run (episode i: seed --seed + i)", "scene": "the furniture"},
                    types={"episodes": positive_int, "seed": seed_int, "views": int_range(MIN_VIEWS, MAX_VIEWS),
                           "size": image_side, "threshold": fraction, "minutes": non_negative_float,
                           "workers": positive_int})


def _eval_pickplace(args) -> dict:
    from defcorn_agent.pickplace_eval import run

    return run(args)


EVAL_COMMANDS: dict[str, Command] = {
    "oricorn": Command("accuracy of oriCORN's decoders on held-out (test split) pairs", _ORICORN_EVAL_DESCRIPTION,
                       _oricorn_eval_arguments, _eval_oricorn),
    "estimation": Command("AP at 3D IoU 0.25/0.5, centre errors and Chamfer of perception on held-out scenes",
                          _ESTIMATION_EVAL_DESCRIPTION, _estimation_eval_arguments, _eval_estimation,
                          _check_estimation),
    "grounding": Command("top-1 grounding on test scenes; f_ray vs f_occ time", _GROUNDING_EVAL_DESCRIPTION,
                         _grounding_eval_arguments, _eval_grounding),
    **{task: Command(f"{task} planning benchmark (oracle or estimated states)", _PLANNING_EVAL_DESCRIPTIONS[task],
                     _planning_eval_arguments(task), _eval_planning) for task in ("motion", "grasp")},
    "pickplace": Command("language pick-and-place episodes of PickPlace-v0 with the agent",
                         _PICKPLACE_EVAL_DESCRIPTION, _pickplace_eval_arguments, _eval_pickplace),
    "segmentation": Command("foreground IoU and boundary precision / recall on held-out scenes",
                            _SEGMENTATION_EVAL_DESCRIPTION, _segmentation_eval_arguments, _eval_segmentation),
}

# ------------------------------------------------------------------------------------ both tools


def _named_command(argv: Sequence[str], commands: dict[str, Command]) -> str | None:
    """The command ``argv`` names (its first word that is no option), or None: the tool's own options
    are -h alone, so this is the word argparse will take as the command."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in commands else None


def build_parser(prog: str, description: str, commands: dict[str, Command], tables: dict | None = None,
                 full: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The tool's parser: one subparser per command, with its own description. Only the commands in
    ``full`` (None: all) get their options (building some imports JAX); commands with a table spec
    ({name: tables.TableSpec}) also take ``--table PATH``."""
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="component", required=True, metavar="COMMAND",
                                title="commands (each has its own --help)", help="one of:")
    for name, command in commands.items():
        p = sub.add_parser(name, help=command.help, description=command.description,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if full is not None and name not in full:
            continue
        command.arguments(p)
        if name in (tables or {}):
            p.add_argument("--table", type=Path, default=None,
                           help="also write the result as a Markdown table beside the paper's numbers and the "
                                "targets here, and as CSV beside it (.csv)")
        amend_arguments(p, helps=COMMON_HELP)
    return parser


def _run(prog: str, description: str, commands: dict[str, Command], argv: Sequence[str] | None,
         tables: dict | None = None) -> int:
    """Parse ``argv`` for ``commands``; print the handler's result as JSON (and write it to ``--out`` where the
    command has one, and the table to ``--table``). User mistakes exit with status 2 and one error line."""
    argv = sys.argv[1:] if argv is None else list(argv)
    named = _named_command(argv, commands)
    parser = build_parser(prog, description, commands, tables, full=() if named is None else (named,))
    args = parser.parse_args(argv)
    command, command_prog = commands[args.component], f"{prog} {args.component}"
    if command.check is not None and (message := command.check(args)):
        usage_error(command_prog, message)
    try:
        result = command.handler(args)
    except user_errors() as exc:
        usage_error(command_prog, str(exc))
    text = json.dumps(result, indent=2)
    print(text)
    if getattr(args, "out", None):
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    if getattr(args, "table", None):
        from defcorn_agent.tables import write_table

        write_table(result, tables[args.component], args.table)
    return 0


def _tables() -> dict:
    from defcorn_agent.tables import TABLES

    return TABLES


def train_parser(full: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """``defcorn-train``'s parser (``full``: the commands given their options; None: all)."""
    return build_parser("defcorn-train", TRAIN_DESCRIPTION, TRAIN_COMMANDS, full=full)


def eval_parser(full: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """``defcorn-eval``'s parser (``full``: the commands given their options; None: all)."""
    return build_parser("defcorn-eval", EVAL_DESCRIPTION, EVAL_COMMANDS, _tables(), full=full)


def train_main(argv: Sequence[str] | None = None) -> int:
    return _run("defcorn-train", TRAIN_DESCRIPTION, TRAIN_COMMANDS, argv)


def eval_main(argv: Sequence[str] | None = None) -> int:
    return _run("defcorn-eval", EVAL_DESCRIPTION, EVAL_COMMANDS, argv, _tables())


if __name__ == "__main__":
    sys.exit(train_main())
