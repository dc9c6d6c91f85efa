"""Failure census of language pick-and-place: each failed episode of ``defcorn-eval pickplace`` JSONs assigned
to the stage that lost it, with the evidence (grip trace and grasp of each row).

    defcorn-eval pickplace --oracle --scene table --seed 200 --episodes 64 --out runs/census/table.json
    python benchmarks/pickplace_census.py runs/census/table.json [more.json ...] --out runs/census/census.md

Stages, in the order an episode meets them:

- ``grounding``: the plan grounded another object than the command's target or goal (with oracle states
  slot k is object k), or grounding itself failed;
- ``grasp``: no grasp was planned, or the fingers closed without the target;
- ``placement``: no placement was planned;
- ``reach``: no motion was planned (reach or carry) or the plan failed elsewhere;
- ``carry drop``: held after the close, lost in the lift or the carry;
- ``release``: the fingers still touch the target after the open action;
- ``misplaced``: released, but the relation does not hold (or, for fetch / give, held but not lifted).
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

STAGES = ("grounding", "grasp", "placement", "reach", "carry drop", "release", "misplaced")
PLAN_STAGES = {"estimation": "grounding", "grounding": "grounding", "grasp": "grasp", "placement": "placement",
               "motion": "reach"}


def failure_stage(row: dict) -> str | None:
    """The stage (one of STAGES) that lost a failed episode row, None for a success."""
    if row["success"]:
        return None
    wrong = row.get("grounded_target", row["target_index"]) != row["target_index"] or (
        row["goal_index"] is not None and row.get("grounded_goal", row["goal_index"]) != row["goal_index"])
    if wrong:
        return "grounding"
    failure = row["failure"] or ""
    if not failure.startswith("execution"):
        return PLAN_STAGES.get(failure.split(":")[0], "reach")
    held = row["held"]
    if len(held) < 2 or not held[1]:
        return "grasp"
    if len(held) < 3 or not held[2]:
        return "carry drop"
    if row["relation"] is not None and len(held) >= 4 and held[3]:
        return "release"
    return "misplaced"


def evidence(row: dict) -> str:
    """The grasp and the trace of the close and carry actions, in a few words."""
    parts = []
    if "grasp" in row:
        g = row["grasp"]
        parts.append(f"grasp score {g['score']:.2f}, contacts {100 * g['offset_m']:.1f} cm from c "
                     f"({100 * g['height_above_centroid_m']:+.1f} cm in z)")
    for name, index in (("close", 1), ("carry", 2)):
        if index < len(row.get("actions", [])):
            a = row["actions"][index]
            text = f"{name}: held {a['held_share']:.0%}"
            if "median_grip_N" in a:
                text += f", grip {a['p05_grip_N']:.0f}-{a['median_grip_N']:.0f} N, slip {100 * a['slip_m']:.1f} cm"
            parts.append(text + f", hand accel max {a['max_hand_accel']:.1f} m/s^2")
    if row["failure"] and not row["failure"].startswith("execution"):
        parts.append(row["failure"] + (f" ({row['error']})" if row.get("error") else ""))
    return "; ".join(parts)


def census(results: list[dict]) -> dict:
    """Episodes, successes and failure counts per stage (STAGES order) over the results' rows, and the rows
    of the failures with their stage and evidence."""
    rows = [dict(r, scene=res["scene"]) for res in results for r in res["rows"]]
    failed = [dict(r, stage=failure_stage(r), evidence=evidence(r)) for r in rows if not r["success"]]
    counts = Counter(r["stage"] for r in failed)
    return {"episodes": len(rows), "successes": sum(r["success"] for r in rows),
            "stages": {s: counts[s] for s in STAGES if counts[s]}, "failures": failed}


def markdown(result: dict, titles: list[str]) -> str:
    lines = [f"Census of {', '.join(titles)}: {result['successes']} / {result['episodes']} succeeded.", "",
             "| stage | failures |", "|---|---|"]
    lines += [f"| {stage} | {count} |" for stage, count in result["stages"].items()]
    lines += ["", "| scene | seed | command | stage | evidence |", "|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['seed']} | {r['command']} | {r['stage']} | {r['evidence']} |"
              for r in sorted(result["failures"], key=lambda r: (STAGES.index(r["stage"]), r["scene"], r["seed"]))]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="defcorn-eval pickplace --out JSONs")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown census here")
    args = parser.parse_args(argv)
    missing = [str(p) for p in args.results if not p.is_file()]
    if missing:
        parser.error(f"no such file: {', '.join(missing)}")
    result = census([json.loads(p.read_text()) for p in args.results])
    text = markdown(result, [p.stem for p in args.results])
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return result


if __name__ == "__main__":
    main()
