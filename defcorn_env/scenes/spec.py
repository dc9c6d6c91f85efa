"""A scene as plain, JSON-serialisable data: support, robot base, objects, cameras."""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace

import numpy as np

from defcorn_env.errors import InvalidSceneError
from defcorn_env.objects import ObjectSpec
from defcorn_env.render.cameras import CameraSpec

SCENE_KINDS = ("table", "shelf")
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _vec(values, n: int, what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n or not np.all(np.isfinite(out)):
        raise InvalidSceneError(f"{what} must be {n} finite numbers, got {values!r}")
    return out


@dataclass(frozen=True)
class BoxSpec:
    """An axis-aligned static box: centre ``pos`` and half-sizes ``half`` (m)."""

    name: str
    pos: Vec3
    half: Vec3
    rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.3, 1.0)

    @property
    def top(self) -> float:
        return self.pos[2] + self.half[2]


@dataclass(frozen=True)
class SupportSurface:
    """A horizontal surface objects may stand on: its height and the xy-rectangle to use (m)."""

    height: float
    min_xy: tuple[float, float]
    max_xy: tuple[float, float]
    clearance: float = 1.0  # free height above the surface (m)


@dataclass(frozen=True)
class PlacedObject:
    """An object recipe and its pose in the world (position of the object frame, quat w-x-y-z)."""

    object: ObjectSpec
    pos: Vec3
    quat: Quat = (1.0, 0.0, 0.0, 0.0)
    surface: int = 0  # index into SceneSpec.surfaces of the surface it stands on


@dataclass(frozen=True)
class SceneSpec:
    """Everything needed to rebuild a scene exactly; compiled by :func:`defcorn_env.scenes.build_scene`."""

    kind: str
    seed: int
    boxes: tuple[BoxSpec, ...]
    surfaces: tuple[SupportSurface, ...]
    objects: tuple[PlacedObject, ...]
    cameras: tuple[CameraSpec, ...]
    robot_base: Vec3 = (0.0, 0.0, 0.0)
    settled: bool = False
    workspace_center: Vec3 = field(default=(0.55, 0.0, 0.0))

    def __post_init__(self):
        if self.kind not in SCENE_KINDS:
            raise InvalidSceneError(f"scene kind must be one of {SCENE_KINDS}, got {self.kind!r}")
        for placed in self.objects:
            if not 0 <= placed.surface < len(self.surfaces):
                raise InvalidSceneError(f"object surface index {placed.surface} out of range")

    def with_objects(self, objects: tuple[PlacedObject, ...], settled: bool) -> "SceneSpec":
        return replace(self, objects=objects, settled=settled)

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "seed": self.seed,
            "boxes": [
                {"name": b.name, "pos": list(b.pos), "half": list(b.half), "rgba": list(b.rgba)} for b in self.boxes
            ],
            "surfaces": [
                {"height": s.height, "min_xy": list(s.min_xy), "max_xy": list(s.max_xy), "clearance": s.clearance}
                for s in self.surfaces
            ],
            "objects": [
                {"object": o.object.to_dict(), "pos": list(o.pos), "quat": list(o.quat), "surface": o.surface}
                for o in self.objects
            ],
            "cameras": [c.to_dict() for c in self.cameras],
            "robot_base": list(self.robot_base),
            "settled": self.settled,
            "workspace_center": list(self.workspace_center),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        try:
            return cls(
                kind=d["kind"],
                seed=int(d["seed"]),
                boxes=tuple(
                    BoxSpec(b["name"], _vec(b["pos"], 3, "box pos"), _vec(b["half"], 3, "box half"), _vec(b["rgba"], 4, "rgba"))
                    for b in d["boxes"]
                ),
                surfaces=tuple(
                    SupportSurface(float(s["height"]), _vec(s["min_xy"], 2, "min_xy"), _vec(s["max_xy"], 2, "max_xy"), float(s["clearance"]))
                    for s in d["surfaces"]
                ),
                objects=tuple(
                    PlacedObject(ObjectSpec.from_dict(o["object"]), _vec(o["pos"], 3, "pos"), _vec(o["quat"], 4, "quat"), int(o["surface"]))
                    for o in d["objects"]
                ),
                cameras=tuple(CameraSpec.from_dict(c) for c in d["cameras"]),
                robot_base=_vec(d["robot_base"], 3, "robot_base"),
                settled=bool(d["settled"]),
                workspace_center=_vec(d["workspace_center"], 3, "workspace_center"),
            )
        except (KeyError, TypeError) as err:
            raise InvalidSceneError(f"malformed scene dict: {err!r}") from err

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "SceneSpec":
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as err:
            raise InvalidSceneError(f"scene JSON does not parse: {err}") from err
