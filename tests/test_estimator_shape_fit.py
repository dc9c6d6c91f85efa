"""Shape fitting: poses, the silhouette score, and fits of library shapes seen through a visual hull."""
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.estimator.hull import hull_objects, visual_hull
from defcorn_agent.estimator.shape_fit import (ShapeFitConfig, build_shape_library, fit_shapes, fitted_geometry, place,
                                               search_space, shape_library, silhouette_iou)
from defcorn_env.objects import ObjectSpec, build_object
from test_estimator_hull import TABLE, _camera

SIZE = (64, 112)
CAMERAS = [_camera(p, size=SIZE, f=80.0) for p in ([0.8, 0.0, 1.25], [0.0, 0.8, 1.25], [-0.55, -0.55, 1.3])]
INTR = np.stack([c[0] for c in CAMERAS])
EXTR = np.stack([c[1] for c in CAMERAS])
TOP = 0.70  # the table's surface


def _masks(points: np.ndarray) -> np.ndarray:
    """(V, H, W) float masks: the pixels dense surface points (Q, 3) project to, holes closed."""
    from scipy import ndimage

    out = np.zeros((len(CAMERAS), *SIZE), np.float32)
    for v, (intr, extr) in enumerate(CAMERAS):
        cam = (points - extr[:3, 3]) @ extr[:3, :3]
        uv = np.floor(cam[:, :2] / cam[:, 2:] * intr[:2] + intr[2:]).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[0])
        out[v, uv[ok, 1], uv[ok, 0]] = 1.0
        out[v] = ndimage.binary_fill_holes(ndimage.binary_closing(out[v] > 0)).astype(np.float32)
    return out


def _world(spec: ObjectSpec, yaw: float, xy) -> np.ndarray:
    """Dense surface samples (Q, 3) of ``spec`` turned by yaw and standing on the table at xy."""
    pts = build_object(spec).sample_surface(20000, seed=11)
    return np.asarray(place(jnp.asarray(pts), jnp.float32(1.0), jnp.float32(yaw), jnp.asarray([*xy, TOP])))


@pytest.fixture(scope="module")
def library():
    return shape_library()


def test_place_turns_scales_and_moves():
    pts = jnp.asarray([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    out = np.asarray(place(pts, jnp.asarray([2.0]), jnp.asarray([np.pi / 2]), jnp.asarray([[0.1, 0.2, 0.3]])))
    np.testing.assert_allclose(out[0], [[0.1, 2.2, 0.3], [0.1, 0.2, 2.3]], atol=1e-6)


def test_silhouette_iou_is_one_for_the_footprint_itself_and_falls_when_shifted():
    pts = _world(ObjectSpec("can", 3, "train", 1.0, "red", "matte"), 0.0, (0.0, 0.0))[:4000]
    crop = 48
    masks = _masks(pts)
    corner = np.zeros((3, 2), np.int32)
    footprint = np.zeros((3, crop, crop), bool)
    for v in range(3):
        rows, cols = np.nonzero(masks[v])
        corner[v] = ((rows.min() + rows.max()) // 2 - crop // 2, (cols.min() + cols.max()) // 2 - crop // 2)
        footprint[v, rows - corner[v, 0], cols - corner[v, 1]] = True
    moved = np.stack([pts, pts + [0.03, 0.0, 0.0]])
    iou = np.asarray(silhouette_iou(jnp.asarray(moved), jnp.asarray(footprint), jnp.asarray(corner),
                                    jnp.asarray(INTR), jnp.asarray(EXTR), crop))
    assert iou[0] > 0.9 and iou[1] < iou[0] - 0.2, iou


@pytest.mark.parametrize("spec, yaw, xy", [
    (ObjectSpec("bottle", 2, "test", 1.0, "blue", "matte"), 0.4, (0.05, -0.03)),
    (ObjectSpec("mug", 5, "test", 1.05, "red", "shiny"), 1.3, (-0.06, 0.04)),
    (ObjectSpec("bowl", 1, "test", 0.95, "green", "matte"), 0.0, (0.02, 0.06)),
])
def test_fit_of_an_unseen_test_shape_is_tighter_than_its_hull(library, spec, yaw, xy):
    truth = _world(spec, yaw, xy)
    masks = _masks(truth)
    hull = visual_hull(masks, INTR, EXTR, np.ones(3, bool), TABLE)
    objects = hull_objects(hull)
    assert len(objects) == 1
    fit, = fit_shapes(search_space(library), objects, 0.01, masks > 0.5, INTR, EXTR, TABLE)
    assert fit is not None and fit.iou > 0.6, fit
    cloud, centroid, reps = fitted_geometry(library, fit)
    true_centroid = np.asarray(place(jnp.asarray(build_object(spec).centroid[None]), jnp.float32(1.0),
                                     jnp.float32(yaw), jnp.asarray([*xy, TOP])))[0]
    assert np.linalg.norm(centroid - true_centroid) < 0.015
    assert abs(fit.base[2] - TOP) < 0.005
    assert abs(cloud[:, 2].max() - truth[:, 2].max()) < 0.015                # the height
    to_truth = lambda p: np.linalg.norm(p[:, None] - truth[::40][None], axis=-1).min(1).mean()
    hull_points = objects[0].points
    assert to_truth(cloud) < to_truth(hull_points), (to_truth(cloud), to_truth(hull_points))
    assert reps.shape == library.rep_points.shape[1:]


def test_no_fit_below_the_least_iou(library):
    truth = _world(ObjectSpec("can", 0, "test", 1.0, "red", "matte"), 0.0, (0.0, 0.0))
    objects = hull_objects(visual_hull(_masks(truth), INTR, EXTR, np.ones(3, bool), TABLE))
    space = search_space(library, ShapeFitConfig(min_iou=1.01))
    fits = fit_shapes(space, objects, 0.01, _masks(truth) > 0.5, INTR, EXTR, TABLE)
    assert fits == [None]


def test_the_shipped_library_is_the_train_split_rebuilt(library):
    rebuilt = build_shape_library()
    assert library.names == rebuilt.names and len(library.names) == 6 * 64
    np.testing.assert_allclose(library.points, rebuilt.points, atol=2e-4)
    for name in ("height", "centroid", "rep_points", "symmetric"):
        np.testing.assert_array_equal(getattr(library, name), getattr(rebuilt, name))


def test_a_missing_library_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no shape library"):
        shape_library(tmp_path / "none.npz")
