"""oriCORN: the object state s = (z, c, p), its FER-VN encoder and its decoders (occ, ray, col, plane).

``model`` holds the networks and pure functions (``init_params``, ``encode``, ``occupancy``, ``ray``,
``collision``, ``plane``, ``pairwise_collision``); ``weights`` loads shipped weights. Training is apart
and imported by name only: ``losses`` (the pre-training loss and steps), ``pretrain`` (the runs and their
export), ``training_log``; nothing here imports them.
"""
from defcorn_agent.oricorn.config import OricornConfig, default_config, small_config
from defcorn_agent.oricorn.model import (
    RayPrediction, collision, encode, encode_batch, encode_batch_jit, init_params, occupancy, pairwise_collision, plane,
    plane_batch, ray,
)
from defcorn_agent.oricorn.state import ObjectState

__all__ = [
    "ObjectState", "OricornConfig", "RayPrediction", "collision", "default_config", "small_config", "encode",
    "encode_batch", "encode_batch_jit", "init_params", "occupancy", "pairwise_collision", "plane", "plane_batch", "ray",
]
