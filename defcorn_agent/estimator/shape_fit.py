"""Shape fitting: each visual-hull object replaced by the library shape whose silhouettes match it best.

A visual hull of two or three views is larger than its object (concavities and the unseen sides are
filled), which makes its shape too loose for grasping and for AP50. The objects of this world stand
upright on their supports, so a TRAIN-split shape library (``shape_library``, shipped in
``assets/shape_library``: every library shape at scale 1, 512 surface samples each) and a small pose
search explain each hull object better:

1. candidates: every library shape at the scales ``scales``, turned about z by ``yaws`` angles (one for
   the shapes of revolution: bowls, bottles, cups, cans), its base on the support under the object and
   its axis at the object's voxel centre in xy; only those whose height is within ``height_tolerance``
   (below, above) of the hull's, less ``height_per_reach`` times the hull's reach from its axis below
   (cameras that look down leave a cone above a wide object uncarved: its hull is taller than it);
2. score (``silhouette_iou``, jitted): the candidate's surface points (the first ``score_points``: the
   samples are uniform) are projected into every view and splatted into a crop about the object; the
   score is the mean over views of the IoU between that silhouette and the object's *footprint* (the
   foreground pixels its hull voxels project to: a visual hull projects onto the silhouettes that
   carved it);
3. the ``refine_top`` best are moved on an xy grid (``shift_steps`` steps of ``shift`` metres each way)
   and scored again; the best candidate wins if its IoU is at least ``min_iou``.

A fit gives the object's surface cloud (the shape's points in the world), its volumetric centroid and
its representative points, which ``seeds.seed_states`` encodes in place of the hull's.

Units: metres, radians; masks are the hull's (V, H, W); intrinsics (V, 4), extrinsics (V, 4, 4) as in
``estimator.hull``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.estimator.hull import HullObject, support_boxes
from defcorn_agent.estimator.model import project_points
from defcorn_env.objects import (CATEGORIES, COLOURS, MATERIALS, SYMMETRIC_CATEGORIES, ObjectSpec, build_object,
                                 library_shape_ids)
from defcorn_env.paths import ASSETS_DIR


@dataclass(frozen=True)
class ShapeFitConfig:
    """The pose search of the module docstring: candidate ``scales``, ``yaws`` turns over 2 pi (asymmetric
    shapes), the ``refine_top`` moved on a grid of 2 ``shift_steps`` + 1 steps of ``shift`` m per axis, crop
    sizes (pixels) to choose from (larger footprints are pooled), the least IoU of a fit, the points a
    candidate is splatted from, and the height window (m, below / above the hull's; ``height_per_reach``
    m per m of reach widens it below)."""

    scales: tuple[float, ...] = (0.9, 1.0, 1.1)
    yaws: int = 8
    refine_top: int = 8
    shift: float = 0.005
    shift_steps: int = 3
    crops: tuple[int, ...] = (24, 32, 48, 64)
    min_iou: float = 0.5
    score_points: int = 160
    height_tolerance: tuple[float, float] = (0.03, 0.015)
    height_per_reach: float = 0.8


class ShapeLibrary(NamedTuple):
    """S library shapes at scale 1 in their canonical frames (base on z = 0, axis on z).

    points (S, P, 3) f32 surface samples, height (S,) f32 m, centroid (S, 3) f32, rep_points (S, M, 3) f32,
    symmetric (S,) bool (shape of revolution), names: S strings ("mug/3").
    """

    points: np.ndarray
    height: np.ndarray
    centroid: np.ndarray
    rep_points: np.ndarray
    symmetric: np.ndarray
    names: tuple[str, ...]


class SearchSpace(NamedTuple):
    """The candidates of a library under a config, built once (``search_space``): rows (C,) of shape index,
    scale, yaw (rad) and height (m), and the scored points of every shape (S, score_points, 3) on the device."""

    library: ShapeLibrary
    config: ShapeFitConfig
    shapes: np.ndarray
    scales: np.ndarray
    yaws: np.ndarray
    heights: np.ndarray
    canonical: jax.Array


class ShapeFit(NamedTuple):
    """The winning candidate of one object: library row, scale, yaw (rad), base position (3,) m, IoU."""

    shape: int
    scale: float
    yaw: float
    base: np.ndarray
    iou: float


LIBRARY_FILE = ASSETS_DIR / "shape_library" / "train.npz"


def build_shape_library(split: str = "train", points: int = 512, seed: int = 0) -> ShapeLibrary:
    """Every library shape of ``split`` (all categories) at scale 1, ``points`` surface samples each."""
    rows = []
    for category in CATEGORIES:
        for shape_id in library_shape_ids(category, split):
            asset = build_object(ObjectSpec(category, shape_id, split, 1.0, next(iter(COLOURS)), MATERIALS[0]))
            rows.append((asset.sample_surface(points, seed), asset.mesh.bounds[1, 2], asset.centroid,
                         asset.rep_points, category in SYMMETRIC_CATEGORIES, f"{category}/{shape_id}"))
    return ShapeLibrary(*(np.stack([r[i] for r in rows]).astype(np.float32) for i in range(4)),
                        np.array([r[4] for r in rows]), tuple(r[5] for r in rows))


def save_shape_library(library: ShapeLibrary, path: Path = LIBRARY_FILE) -> None:
    """Write ``library`` as a compressed npz (points in float16: 0.1 mm at these sizes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = library._asdict()
    arrays["points"] = arrays["points"].astype(np.float16)
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in arrays.items()})


@functools.cache
def shape_library(path: Path = LIBRARY_FILE) -> ShapeLibrary:
    """The shipped TRAIN-split library (``build_shape_library()``, saved by ``save_shape_library``)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"no shape library at {path}: write one with "
                                "save_shape_library(build_shape_library(), path)")
    with np.load(path) as data:
        fields = {k: data[k] for k in ShapeLibrary._fields}
    fields["points"] = fields["points"].astype(np.float32)
    fields["names"] = tuple(str(n) for n in fields["names"])
    return ShapeLibrary(**fields)


def _yaw_matrices(yaw: jax.Array) -> jax.Array:
    """(..., 3, 3) rotations about z by yaw (...,) rad."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack([c, -s, zero, s, c, zero, zero, zero, one], axis=-1).reshape(yaw.shape + (3, 3))


def place(points: jax.Array, scale: jax.Array, yaw: jax.Array, base: jax.Array) -> jax.Array:
    """Canonical points (..., P, 3) scaled, turned about z and moved so their frame origin is at base (..., 3)."""
    return jnp.einsum("...ij,...pj->...pi", _yaw_matrices(yaw), points * scale[..., None, None]) + base[..., None, :]


def silhouette_iou(points: jax.Array, footprint: jax.Array, corner: jax.Array, intrinsics: jax.Array,
                   extrinsics: jax.Array, crop: int, view_mask: jax.Array | None = None) -> jax.Array:
    """Mean over the valid views of the IoU between each candidate's splatted silhouette and the footprint.

    points (C, P, 3) world; footprint (V, crop, crop) bool, the object's pixels in a crop whose top-left
    pixel is corner (V, 2) (row, col); intrinsics (V, 4), extrinsics (V, 4, 4); view_mask (V,) bool
    (default all) -> (C,) IoU in [0, 1].
    The IoU is scaled by the share of the candidate's points inside the crop.
    """

    def one_view(fp, top_left, intr, extr):
        uv, depth = project_points(points, intr, extr)
        row = jnp.floor(uv[..., 1]).astype(jnp.int32) - top_left[0]
        col = jnp.floor(uv[..., 0]).astype(jnp.int32) - top_left[1]
        inside = (depth > 1e-2) & (row >= 0) & (row < crop) & (col >= 0) & (col < crop)
        pixel = jnp.where(inside, row * crop + col, crop * crop)
        cand = jax.vmap(lambda p: jnp.zeros(crop * crop + 1, bool).at[p].set(True)[:-1])(pixel)
        cand = _close(cand.reshape(-1, crop, crop)).reshape(len(pixel), -1)
        fp = fp.reshape(-1)
        inter = jnp.sum(cand & fp, axis=-1)
        union = jnp.sum(cand | fp, axis=-1)
        return inter / jnp.maximum(union, 1) * jnp.mean(inside, axis=-1)

    iou = jax.vmap(one_view, out_axes=1)(footprint, corner, intrinsics, extrinsics)
    valid = jnp.ones(len(footprint), bool) if view_mask is None else view_mask
    return jnp.sum(jnp.where(valid, iou, 0.0), axis=1) / jnp.maximum(jnp.sum(valid), 1)


def _close(masks: jax.Array) -> jax.Array:
    """3 x 3 morphological closing of masks (C, h, w) bool: fills the holes between splatted points."""
    window = (1, 3, 3)
    grown = jax.lax.reduce_window(masks, False, jax.lax.bitwise_or, window, (1, 1, 1), "SAME")
    return jax.lax.reduce_window(grown, True, jax.lax.bitwise_and, window, (1, 1, 1), "SAME")


def _footprints(obj: HullObject, voxel: float, foreground: np.ndarray, intrinsics, extrinsics,
                crops: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The object's foreground pixels per view in crops centred on them: footprints (V, crop, crop) bool,
    the crops' corners (V, 2) (row, col), the crop (the least of ``crops`` twice the footprints' largest
    side) and the pixel stride: footprints too large for the largest crop are pooled by that stride."""
    offsets = np.stack(np.meshgrid(*[(-0.25, 0.25)] * 3, indexing="ij"), -1).reshape(-1, 3) * voxel
    samples = (obj.points[:, None] + offsets[None]).reshape(-1, 3).astype(np.float64)
    height, width = foreground.shape[1:]
    extrinsics = np.asarray(extrinsics, np.float64)
    in_cam = np.einsum("vnj,vji->vni", samples[None] - extrinsics[:, None, :3, 3], extrinsics[:, :3, :3])
    depth = in_cam[..., 2]                                                           # (V, N), as ``project``
    keep = depth > 1e-2
    with np.errstate(divide="ignore", invalid="ignore"):
        intrinsics = np.asarray(intrinsics, np.float64)[:, None]
        uv = intrinsics[..., :2] * in_cam[..., :2] / depth[..., None] + intrinsics[..., 2:]
    uv = np.floor(np.where(keep[..., None], uv, -1.0)).astype(np.int64)
    keep &= (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0) & (uv[..., 1] < height)
    pixels = []
    for v in range(len(intrinsics)):
        pix = uv[v][keep[v]]
        pixels.append(pix[foreground[v, pix[:, 1], pix[:, 0]]][:, ::-1])                  # (row, col)
    side = max([int(np.ptp(p, axis=0).max()) + 1 for p in pixels if len(p)] or [1])
    stride = max(1, int(np.ceil(2 * side / crops[-1])))
    crop = next(c for c in crops if c * stride >= 2 * side or c == crops[-1])
    footprints = np.zeros((len(intrinsics), crop, crop), bool)
    corners = np.zeros((len(intrinsics), 2), np.int32)
    for v, pix in enumerate(pixels):
        if not len(pix):
            continue
        pix = pix // stride
        corners[v] = (pix.min(0) + pix.max(0)) // 2 - crop // 2
        local = pix - corners[v]
        ok = np.all((local >= 0) & (local < crop), axis=1)
        footprints[v, local[ok, 0], local[ok, 1]] = True
    return footprints, corners, crop, stride


def _support_height(obj: HullObject, boxes: np.ndarray, voxel: float) -> float:
    """The top (m) of the highest support surface under the object's lowest voxel."""
    bottom = float(obj.points[:, 2].min()) - voxel / 2
    supports = support_boxes(boxes)
    xy = obj.points[:, :2].mean(0)
    tops = [c[2] + h[2] for c, h in zip(supports[:, :3], supports[:, 3:])
            if np.all(np.abs(xy - c[:2]) <= h[:2] + 0.02) and c[2] + h[2] <= bottom + voxel]
    return max(tops) if tops else bottom


def search_space(library: ShapeLibrary, config: ShapeFitConfig = ShapeFitConfig()) -> SearchSpace:
    """Every candidate of ``library`` under ``config`` (one yaw for the symmetric shapes)."""
    turns = np.arange(config.yaws) * 2 * np.pi / config.yaws
    rows = [(s, scale, yaw) for s in range(len(library.names)) for scale in config.scales
            for yaw in (turns[:1] if library.symmetric[s] else turns)]
    shapes, scales, yaws = (np.array(col) for col in zip(*rows))
    shapes, scales, yaws = shapes.astype(np.int32), scales.astype(np.float32), yaws.astype(np.float32)
    return SearchSpace(library, config, shapes, scales, yaws, library.height[shapes] * scales,
                       jnp.asarray(library.points[:, :config.score_points]))


def fit_shapes(space: SearchSpace, objects: list[HullObject], voxel: float, foreground: np.ndarray,
               intrinsics: np.ndarray, extrinsics: np.ndarray, boxes: np.ndarray) -> list[ShapeFit | None]:
    """The best candidate of ``space`` per hull object (module docstring), None where its IoU < ``min_iou``.

    foreground (V, H, W) bool: the masks the hull was carved from (thresholded)."""
    config, shapes, scales, yaws = space.config, space.shapes, space.scales, space.yaws
    foreground = np.asarray(foreground, bool)
    intrinsics, extrinsics = np.asarray(intrinsics, np.float32), np.asarray(extrinsics, np.float32)
    fits = []
    for obj in objects:
        footprint, corner, crop, stride = _footprints(obj, voxel, foreground, intrinsics, extrinsics, config.crops)
        base0 = np.array([*obj.points[:, :2].mean(0), _support_height(obj, boxes, voxel)], np.float32)
        height = float(obj.points[:, 2].max()) + voxel / 2 - base0[2]
        reach = float(np.linalg.norm(obj.points[:, :2] - base0[:2], axis=1).max())
        below, above = config.height_tolerance
        below += config.height_per_reach * reach
        near = np.nonzero((space.heights >= height - below) & (space.heights <= height + above))[0]
        if not len(near):
            fits.append(None)
            continue
        score = functools.partial(_score, space.canonical,
                                  _device_views(footprint, corner, intrinsics / stride, extrinsics), crop)
        iou = score(shapes[near], scales[near], yaws[near], np.broadcast_to(base0, (len(near), 3)))
        top = near[np.argsort(-iou)[:config.refine_top]]
        steps = np.arange(-config.shift_steps, config.shift_steps + 1) * config.shift
        grid = np.stack(np.meshgrid(steps, steps, indexing="ij"), -1).reshape(-1, 2)
        bases = np.concatenate([base0[None, :2] + grid, np.full((len(grid), 1), base0[2])], 1).astype(np.float32)
        pick = np.repeat(top, len(grid))
        moved = np.tile(bases, (len(top), 1))
        iou2 = score(shapes[pick], scales[pick], yaws[pick], moved)
        best = int(np.argmax(iou2))
        k = pick[best]
        fit = ShapeFit(int(shapes[k]), float(scales[k]), float(yaws[k]), moved[best], float(iou2[best]))
        fits.append(fit if fit.iou >= config.min_iou else None)
    return fits


_CHUNK = 512  # candidates scored per jitted call (a fixed shape: one compilation per crop size and view count)


@functools.partial(jax.jit, static_argnames="crop")
def _score_chunk(canonical, shapes, scales, yaws, bases, footprint, corner, intrinsics, extrinsics, crop: int):
    return silhouette_iou(place(canonical[shapes], scales, yaws, bases), footprint, corner, intrinsics, extrinsics,
                          crop)


def _device_views(footprint, corner, intrinsics, extrinsics) -> tuple[jax.Array, ...]:
    """An object's footprints, crop corners and cameras, put on the device at once (both passes of its fit
    score against them). Not padded to a fixed view count: padded views would cost as much as real ones."""
    return tuple(jax.device_put((footprint, corner, intrinsics, extrinsics)))


def _score(canonical, views: tuple[jax.Array, ...], crop: int, shapes, scales, yaws, bases) -> np.ndarray:
    """(C,) IoU of candidates given as rows (C,) of shape, scale, yaw and bases (C, 3) against ``views``
    (``_device_views``), in fixed-size chunks."""
    out = []
    for lo in range(0, len(shapes), _CHUNK):  # every chunk dispatched before any is read back
        idx = np.resize(np.arange(lo, min(lo + _CHUNK, len(shapes))), _CHUNK)
        out.append(_score_chunk(canonical, shapes[idx], scales[idx], yaws[idx], bases[idx], *views, crop))
    return np.concatenate([np.asarray(iou) for iou in out])[:len(shapes)]


def fitted_geometry(library: ShapeLibrary, fit: ShapeFit) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit's surface cloud (P, 3), volumetric centroid (3,) and representative points (M, 3), world."""
    c, s = np.cos(fit.yaw), np.sin(fit.yaw)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])             # numpy: no device round trips
    cloud, centroid, reps = ((fit.scale * x @ turn.T + fit.base).astype(np.float32) for x in (
        library.points[fit.shape], library.centroid[fit.shape][None], library.rep_points[fit.shape]))
    return cloud, centroid[0], reps


__all__ = ["LIBRARY_FILE", "SearchSpace", "ShapeFit", "ShapeFitConfig", "ShapeLibrary", "build_shape_library",
           "fit_shapes", "fitted_geometry", "place", "save_shape_library", "search_space", "shape_library",
           "silhouette_iou"]
