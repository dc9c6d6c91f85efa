"""``defcorn-eval ... --table PATH``: a result as a Markdown table beside the paper's numbers and the targets,
and the same cells as CSV (PATH with suffix .csv).

Each command has a :class:`TableSpec` (:data:`TABLES`) whose rows name, by dotted key paths into that
command's result, our value, the reference's (the paper's numbers, which every evaluator copies into its
result from its constants) and the target. A row whose own value is missing or None (e.g. estimated states
when no estimator was given) is left out; a missing reference or target reads "–".
"""
from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from defcorn_env.tasks.commands import TEMPLATES

MISSING = "–"
Format = str | Callable[[Any], str]  # a format spec (".3f") or a function of the value


def fraction(rate: dict) -> str:
    """``{"episodes": 20, "successes": 15, "success": 0.75}`` -> "15 / 20 (75%)"."""
    return f"{rate['successes']} / {rate['episodes']} ({rate['success']:.0%})"


@dataclass(frozen=True)
class Row:
    """One row: its label and the dotted key paths of our value, the reference's and the target's
    ("" is the result itself); ``fmt`` renders each of the three."""

    label: str
    ours: str
    reference: str | None = None
    target: str | None = None
    fmt: Format = ".3f"


@dataclass(frozen=True)
class TableSpec:
    """A command's table: its title, rows, and the reference column's header."""

    title: str
    rows: tuple[Row, ...]
    reference: str = "paper"


def lookup(result: dict, path: str | None) -> Any:
    """The value at dotted ``path`` of ``result`` (None where any key is missing)."""
    if path is None:
        return None
    value = result
    for key in filter(None, path.split(".")):
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def cells(result: dict, spec: TableSpec) -> list[list[str]]:
    """The table's rows as text: label, ours, reference, target (None where the result has no value)."""
    def render(value, fmt: Format) -> str | None:
        return None if value is None else fmt(value) if callable(fmt) else format(value, fmt)

    return [[row.label] + [render(lookup(result, path), row.fmt) for path in (row.ours, row.reference, row.target)]
            for row in spec.rows if lookup(result, row.ours) is not None]


def markdown(result: dict, spec: TableSpec) -> str:
    """The Markdown table, under a heading with the result's device if it names one."""
    device = f" on {result['device']}" if "device" in result else ""
    lines = [f"### {spec.title}{device}", "", f"| metric | ours | {spec.reference} | target |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(MISSING if c is None else c for c in row) + " |" for row in cells(result, spec)]
    return "\n".join(lines) + "\n"


def write_table(result: dict, spec: TableSpec, path: Path) -> tuple[Path, Path]:
    """Write ``path`` (Markdown) and ``path`` with suffix .csv (the same cells; missing ones empty)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(markdown(result, spec))
    csv_path = path.with_suffix(".csv")
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["metric", "ours", spec.reference, "target"])
        writer.writerows([["" if c is None else c for c in row] for row in cells(result, spec)])
    return path, csv_path


SECONDS = ".3g"
COUNT = "d"


def _planning_rows() -> tuple[Row, ...]:
    """motion / grasp: success and total time with oracle and estimated states."""
    rows = (Row("scenes", "oracle.scenes", fmt=COUNT),)
    for source in ("oracle", "estimated"):
        rows += (Row(f"success, {source} states", f"{source}.success", "paper.success", "targets.success"),
                 Row(f"total time (s), {source} states", f"{source}.total_s", "paper.total_s", "targets.total_s_gpu",
                     fmt=SECONDS))
    return rows


TABLES: dict[str, TableSpec] = {
    "oricorn": TableSpec("oriCORN decoders on held-out pairs (`defcorn-eval oricorn`)", (
        Row("pairs", "pairs", fmt=COUNT),
        *(Row(f"{name} accuracy", f"accuracy.{key}", f"official_reference.{key}", f"targets.{key}")
          for name, key in (("occupancy", "occ_acc"), ("ray hit", "ray_acc"), ("collision", "col_acc"))),
        Row("plane accuracy", "accuracy.plane_acc"),
        Row("ray depth MAE (m)", "depth_mae_m", fmt=".4f")), reference="official oriCORN"),
    "estimation": TableSpec("Estimation (`defcorn-eval estimation`)", (
        Row("scenes", "num_scenes", fmt=COUNT),
        Row("AP25", "AP25", "paper.AP25", "targets.AP25"),
        Row("AP50", "AP50", "paper.AP50", "targets.AP50"),
        Row("Chamfer of matched objects (IoU 0.25)", "chamfer_mean", fmt=".4f"),
        Row("objects", "objects", fmt=COUNT),
        Row("predictions", "predictions", fmt=COUNT),
        Row("matched centre error, median (m)", "centre_error_median_m", target="targets.centre_error_median_m",
            fmt=".4f"),
        Row("objects within 2 cm", "within_2cm", target="targets.within_2cm"),
        Row("objects unmatched (missed or merged)", "unmatched_objects", fmt=COUNT),
        Row("predictions unmatched (phantoms, pieces)", "unmatched_predictions", fmt=COUNT),
        Row("share of predictions unmatched", "phantom_share", target="targets.phantom_share"),
        Row("inference (s per scene)", "inference_s", fmt=SECONDS),
        Row("refinement (s per scene)", "refinement_s", fmt=SECONDS),
        Row("total (s per scene)", "total_s", "paper.total_s", "targets.total_s", fmt=SECONDS))),
    "motion": TableSpec("Motion planning (`defcorn-eval motion`)", _planning_rows() + (
        Row("nodes in collision, oracle states", "oracle.nodes_in_collision", fmt=".2f"),
        Row("max penetration (m), oracle states", "oracle.max_penetration_m", fmt=".4f"),
        Row("DEF-oriON success, oracle states", "orion.success", "paper.orion_success"),
        Row("DEF-oriON total time (s)", "orion.total_s", "paper.orion_total_s", fmt=SECONDS))),
    "grasp": TableSpec("Grasping (`defcorn-eval grasp`)", _planning_rows() + (
        Row("grasp planning (s), oracle states", "oracle.grasp_s", fmt=SECONDS),
        Row("motion planning (s), oracle states", "oracle.motion_s", fmt=SECONDS))),
    "grounding": TableSpec("Language grounding (`defcorn-eval grounding`)", (
        Row("scenes", "scenes", fmt=COUNT),
        Row("phrases", "phrases", fmt=COUNT),
        Row("top-1, ground-truth states", "top1_gt", target="targets.top1_gt"),
        Row("top-1, estimated states", "top1_estimated"),
        Row("top-1, ground-truth states, f_occ path", "top1_gt_occ_path"),
        Row("time per grounding (s), f_ray", "time_s.ray", "paper.ray_s", "targets.ray_s_gpu", fmt=SECONDS),
        Row("time per grounding (s), f_occ (DEF-oriON)", "time_s.occ", "paper.occ_s", fmt=SECONDS),
        Row("f_occ / f_ray time", "time_s.speedup", target="targets.speedup", fmt=".1f"),
        Row("CLIP features and text (s)", "time_s.clip_features_and_text", fmt=SECONDS))),
    "pickplace": TableSpec("Language pick-and-place (`defcorn-eval pickplace`)", (
        Row("perception", "perception", fmt="s"),
        Row("success, all commands (paper: real robot)", "", "paper", fmt=fraction),
        *(Row(f"success, {t}", f"per_template.{t}", fmt=fraction) for t in TEMPLATES),
        *(Row(f"{stage} (s, median; paper: GPU)", f"stage_median_s.{stage}", f"paper.stage_s.{stage}", fmt=SECONDS)
          for stage in ("estimation", "grounding", "grasp", "motion")),
        Row("placement (s, median)", "stage_median_s.placement", fmt=SECONDS),
        Row("plan (s, median)", "stage_median_s.plan", fmt=SECONDS),
        Row("execution (s, median)", "stage_median_s.execution", fmt=SECONDS))),
}
"""The table of every ``defcorn-eval`` command."""
