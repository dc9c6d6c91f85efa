"""Refinement of sampled scene states by silhouette matching (paper: Algorithms "Refine", "Evaluate").

Each of the B sample sets gets, per object slot, a rigid correction theta = (t, w) (N, 6):
translation t (metres) and axis-angle w (radians) about the slot's initial centroid c,

    x -> R(w) (x - c) + c + t,

applied with ``ObjectState.transform``, so z stays a valid (equivariantly rotated) embedding.
Adam (optax, lr ``lr`` on t and w alike) maximises the set's soft IoU: the mean over valid views of
soft_iou(render_masks(...).foreground, pooled target masks). With ``z_lr`` set, z also gets an
additive correction with its own Adam at that (smaller) rate; it is applied before the motion, so it
lives in the object's initial frame. That can change shapes, not just poses; off by default.

``refine`` is one jitted function: vmap over the B sets of a ``lax.scan`` over the steps, then one
more render for the final IoU, then the top H sets by that IoU. Cost: each step is a forward and
backward pass of f_ray over B N V H' W' rays (H' = H // stride, W' = W // stride; B = 32, N = 7,
V = 3, 64 x 112 at stride 2: 1.2 M rays), the final evaluation a forward pass; memory is one
step's activations over those rays. Measured there on 2 shared CPU cores, small / default oriCORN
config: a render 1.2 / 2.3 s, a step 3.0 / 5.2 s (100 steps: 5 / 9 min; peak RSS 4 / 7 GB).

``ray_fn`` is a static argument hashed by identity: build it once (e.g.
``functools.partial(oricorn.model.ray, params, config=config)``) and reuse it, or every call recompiles.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from defcorn_agent.estimator.model import make_cameras
from defcorn_agent.estimator.render import RayFn, pool_masks, render_masks
from defcorn_agent.oricorn.state import ObjectState

_SMALL_ANGLE2 = 1e-8   # rad^2: below this Rodrigues' coefficients use their Taylor series


class RefineResult(NamedTuple):
    """B refined sample sets and their ranking."""

    states: ObjectState   # (B, N, ...) refined, in input order
    iou: jax.Array        # (B,) final soft IoU
    top: jax.Array        # (H,) int32 indices of the H best sets by final IoU, best first
    history: jax.Array    # (B, steps) soft IoU before each Adam step

    def best(self) -> ObjectState:
        """The top-H states (H, N, ...), best first."""
        return jax.tree.map(lambda x: x[self.top], self.states)


def soft_iou(pred: jax.Array, target: jax.Array, view_mask) -> jax.Array:
    """() mean over valid views of sum(p q) / sum(p + q - p q); pred, target (V, H, W) in [0, 1], view_mask (V,) bool.

    A view where both are empty scores 1; padded views (False) are ignored, even if they hold NaN.
    """
    valid = jnp.asarray(view_mask, bool)
    pred = jnp.where(valid[:, None, None], pred, 0.0)
    target = jnp.where(valid[:, None, None], target, 0.0)
    inter = jnp.sum(pred * target, axis=(1, 2))
    union = jnp.sum(pred + target - pred * target, axis=(1, 2))
    iou = (inter + 1e-6) / (union + 1e-6)
    return jnp.sum(jnp.where(valid, iou, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def axis_angle_matrix(w: jax.Array) -> jax.Array:
    """Rotation matrices (..., 3, 3) of axis-angle vectors w (..., 3) (Rodrigues), smooth with finite gradients at 0."""
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = theta2 < _SMALL_ANGLE2
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    zero = jnp.zeros_like(w[..., 0])
    k = jnp.stack([jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
                   jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], zero], -1)], -2)
    return jnp.eye(3) + a * k + b * (k @ k)


def rigid_correction(states: ObjectState, motion: jax.Array) -> ObjectState:
    """States (leading (N,)) moved by motion (N, 6) = (t, w): x -> R(w) (x - c) + c + t about each own c."""
    rotation = axis_angle_matrix(motion[:, 3:])
    translation = states.c + motion[:, :3] - jnp.einsum("nij,nj->ni", rotation, states.c)
    return states.transform(rotation, translation)


def _corrected(states: ObjectState, params: dict) -> ObjectState:
    if "z" in params:
        states = states.replace(z=states.z + params["z"])
    return rigid_correction(states, params["motion"])


@functools.partial(jax.jit, static_argnames=("ray_fn", "steps", "lr", "z_lr", "stride", "top_h"))
def refine(ray_fn: RayFn, states: ObjectState, object_mask, target_masks, intrinsics, extrinsics, view_mask=None, *,
           steps: int = 100, lr: float = 4e-3, z_lr: float | None = None, stride: int = 2, top_h: int = 2
           ) -> RefineResult:
    """Refine B sample sets of N slots to match the foreground masks; keep the best ``top_h``.

    states: leading (B, N); object_mask (B, N) bool (False = padded slot, left as it is);
    target_masks (V, H, W) foreground probabilities (sigmoid of f_seg) at the cameras' resolution;
    intrinsics (V, 4), extrinsics (V, 4, 4); view_mask (V,) bool, None = all views valid.
    """
    batch = jnp.shape(object_mask)[0]
    if not 1 <= top_h <= batch:
        raise ValueError(f"top_h must lie in [1, B = {batch}], got {top_h}")
    height, width = target_masks.shape[1:]
    cameras = make_cameras(intrinsics, extrinsics, view_mask, center=jnp.zeros(3))
    target = pool_masks(jnp.asarray(target_masks, jnp.float32), stride)
    rates = {"motion": lr} if z_lr is None else {"motion": lr, "z": z_lr}
    optimizer = optax.multi_transform({k: optax.adam(r) for k, r in rates.items()}, {k: k for k in rates})

    def refine_set(set_states, set_mask):
        def evaluate(params):
            render = render_masks(ray_fn, _corrected(set_states, params), set_mask, cameras.intrinsics,
                                  cameras.extrinsics, height, width, stride)
            return soft_iou(render.foreground, target, cameras.mask)

        def step(carry, _):
            params, opt_state = carry
            iou, grad = jax.value_and_grad(evaluate)(params)
            updates, opt_state = optimizer.update(jax.tree.map(jnp.negative, grad), opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), iou

        params = {"motion": jnp.zeros((set_mask.shape[0], 6))}
        if z_lr is not None:
            params["z"] = jnp.zeros_like(set_states.z)
        (params, _), history = jax.lax.scan(step, (params, optimizer.init(params)), length=steps)
        return _corrected(set_states, params), evaluate(params), history

    refined, iou, history = jax.vmap(refine_set)(states, jnp.asarray(object_mask, bool))
    return RefineResult(refined, iou, jax.lax.top_k(iou, top_h)[1].astype(jnp.int32), history)
