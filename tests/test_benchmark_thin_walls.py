"""benchmarks/thin_walls.py: its query sets on a thin-walled box cup and a solid box, and its scoring."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "thin_walls.py"
HALF, HEIGHT, WALL, FLOOR = 0.033, 0.08, 0.003, 0.006  # metres: the box cup


def load_script():
    spec = importlib.util.spec_from_file_location("thin_walls", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = load_script()


def _box_cup() -> trimesh.Trimesh:
    outer = trimesh.creation.box([2 * HALF, 2 * HALF, HEIGHT])
    outer.apply_translation([0.0, 0.0, HEIGHT / 2])
    cavity = trimesh.creation.box([2 * (HALF - WALL), 2 * (HALF - WALL), HEIGHT])
    cavity.apply_translation([0.0, 0.0, FLOOR + HEIGHT / 2])
    return trimesh.boolean.difference([outer, cavity], engine="manifold")


def _inside_box_cup(x: np.ndarray) -> np.ndarray:
    a = np.abs(x[:, :2]).max(-1)
    in_outer = (a < HALF) & (x[:, 2] > 0) & (x[:, 2] < HEIGHT)
    return in_outer & ~((a < HALF - WALL) & (x[:, 2] > FLOOR))


@pytest.fixture(scope="module")
def shapes():
    cup, block = _box_cup(), trimesh.creation.box([0.06, 0.08, 0.1])
    rng = np.random.default_rng(0)
    pad = (max(len(cup.vertices), len(block.vertices)), max(len(cup.faces), len(block.faces)))
    return [cup, block], [bench.sample_shape_queries(m, rng, 400, 600, pad) for m in (cup, block)]


def test_query_sets_are_labelled_and_measured_right(shapes):
    (cup, block), (on_cup, on_block) = shapes
    for s, n_std, n_shell in ((on_cup, 400, 600), (on_block, 400, 600)):
        assert s["standard"].shape == (n_std, 3) and s["standard_inside"].shape == (n_std,)
        for key in ("shell_inside", "shell_distance", "shell_thickness", "thin"):
            assert s[key].shape == (n_shell,), key
        assert s["standard_inside"].dtype == s["thin"].dtype == np.bool_
        assert 0.05 < s["standard_inside"].mean() < 0.8
    # Labels against the analytic cup; shell points closer to the surface than the walls are thick are inside.
    np.testing.assert_array_equal(on_cup["shell_inside"], _inside_box_cup(on_cup["shell"]))
    assert np.mean(on_cup["standard_inside"] == _inside_box_cup(on_cup["standard"])) > 0.99
    thin = on_cup["thin"]
    assert 0.6 < thin.mean() < 0.95  # 0.2-4 mm deep in 3 mm walls: some cross into the cavity
    assert np.all((on_cup["shell_distance"][thin] > 0) & (on_cup["shell_distance"][thin] < bench.THIN_DISTANCE))
    # Thickness along the inward normal: the cup's walls (3 mm) and floor (6 mm) are thin; from the rim, the
    # bottom under the walls and the outer side beside the floor it runs along a wall or the floor (8 / 6.6 cm).
    wall = on_cup["shell_thickness"][thin]
    assert 0.8 < np.mean(wall < bench.THIN_WALL) < 0.95
    np.testing.assert_allclose(np.abs(wall[:, None] - [WALL, FLOOR, HEIGHT, 2 * HALF]).min(1), 0.0, atol=1e-5)
    assert on_block["thin"].mean() > 0.99 and not np.any(on_block["shell_thickness"] < 0.055)
    assert np.all(on_block["shell_inside"])
    ref_distance = np.minimum.reduce([0.03 - np.abs(on_block["shell"][:, 0]), 0.04 - np.abs(on_block["shell"][:, 1]),
                                      0.05 - np.abs(on_block["shell"][:, 2])])
    np.testing.assert_allclose(on_block["shell_distance"], ref_distance, atol=1e-5)  # trimesh: ~2 µm


def test_a_perfect_predictor_scores_one_and_others_less(shapes):
    meshes, samples = shapes
    categories = ["cup", "can"]
    truth = [(s["standard_inside"], s["shell_inside"]) for s in samples]
    # "Perfect" from trimesh's own inside test, not from the labels it is scored against.
    contains = [(m.contains(s["standard"]), m.contains(s["shell"])) for m, s in zip(meshes, samples)]
    for predictions in (truth, contains):
        result = bench.score(categories, samples, predictions)
        assert set(result["per_category"]) == {"cup", "can"}
        for metrics in (*result["per_category"].values(), result["all"]):
            for key in ("thin_recall", "recall_0_1mm", "recall_1_2mm", "recall_2_4mm", "occ_recall"):
                assert metrics[key] == 1.0, key
            assert metrics["occ_acc"] >= (1.0 if predictions is truth else 0.99)
        assert result["per_category"]["cup"]["thin_wall_recall"] == 1.0
    assert result["per_category"]["can"]["thin_wall_points"] == 0
    assert result["per_category"]["can"]["thin_wall_recall"] is None
    assert result["all"]["shapes"] == 2 and result["all"]["thin_points"] == sum(int(s["thin"].sum()) for s in samples)

    outside = [(np.zeros_like(a), np.zeros_like(b)) for a, b in truth]
    nothing = bench.score(categories, samples, outside)["all"]
    assert nothing["thin_recall"] == nothing["occ_recall"] == 0.0
    inside_share = np.mean(np.concatenate([s["standard_inside"] for s in samples]))
    assert nothing["occ_acc"] == pytest.approx(1.0 - inside_share)
    # Only the points within 1 mm of the surface predicted inside: the 0-1 mm stratum alone is recalled.
    shallow = [(a, s["shell_distance"] < 0.001) for (a, _), s in zip(truth, samples)]
    half = bench.score(categories, samples, shallow)["all"]
    assert half["recall_0_1mm"] == 1.0 and half["recall_1_2mm"] == half["recall_2_4mm"] == 0.0
    assert 0.1 < half["thin_recall"] < 0.5
    table = bench.markdown_table(bench.score(categories, samples, truth))
    assert table.startswith("| category | shapes |") and table.count("\n") == 5  # header, rule, cup, can, all
    with pytest.raises(ValueError):
        bench.score(categories, samples, [(a[:-1], b) for a, b in truth])
