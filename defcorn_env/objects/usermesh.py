"""Reading a user's own meshes (OBJ/STL/GLB/...) into the canonical object frame."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InvalidMeshError
from .spec import CATEGORIES, USER_CATEGORY

MESH_SUFFIXES = (".obj", ".stl", ".glb", ".gltf", ".ply", ".off")


def load_user_mesh(path: Path) -> trimesh.Trimesh:
    """Read ``path`` (scenes concatenated) and re-base it: xy bounding-box centre on the z axis,
    lowest point on z = 0, file units kept. Raises ``InvalidMeshError`` naming the file."""
    try:
        loaded = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InvalidMeshError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InvalidMeshError(f"{path}: mesh is empty")
    mesh = loaded
    mesh.merge_vertices()
    if not mesh.is_watertight:
        raise InvalidMeshError(f"{path}: mesh is not watertight")
    if mesh.volume < 0:
        mesh.invert()
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


def category_from_stem(stem: str) -> str:
    """The known category named by the stem's first word ("mug_02", "Bowls-big"), else "object"."""
    words = [w for w in re.split(r"[^A-Za-z]+", stem) if w]
    first = words[0].lower() if words else ""
    for cand in (first, first[:-1] if first.endswith("s") else first):
        if cand in CATEGORIES:
            return cand
    return USER_CATEGORY


def mesh_files(folder: Path) -> list[Path]:
    """Sorted mesh files (by suffix, case-insensitive) directly inside ``folder``."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
