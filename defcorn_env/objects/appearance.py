"""Colour names and surface materials: what language can say about an object's look."""
from __future__ import annotations

import numpy as np

MATERIALS = ("matte", "shiny", "transparent")

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.10, 0.10, 1.0),
    "green": (0.10, 0.65, 0.15, 1.0),
    "blue": (0.10, 0.25, 0.85, 1.0),
    "yellow": (0.95, 0.85, 0.10, 1.0),
    "orange": (0.95, 0.50, 0.05, 1.0),
    "purple": (0.50, 0.15, 0.70, 1.0),
    "pink": (0.95, 0.55, 0.75, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
    "black": (0.08, 0.08, 0.08, 1.0),
    "grey": (0.50, 0.50, 0.50, 1.0),
    "brown": (0.45, 0.27, 0.10, 1.0),
}

# MuJoCo <material> fields per material, plus the factor applied to the colour's alpha.
_MATERIAL_PARAMS: dict[str, dict[str, float]] = {
    "matte": {"specular": 0.0, "shininess": 0.0, "reflectance": 0.0, "alpha": 1.0},
    "shiny": {"specular": 1.0, "shininess": 0.12, "reflectance": 0.3, "alpha": 1.0},
    "transparent": {"specular": 0.6, "shininess": 0.8, "reflectance": 0.1, "alpha": 0.4},
}


def material_params(material: str) -> dict[str, float]:
    """MuJoCo material fields ``specular``, ``shininess``, ``reflectance`` and ``alpha`` (multiplier)."""
    if material not in _MATERIAL_PARAMS:
        raise ValueError(f"unknown material {material!r}; expected one of {MATERIALS}")
    return dict(_MATERIAL_PARAMS[material])


def object_rgba(colour: str, material: str) -> np.ndarray:
    """(4,) float32 RGBA of a colour name with the material's alpha multiplier applied."""
    if colour not in COLOURS:
        raise ValueError(f"unknown colour {colour!r}; expected one of {tuple(COLOURS)}")
    rgba = np.array(COLOURS[colour], dtype=np.float32)
    rgba[3] *= material_params(material)["alpha"]
    return rgba
