"""Checkpoints in a safe format: a folder with flax msgpack bytes, the config as JSON, and a hash.

    ckpt/
      state.msgpack   flax.serialization.to_bytes(pytree)  (no pickle: loading runs no code)
      meta.json       {"config": {...}, "step": int, "sha256": hex digest of state.msgpack, ...}

`save` writes both files under temporary names and renames them, so a run killed while saving
leaves the previous checkpoint readable.

A weights folder (``export_params``) is the same format holding the ``params`` alone; it may hold the
optimiser state beside them in ``optimizer/`` (a checkpoint of {"step", "opt_state"} whose meta records
the sha256 of the params it belongs to), from which a later run resumes (``restore_optimizer``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flax import serialization

from defcorn_agent.errors import DefcornAgentError

STATE_NAME, META_NAME = "state.msgpack", "meta.json"
OPTIMIZER_DIR = "optimizer"  # in a weights folder: the optimiser state the params were left with


class CheckpointError(DefcornAgentError):
    """A checkpoint is missing, incomplete or corrupted, or does not fit the model asked for."""


def save(folder: str | Path, target: Any, config: dict[str, Any], step: int, **extra: Any) -> Path:
    """Write `target` (any pytree of arrays) with its `config` (JSON-able) and `step` to `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    data = serialization.to_bytes(target)
    meta = {"config": config, "step": int(step), "sha256": hashlib.sha256(data).hexdigest(), **extra}
    for name, payload in ((STATE_NAME, data), (META_NAME, json.dumps(meta, indent=2).encode())):
        tmp = folder / f".{name}.tmp"
        tmp.write_bytes(payload)
        os.replace(tmp, folder / name)
    return folder


def load_meta(folder: str | Path) -> dict[str, Any]:
    """The meta.json of a checkpoint folder (config, step, hash, and whatever `save` was given)."""
    path = Path(folder) / META_NAME
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {folder} ({META_NAME} missing)")
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        raise CheckpointError(f"corrupted checkpoint metadata {path}: {exc}") from exc


def restore(folder: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Read a checkpoint into the structure of `template`; returns (restored pytree, meta).

    Raises CheckpointError if a file is missing, the bytes fail their hash, or the stored arrays
    do not fit `template` (another model size or config).
    """
    folder = Path(folder)
    meta = load_meta(folder)
    path = folder / STATE_NAME
    if not path.exists():
        raise CheckpointError(f"checkpoint {folder} has no {STATE_NAME}")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
        raise CheckpointError(f"checkpoint {path} is corrupted (sha256 does not match {META_NAME})")
    try:
        restored = serialization.from_bytes(template, data)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {folder} does not fit this model: {exc}") from exc
    _check_shapes(template, restored, folder)
    return restored, meta


def _check_shapes(template: Any, restored: Any, folder: Path) -> None:
    import jax
    import numpy as np

    for (path, want), got in zip(jax.tree_util.tree_leaves_with_path(template), jax.tree.leaves(restored)):
        if np.shape(want) != np.shape(got):
            raise CheckpointError(f"checkpoint {folder} does not fit this model: "
                                  f"{jax.tree_util.keystr(path)} has shape {np.shape(got)}, expected {np.shape(want)}")


def export_params(checkpoint: str | Path, out: str | Path, template_state: Any, optimizer: bool = False) -> Path:
    """Write the ``params`` of a training checkpoint (a flax TrainState like ``template_state``) as a
    weights folder: the same format, with the checkpoint's config, step and extra metadata.

    ``optimizer``: also write the state's ``opt_state`` and ``step`` to ``out/optimizer`` (otherwise an
    ``optimizer/`` left there by an earlier export is removed: it would not belong to these params).
    """
    state, meta = restore(checkpoint, template_state)
    extra = {k: v for k, v in meta.items() if k not in ("config", "step", "sha256")}
    out = save(out, state.params, meta["config"], meta["step"], **extra)
    if optimizer:
        save(out / OPTIMIZER_DIR, {"step": state.step, "opt_state": state.opt_state}, meta["config"], meta["step"],
             params_sha256=load_meta(out)["sha256"])
    else:
        shutil.rmtree(out / OPTIMIZER_DIR, ignore_errors=True)
    return out


def restore_optimizer(weights: str | Path, state: Any) -> Any:
    """``state`` (a flax TrainState holding the params of the weights folder ``weights``) with the optimiser
    state and step count stored beside those params (``export_params(..., optimizer=True)``).

    Raises CheckpointError when the folder has none, when it belongs to other params (sha256), or when it
    does not fit ``state``'s optimiser (another optimiser, or another set of trained parameters).
    """
    folder = Path(weights) / OPTIMIZER_DIR
    stored = load_meta(folder)
    if stored.get("params_sha256") != load_meta(weights).get("sha256"):
        raise CheckpointError(f"{folder} belongs to other params than those of {weights} (sha256)")
    restored, _ = restore(folder, {"step": state.step, "opt_state": state.opt_state})
    return state.replace(step=restored["step"], opt_state=restored["opt_state"])


def init_record(folder: str | Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Where a run's parameters came from, kept in its checkpoint's config as ``init``: the weights folder
    and that folder's sha256 and step (``meta``)."""
    return {"weights": str(folder), "sha256": meta.get("sha256"), "step": meta.get("step")}


def restore_params(folder: str | Path, make_template: Callable[[], Any]) -> tuple[Any, dict[str, Any]]:
    """:func:`restore` into the shapes of ``make_template()`` (e.g. a model's initialiser), which is only
    traced (``jax.eval_shape``), never compiled or run; returns (params as device arrays, meta)."""
    import jax

    params, meta = restore(folder, jax.eval_shape(make_template))
    return jax.tree.map(jax.numpy.asarray, params), meta
