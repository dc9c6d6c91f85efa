"""load_mesh_folder: every mesh file of a folder as an ObjectAsset (split "user")."""
from __future__ import annotations

from pathlib import Path

from ..errors import InvalidMeshError
from .appearance import COLOURS
from .asset import ObjectAsset, build_object
from .spec import ObjectSpec
from .usermesh import MESH_SUFFIXES, category_from_stem, mesh_files


def load_mesh_folder(folder: str | Path, scale: float = 1.0, colour: str | None = None,
                     material: str = "matte", cache_dir: Path | None = None) -> list[ObjectAsset]:
    """Load the folder's mesh files in sorted order; ``shape_id`` = index in that order.

    ``scale`` converts file units to metres (e.g. 0.001 for mm). ``colour`` None cycles through
    ``COLOURS`` by index. Raises ``InvalidMeshError`` (naming the file) for an unreadable, empty or
    non-watertight mesh, and for a folder with no mesh files; ``FileNotFoundError`` if it is absent.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mesh folder {folder} does not exist")
    files = mesh_files(folder)
    if not files:
        raise InvalidMeshError(f"{folder}: no mesh files ({', '.join(MESH_SUFFIXES)})")
    names = tuple(COLOURS)
    assets = []
    for i, path in enumerate(files):
        spec = ObjectSpec(category=category_from_stem(path.stem), shape_id=i, split="user", scale=scale,
                          colour=colour if colour is not None else names[i % len(names)],
                          material=material, mesh_path=str(path.resolve()))
        assets.append(build_object(spec, cache_dir))
    return assets
