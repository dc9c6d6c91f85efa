"""Seeded sampling of settled table and shelf scenes with 1-7 objects (the procedural library's or given ones)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from defcorn_env.conventions import yaw_quat
from defcorn_env.errors import InvalidSceneError
from defcorn_env.objects import ObjectSpec, build_object, sample_object_spec
from defcorn_env.render.cameras import CameraBounds, sample_cameras
from defcorn_env.scenes.layouts import LAYOUTS
from defcorn_env.scenes.settle import SettleReport, settle
from defcorn_env.scenes.spec import SCENE_KINDS, PlacedObject, SceneSpec

MAX_OBJECTS = 7
_GAP = 0.015  # m between object footprints at placement
_TOP_CLEARANCE = 0.04  # m of free height an object needs above itself on a shelf board


def _footprint_radius(asset) -> float:
    return float(np.linalg.norm(asset.mesh.vertices[:, :2], axis=1).max())


def _place_objects(rng, surfaces, num_objects, split, categories, max_tries=60) -> tuple[PlacedObject, ...]:
    placed: list[tuple[PlacedObject, np.ndarray, float]] = []
    tries = 0
    while len(placed) < num_objects and tries < max_tries * num_objects:
        tries += 1
        spec = sample_object_spec(rng, split=split, categories=categories)
        asset = build_object(spec)
        height = float(asset.mesh.vertices[:, 2].max())
        radius = _footprint_radius(asset)
        spot = _free_spot(rng, surfaces, int(rng.integers(len(surfaces))), spec, height, radius, placed)
        if spot is not None:
            placed.append(spot)
    return tuple(p for p, _, _ in placed)


def _free_spot(rng, surfaces, s: int, spec: ObjectSpec, height: float, radius: float,
               placed: list[tuple[PlacedObject, np.ndarray, float]]) -> tuple[PlacedObject, np.ndarray, float] | None:
    """``spec`` (its height and footprint radius in m) at a random spot of surface ``s`` clear of the ``placed``
    ones, with a random yaw: (placed object, xy, radius), or None where it does not fit there (no draw made)."""
    surface = surfaces[s]
    lo = np.array(surface.min_xy) + radius
    hi = np.array(surface.max_xy) - radius
    if height + _TOP_CLEARANCE > surface.clearance or np.any(lo >= hi):
        return None
    xy = rng.uniform(lo, hi)
    if any(p.surface == s and np.linalg.norm(xy - q) < radius + r + _GAP for p, q, r in placed):
        return None
    pos = (float(xy[0]), float(xy[1]), float(surface.height + 0.002))
    quat = tuple(float(v) for v in yaw_quat(rng.uniform(-np.pi, np.pi)))
    return PlacedObject(spec, pos, quat, s), xy, radius


def _place_given(rng, surfaces, specs: Sequence[ObjectSpec], max_tries=60) -> tuple[PlacedObject, ...]:
    """Each of ``specs``, placed in a random order, at a random free spot of a surface it fits under, or as
    many as could be placed in ``max_tries`` tries each (the caller resamples a layout that lost one);
    returned in the order of ``specs``."""
    placed: list[tuple[PlacedObject, np.ndarray, float]] = []
    order: list[int] = []
    for k in rng.permutation(len(specs)):
        spec = specs[int(k)]
        asset = build_object(spec)
        height = float(asset.mesh.vertices[:, 2].max())
        radius = _footprint_radius(asset)
        for _ in range(max_tries):
            spot = _free_spot(rng, surfaces, int(rng.integers(len(surfaces))), spec, height, radius, placed)
            if spot is not None:
                placed.append(spot)
                order.append(int(k))
                break
    return tuple(placed[i][0] for i in np.argsort(order))


def sample_scene(
    seed: int,
    kind: str | None = None,
    num_objects: int | None = None,
    num_views: int = 3,
    split: str = "train",
    categories: tuple[str, ...] | None = None,
    camera_bounds: CameraBounds | None = None,
    max_attempts: int = 10,
    objects: Sequence[ObjectSpec] | None = None,
) -> tuple[SceneSpec, SettleReport]:
    """A settled scene, deterministic for ``seed``; ``kind``/``num_objects`` are drawn when None.

    ``camera_bounds`` overrides the layout's own (tables and shelves are seen from different places).
    ``objects`` (ObjectSpecs, e.g. a user's meshes: ``[a.spec for a in load_mesh_folder(folder)]``)
    replaces the procedural library (``split`` and ``categories`` then do nothing): each scene holds
    ``num_objects`` of them drawn without replacement (None: all of them, at most MAX_OBJECTS), each
    at a random position and yaw, in the objects' own scale, colour and material.

    A layout that does not settle cleanly (an object dropped, floats, overlaps, or slid more than
    5 cm) is resampled with the next sub-seed, up to ``max_attempts`` times.
    """
    if kind is not None and kind not in SCENE_KINDS:
        raise InvalidSceneError(f"kind must be one of {SCENE_KINDS}, got {kind!r}")
    if num_objects is not None and not 1 <= num_objects <= MAX_OBJECTS:
        raise InvalidSceneError(f"num_objects must be in [1, {MAX_OBJECTS}], got {num_objects}")
    if objects is not None:
        objects = tuple(objects)
        if not objects or not all(isinstance(o, ObjectSpec) for o in objects):
            raise InvalidSceneError("objects must be a non-empty sequence of ObjectSpecs")
        if num_objects is not None and num_objects > len(objects):
            raise InvalidSceneError(f"num_objects is {num_objects}, objects holds only {len(objects)}")
    for attempt in range(max_attempts):
        rng = np.random.default_rng([seed, attempt])
        scene_kind = kind or SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
        if objects is None:
            count = num_objects or int(rng.integers(1, MAX_OBJECTS + 1))
            layout = LAYOUTS[scene_kind](rng)
            placed = _place_objects(rng, layout.surfaces, count, split, categories)
        else:
            count = num_objects or min(len(objects), MAX_OBJECTS)
            layout = LAYOUTS[scene_kind](rng)
            chosen = [objects[int(k)] for k in np.sort(rng.choice(len(objects), count, replace=False))]
            placed = _place_given(rng, layout.surfaces, chosen)
        if len(placed) < count:
            continue
        centre = layout.workspace_center
        cameras = sample_cameras(rng, num_views, np.array(centre), camera_bounds or layout.camera_bounds)
        scene = SceneSpec(scene_kind, seed, layout.boxes, layout.surfaces, placed, cameras, layout.robot_base, False, centre)
        report = settle(scene)
        if report.ok and np.all(report.displacement < 0.05):
            return report.scene, report
    if objects is not None:
        raise InvalidSceneError(f"no scene with {num_objects or min(len(objects), MAX_OBJECTS)} of the {len(objects)} given objects settled cleanly for seed "
                                f"{seed}: {_given_sizes(objects)}")
    raise InvalidSceneError(f"no scene with {num_objects or 'random'} objects settled cleanly for seed {seed}")


def _given_sizes(objects: Sequence[ObjectSpec]) -> str:
    """The given objects' largest footprint radius and height, for an error that may be one of units."""
    assets = [build_object(o) for o in objects]
    radius = max(_footprint_radius(a) for a in assets)
    height = max(float(a.mesh.vertices[:, 2].max()) for a in assets)
    return (f"the widest has a footprint radius of {radius:.3g} m and the tallest a height of {height:.3g} m (too "
            "large for the surfaces, or in millimetres: load_mesh_folder(..., scale=0.001)?), or they do not stand "
            "still on their base")
