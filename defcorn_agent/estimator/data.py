"""DEF training data: scene records (``defcorn_env.datagen.scenes``) -> estimator training batches.

A training batch (B scenes, V view slots, N = the records' object slots, D = the oriCORN z channels)::

    rgb          (B, V, H, W, 3)  uint8    as rendered (the loss converts to float in [0, 1])
    masks        (B, V, H, W)     uint8    0 background, k + 1 object k
    intrinsics   (B, V, 4)        float32  (fx, fy, cx, cy)
    extrinsics   (B, V, 4, 4)     float32  camera-to-world, OpenCV axes
    view_mask    (B, V)           bool
    target_z     (B, N, 8, D)     float32  f_enc of the true surface cloud (zero in padded slots)
    target_c     (B, N, 3)        float32  volumetric centroid, world frame
    target_p     (B, N, M, 3)     float32  representative points, world frame
    target_mask  (B, N)           bool     the record's object_mask
"""
from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path

import jax
import jax.numpy as jnp

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import encode_batch
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.parallel import DataParallel

_PASSED_THROUGH = ("rgb", "masks", "intrinsics", "extrinsics", "view_mask")
_GROUND_TRUTH = ("points", "centroid", "rep_points", "object_mask")
#: Record keys a training batch is made from.
RECORD_KEYS = _PASSED_THROUGH + _GROUND_TRUTH


@functools.partial(jax.jit, static_argnames="oricorn_config")
def _encode_targets(oricorn_params, oricorn_config: OricornConfig, points, centroid, rep_points, object_mask):
    b, n = centroid.shape[:2]
    flat = lambda x: x.reshape((b * n,) + x.shape[2:])  # noqa: E731
    states = encode_batch(oricorn_params, flat(points), flat(centroid), flat(rep_points), oricorn_config)
    states = jax.tree_util.tree_map(lambda x: x.reshape((b, n) + x.shape[1:]), states)
    return states.replace(z=jnp.where(object_mask[:, :, None, None], states.z, 0.0))


def ground_truth_states(oricorn_params, oricorn_config: OricornConfig, batch: dict) -> ObjectState:
    """The target states of a record batch (jitted; other keys are ignored): points (B, N, P, 3),
    centroid (B, N, 3), rep_points (B, N, M, 3), object_mask (B, N) -> ObjectState with leading (B, N);
    z = f_enc(points), c and p from the record. Padded slots get z = 0 (their all-zero clouds are
    encoded too, and the result discarded).
    """
    return _encode_targets(oricorn_params, oricorn_config, *(batch[k] for k in _GROUND_TRUTH))


def training_batch(records: dict, oricorn_params, oricorn_config: OricornConfig) -> dict:
    """A training batch (module docstring) from stacked records holding ``RECORD_KEYS``."""
    states = ground_truth_states(oricorn_params, oricorn_config, records)
    return {**{k: records[k] for k in _PASSED_THROUGH}, "target_z": states.z, "target_c": states.c,
            "target_p": states.p, "target_mask": jnp.asarray(records["object_mask"])}


def estimator_batches(folder: str | Path, batch_size: int, oricorn_params, oricorn_config: OricornConfig,
                      seed: int = 0, shuffle: bool = True, repeat: bool = True,
                      dp: DataParallel | None = None) -> Iterator[dict]:
    """Training batches streamed from a ``defcorn-datagen scenes`` folder (``ShardLoader``; ``repeat``
    cycles forever with a new order each epoch).

    With an active ``dp`` (``defcorn_agent.parallel``), ``batch_size`` is this process's
    share: each process reads its own shards, the records are split over the mesh before the targets
    are encoded (so every device encodes its own scenes), and ``oricorn_params`` should be replicated.
    """
    from defcorn_env.datagen import ShardLoader

    parallel = dp is not None and dp.active
    part = (jax.process_index(), jax.process_count()) if parallel else (0, 1)
    loader = ShardLoader(folder, batch_size, keys=RECORD_KEYS, shuffle=shuffle, seed=seed, repeat=repeat,
                         device_put=not parallel, part=part)
    for records in loader:
        yield training_batch(dp.shard(records) if parallel else records, oricorn_params, oricorn_config)
