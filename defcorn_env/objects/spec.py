"""ObjectSpec: the JSON-safe recipe from which an object asset is rebuilt exactly."""
from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from .appearance import COLOURS, MATERIALS

CATEGORIES = ("bowl", "bottle", "cup", "can", "mug", "camera")
SYMMETRIC_CATEGORIES = frozenset({"bowl", "bottle", "cup", "can"})  # shapes of revolution about their z axis
SPLITS = ("train", "test", "user")
USER_CATEGORY = "object"  # category of a user mesh whose file stem names no known category

Scale = float | tuple[float, float, float]


def check_scale(scale) -> Scale:
    """``scale`` as a float, or for a 3-vector (x, y, z factors: a sequence or 1-D array) a tuple of 3 floats.

    Raises ``ValueError`` unless it is one number or three, each finite and positive.
    """
    if isinstance(scale, numbers.Real):
        if _positive_real(scale):
            return float(scale)
    elif (isinstance(scale, Sequence) and not isinstance(scale, str)
          or isinstance(scale, np.ndarray) and scale.ndim == 1):
        if len(scale) == 3 and all(_positive_real(v) for v in scale):
            return tuple(float(v) for v in scale)
    raise ValueError(f"scale must be a positive finite number or three of them (x, y, z), got {scale!r}")


def _positive_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@dataclass(frozen=True)
class ObjectSpec:
    """One object: a procedural shape (``split`` train/test) or a user mesh file (``split`` user).

    ``scale`` multiplies the canonical (realistically sized, metres) shape; for a user mesh it
    multiplies the file's units. A 3-vector scales x, y and z apart (e.g. ``(1.5, 1, 1)``); it is
    held as a tuple, so specs stay hashable and JSON-safe. ``mesh_path`` is set exactly when
    ``split == "user"``.
    """

    category: str
    shape_id: int
    split: str
    scale: Scale
    colour: str
    material: str
    mesh_path: str | None = None

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"unknown split {self.split!r}; expected one of {SPLITS}")
        allowed = CATEGORIES + ((USER_CATEGORY,) if self.split == "user" else ())
        if self.category not in allowed:
            raise ValueError(f"unknown category {self.category!r}; expected one of {allowed}")
        if self.colour not in COLOURS:
            raise ValueError(f"unknown colour {self.colour!r}; expected one of {tuple(COLOURS)}")
        if self.material not in MATERIALS:
            raise ValueError(f"unknown material {self.material!r}; expected one of {MATERIALS}")
        if isinstance(self.shape_id, bool) or not isinstance(self.shape_id, numbers.Integral) or self.shape_id < 0:
            raise ValueError(f"shape_id must be a non-negative int, got {self.shape_id!r}")
        if (self.split == "user") != (self.mesh_path is not None):
            raise ValueError("mesh_path must be given exactly when split == 'user'")
        object.__setattr__(self, "shape_id", int(self.shape_id))
        object.__setattr__(self, "scale", check_scale(self.scale))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-safe dict; ``ObjectSpec.from_dict(s.to_dict()) == s``."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ObjectSpec":
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ``ValueError``."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ObjectSpec keys {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as e:
            raise ValueError(f"bad ObjectSpec dict {d!r}: {e}") from e
