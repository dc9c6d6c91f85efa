"""The grounding benchmark: top-1 accuracy on held-out scenes, pixel ownership vs the true masks, and
the time per grounding of the f_ray path against the f_occ path (DEF-oriON), in one run.

Per scene (a ``defcorn_env.datagen.scenes`` record, TEST-split shapes), every object that some view
shows and that the env can name uniquely gets the env's fetch command ("Fetch the red mug.");
the parsed phrase is grounded among the ground-truth states (f_enc of the true surface clouds)
and, if an ``estimate_fn`` is given, among estimated ones: an estimated slot counts as correct
when the true object nearest to its centroid is the named one, within ``match_radius``.
Timings are wall-clock per ``ground`` call (phrases already embedded, CLIP features computed once
and timed apart) after a warm-up call per input shape, on the default device.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np

from defcorn_agent.estimator.data import ground_truth_states
from defcorn_agent.grounding.commands import parse_command
from defcorn_agent.grounding.ground import ClipLike, GroundingConfig, ground
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.state import ObjectState
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS
from defcorn_env.tasks.commands import referring_phrases

PAPER = {"ray_s": 0.088, "occ_s": 0.250}                        # the paper's grounding-time table
TARGETS = {"top1_gt": 0.90, "ray_s_gpu": 0.03, "speedup": 3.0}  # this project's
EstimateFn = Callable[[dict], tuple[ObjectState, np.ndarray]]   # scene record -> states (K,), keep (K,) bool

_VIEW_KEYS = ("rgb", "masks", "intrinsics", "extrinsics")


def scene_records(data: str | Path | None = None, count: int = 20, seed: int = 0,
                  image_size: tuple[int, int] = (64, 112)) -> Iterator[dict]:
    """Up to ``count`` scene records: from a ``defcorn-datagen scenes`` folder, or (``data`` None)
    generated on the fly from TEST-split shapes with seeds seed, seed + 1, ..."""
    if data is None:
        from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record

        config = dataclasses.replace(default_scene_config(), split="test", image_size=tuple(image_size))
        for i in range(count):
            yield generate_scene_record(config, seed + i)
        return
    from defcorn_env.datagen import ShardLoader

    for i, batch in enumerate(ShardLoader(data, 1, shuffle=False, device_put=False)):
        if i >= count:
            return
        yield {k: v[0] for k, v in batch.items()}


def valid_views(record: dict) -> dict:
    """The record with its view arrays cut to the valid views (the view mask is a prefix)."""
    v = int(record["num_views"])
    return {**record, **{k: record[k][:v] for k in _VIEW_KEYS}, "view_mask": record["view_mask"][:v]}


def record_states(params, config: OricornConfig, record: dict) -> ObjectState:
    """Ground-truth states (N,) of a record: f_enc of the true surface clouds, c and p from the record."""
    batch = {k: record[k][None] for k in ("points", "centroid", "rep_points", "object_mask")}
    return jax.tree.map(lambda x: x[0], ground_truth_states(params, config, batch))


def fetch_queries(record: dict) -> tuple[list[str], np.ndarray]:
    """Parsed target phrases of the env's fetch command for every uniquely nameable object that some
    view shows, and those objects' slots (Q,)."""
    slots = np.flatnonzero(record["object_mask"])
    colours = tuple(COLOURS)
    objects = [SimpleNamespace(category=CATEGORIES[record["category"][k]], colour_name=colours[record["colour"][k]],
                               material=MATERIALS[record["material"][k]]) for k in slots]
    seen = np.isin(slots + 1, record["masks"])
    chosen = [(parse_command(f"Fetch {p}.").target, k) for p, k, s in zip(referring_phrases(objects), slots, seen)
              if p is not None and s]
    return [p for p, _ in chosen], np.array([k for _, k in chosen], np.int64)


def ownership_counts(ownership: np.ndarray, masks: np.ndarray, stride: int) -> np.ndarray:
    """(agreeing, true object, owned) pixel counts of ownership (V, H', W') against the true instance
    masks (V, H, W), sampled at the stride grid's pixels (s // 2 + s i)."""
    h, w = ownership.shape[1:]
    true = masks[:, stride // 2::stride, stride // 2::stride][:, :h, :w].astype(np.int64)
    agree = (ownership == true) & (true > 0)
    return np.array([agree.sum(), (true > 0).sum(), (ownership > 0).sum()], np.int64)


def _nearest_true(states: ObjectState, chosen: np.ndarray, record: dict, match_radius: float) -> np.ndarray:
    """The true slot nearest to each chosen estimated slot's centroid, -1 beyond ``match_radius``."""
    true_c = np.where(record["object_mask"][:, None], record["centroid"], np.inf)
    dist = np.linalg.norm(np.asarray(states.c)[chosen][:, None] - true_c[None], axis=-1)   # (Q, N)
    return np.where(dist.min(axis=1) <= match_radius, dist.argmin(axis=1), -1)


def _timed(fn: Callable, repeats: int) -> tuple[object, list[float]]:
    out, times = None, []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return out, times


def evaluate_grounding(params, config: OricornConfig, clip: ClipLike, records: Iterable[dict], *,
                       estimate_fn: EstimateFn | None = None, options: GroundingConfig = GroundingConfig(),
                       timing_scenes: int = 5, repeats: int = 3, match_radius: float = 0.05,
                       progress: bool = True) -> dict:
    """Top-1 accuracy (ground-truth states; estimated states with ``estimate_fn``), ownership agreement
    with the true masks, and f_ray vs f_occ time per grounding on the first ``timing_scenes`` scenes.

    ``estimate_fn(record) -> (states (K,), keep (K,) bool)`` gets the record cut to its valid views.
    The f_occ path's numbers (``top1_gt_occ_path``, its ownership agreement) come from the timed scenes.
    Raises ValueError when no scene has an object to ground.
    """
    from tqdm import tqdm

    if timing_scenes < 1 or repeats < 1:
        raise ValueError(f"timing_scenes and repeats must be >= 1, got {timing_scenes}, {repeats}")
    occ_options = dataclasses.replace(options, method="occ")
    hits = {"gt": [], "estimated": [], "occ": []}
    counts = {"ray": np.zeros(3, np.int64), "occ": np.zeros(3, np.int64)}
    times = {"ray": [], "occ": [], "clip": []}
    warm: set = set()
    scenes = 0
    for record in tqdm(records, desc="grounding", disable=not progress):
        record = valid_views(record)
        phrases, slots = fetch_queries(record)
        if not len(phrases):
            continue
        scenes += 1
        timed = scenes <= timing_scenes
        start = time.perf_counter()
        features = np.asarray(clip.dense_features(record["rgb"]))
        text = np.asarray(clip.encode_text(phrases))
        times["clip"].append(time.perf_counter() - start)
        cams = (features, record["intrinsics"], record["extrinsics"], record["view_mask"])
        states = record_states(params, config, record)
        paths = {"ray": options, "occ": occ_options} if timed else {"ray": options}
        for name, opts in paths.items():
            run = functools.partial(ground, params, text, states, record["object_mask"], *cams, config=config,
                                    options=opts)
            key = (name, features.shape, text.shape)
            if key not in warm:
                jax.block_until_ready(run())
                warm.add(key)
            result, took = _timed(run, repeats if timed else 1)
            if timed:
                times[name].extend(took)
            counts[name] += ownership_counts(np.asarray(result.ownership), record["masks"], opts.stride)
            hits["gt" if name == "ray" else "occ"].extend(np.asarray(result.index) == slots)
        if estimate_fn is not None:
            est, keep = estimate_fn(record)
            result = ground(params, text, est, keep, *cams, config=config, options=options)
            matched = _nearest_true(est, np.asarray(result.index), record, match_radius)
            hits["estimated"].extend(matched == slots)

    if not scenes:
        raise ValueError("no scene shows a uniquely nameable object to ground")
    ray_s, occ_s = float(np.mean(times["ray"])), float(np.mean(times["occ"]))
    agreement = lambda c: {"recall": float(c[0] / max(c[1], 1)), "precision": float(c[0] / max(c[2], 1))}  # noqa: E731
    device = jax.devices()[0]
    return {
        "scenes": scenes, "phrases": len(hits["gt"]),
        "top1_gt": float(np.mean(hits["gt"])),
        "top1_estimated": float(np.mean(hits["estimated"])) if estimate_fn is not None else None,
        "top1_gt_occ_path": float(np.mean(hits["occ"])),
        "ownership_vs_true_masks": {"ray": agreement(counts["ray"]), "occ": agreement(counts["occ"])},
        "time_s": {"ray": ray_s, "ray_std": float(np.std(times["ray"])), "occ": occ_s,
                   "occ_std": float(np.std(times["occ"])), "speedup": occ_s / ray_s,
                   "clip_features_and_text": float(np.mean(times["clip"])), "timed_scenes": min(timing_scenes, scenes)},
        "device": f"{device.platform}:{device.device_kind}",
        "options": dataclasses.asdict(options), "paper": PAPER, "targets": TARGETS,
    }


def estimator_states(weights: str | Path, seed: int = 0, samples: int = 8) -> EstimateFn:
    """estimate_fn of DEF's estimator weights: of ``samples`` diffusion sample sets the most confident one
    (``Estimate.ranked``), its kept slots."""
    from defcorn_agent.estimator.diffusion import estimate
    from defcorn_agent.estimator.weights import load_estimator

    params, config, _ = load_estimator(weights)

    def estimate_fn(record: dict) -> tuple[ObjectState, np.ndarray]:
        result = estimate(params, record["rgb"], record["intrinsics"], record["extrinsics"], record["view_mask"],
                          config=config, key=jax.random.PRNGKey(seed + int(record["seed"])), num_samples=samples)
        best = result.ranked(1)
        return jax.tree.map(lambda x: x[0], best.states), np.asarray(best.keep[0])

    return estimate_fn


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``defcorn-eval grounding``."""
    parser.add_argument("--weights", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--clip", default=None, help="a load_clip spec (default: the shipped assets/clip)")
    parser.add_argument("--estimator", type=Path, default=None,
                        help="estimator weights: also ground among DEF's estimated states")
    parser.add_argument("--data", type=Path, default=None,
                        help="a defcorn-datagen scenes folder made with --split test (default: generate test scenes)")
    parser.add_argument("--scenes", type=int, default=20, help="scenes to evaluate")
    parser.add_argument("--seed", type=int, default=0, help="first seed of generated scenes")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 112), metavar=("H", "W"),
                        help="image size of generated scenes")
    parser.add_argument("--stride", type=int, default=1, help="ownership on every stride-th pixel")
    parser.add_argument("--occ-samples", type=int, default=32, help="f_occ samples per ray on the DEF-oriON path")
    parser.add_argument("--timing-scenes", type=int, default=5, help="scenes that time both paths")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per path and scene")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def run(args: argparse.Namespace) -> dict:
    """``defcorn-eval grounding``: CLIP model, oriCORN weights and test scenes -> the numbers (a dict)."""
    from defcorn_agent.grounding.clip import load_clip
    from defcorn_agent.oricorn.weights import load_weights

    params, config, _ = load_weights(args.weights)
    records = scene_records(args.data, args.scenes, args.seed, tuple(args.size))
    return evaluate_grounding(params, config, load_clip(args.clip), records,
                              estimate_fn=estimator_states(args.estimator, args.seed) if args.estimator else None,
                              options=GroundingConfig(stride=args.stride, occ_samples=args.occ_samples),
                              timing_scenes=args.timing_scenes, repeats=args.repeats, progress=not args.no_progress)
