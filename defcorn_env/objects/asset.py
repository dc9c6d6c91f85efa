"""ObjectAsset and build_object: a spec realised as a scaled mesh, convex parts and samplers."""
from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .appearance import COLOURS, MATERIALS, object_rgba
from .decompose import convex_parts
from .shapes import canonical_mesh, library_shape_ids
from .spec import CATEGORIES, ObjectSpec
from .usermesh import load_user_mesh

NUM_REP_POINTS = 32


@dataclass
class ObjectAsset:
    """A realised object in its object frame (z up, base on z = 0), scaled. Treat as read-only.

    mesh: watertight surface; parts: convex part vertices, each (Ni, 3) float32;
    centroid: (3,) volumetric centroid; rep_points: (NUM_REP_POINTS, 3) part centroids padded
    by cyclic repetition; rgba: (4,) with the material's alpha applied.
    """

    spec: ObjectSpec
    mesh: trimesh.Trimesh
    parts: list[np.ndarray]
    centroid: np.ndarray
    rep_points: np.ndarray
    rgba: np.ndarray

    @property
    def category(self) -> str:
        return self.spec.category

    @property
    def colour_name(self) -> str:
        return self.spec.colour

    @property
    def material(self) -> str:
        return self.spec.material

    @property
    def noun(self) -> str:
        """The category, or for a user mesh of category "object" its file stem in words."""
        if self.spec.category in CATEGORIES or self.spec.mesh_path is None:
            return self.spec.category
        words = re.split(r"[^A-Za-z]+", Path(self.spec.mesh_path).stem)
        return " ".join(w.lower() for w in words if w) or self.spec.category

    @property
    def phrase(self) -> str:
        """"the <material> <colour> <noun>", material always named: "the matte red mug"."""
        return f"the {self.material} {self.colour_name} {self.noun}"

    def sample_surface(self, n: int, seed: int, return_normals: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """(n, 3) float32 area-weighted surface points, deterministic for ``seed``; with
        ``return_normals`` also the (n, 3) outward unit face normals."""
        rng = np.random.default_rng(seed)
        area = self.mesh.area_faces
        face = rng.choice(len(area), size=n, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
        tri = self.mesh.triangles[face]
        pts = ((1 - r1) * tri[:, 0] + r1 * (1 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]).astype(np.float32)
        if return_normals:
            return pts, self.mesh.face_normals[face].astype(np.float32)
        return pts


@functools.lru_cache(maxsize=1024)
def _unit_geometry(category: str, shape_id: int, split: str, mesh_path: str | None,
                   cache_dir: Path | None) -> tuple[trimesh.Trimesh, list[np.ndarray], np.ndarray, np.ndarray]:
    """Mesh, convex parts, centroid and representative points of a shape at scale 1 (memoised)."""
    mesh = load_user_mesh(Path(mesh_path)) if split == "user" else canonical_mesh(category, shape_id, split)
    parts = convex_parts(mesh, cache_dir)
    return mesh, parts, np.asarray(mesh.center_mass, np.float32), representative_points(parts)


@functools.lru_cache(maxsize=512)
def build_object(spec: ObjectSpec, cache_dir: Path | None = None) -> ObjectAsset:
    """Realise ``spec`` (deterministic; memoised per process). ``cache_dir`` overrides the
    writable decomposition cache (default ``paths.cache_dir("coacd")``).

    Scaling (one factor, or one per axis) is linear, so convex parts stay convex and centroids and
    representative points scale with the mesh: only the unit-scale geometry of each shape is
    computed (once per process)."""
    canonical, unit_parts, centroid, rep_points = _unit_geometry(
        spec.category, spec.shape_id, spec.split, spec.mesh_path, cache_dir)
    scale = np.asarray(spec.scale, np.float32)  # () or (3,): broadcasts over points (..., 3)
    mesh = canonical.copy()
    mesh.apply_scale(spec.scale)
    return ObjectAsset(
        spec=spec,
        mesh=mesh,
        parts=[_frozen(p * scale) for p in unit_parts],
        centroid=_frozen(centroid * scale),
        rep_points=_frozen(rep_points * scale),
        rgba=_frozen(object_rgba(spec.colour, spec.material)),
    )


def representative_points(parts: list[np.ndarray], m: int = NUM_REP_POINTS) -> np.ndarray:
    """(m, 3) float32 volumetric centroids of the convex parts, cyclically repeated (first m kept)."""
    cents = []
    for p in parts:
        hull = trimesh.convex.convex_hull(p)
        cents.append(hull.center_mass if hull.volume > 1e-12 else p.mean(axis=0))
    return np.resize(np.asarray(cents, dtype=np.float32), (m, 3))


def sample_object_spec(rng: np.random.Generator, split: str = "train",
                       categories: tuple[str, ...] | list[str] | None = None) -> ObjectSpec:
    """A random library object: category, shape id, scale ~ U(0.9, 1.1), colour and material."""
    cats = tuple(categories) if categories is not None else CATEGORIES
    category = cats[rng.integers(len(cats))]
    ids = library_shape_ids(category, split)
    colours = tuple(COLOURS)
    return ObjectSpec(category=category, shape_id=int(ids[rng.integers(len(ids))]), split=split,
                      scale=float(rng.uniform(0.9, 1.1)), colour=colours[rng.integers(len(colours))],
                      material=MATERIALS[rng.integers(len(MATERIALS))])


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a
