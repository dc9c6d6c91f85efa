"""User meshes from a folder: re-basing, categories from file stems, typed errors."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from defcorn_env.errors import InvalidMeshError
from defcorn_env.objects import NUM_REP_POINTS, build_object, load_mesh_folder


@pytest.fixture(autouse=True)
def _tmp_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DEFCORN_CACHE_DIR", str(tmp_path / "cache"))


def _good_folder(folder):
    folder.mkdir()
    box = trimesh.creation.box([0.1, 0.06, 0.04])
    box.apply_translation([0.3, -0.2, 0.5])
    box.export(folder / "teapot_01.obj")
    trimesh.creation.cylinder(0.03, 0.1, sections=24).export(folder / "Cans.stl")
    a, b = trimesh.creation.box([0.02, 0.02, 0.02]), trimesh.creation.icosphere(2, 0.01)
    b.apply_translation([0.05, 0.0, 0.0])
    trimesh.Scene([a, b]).export(folder / "mug-two-parts.glb")
    (folder / "notes.txt").write_text("not a mesh")
    return folder


def test_load_mesh_folder(tmp_path):
    assets = load_mesh_folder(_good_folder(tmp_path / "meshes"), scale=2.0, material="shiny", cache_dir=tmp_path / "c")
    assert [a.category for a in assets] == ["can", "mug", "object"]  # sorted: Cans, mug-..., teapot_01
    assert [a.spec.shape_id for a in assets] == [0, 1, 2]
    teapot = assets[2]
    assert teapot.phrase == f"the shiny {teapot.colour_name} teapot"
    assert assets[0].phrase.endswith(" can")
    np.testing.assert_allclose(teapot.mesh.extents, [0.2, 0.12, 0.08], atol=1e-9)
    for a in assets:
        lo, hi = a.mesh.bounds
        assert a.spec.split == "user" and a.spec.mesh_path.endswith(("obj", "stl", "glb"))
        assert a.mesh.is_watertight
        assert abs(lo[2]) < 1e-9
        np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-9)
        assert a.rep_points.shape == (NUM_REP_POINTS, 3) and len(a.parts) >= 1
        np.testing.assert_allclose(a.centroid, a.mesh.center_mass, atol=1e-6)
        assert a.sample_surface(64, seed=0).shape == (64, 3)
    # the GLB scene was concatenated: both parts are there
    assert len(assets[1].mesh.split()) == 2
    build_object.cache_clear()
    again = build_object(assets[2].spec, tmp_path / "c")
    np.testing.assert_array_equal(again.mesh.vertices, teapot.mesh.vertices)


def _bad(tmp_path, name, write):
    folder = tmp_path / "bad"
    folder.mkdir()
    write(folder / name)
    return folder


def test_non_watertight_mesh_is_rejected_by_name(tmp_path):
    box = trimesh.creation.box([0.1, 0.1, 0.1])
    box.update_faces(np.arange(len(box.faces)) != 0)
    folder = _bad(tmp_path, "holey_box.obj", box.export)
    with pytest.raises(InvalidMeshError, match=r"holey_box\.obj.*not watertight"):
        load_mesh_folder(folder)


def test_empty_mesh_is_rejected_by_name(tmp_path):
    folder = _bad(tmp_path, "nothing.obj", lambda p: p.write_text(""))
    with pytest.raises(InvalidMeshError, match=r"nothing\.obj"):
        load_mesh_folder(folder)


def test_unreadable_mesh_is_rejected_by_name(tmp_path):
    folder = _bad(tmp_path, "garbage.glb", lambda p: p.write_bytes(b"\x00not a glb at all" * 10))
    with pytest.raises(InvalidMeshError, match=r"garbage\.glb"):
        load_mesh_folder(folder)


def test_folder_without_meshes(tmp_path):
    with pytest.raises(InvalidMeshError, match="no mesh files"):
        load_mesh_folder(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_mesh_folder(tmp_path / "absent")
