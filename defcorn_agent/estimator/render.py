"""Soft silhouettes of oriCORN states through f_ray: what the refinement compares with f_seg's masks.

``ray_fn(state, origins (R, 3), directions (R, 3)) -> RayPrediction`` is any f_ray for one object,
e.g. ``functools.partial(oricorn.model.ray, params, config=config)``.

Pixel grid at ``stride`` s: output pixel (I, J) of a view is the ray through the centre of the
s x s block of full-resolution pixels rows [I s, (I + 1) s), columns [J s, (J + 1) s), i.e. the
same camera with intrinsics divided by s; ``pool_masks`` averages full-resolution masks over the
same blocks. H' = H // s, W' = W // s (remainder rows / columns are dropped).

Cost: one f_ray evaluation per object and ray, N V H' W' per render (jittable and vmappable over
sample sets; under ``jit`` the outputs a caller does not use are not computed).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from defcorn_agent.estimator.model import pixel_rays
from defcorn_agent.oricorn.model import RayPrediction
from defcorn_agent.oricorn.state import ObjectState

RayFn = Callable[[ObjectState, jax.Array, jax.Array], RayPrediction]


class Render(NamedTuple):
    """Soft masks of N object slots seen by V cameras on the (H', W') grid."""

    foreground: jax.Array  # (V, H', W') 1 - prod_k (1 - sigmoid(hit_k)) over the valid objects
    objects: jax.Array     # (N, V, H', W') sigmoid(hit) per object; 0 for padded objects
    depth: jax.Array       # (N, V, H', W') f_ray depth along the unit ray, metres


def camera_rays(intrinsics, extrinsics, height: int, width: int, stride: int = 1) -> tuple[jax.Array, jax.Array]:
    """Ray origins (V, 3) and unit world directions (V, H', W', 3) of V cameras, jnp.

    intrinsics (V, 4) (fx, fy, cx, cy) and extrinsics (V, 4, 4) camera-to-world as in
    ``defcorn_env.conventions``; at stride 1 this is ``conventions.pixel_rays`` for every view.
    """
    scaled = jnp.asarray(intrinsics, jnp.float32) / stride
    rays = jax.vmap(pixel_rays, in_axes=(0, 0, None, None))
    return rays(scaled, jnp.asarray(extrinsics, jnp.float32), height // stride, width // stride)


def pool_masks(masks: jax.Array, stride: int) -> jax.Array:
    """Block means of masks (..., H, W) over the stride grid -> (..., H // stride, W // stride)."""
    h, w = masks.shape[-2] // stride, masks.shape[-1] // stride
    blocks = masks[..., :h * stride, :w * stride].reshape(*masks.shape[:-2], h, stride, w, stride)
    return blocks.mean(axis=(-3, -1))


def render_masks(ray_fn: RayFn, states: ObjectState, object_mask, intrinsics, extrinsics,
                 height: int, width: int, stride: int = 1) -> Render:
    """Render N states (leading (N,)), object_mask (N,) bool (False = padded slot), into V cameras.

    intrinsics (V, 4), extrinsics (V, 4, 4) at the full resolution (height, width).
    """
    origins, dirs = camera_rays(intrinsics, extrinsics, height, width, stride)
    grid = dirs.shape[:3]
    flat_origins = jnp.broadcast_to(origins[:, None, None], dirs.shape).reshape(-1, 3)
    pred = jax.vmap(lambda s: ray_fn(s, flat_origins, dirs.reshape(-1, 3)))(states)     # fields (N, R)
    valid = jnp.asarray(object_mask, bool)[:, None]
    log_miss = jnp.where(valid, jax.nn.log_sigmoid(-pred.hit), 0.0)                      # log(1 - sigmoid)
    foreground = -jnp.expm1(jnp.sum(log_miss, axis=0))
    objects = jnp.where(valid, jax.nn.sigmoid(pred.hit), 0.0)
    return Render(foreground.reshape(grid), objects.reshape(-1, *grid), pred.depth.reshape(-1, *grid))


def instance_map(render: Render, threshold: float = 0.5) -> jax.Array:
    """(V, H', W') int32 instance mask: 0 = background, k = slot k - 1, the nearest (by f_ray depth)
    of the objects whose hit probability exceeds ``threshold`` (the environment's mask convention)."""
    hit = render.objects > threshold
    nearest = jnp.argmin(jnp.where(hit, render.depth, jnp.inf), axis=0)
    return jnp.where(jnp.any(hit, axis=0), nearest + 1, 0).astype(jnp.int32)
