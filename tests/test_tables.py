"""defcorn-eval --table: Markdown and CSV beside the paper's numbers; every spec reads the evaluators' own constants."""
import pytest

from defcorn_agent import cli
from defcorn_agent.tables import TABLES, Row, TableSpec, lookup, markdown, write_table

PICKPLACE = {
    "perception": "oracle", "episodes": 3, "successes": 2, "success": 2 / 3, "device": "cpu:cpu",
    "per_template": {"fetch": {"episodes": 2, "successes": 2, "success": 1.0},
                     "place_left": {"episodes": 1, "successes": 0, "success": 0.0}},
    "stage_median_s": {"estimation": 0.0123, "grounding": 0.91, "grasp": 1.764, "motion": 0.21, "plan": 3.2,
                       "execution": 2.5},
    "paper": {"episodes": 20, "successes": 15, "success": 0.75,
              "stage_s": {"estimation": 0.349, "grounding": 0.088, "grasp": 0.604, "motion": 2.6}},
}


def test_pickplace_table():
    assert markdown(PICKPLACE, TABLES["pickplace"]) == """\
### Language pick-and-place (`defcorn-eval pickplace`) on cpu:cpu

| metric | ours | paper | target |
|---|---|---|---|
| perception | oracle | – | – |
| success, all commands (paper: real robot) | 2 / 3 (67%) | 15 / 20 (75%) | – |
| success, fetch | 2 / 2 (100%) | – | – |
| success, place_left | 0 / 1 (0%) | – | – |
| estimation (s, median; paper: GPU) | 0.0123 | 0.349 | – |
| grounding (s, median; paper: GPU) | 0.91 | 0.088 | – |
| grasp (s, median; paper: GPU) | 1.76 | 0.604 | – |
| motion (s, median; paper: GPU) | 0.21 | 2.6 | – |
| plan (s, median) | 3.2 | – | – |
| execution (s, median) | 2.5 | – | – |
"""


def test_rows_without_a_value_are_left_out_and_the_csv_has_the_same_cells(tmp_path):
    spec = TableSpec("T", (Row("a", "x.y", "ref.a", "targets.a"), Row("absent", "nope"), Row("none", "n"),
                           Row("count", "k", fmt="d")), reference="official")
    result = {"x": {"y": 0.5}, "n": None, "k": 7, "ref": {"a": 0.25}}
    md, csv = write_table(result, spec, tmp_path / "out" / "t.md")
    assert md.read_text() == ("### T\n\n| metric | ours | official | target |\n|---|---|---|---|\n"
                              "| a | 0.500 | 0.250 | – |\n| count | 7 | – | – |\n")
    assert csv == tmp_path / "out" / "t.csv"
    assert csv.read_text().splitlines() == ["metric,ours,official,target", "a,0.500,0.250,", "count,7,,"]
    assert lookup(result, "") is result and lookup(result, "x.z") is None and lookup(result, None) is None


def test_every_reference_and_target_names_an_evaluator_constant():
    from defcorn_agent.estimator import evaluate as estimation
    from defcorn_agent.grounding import evaluate as grounding
    from defcorn_agent.oricorn import pretrain
    from defcorn_agent.pickplace_eval import paper_numbers
    from defcorn_agent.planning import evaluate as planning

    constants = {"oricorn": {"official_reference": pretrain.OFFICIAL_REFERENCE, "targets": pretrain.TARGETS},
                 "estimation": {"paper": estimation.PAPER, "targets": estimation.TARGETS},
                 "motion": {"paper": planning.PAPER["motion"], "targets": planning.TARGETS["motion"]},
                 "grasp": {"paper": planning.PAPER["grasp"], "targets": planning.TARGETS["grasp"]},
                 "grounding": {"paper": grounding.PAPER, "targets": grounding.TARGETS},
                 "pickplace": {"paper": paper_numbers()}}
    assert set(constants) == set(TABLES)
    for name, spec in TABLES.items():
        for row in spec.rows:
            for path in (row.reference, row.target):
                if path:
                    assert lookup(constants[name], path) is not None, (name, row.label, path)


@pytest.mark.parametrize("command", sorted(TABLES))
def test_every_eval_command_takes_table(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.eval_main([command, "--help"])
    assert exit_.value.code == 0 and "--table" in capsys.readouterr().out
