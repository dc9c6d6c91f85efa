"""benchmarks/estimator_curve.py in --smoke mode: trains a recipe of the new loss a few steps and writes its table."""
import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "estimator_curve.py"


def load_script():
    spec = importlib.util.spec_from_file_location("estimator_curve", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_smoke_run_writes_curves_and_table(tmp_path):
    bench = load_script()
    out = tmp_path / "curve.json"
    result = bench.main(["--smoke", "--recipes", "huber1cm", "--out", str(out), "--no-progress"])
    stored = json.loads(out.read_text())
    assert [r["recipe"] for r in stored["recipes"]] == ["huber1cm"] == [r["recipe"] for r in result["recipes"]]
    for row in stored["recipes"]:
        assert row["steps"] == 4 and [c["step"] for c in row["curve"]] == [0, 2, 4]
        assert set(row["reached"]) == {"8cm", "5cm", "3cm"}
        assert row["final"]["centre_error_cm"] > 0 and row["final"]["chamfer_cm2"] > 0
    assert stored["recipes"][0]["train_config"]["distance_form"] == "huber"
    assert stored["machine"]["cores"] >= 1
    table = out.with_suffix(".md").read_text()
    assert table.startswith("| recipe |") and "huber1cm" in table
    again = bench.main(["--retable", str(out), "--thresholds", "20", "1"])  # re-tabulates, trains nothing
    assert set(again["recipes"][0]["reached"]) == {"20cm", "1cm"} and again["recipes"][0]["reached"]["1cm"] is None
