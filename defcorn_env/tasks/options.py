"""Checks of the tasks' construction options, run when a config is made (so at ``gym.make``).

Each check raises ``InvalidSceneError`` naming the option, its allowed values and what it got.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Collection, Sequence
from typing import Any, TypeVar

from defcorn_env.errors import InvalidSceneError
from defcorn_env.objects import ObjectAsset, ObjectSpec
from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
from defcorn_env.scenes.sampler import MAX_OBJECTS
from defcorn_env.scenes.spec import SCENE_KINDS

MIN_IMAGE_SIZE = 16  # pixels: the smallest image height / width a task renders
SHAPE_SPLITS = ("train", "test")  # the procedural shape libraries a task's scenes draw from

Config = TypeVar("Config")


def check_int(name: str, value: Any, low: int, high: int | None = None) -> None:
    """``value`` is an integer (not a bool, not a float) in [low, high] (no upper bound if None)."""
    span = f"[{low}, {high}]" if high is not None else f">= {low}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) \
            or value < low or (high is not None and value > high):
        raise InvalidSceneError(f"{name} must be an integer {span}, got {value!r}")


def check_real(name: str, value: Any, low: float = 0.0, high: float = math.inf, *, low_open: bool = True) -> None:
    """``value`` is a finite real number in (low, high] (``low_open``) or [low, high]."""
    span = f"{'(' if low_open else '['}{low:g}, {high:g}]"
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or not (low < value if low_open else low <= value) or value > high:
        raise InvalidSceneError(f"{name} must be a finite number in {span}, got {value!r}")


def check_choice(name: str, value: Any, choices: Collection[str | None]) -> None:
    """``value`` is one of ``choices`` (strings, or None)."""
    if not any(value is c or isinstance(value, str) and value == c for c in choices):
        raise InvalidSceneError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def check_flag(name: str, value: Any) -> None:
    """``value`` is a bool."""
    if not isinstance(value, bool):
        raise InvalidSceneError(f"{name} must be True or False, got {value!r}")


def check_images(height: Any, width: Any, num_views: Any) -> None:
    """Image height and width in pixels (integers >= MIN_IMAGE_SIZE) and the fixed-camera count."""
    check_int("height", height, MIN_IMAGE_SIZE)
    check_int("width", width, MIN_IMAGE_SIZE)
    check_int("num_views", num_views, MIN_VIEWS, MAX_VIEWS)


def check_scene_kind(scene_kind: Any) -> None:
    """One of SCENE_KINDS, or None (each episode draws one)."""
    check_choice("scene_kind", scene_kind, (None, *SCENE_KINDS))


def check_objects(num_objects: Any, split: Any) -> None:
    """The object count (1 to MAX_OBJECTS, or None: each episode draws one) and the shape split."""
    if num_objects is not None:
        check_int("num_objects", num_objects, 1, MAX_OBJECTS)
    check_choice("split", split, SHAPE_SPLITS)


def check_object_list(objects: Any, num_objects: Any) -> tuple[ObjectSpec, ...] | None:
    """The ``objects`` option as a tuple of ObjectSpecs, or None (the procedural library).

    ``objects``: a non-empty list (or tuple) of ObjectAssets -- what ``load_mesh_folder`` returns -- or
    ObjectSpecs; each scene then holds ``num_objects`` of them (None: all, at most MAX_OBJECTS), each at
    most once, so ``num_objects`` may not exceed their count.
    """
    if objects is None:
        return None
    if isinstance(objects, (str, bytes)) or not isinstance(objects, Sequence):
        hint = " (load a folder with defcorn_env.objects.load_mesh_folder)" if isinstance(objects, (str, bytes)) \
            or hasattr(objects, "__fspath__") else ""
        raise InvalidSceneError(f"objects must be a list of ObjectAssets or ObjectSpecs{hint}, "
                                f"got {type(objects).__name__}")
    if not objects:
        skipped = [r for r in getattr(objects, "reports", ()) if r.status == "skipped"]
        why = f": all {len(skipped)} files were skipped (see its .reports)" if skipped else ""
        raise InvalidSceneError(f"objects must hold at least one object, got an empty list{why}")
    specs = []
    for k, obj in enumerate(objects):
        if isinstance(obj, ObjectAsset):
            obj = obj.spec
        if not isinstance(obj, ObjectSpec):
            raise InvalidSceneError(f"objects[{k}] must be an ObjectAsset or ObjectSpec, got {type(obj).__name__}")
        specs.append(obj)
    if num_objects is not None and not isinstance(num_objects, bool) and isinstance(num_objects, numbers.Integral) \
            and num_objects > len(specs):
        raise InvalidSceneError(f"num_objects is {num_objects} but objects holds only {len(specs)} "
                                "(each scene holds each object at most once)")
    return tuple(specs)


def check_range(name: str, value: Any) -> None:
    """A (low, high) pair of finite numbers with 0 <= low <= high."""
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != 2:
        raise InvalidSceneError(f"{name} must be a (low, high) pair of numbers, got {value!r}")
    check_real(f"{name}[0]", value[0], low_open=False)
    check_real(f"{name}[1]", value[1], value[0], low_open=False)


def configure(config: Config, overrides: dict[str, Any]) -> Config:
    """``config`` with ``overrides`` (the keyword options of ``gym.make``) replaced; an unknown
    option raises InvalidSceneError listing the known ones (the replaced config checks the values)."""
    known = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise InvalidSceneError(f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
                                f"the options are {', '.join(known)}")
    return dataclasses.replace(config, **overrides)
