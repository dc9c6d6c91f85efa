"""Parametric shape families: parameter draws per split and canonical watertight meshes.

Canonical meshes are in metres, z up, base on z = 0, the revolution axis on the z axis
(the camera body is centred on it, its lens points along +x). ``ObjectSpec.scale`` is applied
later, so canonical sizes are drawn within ``[lo / 0.9, hi / 1.1]`` of each category's
realistic range and any scale in [0.9, 1.1] keeps the object inside ``SIZE_RANGES``.

Train/test disjointness: every family has a primary parameter ``u`` in [0, 1) that sets its
main proportion (height). [0, 1) is cut into ``NUM_BANDS`` bands; test shapes draw ``u`` only
from ``TEST_BANDS`` and train shapes only from the others, so no train shape can share a test
shape's parameters. The other parameters come from a per-(category, split, shape_id) seed stream.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from ..errors import InvalidMeshError
from .spec import CATEGORIES

NUM_BANDS = 10
TEST_BANDS = (2, 7)
LIBRARY_SIZE = {"train": 64, "test": 16}
_SEED_BASE = 0x0DEFC0
_SECTIONS = 40

# Realistic (scaled) extents in metres: (height range, width range); width = max xy extent.
SIZE_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "bowl": ((0.05, 0.09), (0.12, 0.18)),
    "bottle": ((0.15, 0.25), (0.05, 0.09)),
    "cup": ((0.07, 0.11), (0.06, 0.095)),
    "can": ((0.10, 0.13), (0.05, 0.075)),
    "mug": ((0.08, 0.12), (0.07, 0.14)),
    "camera": ((0.06, 0.11), (0.09, 0.14)),
}


def library_shape_ids(category: str, split: str) -> range:
    """The finite shape library of a category and split (precomputed decompositions ship for it)."""
    _check(category, split)
    return range(LIBRARY_SIZE[split])


def shape_params(category: str, shape_id: int, split: str) -> dict[str, float]:
    """Deterministic parameter draw (metres) of one canonical shape; see the module docstring."""
    _check(category, split)
    rng = np.random.default_rng([_SEED_BASE, CATEGORIES.index(category), ("train", "test").index(split), shape_id])
    bands = [b for b in range(NUM_BANDS) if (b in TEST_BANDS) == (split == "test")]
    u = (bands[rng.integers(len(bands))] + rng.random()) / NUM_BANDS
    return {"u": float(u), **_DRAWS[category](u, rng)}


def canonical_mesh(category: str, shape_id: int, split: str) -> trimesh.Trimesh:
    """(V, 3) watertight canonical mesh of a library shape (unscaled)."""
    params = shape_params(category, shape_id, split)
    mesh = _BUILDERS[category](params)
    if not mesh.is_watertight:
        raise InvalidMeshError(f"{category} {split}/{shape_id} came out non-watertight")
    return mesh


def _check(category: str, split: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if split not in ("train", "test"):
        raise ValueError(f"procedural split must be 'train' or 'test', got {split!r}")


def _canon(category: str, axis: int, u: float | None = None, rng: np.random.Generator | None = None) -> float:
    """A canonical extent in the shrunk range: at fraction ``u``, else uniform from ``rng``."""
    lo, hi = SIZE_RANGES[category][axis]
    t = u if u is not None else rng.random()
    return float(lo / 0.9 + t * (hi / 1.1 - lo / 0.9))


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# ----------------------------------------------------------------------------- parameter draws

def _draw_bowl(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"height": _canon("bowl", 0, u), "rim_radius": _canon("bowl", 1, rng=rng) / 2,
            "foot_ratio": _uniform(rng, 0.35, 0.55), "flare": _uniform(rng, 0.8, 1.0),
            "wall": _uniform(rng, 0.003, 0.005), "floor": _uniform(rng, 0.005, 0.008)}


def _draw_cup(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"height": _canon("cup", 0, u), "rim_radius": _uniform(rng, 0.034, 0.042),
            "foot_ratio": _uniform(rng, 0.65, 0.85), "wall": _uniform(rng, 0.0025, 0.004),
            "floor": _uniform(rng, 0.004, 0.007)}


def _draw_mug(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"height": _canon("mug", 0, u), "rim_radius": _uniform(rng, 0.036, 0.045),
            "foot_ratio": _uniform(rng, 0.93, 1.0), "wall": _uniform(rng, 0.004, 0.006),
            "floor": _uniform(rng, 0.005, 0.008), "handle_centre": _uniform(rng, 0.45, 0.55),
            "handle_half_height": _uniform(rng, 0.25, 0.32), "handle_reach": _uniform(rng, 0.018, 0.028),
            "handle_radius": _uniform(rng, 0.005, 0.007)}


def _draw_can(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"height": _canon("can", 0, u), "radius": _uniform(rng, 0.029, 0.033),
            "chamfer": _uniform(rng, 0.003, 0.006), "neck": _uniform(rng, 0.003, 0.006),
            "recess": _uniform(rng, 0.002, 0.004)}


def _draw_bottle(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"height": _canon("bottle", 0, u), "radius": _uniform(rng, 0.028, 0.04),
            "neck_radius": _uniform(rng, 0.011, 0.015), "body_frac": _uniform(rng, 0.5, 0.65),
            "shoulder_frac": _uniform(rng, 0.12, 0.22), "cap_height": _uniform(rng, 0.014, 0.02)}


def _draw_camera(u: float, rng: np.random.Generator) -> dict[str, float]:
    return {"body_height": 0.06 + 0.015 * u, "body_width": _uniform(rng, 0.1, 0.125),
            "body_depth": _uniform(rng, 0.05, 0.065), "lens_radius": _uniform(rng, 0.02, 0.028),
            "lens_length": _uniform(rng, 0.025, 0.05), "lens_offset": _uniform(rng, -0.015, 0.015),
            "hump_height": _uniform(rng, 0.008, 0.016), "hump_width": _uniform(rng, 0.03, 0.045)}


_DRAWS: dict[str, Callable[[float, np.random.Generator], dict[str, float]]] = {
    "bowl": _draw_bowl, "cup": _draw_cup, "mug": _draw_mug,
    "can": _draw_can, "bottle": _draw_bottle, "camera": _draw_camera,
}


# ----------------------------------------------------------------------------- mesh builders

def _revolve(profile: list[tuple[float, float]] | np.ndarray) -> trimesh.Trimesh:
    """Revolve a (K, 2) (r, z) profile that starts and ends on the axis into a closed solid."""
    pts = np.asarray(profile, dtype=np.float64)
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    pts = np.vstack([pts[:1], pts[1:][step > 1e-5], pts[:1]])
    mesh = trimesh.creation.revolve(pts, sections=_SECTIONS)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _hollow_profile(outer: np.ndarray, normals: np.ndarray, wall: float, floor: float) -> np.ndarray:
    """Closed profile of a vessel: axis -> outer wall ``outer`` (K, 2, bottom to rim) -> rim ->
    inner wall (outer offset by ``wall`` along inward ``normals``) -> inner floor at ``floor`` -> axis."""
    height = outer[-1, 1]
    inner = outer + wall * normals
    keep = (inner[:, 1] > floor + 1e-4) & (inner[:, 1] < height - 1e-4)
    first, last = np.argmax(keep), len(keep) - 1 - np.argmax(keep[::-1])

    def cross(i: int, j: int, z: float) -> np.ndarray:
        a, b = inner[i], inner[j]
        return a + (z - a[1]) / (b[1] - a[1]) * (b - a)

    lo = cross(first - 1, first, floor)
    hi = cross(last, last + 1, height) if last + 1 < len(inner) else np.array([inner[last, 0], height])
    inner_wall = np.vstack([lo, inner[first:last + 1], hi])
    return np.vstack([[0.0, 0.0], outer, inner_wall[::-1], [[0.0, floor]]])


def _line_wall(r0: float, r1: float, height: float, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Straight wall from (r0, 0) to (r1, height): (n, 2) points and inward unit normals."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.array([r0, 0.0]) * (1 - s) + np.array([r1, height]) * s
    tangent = np.array([r1 - r0, height]) / np.hypot(r1 - r0, height)
    normal = np.array([-tangent[1], tangent[0]])
    return pts, np.repeat(normal[None], n, axis=0)


def _build_bowl(p: dict[str, float]) -> trimesh.Trimesh:
    # Outer wall: an elliptical arc from the foot (horizontal tangent) to the rim.
    theta_max = p["flare"] * np.pi / 2
    foot = p["foot_ratio"] * p["rim_radius"]
    a = (p["rim_radius"] - foot) / np.sin(theta_max)
    b = p["height"] / (1 - np.cos(theta_max))
    th = np.linspace(0.0, theta_max, 14)
    outer = np.stack([foot + a * np.sin(th), b * (1 - np.cos(th))], axis=1)
    normals = np.stack([-b * np.sin(th), a * np.cos(th)], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # The flat foot is part of the outer wall (normal straight up).
    outer = np.vstack([[0.5 * foot, 0.0], outer])
    normals = np.vstack([[0.0, 1.0], normals])
    return _revolve(_hollow_profile(outer, normals, p["wall"], p["floor"]))


def _vessel(p: dict[str, float]) -> trimesh.Trimesh:
    """Tapered cup-like vessel with a small chamfer at the foot."""
    rim, foot, h = p["rim_radius"], p["foot_ratio"] * p["rim_radius"], p["height"]
    outer, normals = _line_wall(foot, rim, h)
    return _revolve(_hollow_profile(np.vstack([[0.4 * foot, 0.0], outer]),
                                    np.vstack([[0.0, 1.0], normals]), p["wall"], p["floor"]))


def _build_mug(p: dict[str, float]) -> trimesh.Trimesh:
    body = _vessel(p)
    rim, foot, h, wall = p["rim_radius"], p["foot_ratio"] * p["rim_radius"], p["height"], p["wall"]
    zc, half = p["handle_centre"] * h, p["handle_half_height"] * h

    def r_out(z: float) -> float:
        return foot + (rim - foot) * z / h

    # The handle's two ends sit inside the wall at both heights: never in the cavity.
    x_end = 0.5 * (max(r_out(zc - half), r_out(zc + half)) - wall + min(r_out(zc - half), r_out(zc + half)))
    torus = trimesh.creation.torus(half, p["handle_radius"], major_sections=24, minor_sections=10)
    torus.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    torus.apply_scale([p["handle_reach"] / half, 1.0, 1.0])
    torus.apply_translation([x_end, 0.0, zc])
    extent = 2 * (half + p["handle_reach"] + 0.02)
    keep = trimesh.creation.box([extent, extent, extent])
    keep.apply_translation([x_end + extent / 2, 0.0, zc])
    handle = trimesh.boolean.intersection([torus, keep], engine="manifold")
    return trimesh.boolean.union([body, handle], engine="manifold")


def _build_can(p: dict[str, float]) -> trimesh.Trimesh:
    r, h, c, n, rec = p["radius"], p["height"], p["chamfer"], p["neck"], p["recess"]
    top = r - n
    return _revolve([(0.0, 0.0), (r - c, 0.0), (r, c), (r, h - n - c), (top, h - c), (top, h),
                     (top - 0.003, h), (top - 0.004, h - rec), (0.0, h - rec)])


def _build_bottle(p: dict[str, float]) -> trimesh.Trimesh:
    r, rn, h = p["radius"], p["neck_radius"], p["height"]
    body, shoulder_top = p["body_frac"] * h, (p["body_frac"] + p["shoulder_frac"]) * h
    cap_bottom = h - p["cap_height"]
    s = np.linspace(0.0, 1.0, 7)[1:-1]
    shoulder = np.stack([rn + (r - rn) * 0.5 * (1 + np.cos(np.pi * s)), body + s * (shoulder_top - body)], axis=1)
    rc = rn + 0.002
    prof = [(0.0, 0.0), (r - 0.004, 0.0), (r, 0.004), (r, body), *map(tuple, shoulder), (rn, shoulder_top),
            (rn, cap_bottom), (rc, cap_bottom), (rc, h - 0.002), (rc - 0.002, h), (0.0, h)]
    return _revolve(prof)


def _build_camera(p: dict[str, float]) -> trimesh.Trimesh:
    d, w, hb = p["body_depth"], p["body_width"], p["body_height"]
    body = trimesh.creation.box([d, w, hb])
    body.apply_translation([0.0, 0.0, hb / 2])
    hump = trimesh.creation.box([0.8 * d, p["hump_width"], p["hump_height"] + 0.004])
    hump.apply_translation([-0.05 * d, 0.0, hb + p["hump_height"] / 2 - 0.002])
    lens_len = p["lens_length"] + 0.005
    lens = trimesh.creation.cylinder(p["lens_radius"], lens_len, sections=32)
    lens.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    lens.apply_translation([d / 2 + lens_len / 2 - 0.005, p["lens_offset"], 0.5 * hb])
    hood = trimesh.creation.cylinder(p["lens_radius"] + 0.003, 0.008, sections=32)
    hood.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    hood.apply_translation([d / 2 + lens_len - 0.009, p["lens_offset"], 0.5 * hb])
    return trimesh.boolean.union([body, hump, lens, hood], engine="manifold")


_BUILDERS: dict[str, Callable[[dict[str, float]], trimesh.Trimesh]] = {
    "bowl": _build_bowl, "cup": _vessel, "mug": _build_mug,
    "can": _build_can, "bottle": _build_bottle, "camera": _build_camera,
}
