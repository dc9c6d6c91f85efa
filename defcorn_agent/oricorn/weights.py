"""oriCORN weights: load a weights folder for inference (``pretrain.export_weights`` writes them).

A weights folder (``assets/oricorn`` ships one) is a ``defcorn_agent.checkpoint`` folder holding
only the ``params`` tree, with the model config and the training record in ``meta.json`` and a
``MODEL_CARD.md`` that says how the weights were made. It may also hold the optimiser state the
training left (``optimizer/``: a run started from the folder resumes it) and ``training_log.json``
(the runs behind the weights, with cumulative steps, pairs and GPU minutes). Weights whose encoders
are equal make the same states, so an estimator trained on one's targets serves the other:
``encoder_sha256`` tells.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import jax
from flax import serialization

from defcorn_agent.checkpoint import CheckpointError, load_meta, restore_params
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import init_params
from defcorn_env.paths import ASSETS_DIR

SHIPPED_WEIGHTS = ASSETS_DIR / "oricorn"


def config_from_meta(meta: dict, folder: Path) -> OricornConfig:
    """The OricornConfig recorded in a folder's ``meta`` (meta.json); CheckpointError if it records none."""
    try:
        return OricornConfig(**meta["config"]["model"])
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{folder} does not record an oriCORN model config: {exc}") from exc


def trains_encoder(checkpoint_config: dict) -> bool:
    """Whether the pre-training run of a checkpoint's ``meta.json`` config trains f_enc (older runs all did)."""
    return checkpoint_config["pretrain"].get("train_encoder", True)


def encoder_sha256(params: dict) -> str:
    """Hex digest of f_enc's parameters (the ``"encoder"`` subtree of ``params``) as stored."""
    return hashlib.sha256(serialization.to_bytes(jax.device_get(params["encoder"]))).hexdigest()


def load_weights(folder: str | Path | None = None) -> tuple[dict, OricornConfig, dict]:
    """(params, config, meta) from a weights folder (default: the shipped ``assets/oricorn``); meta gets
    ``encoder_sha256`` (computed, not read).

    Raises CheckpointError when the folder is missing, incomplete, corrupted or of another model.
    """
    folder = Path(folder) if folder is not None else SHIPPED_WEIGHTS
    meta = load_meta(folder)
    config = config_from_meta(meta, folder)
    params, meta = restore_params(folder, lambda: init_params(jax.random.PRNGKey(0), config))
    return params, config, {**meta, "encoder_sha256": encoder_sha256(params)}
