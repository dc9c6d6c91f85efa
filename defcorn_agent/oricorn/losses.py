"""oriCORN pre-training: the loss over a batch of object pairs, and jitted train / eval steps.

Pair batch (B pairs, the two objects on axis 1; float32 unless noted):
points (B,2,N,3), centroid (B,2,3), rep_points (B,2,M,3), occ_queries (B,2,Q,3),
occ_labels (B,2,Q) bool, ray_origins / ray_dirs (B,2,R,3), ray_hit (B,2,R) bool, ray_depth (B,2,R)
(0 where missed), ray_normal (B,2,R,3), plane_points / plane_normals (B,2,L,3),
plane_labels (B,2,L) bool, collision (B,) bool. Other keys (e.g. normals) are ignored.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import struct
from flax.training import train_state

from defcorn_agent.optim import clipped_adam
from defcorn_agent.oricorn.config import OricornConfig, default_config
from defcorn_agent.oricorn.model import collision, encode_batch, init_params, occupancy, plane, ray


class TrainState(train_state.TrainState):
    """flax TrainState that also carries the (static) model configuration."""

    config: OricornConfig = struct.field(pytree_node=False, default_factory=default_config)


def _bce(logits: jax.Array, labels: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean binary cross-entropy and accuracy (logit > 0 predicts True)."""
    labels = labels.astype(jnp.float32)
    loss = jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels))
    return loss, jnp.mean(((logits > 0) == (labels > 0.5)).astype(jnp.float32))


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    mask = mask.astype(jnp.float32)
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def oricorn_loss(params, batch: dict, config: OricornConfig) -> tuple[jax.Array, dict]:
    """Weighted sum of the occupancy, ray, collision and plane BCEs (+ depth / normal on hits).

    Returns (loss, metrics) with per-term losses, accuracies and the depth error on hit rays (m).
    """
    num_pairs = batch["points"].shape[0]
    objects = lambda x: x.reshape((2 * num_pairs,) + x.shape[2:])     # (B, 2, ...) -> (2B, ...)
    states = encode_batch(params, objects(batch["points"]), objects(batch["centroid"]),
                          objects(batch["rep_points"]), config)

    occ_logits = jax.vmap(lambda s, q: occupancy(params, s, q, config))(states, objects(batch["occ_queries"]))
    rays = jax.vmap(lambda s, o, d: ray(params, s, o, d, config))(
        states, objects(batch["ray_origins"]), objects(batch["ray_dirs"]))
    plane_logits = jax.vmap(jax.vmap(lambda s, q, n: plane(params, s, q, n, config), in_axes=(None, 0, 0)))(
        states, objects(batch["plane_points"]), objects(batch["plane_normals"]))
    pairs = jax.tree_util.tree_map(lambda x: x.reshape((num_pairs, 2) + x.shape[1:]), states)
    col_logits = jax.vmap(lambda a, b: collision(params, a, b, config))(
        jax.tree_util.tree_map(lambda x: x[:, 0], pairs), jax.tree_util.tree_map(lambda x: x[:, 1], pairs))

    occ_loss, occ_acc = _bce(occ_logits, objects(batch["occ_labels"]))
    ray_loss, ray_acc = _bce(rays.hit, objects(batch["ray_hit"]))
    plane_loss, plane_acc = _bce(plane_logits, objects(batch["plane_labels"]))
    col_loss, col_acc = _bce(col_logits, batch["collision"])
    hit = objects(batch["ray_hit"])
    depth_err = jnp.abs(rays.depth - objects(batch["ray_depth"]))
    depth_loss = _masked_mean(optax.huber_loss(depth_err / config.length_scale, delta=0.1), hit)
    normal_loss = _masked_mean(1.0 - jnp.sum(rays.normal * objects(batch["ray_normal"]), axis=-1), hit)

    loss = (config.lambda_occ * occ_loss + config.lambda_ray * ray_loss + config.lambda_col * col_loss
            + config.lambda_plane * plane_loss + config.lambda_depth * depth_loss
            + config.lambda_normal * normal_loss)
    metrics = dict(loss=loss, occ_loss=occ_loss, ray_loss=ray_loss, col_loss=col_loss, plane_loss=plane_loss,
                   depth_loss=depth_loss, normal_loss=normal_loss, occ_acc=occ_acc, ray_acc=ray_acc,
                   col_acc=col_acc, plane_acc=plane_acc, depth_mae=_masked_mean(depth_err, hit))
    return loss, metrics


def create_train_state(rng: jax.Array, config: OricornConfig | None = None, train_encoder: bool = True) -> TrainState:
    """Fresh parameters with Adam (``config.learning_rate``) after global-norm clipping.

    ``train_encoder=False`` freezes f_enc (its updates are zero, it keeps no Adam moments): the decoders
    learn while every state z, and so every estimator trained on f_enc's targets, stays as it was.
    """
    config = config or default_config()
    tx = _optimizer(config.learning_rate, config.grad_clip, train_encoder)
    state = TrainState.create(apply_fn=None, params=init_params(rng, config), tx=tx, config=config)
    return state.replace(step=jnp.zeros((), jnp.int32))  # a strong int32, as a restored checkpoint has: one compile


@functools.lru_cache(maxsize=None)
def _optimizer(learning_rate: float, grad_clip: float, train_encoder: bool) -> optax.GradientTransformation:
    # One object per setting, as ``clipped_adam`` (the optimiser is static TrainState metadata).
    tx = clipped_adam(learning_rate, grad_clip)
    if train_encoder:
        return tx
    return optax.multi_transform({"trained": tx, "frozen": optax.set_to_zero()}, _encoder_frozen)


def _encoder_frozen(params: dict) -> dict:
    return {name: jax.tree.map(lambda _, frozen=name == "encoder": "frozen" if frozen else "trained", tree)
            for name, tree in params.items()}


@jax.jit
def train_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    """One optimiser step on a pair batch -> (new state, metrics)."""
    grads, metrics = jax.grad(oricorn_loss, has_aux=True)(state.params, batch, state.config)
    return state.apply_gradients(grads=grads), metrics


@functools.partial(jax.jit, static_argnames="config")
def eval_step(params, batch: dict, config: OricornConfig | None = None) -> dict:
    """Metrics of ``oricorn_loss`` on a pair batch, without gradients."""
    return oricorn_loss(params, batch, config or default_config())[1]
