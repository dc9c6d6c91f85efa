"""Mending a user's mesh into a closed, outward-wound volume, or naming what is wrong with it.

``repair_mesh`` runs these steps in order; each one that changes the mesh is reported in words:

1. merge coincident vertices that a file keeps apart along texture / normal seams (OBJ exports);
2. drop degenerate (zero-area) faces and duplicate faces (same three vertices, either winding);
3. fill holes (``trimesh.repair.fill_holes``): with fans where every fan faces one way (each of
   its triangles within 90 degrees of their mean normal: a loop that is roughly planar and
   star-shaped from the fan's apex), else only the holes of three or four edges. A surface that is
   open by design (a cup modelled without wall thickness) is thus capped, and the report says so;
4. drop open debris: connected pieces (through edges of exactly two faces) that enclose no volume,
   such as a fin hanging off an edge or a stray triangle, when the closed pieces that remain carry
   at least ``1 - DEBRIS_AREA_FRACTION`` of the surface;
5. make the winding consistent and the normals point outwards (``trimesh.repair.fix_normals``);
6. last resort, for a mesh still open, non-manifold or enclosing no volume: a voxel remesh. The
   surface is voxelised at a pitch of ``1 / REMESH_RESOLUTION`` of its largest extent, closed by one
   voxel (so gaps narrower than about two pitches are bridged), filled, and its iso-surface is
   extracted with manifold3d's level set. It is kept only if it lies within ``REMESH_TOLERANCE``
   pitches (3.75 % of the largest extent) of the original surface and no point of the original
   surface lies farther than that outside it (structure inside, like an internal wall, is dropped).

A mesh that none of this makes a volume raises ``InvalidMeshError`` naming the file and its defects.
"""
from __future__ import annotations

import manifold3d
import numpy as np
import trimesh
from scipy import ndimage

from ..errors import InvalidMeshError

DEBRIS_AREA_FRACTION = 0.1  # at most this share of the surface may be dropped as open debris
REMESH_RESOLUTION = 40  # voxels along the largest extent in the last-resort remesh
REMESH_TOLERANCE = 1.5  # pitches: the largest distance between the remeshed and the original surface
_REMESH_SAMPLES = 2000  # points per surface for the tolerance check
_PAD = 3  # empty voxels around the grid, so the closing and the level set see outside space
_VOLUME_EPS = 1e-9  # a piece encloses no volume below this fraction of its bounding box's
# The level set's grid (spacing and corner, in pitches) is kept off the voxel lattice: on it, manifold3d
# 3.5 was seen to crash (SIGSEGV) on axis-aligned flat faces, whose values hit the level exactly.
_LEVEL_SET_SPACING = 1.0954
_LEVEL_SET_OFFSET = 0.3711


def repair_mesh(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, tuple[str, ...]]:
    """The repaired mesh (a closed volume, normals outwards, same units) and the repairs made, in words.

    ``mesh`` is modified in place (pass a copy to keep it). ``name`` (the file) prefixes the
    ``InvalidMeshError`` raised when the mesh cannot be made a volume.
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # pieces enclosing no volume have no centre of mass
        return _repair(mesh, name)


def _repair(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, tuple[str, ...]]:
    repairs = [_merge_seams(mesh)]
    defects = mesh_defects(mesh)
    repairs.append(_drop_bad_faces(mesh))
    if len(mesh.faces) == 0:
        raise _unrepairable(name, defects, "every face is degenerate")
    mesh, filled = _fill_holes(mesh)
    mesh, dropped = _drop_open_debris(mesh)
    repairs += [filled, dropped, _fix_orientation(mesh)]
    if not mesh.is_volume:
        mesh, remeshed = _voxel_remesh(mesh, name, defects)
        repairs.append(remeshed)
    return mesh, tuple(r for r in repairs if r)


def mesh_defects(mesh: trimesh.Trimesh) -> tuple[str, ...]:
    """What keeps ``mesh`` from being a closed volume, in words (empty for a valid volume)."""
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    defects = [f"{n} {what}" for n, what in (((counts == 1).sum(), "open edges"),
                                              ((counts > 2).sum(), "edges shared by more than two faces")) if n]
    if defects:
        return tuple(defects)
    if not mesh.is_winding_consistent:
        return ("inconsistent winding",)
    if mesh.volume < 0:
        return ("inside-out normals",)
    return () if mesh.is_volume else ("no enclosed volume",)


def _merge_seams(mesh: trimesh.Trimesh) -> str | None:
    mesh.remove_unreferenced_vertices()
    before = len(mesh.vertices)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    merged = before - len(mesh.vertices)
    return f"merged {merged} duplicated seam vertices" if merged else None


def _drop_bad_faces(mesh: trimesh.Trimesh) -> str | None:
    kept = mesh.nondegenerate_faces()
    mesh.update_faces(kept)
    unique = mesh.unique_faces()
    mesh.update_faces(unique)
    mesh.remove_unreferenced_vertices()
    degenerate, duplicate = int((~kept).sum()), int((~unique).sum())
    dropped = [f"{n} {what} faces" for n, what in ((degenerate, "degenerate"), (duplicate, "duplicate")) if n]
    return f"dropped {' and '.join(dropped)}" if dropped else None


def _fill_holes(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, str | None]:
    before = len(mesh.faces)
    fanned = mesh.copy()
    trimesh.repair.fill_holes(fanned, use_fan=True)
    if _fans_face_one_way(fanned, before):
        mesh = fanned
    else:
        trimesh.repair.fill_holes(mesh)
    added = len(mesh.faces) - before
    return mesh, (f"filled holes with {added} faces" if added else None)


def _fans_face_one_way(mesh: trimesh.Trimesh, first_new: int) -> bool:
    """Whether each patch of the faces from ``first_new`` on has all its normals within 90 degrees
    of the patch's area-weighted mean normal (a fan that does not fold over itself)."""
    patches = trimesh.Trimesh(mesh.vertices, mesh.faces[first_new:], process=False).split(
        only_watertight=False, repair=False)
    return all((p.face_normals @ (p.face_normals * p.area_faces[:, None]).sum(axis=0) >= 0).all() for p in patches)


def _encloses_volume(piece: trimesh.Trimesh) -> bool:
    return piece.is_watertight and abs(piece.volume) > _VOLUME_EPS * np.prod(np.maximum(piece.extents, 1e-12))


def _drop_open_debris(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, str | None]:
    pieces = mesh.split(only_watertight=False, repair=False)
    closed = [p for p in pieces if _encloses_volume(p)]
    if not closed or len(closed) == len(pieces):
        return mesh, None
    kept = trimesh.util.concatenate(closed)
    if kept.area < (1 - DEBRIS_AREA_FRACTION) * mesh.area:
        return mesh, None
    dropped = len(mesh.faces) - len(kept.faces)
    return kept, f"dropped {dropped} faces of {len(pieces) - len(closed)} open pieces enclosing no volume"


def _fix_orientation(mesh: trimesh.Trimesh) -> str | None:
    before = mesh.faces.copy()
    trimesh.repair.fix_normals(mesh, multibody=True)
    flipped = int((mesh.faces != before).any(axis=1).sum())
    return f"flipped {flipped} faces to a consistent outward winding" if flipped else None


def _voxel_remesh(mesh: trimesh.Trimesh, name: str, defects: tuple[str, ...]) -> tuple[trimesh.Trimesh, str]:
    """The level set of ``mesh``'s closed voxelisation, checked against ``REMESH_TOLERANCE``."""
    pitch = float(mesh.extents.max()) / REMESH_RESOLUTION
    solid, origin = _solid_voxels(mesh, pitch, name, defects)
    remeshed = _level_set(solid, origin, pitch)
    if not remeshed.is_volume:
        raise _unrepairable(name, defects, "its voxel remesh is not a closed volume either")
    deviation = _surface_deviation(mesh, remeshed)
    if deviation > REMESH_TOLERANCE * pitch:
        raise _unrepairable(name, defects, f"its voxel remesh deviates {deviation:.3g} from the surface, more than "
                                           f"{REMESH_TOLERANCE} voxel pitches ({REMESH_TOLERANCE * pitch:.3g})")
    return remeshed, f"voxel remesh at pitch {pitch:.3g} (largest deviation {deviation:.3g})"


def _solid_voxels(mesh: trimesh.Trimesh, pitch: float, name: str,
                  defects: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Boolean grid (X, Y, Z) of the voxels inside the closed surface and the (3,) centre of voxel 0."""
    voxels = mesh.voxelized(pitch)
    shell = ndimage.binary_dilation(np.pad(voxels.matrix, _PAD))
    filled = ndimage.binary_fill_holes(shell)
    if not (filled & ~shell).any():
        raise _unrepairable(name, defects, "even closed by a voxel the surface encloses no volume")
    origin = voxels.transform[:3, 3] - _PAD * pitch
    return ndimage.binary_erosion(filled), origin


def _level_set(solid: np.ndarray, origin: np.ndarray, pitch: float) -> trimesh.Trimesh:
    """The surface half a voxel inside the boundary of ``solid``, simplified to within half a pitch."""
    field = _GridField(ndimage.distance_transform_edt(solid) - ndimage.distance_transform_edt(~solid), origin, pitch)
    bottom, top = origin + _LEVEL_SET_OFFSET * pitch, origin + (np.array(solid.shape) - 1) * pitch
    manifold = manifold3d.Manifold.level_set(field, [*bottom, *top], _LEVEL_SET_SPACING * pitch,
                                             level=0.5).simplify(0.5 * pitch)
    out = manifold.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts))


class _GridField:
    """Trilinear interpolation of a (X, Y, Z) grid of values whose voxel 0 is centred at ``origin``
    (3,) with spacing ``pitch``; a plain-Python callable, as manifold3d's level set calls it per point."""

    def __init__(self, values: np.ndarray, origin: np.ndarray, pitch: float):
        self.values = values.ravel().tolist()
        self.shape = values.shape
        self.origin = origin.tolist()
        self.pitch = pitch

    def __call__(self, x: float, y: float, z: float) -> float:
        (i, fi), (j, fj), (k, fk) = (self._cell(c, o, n) for c, o, n in zip((x, y, z), self.origin, self.shape))
        ny, nz, v = self.shape[1], self.shape[2], self.values

        def edge(a: int, b: int) -> float:  # along z at (a, b)
            base = (a * ny + b) * nz + k
            return v[base] + (v[base + 1] - v[base]) * fk

        near = edge(i, j) + (edge(i, j + 1) - edge(i, j)) * fj
        far = edge(i + 1, j) + (edge(i + 1, j + 1) - edge(i + 1, j)) * fj
        return near + (far - near) * fi

    def _cell(self, coord: float, origin: float, size: int) -> tuple[int, float]:
        """Lower grid index of the cell holding ``coord`` and the fraction across it (clamped to the grid)."""
        u = min(max((coord - origin) / self.pitch, 0.0), size - 1.0)
        index = min(int(u), size - 2)
        return index, u - index


def _surface_deviation(original: trimesh.Trimesh, remeshed: trimesh.Trimesh) -> float:
    """Largest distance of sampled points of ``remeshed`` from ``original``'s surface, and of
    sampled points of ``original`` outside ``remeshed`` from it (same units; inf if it is empty)."""
    if len(remeshed.faces) == 0:
        return float("inf")
    on_remesh, _ = trimesh.sample.sample_surface(remeshed, _REMESH_SAMPLES, seed=0)
    on_original, _ = trimesh.sample.sample_surface(original, _REMESH_SAMPLES, seed=0)
    outside = -remeshed.nearest.signed_distance(on_original)  # signed distance is positive inside
    return max(float(original.nearest.on_surface(on_remesh)[1].max()), float(outside.max()), 0.0)


def _unrepairable(name: str, defects: tuple[str, ...], reason: str) -> InvalidMeshError:
    what = "not watertight" if any("edges" in d for d in defects) else "not a closed volume"
    return InvalidMeshError(f"{name}: mesh is {what} ({', '.join(defects) or 'no enclosed volume'}) "
                            f"and cannot be repaired: {reason}")
