"""User meshes from a folder: re-basing, categories from file stems, repairs and their report, typed errors."""
from __future__ import annotations

import dataclasses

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


def _defective_folder(folder):
    """One file per outcome: sound, a flipped face, a missing triangle, a stray triangle soup, not a mesh."""
    folder.mkdir()
    box = trimesh.creation.box([0.1, 0.06, 0.04])
    box.export(folder / "a_sound.stl")
    flipped = box.faces.copy()
    flipped[0] = flipped[0][::-1]
    trimesh.Trimesh(box.vertices, flipped, process=False).export(folder / "b_flipped.ply")
    trimesh.Trimesh(box.vertices, box.faces[1:], process=False).export(folder / "c_holey.obj")
    soup = np.random.default_rng(0).random((12, 3)) * 0.1
    trimesh.Trimesh(soup, np.arange(12).reshape(4, 3), process=False).export(folder / "d_soup.stl")
    (folder / "e_text.off").write_text("not a mesh at all")
    return folder


def test_a_non_strict_load_reports_what_was_loaded_repaired_or_skipped(tmp_path):
    assets = load_mesh_folder(_defective_folder(tmp_path / "meshes"), strict=False)
    reports = assets.reports
    assert [(r.path.name, r.status) for r in reports] == [
        ("a_sound.stl", "loaded"), ("b_flipped.ply", "repaired"), ("c_holey.obj", "repaired"),
        ("d_soup.stl", "skipped"), ("e_text.off", "skipped")]
    assert reports[0].repairs == () and reports[0].reason is None
    assert reports[1].repairs == ("flipped 1 faces to a consistent outward winding",)
    assert reports[2].repairs == ("filled holes with 1 faces",)
    assert "d_soup.stl: mesh is not watertight (12 open edges) and cannot be repaired" in reports[3].reason
    assert "e_text.off" in reports[4].reason and reports[3].repairs == reports[4].repairs == ()
    assert [a.spec.shape_id for a in assets] == [0, 1, 2]   # the skipped files keep their indices
    for a in assets:
        assert a.mesh.is_volume
        np.testing.assert_allclose(a.mesh.extents, [0.1, 0.06, 0.04], atol=1e-7)
    with pytest.raises(dataclasses.FrozenInstanceError):
        reports[0].status = "skipped"


def test_a_strict_load_raises_on_the_first_bad_file_by_name(tmp_path):
    folder = _defective_folder(tmp_path / "meshes")
    with pytest.raises(InvalidMeshError, match=r"d_soup\.stl: mesh is not watertight \(12 open edges\)"):
        load_mesh_folder(folder)
    (folder / "d_soup.stl").unlink()
    with pytest.raises(InvalidMeshError, match=r"e_text\.off"):
        load_mesh_folder(folder, strict=True)
    (folder / "e_text.off").unlink()
    assert [r.status for r in load_mesh_folder(folder).reports] == ["loaded", "repaired", "repaired"]


def test_a_per_axis_scale_stretches_mesh_parts_and_points(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box([0.1, 0.06, 0.04]).export(folder / "brick.stl")
    unit, = load_mesh_folder(folder, cache_dir=tmp_path / "c")
    stretched, = load_mesh_folder(folder, scale=[1.5, 1, 2], cache_dir=tmp_path / "c")
    assert stretched.spec.scale == (1.5, 1.0, 2.0)
    np.testing.assert_allclose(stretched.mesh.extents, [0.15, 0.06, 0.08], atol=1e-9)
    np.testing.assert_allclose(stretched.centroid, unit.centroid * [1.5, 1, 2], atol=1e-7)
    np.testing.assert_allclose(stretched.rep_points, unit.rep_points * [1.5, 1, 2], atol=1e-7)
    for part, unit_part in zip(stretched.parts, unit.parts, strict=True):
        np.testing.assert_allclose(part, unit_part * [1.5, 1, 2], atol=1e-7)
    assert np.ptp(np.concatenate(stretched.parts)[:, 0]) > 1.4 * np.ptp(np.concatenate(unit.parts)[:, 0])


@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan"), (1.5, 1.0), (1.0, 0.0, 1.0), (1.0, float("inf"), 1.0),
                                   "big", [[1.0, 1.0, 1.0]]])
def test_a_bad_scale_is_refused_before_any_file_is_read(tmp_path, scale):
    with pytest.raises(ValueError, match="scale must be a positive finite number or three of them"):
        load_mesh_folder(_good_folder(tmp_path / "meshes"), scale=scale)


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
