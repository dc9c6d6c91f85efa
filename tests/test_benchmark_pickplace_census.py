import importlib.util
import json
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("pickplace_census", Path(__file__).parents[1] / "benchmarks" / "pickplace_census.py")
census_module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(census_module)


def row(success=False, failure="execution: dropped", held=(False, True, False), relation="left", **extra):
    return {"seed": 0, "command": "c", "success": success, "failure": None if success else failure, "held": list(held),
            "relation": relation, "target_index": 1, "goal_index": 2 if relation else None, "actions": [], **extra}


@pytest.mark.parametrize("episode, stage", [
    (row(success=True, held=(False, True, True, False)), None),
    (row(grounded_target=0, grounded_goal=2), "grounding"),
    (row(relation=None, grounded_target=1), "carry drop"),
    (row(failure="grasp: NoGraspError", held=()), "grasp"),
    (row(failure="placement: PlacementError", held=()), "placement"),
    (row(failure="motion: MotionPlanningError", held=()), "reach"),
    (row(held=(False, False)), "grasp"),
    (row(held=(False, True, True, True), failure="execution: misplaced"), "release"),
    (row(held=(False, True, True, False), failure="execution: misplaced"), "misplaced"),
    (row(relation=None, held=(False, True, True), failure="execution: not lifted"), "misplaced"),
])
def test_each_failure_goes_to_its_stage(episode, stage):
    assert census_module.failure_stage(episode) == stage


def test_census_counts_and_writes_markdown(tmp_path):
    result = {"scene": "shelf", "rows": [row(), row(), row(success=True, held=(False, True, True, False)),
                                         row(failure="grasp: NoGraspError", held=())]}
    path = tmp_path / "shelf.json"
    path.write_text(json.dumps(result))
    out = census_module.main([str(path), "--out", str(tmp_path / "census.md")])
    assert (out["episodes"], out["successes"], out["stages"]) == (4, 1, {"grasp": 1, "carry drop": 2})
    text = (tmp_path / "census.md").read_text()
    assert "1 / 4 succeeded" in text and "| grasp | 1 |" in text and "| shelf | 0 | c | carry drop |" in text
