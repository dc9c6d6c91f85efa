"""Your own photos: image files and a calibration JSON -> the perception's hypotheses of the objects.

    from defcorn_agent.photos import perceive_photos, save_observation
    hyp = perceive_photos("my_scene/calibration.json")            # images named in the JSON, beside it
    hyp = perceive_photos(calib, images=["a.jpg", "b.jpg"], boxes=[[0.5, 0, 0.38, 0.4, 0.6, 0.02]])
    save_observation(obs, "env_scene/")                          # an env observation in this format

Inference only: :class:`defcorn_agent.perception.Perception` on the views (by default the shipped
weights and method: the visual hull of the segmentation net's masks, shape-fitted). Images of any size
and aspect (PNG, JPEG, anything Pillow reads; EXIF orientation applied, as OpenCV's ``imread`` does) are
resized with their intrinsics (``perception.fit_views``) to the perception's size, 64 x 112.

Calibration JSON (version 1; ``save_observation`` writes one)::

    {
      "format": "defcorn-calibration", "version": 1,           # both optional; checked when given
      "views": [                                               # one per image, in order (2-5 for the agent)
        {"image": "view_0.png",                                # path relative to the JSON (optional when
                                                               # the images are given to the call)
         "width": 112, "height": 64,                           # optional: the image size fx..cy are for; an
                                                               # image of another size (same aspect) rescales them
         "fx": 96.0, "fy": 96.0, "cx": 56.0, "cy": 32.0,        # pixels; pixel (i, j) covers u in [j, j + 1),
                                                               # v in [i, i + 1): the top-left pixel's centre is
                                                               # (0.5, 0.5); OpenCV puts it at (0, 0): add 0.5
         "camera_to_world": [[...], [...], [...], [0, 0, 0, 1]]  # 4x4, metres, OpenCV camera axes (x right,
                                                               # y down, z forward), world z up
        }
      ],
      "boxes": [{"name": "table", "center": [0.55, 0, 0.38], "half_size": [0.4, 0.6, 0.02]}]   # optional
    }

The fields are the env's ``obs["intrinsics"]`` (V, 4) = (fx, fy, cx, cy) and ``obs["extrinsics"]``
(V, 4, 4) camera-to-world (``defcorn_env.conventions``). The world frame must have z up, in metres: an
OpenCV chessboard's frame has z pointing into the board, so turn it (e.g. 180 degrees about its x axis).

Furniture boxes (centre and half-sizes, world frame, axis-aligned): the hull methods carve the space
above the thin, wide ones (table tops, shelf boards) and let all of them occlude. Taken from the call's
``boxes``, else the JSON's ``boxes``, else (:func:`default_support`) a table top whose upper face is the
plane z = 0, as wide as the views see together: the objects are then taken to stand on z = 0.
"""
from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defcorn_agent.perception import Hypotheses, Perception, PerceptionConfig, PerceptionInputError, fit_views
from defcorn_env import conventions as C
from defcorn_env.conventions import validate_camera
from defcorn_env.errors import InvalidCameraError

CALIBRATION_FORMAT = "defcorn-calibration"
CALIBRATION_VERSION = 1
CALIBRATION_FILE = "calibration.json"
VIEW_KEYS = ("image", "width", "height", "fx", "fy", "cx", "cy", "camera_to_world")
BOX_KEYS = ("name", "center", "half_size")
ASPECT_TOLERANCE = 0.01  # relative: an image may differ from its calibrated size only by a uniform scale
SUPPORT_HALF_THICKNESS = 0.01  # m: the default support's half thickness (its top is z = 0)
SUPPORT_MAX_HALF_WIDTH = 1.5  # m: the default support is at most this wide (half), about the views' centre
SUPPORT_MIN_HALF_WIDTH = 0.1  # m: ... and at least this wide (the hull takes boxes of >= 0.08 m as supports)

PathLike = str | Path


class PhotoInputError(PerceptionInputError):
    """Photos or their calibration cannot be used (the message names the file and the field)."""


class MissingPhotoError(PhotoInputError, FileNotFoundError):
    """An image or calibration file does not exist."""


class CalibrationError(PhotoInputError):
    """The calibration JSON does not parse or does not follow the schema (module docstring)."""


class ViewCountError(PhotoInputError):
    """The number of images differs from the number of calibrated views."""


@dataclass(frozen=True)
class ViewCalibration:
    """One calibrated view: its image file (None when not named), the size its intrinsics are for (None:
    any), (fx, fy, cx, cy) and the camera-to-world (4, 4) in OpenCV axes."""

    image: Path | None
    size: tuple[int, int] | None  # (height, width)
    intrinsics: np.ndarray  # (4,)
    camera_to_world: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class Calibration:
    """A parsed calibration JSON: its views in order and the furniture boxes (P, 6) (None: not given)."""

    path: Path | None
    views: tuple[ViewCalibration, ...]
    boxes: np.ndarray | None


@dataclass(frozen=True)
class Photos:
    """Views ready for ``Perception``: images (V, H, W, 3) uint8 at one size, intrinsics (V, 4) for that size,
    extrinsics (V, 4, 4), boxes (P, 6) or None, the image files and their own sizes (height, width)."""

    images: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    boxes: np.ndarray | None
    paths: tuple[Path, ...]
    sizes: tuple[tuple[int, int], ...]


# ---------------------------------------------------------------------------------------------- reading
def read_calibration(calibration: PathLike | dict) -> Calibration:
    """The calibration of a JSON file (or its already parsed dict); CalibrationError naming what is wrong,
    MissingPhotoError if the file does not exist."""
    path = None
    if not isinstance(calibration, dict):
        path = Path(calibration)
        if path.is_dir():
            path = path / CALIBRATION_FILE
        if not path.is_file():
            raise MissingPhotoError(f"calibration file {path} does not exist")
        try:
            calibration = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"{path}: not valid JSON ({exc})") from exc
    where = str(path) if path is not None else "calibration"
    if not isinstance(calibration, dict):
        raise CalibrationError(f"{where}: the top level must be an object with a 'views' list, got "
                               f"{type(calibration).__name__}")
    unknown = sorted(set(calibration) - {"format", "version", "views", "boxes"})
    if unknown:
        raise CalibrationError(f"{where}: unknown keys {unknown}; the keys are format, version, views, boxes")
    if calibration.get("format", CALIBRATION_FORMAT) != CALIBRATION_FORMAT:
        raise CalibrationError(f"{where}: format must be {CALIBRATION_FORMAT!r}, got {calibration['format']!r}")
    if calibration.get("version", CALIBRATION_VERSION) != CALIBRATION_VERSION:
        raise CalibrationError(f"{where}: version {calibration['version']!r} is not supported (this reads "
                               f"version {CALIBRATION_VERSION})")
    views = calibration.get("views")
    if not isinstance(views, list) or not views:
        raise CalibrationError(f"{where}: 'views' must be a non-empty list of views, got {views!r}")
    folder = path.parent if path is not None else Path(".")
    parsed = tuple(_view(view, f"{where}: views[{k}]", folder) for k, view in enumerate(views))
    boxes = calibration.get("boxes")
    return Calibration(path, parsed, None if boxes is None else _boxes(boxes, f"{where}: boxes"))


def _number(value, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
            or (positive and value <= 0):
        raise CalibrationError(f"{where} must be a finite{' positive' if positive else ''} number, got {value!r}")
    return float(value)


def _view(view, where: str, folder: Path) -> ViewCalibration:
    if not isinstance(view, dict):
        raise CalibrationError(f"{where} must be an object with keys {', '.join(VIEW_KEYS)}, got {view!r}")
    unknown = sorted(set(view) - set(VIEW_KEYS))
    if unknown:
        raise CalibrationError(f"{where}: unknown keys {unknown}; a view has {', '.join(VIEW_KEYS)}")
    missing = [k for k in ("fx", "fy", "cx", "cy", "camera_to_world") if k not in view]
    if missing:
        raise CalibrationError(f"{where}: missing {', '.join(missing)}")
    intrinsics = np.array([_number(view[k], f"{where}.{k}", positive=k in ("fx", "fy"))
                           for k in ("fx", "fy", "cx", "cy")], np.float32)
    try:
        pose = np.array(view["camera_to_world"], np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}.camera_to_world must be a 4x4 array of numbers ({exc})") from exc
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise CalibrationError(f"{where}.camera_to_world must be a finite 4x4 array, got shape {pose.shape}")
    if not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise CalibrationError(f"{where}.camera_to_world's last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    try:
        validate_camera(intrinsics, pose)
    except InvalidCameraError as exc:
        raise CalibrationError(f"{where}: {exc} (camera_to_world's 3x3 block must be a rotation)") from exc
    size = None
    if "width" in view or "height" in view:
        if not ("width" in view and "height" in view):
            raise CalibrationError(f"{where}: give both width and height (the image size of fx..cy) or neither")
        w, h = (_number(view[k], f"{where}.{k}", positive=True) for k in ("width", "height"))
        if w != int(w) or h != int(h):
            raise CalibrationError(f"{where}: width and height must be whole pixels, got {w} x {h}")
        size = (int(h), int(w))
    image = view.get("image")
    if image is not None and not isinstance(image, str):
        raise CalibrationError(f"{where}.image must be a file name (relative to the JSON's folder), got {image!r}")
    return ViewCalibration(None if image is None else folder / image, size, intrinsics, pose.astype(np.float32))


def _boxes(boxes, where: str) -> np.ndarray:
    """(P, 6) from a list of {"center", "half_size"} objects (or of 6 numbers)."""
    if not isinstance(boxes, list):
        raise CalibrationError(f"{where} must be a list of boxes, got {type(boxes).__name__}")
    rows = []
    for k, box in enumerate(boxes):
        here = f"{where}[{k}]"
        if isinstance(box, dict):
            unknown = sorted(set(box) - set(BOX_KEYS))
            if unknown or "center" not in box or "half_size" not in box:
                raise CalibrationError(f"{here} must have center and half_size (and optionally name), got keys "
                                       f"{sorted(box)}")
            values = [box["center"], box["half_size"]]
        else:
            values = [box]
        try:
            row = np.concatenate([np.asarray(v, np.float64).reshape(-1) for v in values])
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{here}: not numbers ({exc})") from exc
        if row.shape != (6,) or not np.all(np.isfinite(row)) or np.any(row[3:] <= 0):
            raise CalibrationError(f"{here} must be a centre (3) and positive half-sizes (3), got {row.tolist()}")
        rows.append(row)
    return np.asarray(rows, np.float32).reshape(-1, 6)


def read_image(path: PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (EXIF orientation applied); MissingPhotoError / PhotoInputError."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise MissingPhotoError(f"image file {path} does not exist")
    try:
        with Image.open(path) as im:
            return np.asarray(ImageOps.exif_transpose(im).convert("RGB"), np.uint8)
    except (UnidentifiedImageError, OSError) as exc:
        raise PhotoInputError(f"{path}: cannot read the image ({exc})") from exc


def _fitted(view: ViewCalibration, image: np.ndarray, path: Path) -> np.ndarray:
    """The view's intrinsics for ``image``'s own size (rescaled from its calibrated size)."""
    h, w = image.shape[:2]
    if view.size is None or view.size == (h, w):
        return view.intrinsics
    ch, cw = view.size
    sx, sy = w / cw, h / ch
    if abs(sx / sy - 1) > ASPECT_TOLERANCE:
        raise CalibrationError(f"{path} is {w} x {h} pixels, calibrated at {cw} x {ch}: another aspect ratio "
                               "(cropped?); calibrate at this size or give its intrinsics")
    return (view.intrinsics * np.array([sx, sy, sx, sy], np.float32)).astype(np.float32)


def load_photos(calibration: PathLike | dict | Calibration, images: Sequence[PathLike] | None = None,
                boxes=None, size: tuple[int, int] | None = None) -> Photos:
    """The photos of a calibration, read and brought to one size (``size`` (H, W); None: the first image's).

    ``images``: the image files in the calibration's view order (None: the ``image`` each view names).
    ``boxes`` (P, 6) override the calibration's. Raises MissingPhotoError for a missing file,
    ViewCountError when the images and the calibrated views differ in number, CalibrationError for a
    bad calibration (module docstring), PhotoInputError for an unreadable image.
    """
    calib = calibration if isinstance(calibration, Calibration) else read_calibration(calibration)
    if images is None:
        unnamed = [k for k, v in enumerate(calib.views) if v.image is None]
        if unnamed:
            raise CalibrationError(f"{calib.path or 'calibration'}: views {unnamed} name no image; name one per "
                                   "view ('image') or pass the image files")
        paths = [v.image for v in calib.views]
    else:
        if isinstance(images, (str, Path)):
            raise PhotoInputError(f"images must be a list of image files, got the single path {images!r}")
        paths = [Path(p) for p in images]
        if len(paths) != len(calib.views):
            raise ViewCountError(f"{len(paths)} images for the {len(calib.views)} views of "
                                 f"{calib.path or 'the calibration'}: give one image per calibrated view, in order")
    pictures = [read_image(p) for p in paths]
    intrinsics = [_fitted(v, im, p) for v, im, p in zip(calib.views, pictures, paths)]
    size = tuple(size) if size is not None else pictures[0].shape[:2]
    fitted = [fit_views(im[None], k[None], size) for im, k in zip(pictures, intrinsics)]
    if boxes is not None:
        boxes = np.asarray(boxes, np.float32)
        if boxes.ndim != 2 or boxes.shape[1] != 6 or not np.all(np.isfinite(boxes)):
            raise PhotoInputError(f"boxes must be finite (P, 6) centre + half-sizes, got shape {boxes.shape}")
    else:
        boxes = calib.boxes
    return Photos(np.concatenate([f[0] for f in fitted]), np.concatenate([f[1] for f in fitted]).astype(np.float32),
                  np.stack([v.camera_to_world for v in calib.views]), boxes, tuple(paths),
                  tuple(im.shape[:2] for im in pictures))


def default_support(intrinsics: np.ndarray, extrinsics: np.ndarray, size: tuple[int, int],
                    min_views: int = 2) -> np.ndarray:
    """(1, 6) a thin table top whose upper face is the plane z = 0: the xy box of the points of that plane
    that at least ``min_views`` of the views (intrinsics (V, 4) for images of ``size`` (H, W)) see, at most
    SUPPORT_MAX_HALF_WIDTH (half) about their mean. PhotoInputError if no part of z = 0 is seen so."""
    intrinsics, extrinsics = np.asarray(intrinsics, np.float64), np.asarray(extrinsics, np.float64)
    h, w = size
    footprints = []
    for k, pose in zip(intrinsics, extrinsics):  # where the image corners' rays meet z = 0
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, h / 2]], np.float64)
        rays = C.unproject(corners, np.ones(len(corners)), k, pose) - pose[:3, 3]
        down = rays[:, 2] < -1e-6
        if pose[2, 3] > 0 and down.any():
            t = -pose[2, 3] / rays[down, 2]
            footprints.append(pose[:3, 3][None, :2] + t[:, None] * rays[down, :2])
    if not footprints:
        raise PhotoInputError("no view looks down at the plane z = 0 from above it: give the furniture boxes "
                              "(is the world frame z up, in metres?)")
    points = np.concatenate(footprints)
    centre = points.mean(axis=0)
    lo = np.maximum(points.min(axis=0), centre - SUPPORT_MAX_HALF_WIDTH)
    hi = np.minimum(points.max(axis=0), centre + SUPPORT_MAX_HALF_WIDTH)
    xs, ys = np.meshgrid(np.linspace(lo[0], hi[0], 64), np.linspace(lo[1], hi[1], 64))
    grid = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    seen = np.zeros(len(grid), int)
    for k, pose in zip(intrinsics, extrinsics):
        uv, depth = C.project(grid, k, pose)
        seen += (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    together = grid[seen >= min(min_views, len(extrinsics))]
    if not len(together):
        raise PhotoInputError(f"no point of the plane z = 0 is seen by {min_views} views: give the furniture boxes")
    lo, hi = together[:, :2].min(axis=0), together[:, :2].max(axis=0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, SUPPORT_MIN_HALF_WIDTH)
    return np.array([[centre[0], centre[1], -SUPPORT_HALF_THICKNESS, half[0], half[1], SUPPORT_HALF_THICKNESS]],
                    np.float32)


# ---------------------------------------------------------------------------------------------- perceiving
@functools.lru_cache(maxsize=4)
def default_perception(config: PerceptionConfig = PerceptionConfig()) -> Perception:
    """A Perception of the shipped weights (oriCORN, segmentation; DEF for the def methods), one per config."""
    from defcorn_agent.oricorn.weights import load_weights

    params, oricorn_config, meta = load_weights()
    return Perception(params, oricorn_config, config, oricorn_encoder_sha256=meta["encoder_sha256"])


def perceive_photos(calibration: PathLike | dict | Calibration, images: Sequence[PathLike] | None = None,
                    boxes=None, perception: Perception | None = None) -> Hypotheses:
    """The perception's hypotheses of the objects in your photos (module docstring).

    ``calibration``: the JSON file (or its folder, holding ``calibration.json``, or its parsed dict);
    ``images``: the image files in view order (None: those the JSON names); ``boxes`` (P, 6): the furniture
    (None: the JSON's, else :func:`default_support` for the hull methods); ``perception``: None for
    :func:`default_perception`. Raises the errors of :func:`load_photos`, and PerceptionInputError /
    NothingSeenError from the perception (e.g. no object seen above the support).
    """
    perception = perception or default_perception()
    photos = load_photos(calibration, images, boxes, size=perception.image_size)
    boxes = photos.boxes
    if boxes is None and perception.config.method != "def":
        boxes = default_support(photos.intrinsics, photos.extrinsics, photos.images.shape[1:3],
                                perception.config.min_views)
    return perception(photos.images, photos.intrinsics, photos.extrinsics, boxes)


# ---------------------------------------------------------------------------------------------- writing
def save_observation(obs: dict, folder: PathLike, boxes: bool = True, prefix: str = "view") -> Path:
    """Write an env observation as a photo folder: ``<prefix>_<k>.png`` per view and ``calibration.json``
    (with the non-empty rows of ``obs["boxes"]`` unless ``boxes`` is False); returns the JSON's path."""
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    images = np.asarray(obs[C.OBS_IMAGES])
    intrinsics, extrinsics = np.asarray(obs[C.OBS_INTRINSICS]), np.asarray(obs[C.OBS_EXTRINSICS])
    if images.ndim != 4 or images.dtype != np.uint8 or intrinsics.shape != (len(images), 4) \
            or extrinsics.shape != (len(images), 4, 4):
        raise PhotoInputError(f"an observation's images (V, H, W, 3) uint8, intrinsics (V, 4), extrinsics (V, 4, 4), "
                              f"got {images.shape} {images.dtype}, {intrinsics.shape}, {extrinsics.shape}")
    views = []
    for k, (image, intr, pose) in enumerate(zip(images, intrinsics, extrinsics)):
        name = f"{prefix}_{k}.png"
        Image.fromarray(image).save(folder / name)
        views.append({"image": name, "width": int(image.shape[1]), "height": int(image.shape[0]),
                      **{key: float(v) for key, v in zip(("fx", "fy", "cx", "cy"), intr)},
                      "camera_to_world": np.asarray(pose, np.float64).round(7).tolist()})
    calibration = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "views": views}
    if boxes and C.OBS_BOXES in obs:
        rows = [r for r in np.asarray(obs[C.OBS_BOXES], np.float64) if np.any(r[3:] > 0)]
        calibration["boxes"] = [{"name": f"box_{k}", "center": r[:3].round(7).tolist(),
                                 "half_size": r[3:].round(7).tolist()} for k, r in enumerate(rows)]
    path = folder / CALIBRATION_FILE
    path.write_text(json.dumps(calibration, indent=1))
    return path


__all__ = ["CALIBRATION_FILE", "CALIBRATION_FORMAT", "CALIBRATION_VERSION", "Calibration", "CalibrationError",
           "MissingPhotoError", "PhotoInputError", "Photos", "ViewCalibration", "ViewCountError", "default_perception",
           "default_support", "load_photos", "perceive_photos", "read_calibration", "read_image", "save_observation"]
