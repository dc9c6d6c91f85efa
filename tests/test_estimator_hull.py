"""The visual hull: the grid over the furniture, carving, splitting, phantoms, and its typed errors."""
import numpy as np
import pytest

from defcorn_agent.estimator.config import EstimatorInputError
from defcorn_agent.estimator.hull import (EmptyWorkspaceError, blobs, hull_objects, in_capsules, support_boxes,
                                          visual_hull, workspace_grid)
from defcorn_env import conventions as C

TABLE = np.array([[0.0, 0.0, 0.68, 0.4, 0.4, 0.02],      # a table top: its surface at z = 0.70
                  [0.3, 0.3, 0.34, 0.03, 0.03, 0.34]],   # a leg: no support
                 np.float32)


def _camera(position, target=(0.0, 0.0, 0.75), size=(96, 128), f=110.0):
    """OpenCV camera-to-world looking from ``position`` at ``target``."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    extr = np.eye(4)
    extr[:3, :3] = np.stack([x, y, z], axis=1)
    extr[:3, 3] = position
    return np.array([f, f, size[1] / 2, size[0] / 2], np.float32), extr.astype(np.float32)


def _instances(boxes, cams, size=(96, 128)):
    """Instance masks (V, H, W) of axis-aligned boxes (K, 6) seen by cameras: k + 1 = the nearest box hit."""
    out = np.zeros((len(cams), *size), np.int32)
    for v, (intr, extr) in enumerate(cams):
        origin, dirs = C.pixel_rays(intr, extr, *size)
        nearest = np.full(size, np.inf)
        for k, box in enumerate(boxes):
            lo, hi = box[:3] - box[3:], box[:3] + box[3:]
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (lo - origin) / dirs, (hi - origin) / dirs
            near = np.nanmax(np.minimum(t0, t1), axis=-1)
            far = np.nanmin(np.maximum(t0, t1), axis=-1)
            hit = (far >= np.maximum(near, 0)) & (near < nearest)
            out[v][hit], nearest[hit] = k + 1, near[hit]
    return out


CAMERAS = [_camera(p) for p in ([0.9, 0.0, 1.3], [0.0, 0.9, 1.3], [-0.6, -0.6, 1.4])]
OBJECTS = np.array([[0.10, 0.05, 0.75, 0.03, 0.03, 0.05], [-0.12, -0.08, 0.74, 0.04, 0.025, 0.04]], np.float32)


def _hull(objects=OBJECTS, cams=CAMERAS):
    fg = (_instances(objects, cams) > 0).astype(np.float32)
    intr = np.stack([c[0] for c in cams])
    extr = np.stack([c[1] for c in cams])
    return visual_hull(fg, intr, extr, np.ones(len(cams), bool), TABLE), fg, extr


def test_workspace_grid_is_the_space_above_the_support():
    assert len(support_boxes(TABLE)) == 1
    grid = workspace_grid(TABLE, voxel=0.02, max_height=0.2)
    centres = grid.centres(np.argwhere(grid.admissible))
    assert centres[:, 2].min() > 0.70 and centres[:, 2].max() < 0.91
    assert np.abs(centres[:, :2]).max() < 0.4


def test_hull_finds_two_boxes_at_their_centres():
    hull, fg, extr = _hull()
    objects = hull_objects(hull, blobs(fg), extr[:, :3, 3])
    assert len(objects) == 2
    centres = np.array([o.points.mean(0) for o in objects])
    errors = np.linalg.norm(centres[:, None] - OBJECTS[None, :, :3], axis=-1).min(axis=1)
    assert errors.max() < 0.015, errors


def test_an_excluded_capsule_carves_nothing():
    # the first box stands inside a capsule (the robot's link, say): only the second is found
    box = OBJECTS[0]
    capsule = (np.array([[box[:3] - [0, 0, 0.05], box[:3] + [0, 0, 0.05]]]), np.array([0.045]))
    fg = (_instances(OBJECTS, CAMERAS) > 0).astype(np.float32)
    intr, extr = np.stack([c[0] for c in CAMERAS]), np.stack([c[1] for c in CAMERAS])
    hull = visual_hull(fg, intr, extr, np.ones(len(CAMERAS), bool), TABLE, exclude=capsule)
    objects = hull_objects(hull, blobs(fg), extr[:, :3, 3])
    assert len(objects) == 1
    assert np.linalg.norm(objects[0].points.mean(0) - OBJECTS[1, :3]) < 0.015
    grid = workspace_grid(TABLE)
    near = grid.centres(np.argwhere(in_capsules(grid, *capsule)))
    assert len(near) and np.abs(near[:, :2] - box[:2]).max() <= 0.045 + 0.01 + 1e-6
    with pytest.raises(EstimatorInputError, match="exclude"):
        in_capsules(grid, np.full((1, 2, 3), np.nan), [0.1])


def test_touching_boxes_are_split_along_the_instance_boundaries_of_a_view():
    from defcorn_agent.segmentation import boundary_target

    touching = np.array([[0.0, 0.0, 0.75, 0.03, 0.03, 0.05], [0.0, 0.062, 0.75, 0.03, 0.03, 0.05]], np.float32)
    hull, fg, extr = _hull(touching)
    assert len(hull_objects(hull, blobs(fg), extr[:, :3, 3])) == 1       # no view shows a gap between them
    boundary = np.asarray(boundary_target(_instances(touching, CAMERAS)), np.float32)
    objects = hull_objects(hull, blobs(fg, boundary), extr[:, :3, 3])
    assert len(objects) == 2
    centres = np.sort(np.array([o.points.mean(0)[1] for o in objects]))
    assert np.abs(centres - touching[:, 1]).max() < 0.015, centres


def test_phantoms_where_silhouette_cones_cross_are_dropped():
    # two views at right angles, two boxes on a diagonal: their silhouette cones also cross in two empty places
    cams = [_camera([1.2, 0.0, 0.9]), _camera([0.0, 1.2, 0.9])]
    diagonal = np.array([[0.12, 0.12, 0.74, 0.03, 0.03, 0.04], [-0.12, -0.12, 0.74, 0.03, 0.03, 0.04]], np.float32)
    hull, fg, extr = _hull(diagonal, cams)
    with_ghosts = hull_objects(hull, None, phantom_cover=2.0)     # cover > 1: nothing is ever dropped
    assert len(with_ghosts) == 4
    objects = hull_objects(hull, None)
    assert len(objects) == 2
    centres = np.array([o.points.mean(0) for o in objects])
    assert np.linalg.norm(centres[:, None, :2] - diagonal[None, :, :2], axis=-1).min(axis=1).max() < 0.015


def test_cameras_that_do_not_see_the_workspace_are_an_error():
    away = [_camera([0.0, 0.0, 3.0], target=(0.0, 5.0, 3.0)), _camera([0.1, 0.0, 3.0], target=(0.1, 5.0, 3.0))]
    fg = np.ones((2, 96, 128), np.float32)
    with pytest.raises(EmptyWorkspaceError, match="seen by 2 views"):
        visual_hull(fg, np.stack([c[0] for c in away]), np.stack([c[1] for c in away]), np.ones(2, bool), TABLE)


def test_furniture_without_a_support_or_with_nan_is_an_error():
    with pytest.raises(EmptyWorkspaceError, match="no support surface"):
        workspace_grid(TABLE[1:])
    bad = TABLE.copy()
    bad[0, 0] = np.nan
    with pytest.raises(EstimatorInputError, match="NaN"):
        workspace_grid(bad)
