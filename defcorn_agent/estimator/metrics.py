"""Estimation metrics of the paper: AP at 3-D IoU of oriented boxes, and Chamfer distance.

The pipeline (paper, estimation experiment and appendix "point cloud sampling"): sample a surface
cloud of each estimated state from f_occ (``oricorn.surface.occupancy_point_cloud``); fit one oriented box to it and
one to the true surface cloud, the same way (``oriented_box``); score box pairs by exact 3-D IoU
(``box_iou_3d``, best over rotations about the vertical axis for the symmetric categories); match
greedily by confidence and integrate precision over recall (``average_precision``); report the
Chamfer distance of the matched clouds (``chamfer_distance``). ``evaluate_scenes`` does all of it.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError, cKDTree

from defcorn_env.objects import SYMMETRIC_CATEGORIES



class Box(NamedTuple):
    """An oriented box: world point x = centre + rotation @ local, |local_i| <= extents_i / 2."""

    centre: np.ndarray    # (3,)
    rotation: np.ndarray  # (3, 3), columns = box axes, det +1
    extents: np.ndarray   # (3,) full side lengths, metres

    @property
    def volume(self) -> float:
        return float(np.prod(self.extents))


class Prediction(NamedTuple):
    """One estimated object; ``category`` None = class-agnostic (matches a target of any category)."""

    box: Box
    confidence: float
    category: str | None = None


class GroundTruth(NamedTuple):
    """One true object; its category decides the symmetric IoU."""

    box: Box
    category: str


def oriented_box(points, up: Sequence[float] | None = (0.0, 0.0, 1.0)) -> Box:
    """The oriented box of a point cloud (P, 3); predicted and true clouds both go through this.

    ``up`` given (default, world z): a gravity-aligned box, the definition for objects resting
    upright on supports. Its third axis is ``up``; the yaw is that of the minimum-area rectangle of
    the clouds' projection on the plane normal to ``up`` (exact, over the 2-D convex hull's edges);
    the height spans the min/max along ``up``. ``up=None``: trimesh's minimum-volume 3-D box
    (``trimesh.bounds.oriented_bounds``), for objects in arbitrary orientations.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if up is None:
        to_origin, extents = trimesh.bounds.oriented_bounds(pts)
        pose = np.linalg.inv(to_origin)
        return Box(pose[:3, 3], pose[:3, :3], np.asarray(extents, dtype=np.float64))
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    e_a = np.cross(u, np.eye(3)[np.argmin(np.abs(u))])
    e_a /= np.linalg.norm(e_a)
    e_b = np.cross(u, e_a)
    yaw = _min_area_rectangle_angle(pts @ np.stack([e_a, e_b], axis=1))
    e1 = np.cos(yaw) * e_a + np.sin(yaw) * e_b
    rotation = np.stack([e1, np.cross(u, e1), u], axis=1)
    local = pts @ rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    return Box(rotation @ ((lo + hi) / 2), rotation, hi - lo)


def _min_area_rectangle_angle(xy: np.ndarray) -> float:
    """Direction (radians, in [0, pi/2)) of the first side of the minimum-area enclosing rectangle."""
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # collinear or < 3 points: the principal direction is exact
        _, _, vt = np.linalg.svd(xy - xy.mean(axis=0))
        return float(np.arctan2(vt[0, 1], vt[0, 0]) % (np.pi / 2))
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.arctan2(edges[:, 1], edges[:, 0]) % (np.pi / 2)
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    along = cos * hull[None, :, 0] + sin * hull[None, :, 1]
    across = -sin * hull[None, :, 0] + cos * hull[None, :, 1]
    areas = np.ptp(along, axis=1) * np.ptp(across, axis=1)
    return float(angles[np.argmin(areas)])


def _solid(box: Box) -> manifold3d.Manifold:
    pose = np.concatenate([box.rotation, box.centre[:, None]], axis=1)
    return manifold3d.Manifold.cube(tuple(box.extents), center=True).transform(pose)


def _intersection_volume(a: Box, b: Box) -> float:
    """Exact: a 3-D manifold3d boolean; for parallel third axes, footprint area x height overlap."""
    if a.rotation[:, 2] @ b.rotation[:, 2] < 1 - 1e-9:
        return (_solid(a) ^ _solid(b)).volume()
    offset = a.rotation.T @ (b.centre - a.centre)  # b in a's frame
    half_a, half_b = a.extents[2] / 2, b.extents[2] / 2
    height = min(half_a, offset[2] + half_b) - max(-half_a, offset[2] - half_b)
    if height <= 0:
        return 0.0
    scale = max(a.extents[:2].max(), b.extents[:2].max())  # 2-D booleans work on a fixed grid: use O(1) units
    turn = (a.rotation.T @ b.rotation)[:2, :2]
    foot_a = manifold3d.CrossSection.square(tuple(a.extents[:2] / scale), center=True)
    foot_b = manifold3d.CrossSection.square(tuple(b.extents[:2] / scale), center=True).transform(
        np.concatenate([turn, offset[:2, None] / scale], axis=1))
    return (foot_a ^ foot_b).area() * scale**2 * height


def _exact_iou(a: Box, b: Box) -> float:
    inter = _intersection_volume(a, b)
    return float(inter / (a.volume + b.volume - inter))


def _rotate_about_own_axis(box: Box, angle: float) -> Box:
    axis = box.rotation[:, 2]
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
    return Box(box.centre, turn @ box.rotation, box.extents)


def box_iou_3d(a: Box, b: Box, symmetric: bool = False, yaw_steps: int = 18) -> float:
    """Exact 3-D IoU of two oriented boxes (manifold3d booleans, see ``_intersection_volume``).

    ``symmetric``: b's object is rotationally symmetric about b's third axis (``up`` for
    ``oriented_box`` boxes), so b's yaw is arbitrary; the IoU is the best over b rotated about that
    axis through its centre (Objectron's protocol, as in the paper), tried at the yaw that aligns b's
    first axis with a's and at steps of 90° / ``yaw_steps`` from it over half a turn (a box repeats
    every half turn), which includes both axis-aligned pairings. Degenerate boxes score 0. Boxes
    with parallel third axes go through 2-D polygon booleans (Clipper2's fixed grid: relative error
    ~1e-8), others through the 3-D mesh boolean.
    """
    if a.volume <= 0 or b.volume <= 0:
        return 0.0
    if np.linalg.norm(a.centre - b.centre) >= (np.linalg.norm(a.extents) + np.linalg.norm(b.extents)) / 2:
        return 0.0  # bounding spheres apart
    if not symmetric:
        return _exact_iou(a, b)
    axis, first = b.rotation[:, 2], b.rotation[:, 0]
    target = a.rotation[:, 0] - (a.rotation[:, 0] @ axis) * axis
    aligned = float(np.arctan2(np.cross(first, target) @ axis, first @ target))
    yaws = aligned + np.arange(2 * yaw_steps) * (np.pi / 2 / yaw_steps)
    return max(_exact_iou(a, _rotate_about_own_axis(b, yaw)) for yaw in yaws)


def iou_matrix(predictions: Sequence[Prediction], ground_truth: Sequence[GroundTruth],
               yaw_steps: int = 18) -> np.ndarray:
    """(P, G) IoUs of one scene; -1 where a prediction's category rules the target out."""
    ious = np.full((len(predictions), len(ground_truth)), -1.0)
    for i, pred in enumerate(predictions):
        for j, gt in enumerate(ground_truth):
            if pred.category is None or pred.category == gt.category:
                ious[i, j] = box_iou_3d(pred.box, gt.box, gt.category in SYMMETRIC_CATEGORIES, yaw_steps)
    return ious


def _match(confidences: Sequence[Sequence[float]], ious: Sequence[np.ndarray], threshold: float):
    """Greedy matching over a dataset, most confident prediction first (stable on ties).

    Each prediction takes the unmatched target of highest IoU >= threshold in its scene (NOCS /
    ShAPO's rule, as the paper states) or is a false positive. Returns the true-positive flags in
    confidence order and the matched (scene, prediction, target) triples.
    """
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in (0, 1], got {threshold}")
    flat = [(s, i, conf) for s, scene in enumerate(confidences) for i, conf in enumerate(scene)]
    order = np.argsort([-conf for _, _, conf in flat], kind="stable")
    taken = [np.zeros(m.shape[1], dtype=bool) for m in ious]
    tp = np.zeros(len(flat), dtype=bool)
    pairs = []
    for rank, k in enumerate(order):
        s, i, _ = flat[k]
        row = np.where(taken[s], -1.0, ious[s][i])
        if row.size and row.max() >= threshold:
            j = int(np.argmax(row))
            taken[s][j] = tp[rank] = True
            pairs.append((s, i, j))
    return tp, pairs


def _ap_from_flags(tp: np.ndarray, num_targets: int) -> float:
    """VOC all-point interpolated AP: area under the precision envelope over recall."""
    if num_targets == 0:
        return float("nan")
    hits = np.cumsum(tp)
    recall = np.concatenate([[0.0], hits / num_targets, [1.0]])
    precision = np.concatenate([[0.0], hits / np.arange(1, tp.size + 1), [0.0]])
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall) * envelope[1:]))


def average_precision(predictions: Sequence[Sequence[Prediction]],
                      ground_truth: Sequence[Sequence[GroundTruth]],
                      iou_threshold: float, yaw_steps: int = 18) -> float:
    """AP over a dataset of scenes (lists of predictions and targets, scene by scene).

    One pooled ranking by confidence across scenes and categories (the estimator is
    class-agnostic; a prediction with a category only matches targets of it). NaN if there are
    no targets.
    """
    if len(predictions) != len(ground_truth):
        raise ValueError("predictions and ground_truth must list the same scenes")
    ious = [iou_matrix(p, g, yaw_steps) for p, g in zip(predictions, ground_truth)]
    tp, _ = _match([[p.confidence for p in scene] for scene in predictions], ious, iou_threshold)
    return _ap_from_flags(tp, sum(len(g) for g in ground_truth))


def chamfer_distance(points_a, points_b) -> float:
    """Chamfer-L1 of Occupancy Networks, metres: mean of the two mean nearest (unsquared) distances."""
    a = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    return float(0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()))


def evaluate_scenes(pred_points: Sequence[Sequence[np.ndarray]], pred_confidences: Sequence[Sequence[float]],
                    gt_points: Sequence[Sequence[np.ndarray]], gt_categories: Sequence[Sequence[str]],
                    pred_categories: Sequence[Sequence[str | None]] | None = None,
                    up: Sequence[float] | None = (0.0, 0.0, 1.0), yaw_steps: int = 18) -> dict:
    """The paper's estimation numbers from clouds, scene by scene.

    pred_points[s][i]: (P, 3) cloud of prediction i (e.g. ``occupancy_point_cloud``) with
    confidence pred_confidences[s][i]; gt_points[s][j]: (G, 3) true surface cloud of category
    gt_categories[s][j]. Boxes come from ``oriented_box(·, up)`` on both sides. Returns AP25 /
    AP50 and the mean Chamfer distance (metres) of the pairs matched at each threshold
    (``chamfer_mean`` at IoU 0.25, the paper's first column; ``chamfer50``; NaN without matches)
    plus counts.
    """
    if not len(pred_points) == len(pred_confidences) == len(gt_points) == len(gt_categories):
        raise ValueError("all per-scene inputs must list the same scenes")
    if pred_categories is None:
        pred_categories = [[None] * len(scene) for scene in pred_points]
    preds = [[Prediction(oriented_box(x, up), float(conf), cat) for x, conf, cat in zip(xs, confs, cats, strict=True)]
             for xs, confs, cats in zip(pred_points, pred_confidences, pred_categories, strict=True)]
    gts = [[GroundTruth(oriented_box(x, up), cat) for x, cat in zip(xs, cats, strict=True)]
           for xs, cats in zip(gt_points, gt_categories)]
    ious = [iou_matrix(p, g, yaw_steps) for p, g in zip(preds, gts)]
    confidences = [[p.confidence for p in scene] for scene in preds]
    num_targets = sum(len(g) for g in gts)
    out = {"num_scenes": len(gts), "num_predictions": sum(len(p) for p in preds), "num_ground_truth": num_targets}
    chamfer = {}  # matched (scene, prediction, target) -> distance, shared by both thresholds
    for name, threshold in (("25", 0.25), ("50", 0.5)):
        tp, pairs = _match(confidences, ious, threshold)
        for s, i, j in set(pairs) - chamfer.keys():
            chamfer[s, i, j] = chamfer_distance(pred_points[s][i], gt_points[s][j])
        distances = [chamfer[pair] for pair in pairs]
        out[f"AP{name}"] = _ap_from_flags(tp, num_targets)
        out["chamfer_mean" if name == "25" else "chamfer50"] = float(np.mean(distances)) if distances else float("nan")
        out[f"num_matched{name}"] = len(pairs)
    return out
