"""Reading a user's own meshes (OBJ/STL/GLB/...) into the canonical object frame."""
from __future__ import annotations

import functools
import re
from pathlib import Path

import trimesh

from ..errors import InvalidMeshError
from .repair import repair_mesh
from .spec import CATEGORIES, USER_CATEGORY

MESH_SUFFIXES = (".obj", ".stl", ".glb", ".gltf", ".ply", ".off")


def load_user_mesh(path: Path) -> trimesh.Trimesh:
    """Read ``path`` (scenes concatenated), repair it (``repair.repair_mesh``) and re-base it: xy
    bounding-box centre on the z axis, lowest point on z = 0, file units kept. Raises
    ``InvalidMeshError`` naming the file."""
    return read_user_mesh(path)[0]


def read_user_mesh(path: Path) -> tuple[trimesh.Trimesh, tuple[str, ...]]:
    """``load_user_mesh``'s mesh (a copy, free to modify) and the repairs it needed, in words.

    Memoised per file version (path, modification time, size), so a folder's report and the
    object built from the file read and repair it once."""
    try:
        stat = Path(path).stat()
    except OSError as e:
        raise InvalidMeshError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    mesh, repairs = _read_repaired(str(path), stat.st_mtime_ns, stat.st_size)
    return mesh.copy(), repairs


@functools.lru_cache(maxsize=64)
def _read_repaired(path: str, mtime_ns: int, size: int) -> tuple[trimesh.Trimesh, tuple[str, ...]]:
    """The repaired, re-based mesh of one file version (keep it unmodified: it is shared)."""
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InvalidMeshError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InvalidMeshError(f"{path}: mesh is empty")
    mesh, repairs = repair_mesh(loaded, path)
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh, repairs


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
