"""load_mesh_folder: every mesh file of a folder as an ObjectAsset (split "user"), with a per-file report."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import InvalidMeshError
from .appearance import COLOURS
from .asset import ObjectAsset, build_object
from .spec import ObjectSpec, Scale, check_scale
from .usermesh import MESH_SUFFIXES, category_from_stem, mesh_files, read_user_mesh

MeshStatus = Literal["loaded", "repaired", "skipped"]


@dataclass(frozen=True)
class MeshFileReport:
    """What became of one mesh file: ``loaded`` as it was, ``repaired`` (``repairs`` says how, in
    the order applied; see ``repair.repair_mesh``) or ``skipped`` (``reason``: the
    ``InvalidMeshError`` message, naming the file and its defect; only with ``strict=False``)."""

    path: Path
    status: MeshStatus
    repairs: tuple[str, ...] = ()
    reason: str | None = None


class LoadedMeshes(list[ObjectAsset]):
    """The assets loaded from a folder (a plain list of them, in file order) and ``reports``: one
    MeshFileReport per mesh file of the folder, skipped ones included, in the same order."""

    def __init__(self, assets: list[ObjectAsset], reports: tuple[MeshFileReport, ...]):
        super().__init__(assets)
        self.reports = reports


def load_mesh_folder(folder: str | Path, scale: Scale = 1.0, colour: str | None = None,
                     material: str = "matte", cache_dir: Path | None = None, strict: bool = True) -> LoadedMeshes:
    """Load the folder's mesh files in sorted order; ``shape_id`` = index in that order.

    ``scale`` converts file units to metres (e.g. 0.001 for mm): one factor, or a 3-vector of
    x, y, z factors (``(1.5, 1, 1)`` stretches along x). ``colour`` None cycles through
    ``COLOURS`` by index. Meshes are repaired where they can be (``repair.repair_mesh``); a file
    that cannot be read or repaired raises ``InvalidMeshError`` naming it and its defect, or with
    ``strict=False`` is skipped (its index stays taken) and reported. Raises ``InvalidMeshError``
    for a folder with no mesh files, ``FileNotFoundError`` if it is absent and ``ValueError``
    for a bad scale, colour or material.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mesh folder {folder} does not exist")
    files = mesh_files(folder)
    if not files:
        raise InvalidMeshError(f"{folder}: no mesh files ({', '.join(MESH_SUFFIXES)})")
    scale = check_scale(scale)
    loaded = [_load_file(_file_spec(path, i, scale, colour, material), cache_dir, strict)
              for i, path in enumerate(files)]
    return LoadedMeshes([asset for asset, _ in loaded if asset is not None], tuple(report for _, report in loaded))


def _file_spec(path: Path, index: int, scale: Scale, colour: str | None, material: str) -> ObjectSpec:
    """The spec of the folder's ``index``-th file: category from its stem, colour cycled by index unless given."""
    names = tuple(COLOURS)
    return ObjectSpec(category=category_from_stem(path.stem), shape_id=index, split="user", scale=scale,
                      colour=colour if colour is not None else names[index % len(names)], material=material,
                      mesh_path=str(path.resolve()))


def _load_file(spec: ObjectSpec, cache_dir: Path | None, strict: bool) -> tuple[ObjectAsset | None, MeshFileReport]:
    """The asset of one file (None where skipped) and its report; raises InvalidMeshError if ``strict``."""
    path = Path(spec.mesh_path)
    try:
        _, repairs = read_user_mesh(path)
    except InvalidMeshError as e:
        if strict:
            raise
        return None, MeshFileReport(path, "skipped", reason=str(e))
    return build_object(spec, cache_dir), MeshFileReport(path, "repaired" if repairs else "loaded", repairs)
