"""oriCORN: the object state s = (z, c, p), its FER-VN encoder and its decoders (occ, ray, col, plane).

``model`` holds the networks and pure functions (``init_params``, ``encode``, ``occupancy``, ``ray``,
``collision``, ``plane``, ``pairwise_collision``); ``losses`` the pre-training loss and steps.
"""
from defcorn_agent.oricorn.config import OricornConfig, default_config, small_config
from defcorn_agent.oricorn.losses import TrainState, create_train_state, eval_step, oricorn_loss, train_step
from defcorn_agent.oricorn.model import (
    RayPrediction, collision, encode, encode_batch, encode_batch_jit, init_params, occupancy, pairwise_collision, plane,
    plane_batch, ray,
)
from defcorn_agent.oricorn.state import ObjectState

__all__ = [
    "ObjectState", "OricornConfig", "RayPrediction", "TrainState", "collision", "create_train_state",
    "default_config", "small_config", "encode", "encode_batch", "encode_batch_jit", "eval_step", "init_params",
    "occupancy", "oricorn_loss", "pairwise_collision", "plane", "plane_batch", "ray", "train_step",
]
