"""Estimation metrics: exact oriented-box IoU, symmetric yaw, AP matching, Chamfer."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from defcorn_agent.estimator import metrics as M
from defcorn_env.objects import CATEGORIES


def _box(centre=(0, 0, 0), extents=(0.1, 0.1, 0.1), yaw_deg=0.0):
    rot = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    return M.Box(np.asarray(centre, float), rot, np.asarray(extents, float))


def _cuboid_surface(extents, yaw_deg=0.0, centre=(0, 0, 0), n=3000, seed=0):
    """Points on the faces of a cuboid (area-uniform)."""
    rng = np.random.default_rng(seed)
    e = np.asarray(extents, float) / 2
    pts = rng.uniform(-e, e, (n, 3))
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = e[face] * rng.choice([-1.0, 1.0], n)
    return pts @ Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix().T + np.asarray(centre)


def _cylinder_surface(radius, height, centre=(0, 0, 0), n=3000, seed=0):
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.where(rng.random(n) < 0.5, radius, radius * np.sqrt(rng.random(n)))
    z = np.where(r < radius, rng.choice([-height / 2, height / 2], n), rng.uniform(-height / 2, height / 2, n))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1) + np.asarray(centre)


def test_symmetric_categories_follow_the_object_library():
    assert M.SYMMETRIC_CATEGORIES == {"bowl", "bottle", "cup", "can"} < set(CATEGORIES)


def test_iou_identical_disjoint_and_half_shift():
    a = _box(extents=(0.1, 0.2, 0.3), yaw_deg=30)
    assert M.box_iou_3d(a, a) == pytest.approx(1.0, abs=1e-9)
    assert M.box_iou_3d(a, _box(centre=(1.0, 0, 0))) == 0.0
    assert M.box_iou_3d(_box(), _box(centre=(0.11, 0, 0))) == pytest.approx(0.0, abs=1e-12)  # near, apart
    # Shifted by half a side: intersection 1/2, union 3/2.
    assert M.box_iou_3d(_box(), _box(centre=(0.05, 0, 0))) == pytest.approx(1 / 3, abs=1e-9)
    # Shifted in all axes by half: intersection 1/8, union 2 - 1/8.
    assert M.box_iou_3d(_box(), _box(centre=(0.05, 0.05, 0.05))) == pytest.approx((1 / 8) / (15 / 8), abs=1e-9)


def test_iou_rotated_about_z():
    square = _box(extents=(0.1, 0.1, 0.25))
    assert M.box_iou_3d(square, _box(extents=(0.1, 0.1, 0.25), yaw_deg=90)) == pytest.approx(1.0, abs=1e-9)
    # 45°: the footprints meet in a regular octagon of area 2(sqrt2 - 1) s^2 -> IoU 1/sqrt2.
    assert M.box_iou_3d(square, _box(extents=(0.1, 0.1, 0.25), yaw_deg=45)) == pytest.approx(2**-0.5, abs=1e-7)
    # A 1 x 2 footprint turned 90° about its centre: overlap 1 x 1 of union 3.
    rect = _box(extents=(0.1, 0.2, 0.1))
    assert M.box_iou_3d(rect, _box(extents=(0.1, 0.2, 0.1), yaw_deg=90)) == pytest.approx(1 / 3, abs=1e-9)


def test_iou_of_tilted_boxes_and_both_exact_paths_agree():
    # Third axes not parallel (general 3-D path): a cube turned 90° about x, shifted by half -> 1/3;
    # a 0.25 x 0.1 x 0.1 bar against itself turned 45° about its long axis -> 1/sqrt2.
    about_x = lambda deg: Rotation.from_euler("x", deg, degrees=True).as_matrix()
    cube = _box()
    turned = M.Box(np.array([0.05, 0, 0]), about_x(90), cube.extents)
    assert M.box_iou_3d(cube, turned) == pytest.approx(1 / 3, abs=1e-9)
    bar = _box(extents=(0.25, 0.1, 0.1))
    assert M.box_iou_3d(bar, M.Box(bar.centre, about_x(45), bar.extents)) == pytest.approx(2**-0.5, abs=1e-9)
    # A common tilt keeps the IoU (parallel third axes: footprint x height path).
    tilt = Rotation.from_euler("xyz", [30, -50, 10], degrees=True).as_matrix()
    moved = lambda box: M.Box(tilt @ box.centre, tilt @ box.rotation, box.extents)
    assert M.box_iou_3d(moved(cube), moved(_box(centre=(0.05, 0, 0)))) == pytest.approx(1 / 3, abs=1e-7)
    # Gravity-aligned pairs (footprint x height path) match the 3-D boolean.
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = _box(rng.uniform(-0.03, 0.03, 3), rng.uniform(0.02, 0.15, 3), rng.uniform(0, 360))
        b = _box(rng.uniform(-0.03, 0.03, 3), rng.uniform(0.02, 0.15, 3), rng.uniform(0, 360))
        inter = (M._solid(a) ^ M._solid(b)).volume()
        assert M.box_iou_3d(a, b) == pytest.approx(inter / (a.volume + b.volume - inter), abs=1e-7)


def test_symmetric_iou_is_yaw_free_for_the_target():
    pred = _box(extents=(0.06, 0.07, 0.12), yaw_deg=10)
    target = _box(extents=(0.06, 0.07, 0.12), yaw_deg=63)
    plain = M.box_iou_3d(pred, target)
    assert plain < 0.8
    assert M.box_iou_3d(pred, target, symmetric=True) == pytest.approx(1.0, abs=1e-7)
    # Swapped side pairing (90° off) is found too, and the best is never below the plain IoU.
    swapped = _box(extents=(0.07, 0.06, 0.12), yaw_deg=-47)
    assert M.box_iou_3d(pred, swapped, symmetric=True) == pytest.approx(1.0, abs=1e-7)
    shifted = _box(centre=(0.02, 0.01, 0.0), extents=(0.05, 0.09, 0.1), yaw_deg=71)
    assert M.box_iou_3d(pred, shifted, symmetric=True) >= M.box_iou_3d(pred, shifted) - 1e-12


def test_symmetric_categories_use_the_yaw_free_iou_in_matching():
    pred = [[M.Prediction(_box(extents=(0.1, 0.2, 0.1)), 0.9)]]
    turned = _box(extents=(0.1, 0.2, 0.1), yaw_deg=90)  # IoU 1/3 unless yaw is free
    assert M.average_precision(pred, [[M.GroundTruth(turned, "can")]], 0.5) == pytest.approx(1.0)
    assert M.average_precision(pred, [[M.GroundTruth(turned, "mug")]], 0.5) == 0.0


def test_gravity_aligned_box_recovers_a_yawed_cuboid():
    pts = _cuboid_surface((0.12, 0.05, 0.08), yaw_deg=37, centre=(0.3, -0.2, 0.04))
    box = M.oriented_box(pts)
    np.testing.assert_allclose(box.rotation[:, 2], [0, 0, 1], atol=1e-12)
    assert np.linalg.det(box.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(box.centre, [0.3, -0.2, 0.04], atol=2e-3)
    np.testing.assert_allclose(sorted(box.extents[:2]), [0.05, 0.12], atol=2e-3)
    assert box.extents[2] == pytest.approx(0.08, abs=2e-3)
    assert M.box_iou_3d(box, _box((0.3, -0.2, 0.04), (0.12, 0.05, 0.08), 37)) > 0.95
    free = M.oriented_box(pts, up=None)
    assert np.linalg.det(free.rotation) == pytest.approx(1.0)
    assert free.volume == pytest.approx(0.12 * 0.05 * 0.08, rel=0.05)


def test_ap_perfect_none_and_a_leading_false_positive():
    gts = [[M.GroundTruth(_box((0.3 * j, 0, 0)), "mug") for j in range(3)] for _ in range(4)]
    perfect = [[M.Prediction(g.box, 0.5 + 0.1 * j) for j, g in enumerate(scene)] for scene in gts]
    assert M.average_precision(perfect, gts, 0.5) == pytest.approx(1.0)
    assert M.average_precision([[] for _ in gts], gts, 0.25) == 0.0
    # Two targets; ranked: FP (0.9), TP (0.8), TP (0.7) -> precision 0, 1/2, 2/3 at recall 0, 1/2, 1;
    # the envelope is 2/3 over the whole recall range.
    two = [[M.GroundTruth(_box((0, 0, 0)), "camera"), M.GroundTruth(_box((0.5, 0, 0)), "camera")]]
    ranked = [[M.Prediction(_box((0.25, 0.3, 0)), 0.9), M.Prediction(two[0][0].box, 0.8),
               M.Prediction(two[0][1].box, 0.7)]]
    assert M.average_precision(ranked, two, 0.5) == pytest.approx(2 / 3)
    # A duplicate of a matched target is a false positive; a wrong category never matches.
    dup = [[M.Prediction(two[0][0].box, 0.9), M.Prediction(two[0][0].box, 0.8)]]
    assert M.average_precision(dup, two, 0.5) == pytest.approx(0.5)
    wrong = [[M.Prediction(g.box, 0.9, "mug") for g in two[0]]]
    assert M.average_precision(wrong, two, 0.25) == 0.0


def test_match_takes_the_best_unmatched_target():
    ious = [np.array([[0.6, 0.9], [0.55, 0.8]])]
    tp, pairs = M._match([[0.9, 0.8]], ious, 0.5)
    assert tp.tolist() == [True, True]
    assert pairs == [(0, 0, 1), (0, 1, 0)]
    with pytest.raises(ValueError):
        M._match([[0.9]], [np.array([[0.6]])], 0.0)


def test_chamfer_zero_for_identical_and_known_offset():
    pts = np.random.default_rng(0).normal(size=(500, 3))
    assert M.chamfer_distance(pts, pts) == 0.0
    grid = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert M.chamfer_distance(grid, grid + [0, 0, 0.1]) == pytest.approx(0.1)


def test_evaluate_scenes_end_to_end():
    rng = np.random.default_rng(3)
    gt_points, gt_cats, pred_points, confs = [], [], [], []
    for s in range(3):
        cans = [_cylinder_surface(0.03, 0.12, (0.2 * j, 0.1 * s, 0.06), seed=10 * s + j) for j in range(2)]
        mug = _cuboid_surface((0.12, 0.06, 0.1), yaw_deg=20 * s, centre=(0.5, 0, 0.05), seed=s)
        gt_points.append(cans + [mug])
        gt_cats.append(["can", "can", "mug"])
        # Good can estimates, the mug turned 90° (IoU < 0.5 but > 0.25), one spurious object.
        noisy = [c + rng.normal(0, 1e-3, c.shape) for c in cans]
        turned = _cuboid_surface((0.12, 0.06, 0.1), yaw_deg=20 * s + 90, centre=(0.5, 0, 0.05), seed=s + 7)
        spurious = _cuboid_surface((0.05, 0.05, 0.05), centre=(1.0, 1.0, 0.025), seed=s)
        pred_points.append(noisy + [turned, spurious])
        confs.append([0.9, 0.8, 0.7, 0.1])
    out = M.evaluate_scenes(pred_points, confs, gt_points, gt_cats)
    assert out["num_scenes"] == 3 and out["num_ground_truth"] == 9 and out["num_predictions"] == 12
    assert out["num_matched25"] == 9 and out["num_matched50"] == 6
    # IoU25: 9 TPs ranked first -> AP 1. IoU50: cans (0.9, 0.8) TP, mugs (0.7) FP, spurious (0.1) FP.
    assert out["AP25"] == pytest.approx(1.0)
    assert out["AP50"] == pytest.approx(6 / 9)
    assert 0 < out["chamfer50"] < 3e-3 < out["chamfer_mean"]
    with pytest.raises(ValueError):
        M.evaluate_scenes(pred_points[:2], confs, gt_points, gt_cats)
