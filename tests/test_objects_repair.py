"""repair_mesh: one test mesh per defect, each repaired by the step meant for it, or refused by name."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from defcorn_env.errors import InvalidMeshError
from defcorn_env.objects import mesh_defects, read_user_mesh, repair_mesh
from defcorn_env.objects.repair import REMESH_RESOLUTION, REMESH_TOLERANCE

SIZE = (0.1, 0.06, 0.04)


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(SIZE)


def _raw(vertices, faces) -> trimesh.Trimesh:
    """A mesh exactly as given (trimesh's own processing would already mend some defects)."""
    return trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)


def _flipped_face() -> trimesh.Trimesh:
    box = _box()
    faces = box.faces.copy()
    faces[0] = faces[0][::-1]
    return _raw(box.vertices, faces)


def _inside_out() -> trimesh.Trimesh:
    box = _box()
    return _raw(box.vertices, box.faces[:, ::-1])


def _one_triangle_missing() -> trimesh.Trimesh:
    box = _box()
    return _raw(box.vertices, box.faces[1:])


def _degenerate_and_duplicates() -> trimesh.Trimesh:
    box = _box()
    extra = [[0, 0, 1], box.faces[3], box.faces[5][::-1]]  # a sliver of no area; a copy; a copy wound backwards
    return _raw(box.vertices, np.vstack([box.faces, extra]))


def _fin_on_an_edge() -> trimesh.Trimesh:
    """A box with a triangle hanging off one of its edges: that edge is shared by three faces."""
    box = _box()
    a, b = (int(np.flatnonzero((np.sign(box.vertices) == corner).all(axis=1))[0])
            for corner in ([-1, -1, 1], [1, -1, 1]))
    tip = [0.0, -0.05, 0.04]  # off the top edge along x at y = -0.03, z = 0.02, leaning outwards
    return _raw(np.vstack([box.vertices, tip]), np.vstack([box.faces, [[a, b, len(box.vertices)]]]))


def _two_cubes_with_a_wall() -> trimesh.Trimesh:
    """Two 10 cm cubes side by side, each with its own face on the shared square: the square's
    edges are shared by three faces and no piece is closed without the other."""
    a = trimesh.creation.box([0.1, 0.1, 0.1])
    b = a.copy()
    b.apply_translation([0.1, 0.0, 0.0])
    both = trimesh.util.concatenate([a, b])
    both.merge_vertices()
    return both


def _triangle_soup() -> trimesh.Trimesh:
    vertices = np.random.default_rng(0).random((12, 3)) * 0.1
    return _raw(vertices, np.arange(12).reshape(4, 3))


def test_a_sound_mesh_is_left_as_it_is():
    box = _box()
    repaired, repairs = repair_mesh(box.copy(), "box")
    assert repairs == () and mesh_defects(box) == ()
    np.testing.assert_array_equal(repaired.vertices, box.vertices)
    np.testing.assert_array_equal(repaired.faces, box.faces)


@pytest.mark.parametrize("make, defects, repairs, faces", [
    (_flipped_face, ("inconsistent winding",), ("flipped 1 faces to a consistent outward winding",), 12),
    (_inside_out, ("inside-out normals",), ("flipped 12 faces to a consistent outward winding",), 12),
    (_one_triangle_missing, ("3 open edges",), ("filled holes with 1 faces",), 12),
    (_degenerate_and_duplicates, ("1 open edges", "7 edges shared by more than two faces"),
     ("dropped 1 degenerate faces and 2 duplicate faces",), 12),
    (_fin_on_an_edge, ("2 open edges", "1 edges shared by more than two faces"),
     ("dropped 1 faces of 1 open pieces enclosing no volume",), 12),
])
def test_each_defect_is_repaired_by_its_step(make, defects, repairs, faces):
    mesh = make()
    assert mesh_defects(mesh) == defects and not mesh.is_volume
    repaired, done = repair_mesh(mesh, "m")
    assert done == repairs
    assert repaired.is_volume and len(repaired.faces) == faces
    assert repaired.volume == pytest.approx(np.prod(SIZE), rel=1e-9)
    np.testing.assert_allclose(repaired.extents, SIZE, atol=1e-12)


def test_a_five_edge_hole_is_capped_with_a_fan():
    sphere = trimesh.creation.icosphere(3, 0.05)
    holey = _raw(sphere.vertices, sphere.faces[~np.any(sphere.faces == 0, axis=1)])   # vertex 0 has 5 faces
    assert mesh_defects(holey) == ("5 open edges",)
    repaired, repairs = repair_mesh(holey, "sphere")
    assert repairs == ("filled holes with 3 faces",) and repaired.is_volume
    assert repaired.volume == pytest.approx(sphere.volume, rel=1e-3)


def test_an_internal_wall_is_remeshed_within_the_stated_tolerance():
    mesh = _two_cubes_with_a_wall()
    assert mesh_defects(mesh) == ("4 edges shared by more than two faces",)
    repaired, repairs = repair_mesh(mesh, "cubes")
    pitch = 0.2 / REMESH_RESOLUTION
    assert len(repairs) == 1 and repairs[0].startswith(f"voxel remesh at pitch {pitch:.3g}")
    assert repaired.is_volume
    np.testing.assert_allclose(repaired.extents, [0.2, 0.1, 0.1], atol=REMESH_TOLERANCE * pitch)
    assert repaired.volume == pytest.approx(0.002, rel=0.1)
    assert np.abs(repaired.bounds - [[-0.05] * 3, [0.15, 0.05, 0.05]]).max() <= REMESH_TOLERANCE * pitch


def test_a_triangle_soup_is_refused_naming_the_mesh_and_its_defect():
    with pytest.raises(InvalidMeshError, match=r"^soup\.stl: mesh is not watertight \(12 open edges\) and cannot be "
                                               r"repaired: even closed by a voxel the surface encloses no volume$"):
        repair_mesh(_triangle_soup(), "soup.stl")


def test_only_degenerate_faces_are_refused():
    with pytest.raises(InvalidMeshError, match="every face is degenerate"):
        repair_mesh(_raw([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]), "line")


def test_obj_seam_vertices_are_merged_on_reading(tmp_path):
    box = _box()
    box.unmerge_vertices()   # three vertices per face, each with its own texture coordinate
    uv = np.tile([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], (len(box.faces), 1)) + np.repeat(np.arange(12), 3)[:, None] / 100
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (4, 4)))
    box.export(tmp_path / "box.obj")
    as_read = trimesh.load(tmp_path / "box.obj", force="mesh")
    as_read.merge_vertices()   # trimesh's own merge keeps the texture seams apart
    assert len(as_read.vertices) == 36 and not as_read.is_watertight
    mesh, repairs = read_user_mesh(tmp_path / "box.obj")
    assert repairs == ("merged 28 duplicated seam vertices",)
    assert len(mesh.vertices) == 8 and mesh.is_volume
    np.testing.assert_allclose(mesh.extents, SIZE, atol=1e-7)
