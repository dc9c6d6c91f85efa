"""Estimator weights: load a DEF weights folder for inference (``train`` makes and exports them).

A weights folder is a ``defcorn_agent.checkpoint`` folder holding the ``params`` tree, with the estimator
config and the training record in ``meta.json``; ``meta["config"]["oricorn_encoder_sha256"]`` names the
oriCORN encoder whose states it learnt to estimate.
"""
from __future__ import annotations

from pathlib import Path

import jax

from defcorn_agent.checkpoint import CheckpointError, load_meta, restore_params
from defcorn_agent.estimator import model
from defcorn_agent.estimator.config import EstimatorConfig


def config_from_meta(folder: Path) -> EstimatorConfig:
    """The EstimatorConfig recorded in ``folder``'s meta.json; CheckpointError if it records none."""
    try:
        return EstimatorConfig(**load_meta(folder)["config"]["estimator"])
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{folder} does not record an estimator config: {exc}") from exc


def load_estimator(folder: str | Path, oricorn_encoder_sha256: str | None = None) -> tuple[dict, EstimatorConfig, dict]:
    """(params, config, meta) of an estimator weights folder; CheckpointError if missing or corrupted, or
    when ``oricorn_encoder_sha256`` (``load_weights``' meta has it) is given and the estimator learnt the
    targets of another oriCORN encoder."""
    config = config_from_meta(Path(folder))
    params, meta = restore_params(folder, lambda: model.init_params(jax.random.PRNGKey(0), config))
    if oricorn_encoder_sha256 is not None:
        check_targets(folder, meta, oricorn_encoder_sha256)
    return params, config, meta


def check_targets(folder: str | Path, meta: dict, oricorn_encoder_sha256: str) -> None:
    """CheckpointError unless the estimator weights of ``meta`` learnt the targets of the oriCORN encoder
    with this sha256 (weights that differ in their decoders alone make the same targets)."""
    trained_on = meta["config"].get("oricorn_encoder_sha256")
    if trained_on != oricorn_encoder_sha256:
        raise CheckpointError(f"{folder} was trained on the targets of other oriCORN weights (encoder sha256 "
                              f"{trained_on}, not {oricorn_encoder_sha256}): use oriCORN weights with the encoder "
                              "it was trained with, or retrain it")


__all__ = ["check_targets", "config_from_meta", "load_estimator"]
