"""ShapePool: every oriCORN pre-training shape as padded numpy arrays, one row per shape.

Rows, in order: the library objects of a split (all categories, canonical scale 1.0), the Panda
collision links link0..link7 (each in its MuJoCo body frame), the gripper (hand + both fingers
open at ``FINGER_OPEN``, unioned, in the ``panda0_link7`` frame) and ``num_boards`` shelf/table
boards (boxes centred on the origin). Padding: vertices repeat vertex 0 (so bounding boxes are
unchanged), faces are degenerate (0, 0, 0) triangles (zero area, zero winding number, never hit
by a ray), parts follow ``geometry.pad_parts`` (padded parts copy part 0, padded vertices repeat
a part's first vertex, so every part vertex is a real one).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import trimesh

from defcorn_env.geometry import pad_parts
from defcorn_env.objects import (
    CATEGORIES, COLOURS, MATERIALS, NUM_REP_POINTS, ObjectSpec, build_object, convex_parts,
    library_shape_ids, representative_points,
)
from defcorn_env import robot

SOURCES = ("library", "panda_link", "gripper", "board")
MAX_PARTS, MAX_PART_VERTS = 8, 32  # the coacd limits (COACD_PARAMS)
BOARD_DIMS = ((0.2, 0.8), (0.15, 0.4), (0.01, 0.04))  # metres: (lo, hi) of each box extent


@dataclass(frozen=True, eq=False)
class ShapePool:
    """S shapes, padded to Vmax vertices, Fmax faces, MAX_PARTS parts of MAX_PART_VERTS vertices.

    vertices (S, Vmax, 3) f32, faces (S, Fmax, 3) i32, face_areas (S, Fmax) f32 (0 on padding),
    face_normals (S, Fmax, 3) f32 outward unit (0 on padding), num_vertices / num_faces (S,) i32,
    parts (S, 8, 32, 3) f32, part_mask (S, 8) bool, centroid (S, 3) f32 volumetric,
    rep_points (S, 32, 3) f32, radius (S,) f32 bounding radius about the centroid (mesh and part
    vertices), source (S,) i8 index into SOURCES, category (S,) i8 index into CATEGORIES or -1,
    names: S strings ("mug/3", "panda/link4", "gripper", "board/0").
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_areas: np.ndarray
    face_normals: np.ndarray
    num_vertices: np.ndarray
    num_faces: np.ndarray
    parts: np.ndarray
    part_mask: np.ndarray
    centroid: np.ndarray
    rep_points: np.ndarray
    radius: np.ndarray
    source: np.ndarray
    category: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.names)

    def arrays(self) -> dict:
        """Every array field as a jax array on the default device (what ``make_pair_batch`` takes)."""
        import jax.numpy as jnp

        return {f.name: jnp.asarray(getattr(self, f.name)) for f in fields(self) if f.name != "names"}

    def mesh(self, i: int) -> trimesh.Trimesh:
        """Row ``i``'s unpadded mesh in its shape frame."""
        return trimesh.Trimesh(self.vertices[i, :self.num_vertices[i]], self.faces[i, :self.num_faces[i]], process=False)


def build_shape_pool(split: str = "train", max_library_shapes_per_category: int | None = None,
                     num_boards: int = 16, seed: int = 0) -> ShapePool:
    """Build the pool (library parts come from the shipped coacd cache, Panda parts from the user
    cache after the first build). Board extents are drawn uniformly within BOARD_DIMS from ``seed``."""
    rows = []  # (name, source, category, mesh, parts, centroid, rep_points)
    for ci, cat in enumerate(CATEGORIES):
        for sid in library_shape_ids(cat, split)[:max_library_shapes_per_category]:
            a = build_object(ObjectSpec(cat, sid, split, 1.0, next(iter(COLOURS)), MATERIALS[0]))
            rows.append((f"{cat}/{sid}", 0, ci, a.mesh, a.parts, a.centroid, a.rep_points))
    for name, mesh in robot.collision_meshes().items():
        parts = convex_parts(mesh)
        rows.append((name, 2 if name == "gripper" else 1, -1, mesh, parts, mesh.center_mass, representative_points(parts)))
    rng = np.random.default_rng(seed)
    for k in range(num_boards):
        box = trimesh.creation.box(extents=[rng.uniform(lo, hi) for lo, hi in BOARD_DIMS])
        parts = [np.asarray(box.vertices, np.float32)]
        rows.append((f"board/{k}", 3, -1, box, parts, box.center_mass, representative_points(parts)))
    return _stack(rows)


def _stack(rows) -> ShapePool:
    vmax = max(len(r[3].vertices) for r in rows)
    fmax = max(len(r[3].faces) for r in rows)
    s = len(rows)
    out = {"vertices": np.zeros((s, vmax, 3), np.float32), "faces": np.zeros((s, fmax, 3), np.int32),
           "face_areas": np.zeros((s, fmax), np.float32), "face_normals": np.zeros((s, fmax, 3), np.float32),
           "parts": np.zeros((s, MAX_PARTS, MAX_PART_VERTS, 3), np.float32), "part_mask": np.zeros((s, MAX_PARTS), bool)}
    for i, (_, _, _, mesh, parts, centroid, _) in enumerate(rows):
        v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
        out["vertices"][i] = v[0]
        out["vertices"][i, :len(v)] = v
        out["faces"][i, :len(f)] = f
        out["face_areas"][i, :len(f)] = mesh.area_faces
        out["face_normals"][i, :len(f)] = mesh.face_normals
        out["parts"][i], out["part_mask"][i] = pad_parts(parts, MAX_PARTS, MAX_PART_VERTS)
    centroid = np.array([r[5] for r in rows], np.float32)
    reach = np.concatenate([out["vertices"], out["parts"].reshape(s, -1, 3)], 1) - centroid[:, None]
    return ShapePool(
        **out,
        num_vertices=np.array([len(r[3].vertices) for r in rows], np.int32),
        num_faces=np.array([len(r[3].faces) for r in rows], np.int32),
        centroid=centroid,
        rep_points=np.array([r[6] for r in rows], np.float32).reshape(s, NUM_REP_POINTS, 3),
        radius=np.linalg.norm(reach, axis=-1).max(1).astype(np.float32),
        source=np.array([r[1] for r in rows], np.int8),
        category=np.array([r[2] for r in rows], np.int8),
        names=tuple(r[0] for r in rows),
    )


