"""``training_log.json``: the oriCORN runs behind a checkpoint or weights folder, with cumulative totals.

``pretrain`` keeps the log in its checkpoint folder (rewritten at every checkpoint) and the
export copies it beside the weights; a run started from a weights folder (``--init-weights``) starts
from that folder's log, so the totals accumulate over every run behind a set of weights:

    {"runs": [{"date", "device", "devices", "first_step", "last_step", "steps", "pairs", "minutes",
               "gpu_minutes", ...}, ...],
     "total": {"steps", "pairs", "gpu_minutes", "gpu_minutes_complete"}}

``gpu_minutes`` is a run's wall time (its training loop, the compile included) times its GPU count:
0 on the CPU, None where unknown. A folder trained before the log began gets one run read from its
``meta.json``, with the steps and pairs alone (``gpu_minutes_complete`` is then false).
"""
from __future__ import annotations

import datetime
import json
import os
from pathlib import Path

from defcorn_agent.checkpoint import CheckpointError, load_meta

TRAINING_LOG = "training_log.json"


def read_log(folder: str | Path) -> dict | None:
    """The log of a checkpoint or weights folder (None where it has none)."""
    path = Path(folder) / TRAINING_LOG
    if not path.exists():
        return None
    try:
        log = json.loads(path.read_text())
    except ValueError as exc:
        raise CheckpointError(f"corrupted training log {path}: {exc}") from exc
    return with_run(log, None)


def start_log(folder: str | Path | None) -> dict:
    """The history a run from ``folder`` (a checkpoint or weights folder; None: nothing) continues: its log,
    or, for a folder without one, one run of the steps in its ``meta.json`` (pairs from the batch size of
    its pre-training config, GPU minutes unknown)."""
    if folder is None:
        return with_run({"runs": []}, None)
    log = read_log(folder)
    if log is not None:
        return log
    meta = load_meta(folder)
    batch = meta.get("config", {}).get("pretrain", {}).get("batch_size")
    steps = int(meta.get("step", 0))
    run = {"note": f"before the training log: read from {folder}/meta.json", "first_step": 0, "last_step": steps,
           "steps": steps, "pairs": steps * batch if isinstance(batch, int) else None, "gpu_minutes": None}
    return with_run({"runs": []}, run)


def run_record(first_step: int, last_step: int, batch_size: int, seconds: float, **extra) -> dict:
    """One run's entry: its steps, pairs, wall minutes and GPU minutes on this process's devices."""
    import jax

    devices = jax.devices()
    minutes = seconds / 60.0
    return {"date": datetime.date.today().isoformat(), "device": f"{devices[0].platform}:{devices[0].device_kind}",
            "devices": len(devices), "first_step": int(first_step), "last_step": int(last_step),
            "steps": int(last_step - first_step), "pairs": int((last_step - first_step) * batch_size),
            "batch_size": int(batch_size), "minutes": round(minutes, 3),
            "gpu_minutes": round(minutes * len(devices), 3) if devices[0].platform == "gpu" else 0.0, **extra}


def with_run(log: dict, run: dict | None) -> dict:
    """A copy of ``log`` with ``run`` appended (None: none) and the totals recomputed."""
    runs = list(log.get("runs", [])) + ([run] if run is not None else [])
    known = [r.get("gpu_minutes") for r in runs if r.get("gpu_minutes") is not None]
    total = {"steps": sum(int(r.get("steps") or 0) for r in runs),
             "pairs": sum(int(r.get("pairs") or 0) for r in runs),
             "gpu_minutes": round(sum(known), 3), "gpu_minutes_complete": len(known) == len(runs)}
    return {**{k: v for k, v in log.items() if k not in ("runs", "total")}, "runs": runs, "total": total}


def write_log(folder: str | Path, log: dict) -> Path:
    """Write ``log`` into ``folder`` (atomically: a run killed while writing leaves the previous log)."""
    path = Path(folder) / TRAINING_LOG
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{TRAINING_LOG}.tmp"
    tmp.write_text(json.dumps(log, indent=2))
    os.replace(tmp, path)
    return path
