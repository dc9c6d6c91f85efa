"""`defcorn-train` and `defcorn-eval`: train and evaluate the agent's learned components.

    defcorn-train oricorn --workdir runs/oricorn --minutes 8       # resumes from runs/oricorn/checkpoint
    defcorn-train oricorn --workdir runs/oricorn --export assets/oricorn   # + optimizer/ and training_log.json
    defcorn-train oricorn --workdir runs/tuned --init-weights assets/oricorn --freeze-encoder --minutes 7
    defcorn-train estimator --workdir runs/def --data data/scenes --oricorn-weights assets/oricorn --minutes 8
    defcorn-train oricorn ... --coordinator host0:1234 --num-processes 2 --process-id 0   # several hosts
    defcorn-train clip --workdir runs/clip --data data/clip.npz --eval-data data/clip_test.npz --render 2000 --workers 8
    defcorn-train clip --workdir runs/clip --export assets/clip          # open_clip local-dir folder
    defcorn-eval  oricorn [--weights assets/oricorn] [--pairs 2048]
    defcorn-eval  estimation --weights runs/def/weights --data data/scenes_test [--samples 32]
    defcorn-eval  grounding [--clip assets/clip] [--weights assets/oricorn] [--scenes 20]
    defcorn-eval  motion | grasp [--scenes 200] [--estimator runs/def/weights]
    defcorn-eval  pickplace --oracle [--episodes 20] [--templates fetch place_left] [--workers 2]
    defcorn-eval  ... --table results/grasp.md      # also a Markdown table beside the paper's numbers (+ .csv)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def _run_arguments(p: argparse.ArgumentParser, batch_size: int,
                   export_help: str = "write the trained weights (params only) here and stop") -> None:
    """What every resumable training run takes: work folder, budget, batch, seed, logging, export."""
    p.add_argument("--workdir", type=Path, required=True, help="checkpoint + metrics.jsonl (resumed if present)")
    p.add_argument("--minutes", type=float, default=10.0, help="wall-time budget of this run")
    p.add_argument("--steps", type=int, default=None, help="stop at this total step count")
    p.add_argument("--batch-size", type=int, default=batch_size)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", choices=("default", "small"), default="default", help="network size (small: CPU runs)")
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--export", type=Path, default=None, help=export_help)
    p.add_argument("--no-progress", action="store_true")


def _distributed_arguments(p: argparse.ArgumentParser) -> None:
    """Data-parallel JAX training: all local devices always; these join several processes / hosts."""
    g = p.add_argument_group("several processes or hosts (jax.distributed; --batch-size is the global batch)")
    g.add_argument("--coordinator", default=None,
                   help="host:port of process 0 (or 'auto': SLURM / Open MPI detection; env DEFCORN_COORDINATOR)")
    g.add_argument("--num-processes", type=int, default=None, help="env DEFCORN_NUM_PROCESSES")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0 .. N - 1 (env DEFCORN_PROCESS_ID)")


def _initialize_distributed(args) -> None:
    from defcorn_agent.parallel import initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)


def _train_parser(sub) -> None:
    p = sub.add_parser("oricorn", help="pre-train oriCORN on generated object pairs")
    _run_arguments(p, batch_size=128, export_help="write the trained weights here (with the optimiser state in "
                                                  "optimizer/ and training_log.json) and stop")
    p.add_argument("--no-optimizer-state", action="store_true",
                   help="--export: the params (and training log) alone, without the optimiser state")
    _distributed_arguments(p)
    p.add_argument("--data", type=Path, default=None, help="a defcorn-datagen pairs folder (default: generate on the fly)")
    p.add_argument("--shapes-per-category", type=int, default=None, help="cap the library (small runs)")
    p.add_argument("--object-chunk", type=int, default=None,
                   help="objects the pair generator labels at once (GPU: 256; memory ~ chunk * 17 MB)")
    p.add_argument("--init-weights", type=Path, default=None,
                   help="start from these oriCORN weights (e.g. assets/oricorn) instead of random ones, resuming "
                        "the optimiser state and step count stored beside them where they fit")
    p.add_argument("--freeze-encoder", action="store_true",
                   help="train the decoders alone: the states, and estimators trained on them, stay valid")
    p.add_argument("--warmup-steps", type=int, default=0,
                   help="ramp the learning rate up linearly over this run's first N steps (a fresh optimiser on "
                        "trained weights, e.g. --init-weights without a stored optimiser state)")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-pairs", type=int, default=1024)


def _estimator_train_parser(sub) -> None:
    from defcorn_agent.estimator.config import CONFIDENCE_TARGETS
    from defcorn_agent.estimator.losses import DISTANCE_FORMS
    from defcorn_agent.estimator.train import EstimatorTrainConfig

    p = sub.add_parser("estimator", help="train the DEF estimator on a defcorn-datagen scenes folder")
    _run_arguments(p, batch_size=16)
    _distributed_arguments(p)
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder")
    p.add_argument("--oricorn-weights", type=Path, default=None, help="targets' encoder (default: the shipped one)")
    p.add_argument("--variant", choices=("def", "detr3d", "nondm"), default="def")
    p.add_argument("--confidence-target", choices=CONFIDENCE_TARGETS, default="quality",
                   help="confidence head target: distance to the nearest object, or the paper's Hungarian match")
    p.add_argument("--learning-rate", type=float, default=4e-4)
    p.add_argument("--distance-form", choices=DISTANCE_FORMS, default=EstimatorTrainConfig.distance_form,
                   help="matched-slot loss of the point and centre terms: squared metres, metres, or Huber")
    p.add_argument("--huber-delta", type=float, default=EstimatorTrainConfig.huber_delta,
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


def _clip_train_parser(sub) -> None:
    p = sub.add_parser("clip", help="train the grounding CLIP on object crops and views rendered by the env")
    _run_arguments(p, batch_size=256)
    p.add_argument("--data", type=Path, required=True, help="a clip_data .npz of TRAIN-split renders")
    p.add_argument("--eval-data", type=Path, default=None, help="a clip_data .npz of TEST-split renders")
    p.add_argument("--render", type=int, default=None, metavar="SCENES",
                   help="first render SCENES train scenes into --data (and SCENES // 4 test ones into --eval-data)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes for --render")
    p.add_argument("--view-batch", type=int, default=32, help="whole views per step (region loss)")
    p.add_argument("--eval-every", type=int, default=1000)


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


def _segmentation_train_parser(sub) -> None:
    p = sub.add_parser("segmentation", help="train the foreground + boundary segmentation U-Net on a scenes folder")
    _run_arguments(p, batch_size=16)
    p.add_argument("--data", type=Path, default=None, help="a defcorn-datagen scenes folder (required unless --export)")
    p.add_argument("--learning-rate", type=float, default=2e-3)
    p.add_argument("--init-weights", type=Path, default=None,
                   help="start from these segmentation weights (e.g. assets/segmentation) instead of random ones")


def _train_segmentation(args) -> dict:
    from defcorn_agent.segmentation.model import SegmentationConfig
    from defcorn_agent.segmentation.train import SegmentationTrainConfig, export_segmenter, train_segmenter

    if args.export:
        return {"exported": str(export_segmenter(args.workdir, args.export))}
    if args.data is None:
        raise SystemExit("defcorn-train segmentation: --data is required (unless --export)")
    config = SegmentationConfig(widths=(8, 16, 32, 64)) if args.model == "small" else None
    train = SegmentationTrainConfig(learning_rate=args.learning_rate, log_every=args.log_every)
    return train_segmenter(args.workdir, args.data, args.minutes, args.steps, args.batch_size, args.init_weights,
                           args.seed, progress=not args.no_progress, config=config, train=train)


def _segmentation_eval_parser(sub) -> None:
    p = sub.add_parser("segmentation", help="foreground IoU and boundary precision / recall on held-out scenes")
    p.add_argument("--weights", type=Path, default=None, help="segmentation weights (default: the shipped ones)")
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder (--split test)")
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _eval_segmentation(args) -> dict:
    from defcorn_agent.segmentation.model import load_segmenter
    from defcorn_agent.segmentation.train import evaluate_segmenter

    params, config, meta = load_segmenter(args.weights)
    return {"weights_step": meta.get("step"), **evaluate_segmenter(params, config, args.data, args.max_scenes)}


def _eval_parser(sub) -> None:
    p = sub.add_parser("oricorn", help="accuracy of oriCORN's decoders on held-out (test split) pairs")
    p.add_argument("--weights", type=Path, default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--pairs", type=int, default=2048)
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--shapes-per-category", type=int, default=None)
    p.add_argument("--occ-inside-fraction", type=float, default=0.0,
                   help="occupancy queries moved inward from the surface (PairConfig.occ_inside_fraction; training "
                        "draws them): 0, the default, gives the query mix of the reference accuracies")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _train_oricorn(args) -> dict:
    from defcorn_agent.oricorn import config as model_configs
    from defcorn_agent.oricorn.pretrain import PretrainConfig, pretrain
    from defcorn_agent.oricorn.weights import export_weights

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


def _estimation_eval_parser(sub) -> None:
    from defcorn_agent.perception import PerceptionConfig

    p = sub.add_parser("estimation", help="AP at 3D IoU 0.25/0.5, centre errors and Chamfer of perception on "
                                          "held-out scenes")
    p.add_argument("--method", choices=("hull", "def", "hull+def"), default="hull",
                   help="the visual hull of the segmentation masks (default), DEF's diffusion, or DEF from the hull")
    p.add_argument("--oracle", action="store_true",
                   help="score the training targets (f_enc of the true clouds) instead: the ceiling of any estimator")
    p.add_argument("--true-masks", action="store_true",
                   help="hull methods: carve the scenes' true foreground masks (the ceiling of the segmentation)")
    p.add_argument("--weights", type=Path, default=None, help="DEF weights (default: the shipped assets/estimator)")
    p.add_argument("--segmenter", type=Path, default=None, help="segmentation weights (default: the shipped ones)")
    p.add_argument("--oricorn-weights", type=Path, default=None, help="default: the shipped ones")
    p.add_argument("--data", type=Path, required=True, help="a defcorn-datagen scenes folder (--split test)")
    p.add_argument("--samples", type=int, default=None, help="B sample sets per scene (default: def 32, hull 1)")
    p.add_argument("--voxel", type=float, default=PerceptionConfig.voxel, help="hull methods: voxel edge (m)")
    p.add_argument("--shrink", type=float, default=PerceptionConfig.hull_shrink,
                   help="hull methods: draw the encoded surface this far (m) inside the hull's")
    p.add_argument("--shape-fit", action=argparse.BooleanOptionalAction, default=PerceptionConfig.shape_fit,
                   help="hull methods: replace each hull object by the best-fitting library shape")
    p.add_argument("--min-volume", type=float, default=PerceptionConfig.min_volume,
                   help="hull methods: the least volume (m³) of an object")
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--refine-steps", type=int, default=0, help="Adam steps of mask refinement (paper: ~100; 0: off)")
    p.add_argument("--refine-stride", type=int, default=2, help="render masks on every stride-th pixel")
    p.add_argument("--refine-sets", type=int, default=None, help="def: refine only the most confident sets (default: all)")
    p.add_argument("--threshold", type=float, default=None, help="def: confidence threshold epsilon (default: the config's)")
    p.add_argument("--minutes", type=float, default=None, help="stop after the scene in which this budget runs out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _eval_estimation(args) -> dict:
    from defcorn_agent.estimator.evaluate import evaluate_estimator, evaluate_perception, evaluate_targets, make_refiner
    from defcorn_agent.estimator.train import load_estimator
    from defcorn_agent.oricorn.weights import load_weights

    if args.true_masks and args.method == "def":
        raise SystemExit("defcorn-eval estimation: --true-masks is for the hull methods (--method hull / hull+def)")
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


def _grounding_eval_parser(sub) -> None:
    from defcorn_agent.grounding.evaluate import add_arguments

    add_arguments(sub.add_parser("grounding", help="top-1 grounding on test scenes; f_ray vs f_occ time"))


def _eval_grounding(args) -> dict:
    from defcorn_agent.grounding.evaluate import run

    return run(args)


def _planning_eval_parser(task: str):
    def add_parser(sub) -> None:
        from defcorn_agent.planning.evaluate import add_arguments

        add_arguments(sub.add_parser(task, help=f"{task} planning benchmark (oracle or estimated states)"), task)
    return add_parser


def _eval_planning(args) -> dict:
    from defcorn_agent.planning.evaluate import run

    return run(args)


def _pickplace_eval_parser(sub) -> None:
    from defcorn_agent.pickplace_eval import add_arguments

    add_arguments(sub.add_parser("pickplace", help="language pick-and-place episodes of PickPlace-v0 with the agent"))


def _eval_pickplace(args) -> dict:
    from defcorn_agent.pickplace_eval import run

    return run(args)


def _run(prog: str, commands: dict, argv: list[str] | None, tables: dict | None = None) -> int:
    """Parse ``argv`` for ``commands`` {name: (add_parser(sub), handler(args) -> dict)}; print the handler's
    result as JSON (and write it to ``--out`` where the command has one). Commands with a table spec
    ({name: tables.TableSpec}) also take ``--table PATH``."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="component", required=True)
    for add_parser, _ in commands.values():
        add_parser(sub)
    for name in tables or {}:
        sub.choices[name].add_argument("--table", type=Path, default=None,
                                       help="also write the result as a Markdown table beside the paper's numbers "
                                            "and the targets here, and as CSV beside it (.csv)")
    args = parser.parse_args(argv)
    result = commands[args.component][1](args)
    text = json.dumps(result, indent=2)
    print(text)
    if getattr(args, "out", None):
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    if getattr(args, "table", None):
        from defcorn_agent.tables import write_table

        write_table(result, tables[args.component], args.table)
    return 0


def train_main(argv: list[str] | None = None) -> int:
    return _run("defcorn-train", {"oricorn": (_train_parser, _train_oricorn),
                                  "estimator": (_estimator_train_parser, _train_estimator),
                                  "clip": (_clip_train_parser, _train_clip),
                                  "segmentation": (_segmentation_train_parser, _train_segmentation)}, argv)


def eval_main(argv: list[str] | None = None) -> int:
    from defcorn_agent.tables import TABLES

    return _run("defcorn-eval", {"oricorn": (_eval_parser, _eval_oricorn),
                                 "estimation": (_estimation_eval_parser, _eval_estimation),
                                 "grounding": (_grounding_eval_parser, _eval_grounding),
                                 "motion": (_planning_eval_parser("motion"), _eval_planning),
                                 "grasp": (_planning_eval_parser("grasp"), _eval_planning),
                                 "pickplace": (_pickplace_eval_parser, _eval_pickplace),
                                 "segmentation": (_segmentation_eval_parser, _eval_segmentation)}, argv, TABLES)


if __name__ == "__main__":
    sys.exit(train_main())
