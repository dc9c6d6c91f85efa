"""The estimation benchmark: AP at 3D IoU 0.25 / 0.5 and Chamfer on held-out scenes, with timings.

Each scene of a ``defcorn-datagen scenes`` folder (use ``--split test``: novel shapes) goes through
``diffusion.estimate`` with B sample sets; the set with the highest mean confidence of its kept
slots is scored (refinement, when given, re-ranks the sets by mask IoU instead). Every kept slot
becomes a surface cloud sampled from f_occ, and boxes / IoU / AP come from ``metrics``. Timings
are wall-clock per scene after a warm-up scene (compilation excluded), on the default device.
``evaluate_targets`` scores the training targets themselves the same way: the ceiling of the table.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from defcorn_agent.estimator.config import EstimatorConfig
from defcorn_agent.estimator.data import ground_truth_states
from defcorn_agent.estimator.diffusion import Estimate, estimate
from defcorn_agent.estimator.metrics import evaluate_scenes
from defcorn_agent.oricorn.surface import occupancy_point_cloud
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import occupancy
from defcorn_agent.oricorn.state import ObjectState
from defcorn_env.objects import CATEGORIES

PAPER = {"AP25": 0.528, "AP50": 0.109, "total_s": 0.349}   # DEF-oriCORN, the paper's estimation table
TARGETS = {"AP25": 0.70, "AP50": 0.30, "total_s": 0.10,      # this project's, on one GPU
           "centre_error_median_m": 0.015, "within_2cm": 0.85, "phantom_share": 0.10}


def make_refiner(params, config: EstimatorConfig, oricorn_params, oricorn_config: OricornConfig, steps: int = 100,
                 stride: int = 2, sets: int | None = None) -> Callable[[dict, Estimate], tuple[Estimate, np.ndarray]]:
    """refine_fn for ``evaluate_estimator``: f_seg's foreground masks as targets, f_ray-rendered masks fitted
    by ``refine.refine`` on a grid of ``stride``; returns the refined estimate and each set's final soft IoU.

    ``sets``: refine only that many of the B sets, those of highest mean kept confidence (None: all);
    the estimate returned then holds just those sets. Cost is linear in sets x steps / stride².
    """
    import functools

    from defcorn_agent.estimator import model
    from defcorn_agent.estimator.refine import refine
    from defcorn_agent.oricorn.model import ray

    ray_fn = functools.partial(ray, oricorn_params, config=oricorn_config)  # one object: refine's jit keys on it

    def refine_fn(record: dict, result: Estimate) -> tuple[Estimate, np.ndarray]:
        cams = (record["intrinsics"], record["extrinsics"], record["view_mask"])
        target = model.foreground_probability(params, record["rgb"], *cams, config=config)
        if sets is not None:
            result = result.ranked(sets)
        out = refine(ray_fn, result.states, result.keep, target, *cams, steps=steps, stride=stride,
                     top_h=min(2, result.keep.shape[0]))
        return result._replace(states=jax.block_until_ready(out.states)), np.asarray(out.iou)

    return refine_fn


def _score_scenes(predict: Callable[[int, dict], tuple[ObjectState, np.ndarray, np.ndarray]], oricorn_params,
                  oricorn_config: OricornConfig, scenes: str | Path, max_scenes: int | None, num_points: int,
                  seed: int, progress: bool, minutes: float | None) -> dict:
    """evaluate_scenes' numbers over (up to ``max_scenes``) scenes of a folder, stopping after the scene in
    which ``minutes`` of wall time run out. predict(i, record) -> (states with leading (N,), kept slot
    indices, their confidences); each kept slot becomes a cloud sampled from f_occ; ``centre_metrics`` of the
    kept slots' c against the true centroids join the numbers."""
    from tqdm import tqdm

    from defcorn_env.datagen import ShardLoader

    occ_fn = lambda s, q: occupancy(oricorn_params, s, q, oricorn_config)  # noqa: E731
    clouds = jax.jit(jax.vmap(lambda s, k: occupancy_point_cloud(occ_fn, s, k, num_points)))
    loader = ShardLoader(scenes, 1, shuffle=False, device_put=False)
    total = loader.num_items if max_scenes is None else min(max_scenes, loader.num_items)
    preds, confs, gts, cats, centres, truths = [], [], [], [], [], []
    key, deadline = jax.random.PRNGKey(seed), time.perf_counter() + 60 * (minutes if minutes is not None else np.inf)
    for i, batch in enumerate(tqdm(loader, total=total, desc="estimation", disable=not progress)):
        if i >= total or (i and time.perf_counter() > deadline):
            break
        record = {k: v[0] for k, v in batch.items()}
        states, kept, confidences = predict(i, record)
        keys = jax.random.split(jax.random.fold_in(key, 10**6 + i), states.c.shape[0])
        points = np.asarray(clouds(states, keys))
        preds.append([points[k] for k in kept])
        confs.append([float(c) for c in confidences])
        valid = np.flatnonzero(record["object_mask"])
        gts.append([record["points"][k] for k in valid])
        cats.append([CATEGORIES[int(record["category"][k])] for k in valid])
        centres.append(np.asarray(states.c)[kept])
        truths.append(record["centroid"][valid])
    return {**evaluate_scenes(preds, confs, gts, cats), **centre_metrics(centres, truths)}


def evaluate_estimator(params, config: EstimatorConfig, oricorn_params, oricorn_config: OricornConfig,
                       scenes: str | Path, num_samples: int = 1, max_scenes: int | None = None,
                       refine_fn: Callable[[dict, Estimate], tuple[Estimate, np.ndarray]] | None = None,
                       num_points: int = 512, seed: int = 0, progress: bool = True,
                       minutes: float | None = None, threshold: float | None = None) -> dict:
    """The benchmark numbers over (up to ``max_scenes``) scenes of a folder, stopping after the scene in
    which ``minutes`` of wall time (compilation included) run out.

    refine_fn(record, estimate) -> (refined estimate, per-set scores (B,)): optional; the best-scoring set is used.
    ``threshold``: the confidence threshold epsilon (default the config's), for renewal and keeping alike.
    Returns evaluate_scenes' numbers plus inference_s / refinement_s / total_s (mean per scene) and the
    paper's numbers and targets for comparison.
    """
    key, times = jax.random.PRNGKey(seed), []

    def predict(i: int, record: dict):
        args = (params, record["rgb"], record["intrinsics"], record["extrinsics"], record["view_mask"])
        run = lambda: jax.block_until_ready(estimate(*args, config=config, key=jax.random.fold_in(key, i),  # noqa: E731
                                                     num_samples=num_samples, threshold=threshold))
        if i == 0:  # compile outside the timings
            warm = run()
            if refine_fn is not None:
                jax.block_until_ready(refine_fn(record, warm))
        start = time.perf_counter()
        result = run()
        inference = time.perf_counter() - start
        refinement, best = 0.0, int(np.argmax(result.set_scores()))
        if refine_fn is not None:
            start = time.perf_counter()
            result, scores = refine_fn(record, result)
            refinement, best = time.perf_counter() - start, int(np.argmax(scores))
        times.append((inference, refinement))
        kept = np.flatnonzero(np.asarray(result.keep[best]))
        return jax.tree.map(lambda x: x[best], result.states), kept, np.asarray(result.confidence[best])[kept]

    numbers = _score_scenes(predict, oricorn_params, oricorn_config, scenes, max_scenes, num_points, seed,
                            progress, minutes)
    inference_s, refinement_s = (float(np.mean(t)) for t in zip(*times))
    return {**numbers, "inference_s": inference_s, "refinement_s": refinement_s,
            "total_s": inference_s + refinement_s, "num_samples": num_samples, "variant": config.variant,
            "threshold": config.conf_threshold if threshold is None else threshold,
            "num_scenes_timed": len(times), "device": _device(), "paper": PAPER, "targets": TARGETS}


def evaluate_targets(oricorn_params, oricorn_config: OricornConfig, scenes: str | Path, max_scenes: int | None = None,
                     num_points: int = 512, seed: int = 0, progress: bool = True, minutes: float | None = None) -> dict:
    """The ceiling of any estimator trained on these targets: the same numbers for the training targets
    themselves (f_enc of each true surface cloud, every object kept at confidence 1).

    What it loses against 1.0 is oriCORN's: f_occ's decoded shapes (e.g. thin walls) and the box fit.
    """
    def predict(_: int, record: dict):
        batch = {k: v[None] for k, v in record.items() if isinstance(v, np.ndarray)}
        states = jax.tree.map(lambda x: x[0], ground_truth_states(oricorn_params, oricorn_config, batch))
        kept = np.flatnonzero(record["object_mask"])
        return states, kept, np.ones(len(kept))

    numbers = _score_scenes(predict, oricorn_params, oricorn_config, scenes, max_scenes, num_points, seed,
                            progress, minutes)
    return {**numbers, "variant": "oracle targets", "device": _device(), "paper": PAPER, "targets": TARGETS}


MATCH_RADIUS = 0.05  # m: a predicted centre within this of a true centroid (Hungarian) is that object's


def centre_metrics(predicted: list[np.ndarray], true: list[np.ndarray], radius: float = MATCH_RADIUS) -> dict:
    """Centre accuracy over scenes: per scene predicted centres (P, 3) and true centroids (K, 3) are
    matched by the Hungarian method on distance; pairs farther than ``radius`` do not count.

    Returns the median matched error (m), the share of objects matched within 2 cm and within ``radius``,
    the objects left unmatched (missed or merged into another's estimate) and the predictions left
    unmatched (phantoms, or pieces of a split object), with their share of all predictions.
    """
    from scipy.optimize import linear_sum_assignment

    errors, objects, predictions, matched = [], 0, 0, 0
    for pred, gt in zip(predicted, true):
        pred, gt = np.asarray(pred).reshape(-1, 3), np.asarray(gt).reshape(-1, 3)
        objects, predictions = objects + len(gt), predictions + len(pred)
        if not len(pred) or not len(gt):
            continue
        cost = np.linalg.norm(gt[:, None] - pred[None], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        close = cost[rows, cols] <= radius
        matched += int(close.sum())
        errors += cost[rows, cols][close].tolist()
    errors = np.asarray(errors)
    return {"objects": objects, "predictions": predictions, "matched": matched,
            "centre_error_median_m": float(np.median(errors)) if len(errors) else float("nan"),
            "within_2cm": float((errors <= 0.02).sum() / max(objects, 1)),
            "recall_matched": matched / max(objects, 1),
            "unmatched_objects": objects - matched, "unmatched_predictions": predictions - matched,
            "phantom_share": (predictions - matched) / max(predictions, 1)}


def evaluate_perception(perception, oricorn_params, oricorn_config: OricornConfig, scenes: str | Path,
                        max_scenes: int | None = None, true_masks: bool = False, num_points: int = 512,
                        seed: int = 0, progress: bool = True, minutes: float | None = None) -> dict:
    """The benchmark numbers of a ``perception.Perception`` (any method) over the scenes of a folder: AP and
    Chamfer (``evaluate_scenes``), ``centre_metrics``, and the seconds per scene (after a warm-up scene).

    The best hypothesis is scored, every slot it keeps at its confidence (``Hypotheses.confidence``).
    ``true_masks``: the hull carves the scenes' true foreground masks instead of the segmentation net's
    (the ceiling of the masks; the boundaries come from the true instance masks).
    A scene in which perception sees nothing (``NothingSeenError``) counts with no prediction.
    """
    from defcorn_agent.perception import NothingSeenError, placeholder_states
    from defcorn_env.scenes.spec import SceneSpec
    from defcorn_env.tasks.motion import box_array

    times, nothing = [], []
    empty = placeholder_states(oricorn_config)

    def predict(i: int, record: dict):
        views = np.flatnonzero(record["view_mask"])
        args = (record["rgb"][views], record["intrinsics"][views], record["extrinsics"][views],
                box_array(SceneSpec.from_json(str(record["scene_json"]))))
        extra = {}
        if true_masks:
            from defcorn_agent.segmentation import boundary_target

            masks = record["masks"][views]
            extra = {"foreground": (masks > 0).astype(np.float32),
                     "boundary": np.asarray(boundary_target(masks), np.float32)}
        try:
            if i == 0:
                perception(*args, **extra)  # compile outside the timings
            hyp = perception(*args, **extra)
        except NothingSeenError:
            nothing.append(i)
            return jax.tree.map(lambda x: x[0], empty), np.zeros(0, int), np.zeros(0)
        times.append(hyp.seconds)
        kept = np.flatnonzero(hyp.mask[0])
        return jax.tree.map(lambda x: x[0], hyp.states), kept, hyp.confidence[0, kept]

    numbers = _score_scenes(predict, oricorn_params, oricorn_config, scenes, max_scenes, num_points, seed,
                            progress, minutes)
    return {**numbers, "total_s": float(np.mean(times)) if times else float("nan"),
            "method": perception.config.method, "true_masks": true_masks, "num_scenes_timed": len(times),
            "scenes_with_nothing_seen": nothing,
            "device": _device(), "paper": PAPER, "targets": TARGETS}


def _device() -> str:
    device = jax.devices()[0]
    return f"{device.platform}:{device.device_kind}"
