"""DEF diffusion: cosine schedule, forward noising, the DDIM x0-prediction sampler, validated ``estimate``.

States are the normalised flat slots of ``config.flatten_state`` (x ~ unit range, noise N(0, I)).
Training draws t uniformly in [0, train_timesteps) and noises with :func:`q_sample`; inference runs
``diffusion_steps`` DDIM steps (eta = 0) on the evenly spaced times of :func:`inference_times`. After
each step but the last, slots whose confidence is not above the threshold restart from N(0, I)
(the paper replaces their s0 by a standard Gaussian and forward-noises it, which is N(0, I) as well).
NonDM instead makes one pass from its learned queries at t = 0.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.estimator.config import EstimatorConfig, EstimatorInputError, flatten_state, unflatten_state
from defcorn_agent.estimator.model import Cameras, denoise_flat, image_features, learned_queries, make_cameras
from defcorn_agent.oricorn.state import ObjectState
from defcorn_env.conventions import validate_camera
from defcorn_env.errors import InvalidCameraError


class Estimate(NamedTuple):
    """B sample sets of N slots: states (world frame) with leading (B, N), confidence (B, N) in [0, 1], keep (B, N)."""

    states: ObjectState
    confidence: jax.Array
    keep: jax.Array

    def set_scores(self) -> np.ndarray:
        """(B,) mean confidence of each set's kept slots (0 for a set that keeps none): how sets are ranked."""
        keep = np.asarray(self.keep)
        return (np.asarray(self.confidence) * keep).sum(1) / np.maximum(keep.sum(1), 1)

    def ranked(self, count: int | None = None) -> "Estimate":
        """The ``count`` (default all) sets of highest ``set_scores``, best first."""
        order = np.argsort(-self.set_scores(), kind="stable")[:count]
        return jax.tree.map(lambda x: x[order], self)


def alphas_cumprod(config: EstimatorConfig) -> np.ndarray:
    """Cosine schedule (Nichol & Dhariwal): alpha_bar[t], t = 0 .. train_timesteps - 1, from ~1 down to 0."""
    s, steps = config.cosine_offset, config.train_timesteps
    f = lambda u: np.cos((u + s) / (1 + s) * np.pi / 2) ** 2
    return np.clip(f(np.arange(1, steps + 1) / steps) / f(0.0), 0.0, 1.0).astype(np.float32)


def _alpha_bar(t, config: EstimatorConfig) -> jax.Array:
    """alpha_bar at integer times t (any shape); t = -1 (clean) gives 1."""
    t = jnp.asarray(t, jnp.int32)
    return jnp.where(t >= 0, jnp.asarray(alphas_cumprod(config))[jnp.maximum(t, 0)], 1.0)


def q_sample(key: jax.Array, x0: jax.Array, t, config: EstimatorConfig) -> jax.Array:
    """Forward noising: x0 (..., K), t () or (...) -> sqrt(a_t) x0 + sqrt(1 - a_t) noise."""
    a = _alpha_bar(t, config)[..., None]
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * jax.random.normal(key, x0.shape, x0.dtype)


def q_sample_state(key: jax.Array, x0: ObjectState, t, cameras: Cameras, config: EstimatorConfig) -> ObjectState:
    """:func:`q_sample` of world states (leading (N,)) in the normalised frame of ``cameras.center``; world out."""
    return unflatten_state(q_sample(key, flatten_state(x0, cameras.center, config), t, config), cameras.center, config)


def ddim_step(x_t: jax.Array, x0_hat: jax.Array, t, t_next, config: EstimatorConfig) -> jax.Array:
    """Deterministic DDIM (eta = 0) from time t to t_next < t given the x0-prediction; t_next = -1 gives x0_hat."""
    a, a_next = _alpha_bar(t, config)[..., None], _alpha_bar(t_next, config)[..., None]
    eps = (x_t - jnp.sqrt(a) * x0_hat) / jnp.sqrt(jnp.maximum(1.0 - a, 1e-8))
    return jnp.sqrt(a_next) * x0_hat + jnp.sqrt(1.0 - a_next) * eps


def renew_slots(key: jax.Array, x: jax.Array, confidence: jax.Array, threshold) -> jax.Array:
    """Slots (N, K) whose confidence (N,) is not above ``threshold`` restart from fresh N(0, I) noise."""
    return jnp.where((confidence > threshold)[:, None], x, jax.random.normal(key, x.shape, x.dtype))


def suppress_duplicates(centres: jax.Array, confidence: jax.Array, keep: jax.Array, radius) -> jax.Array:
    """Greedy non-maximum suppression of one set: centres (N, 3), confidence (N,), keep (N,) bool -> keep (N,).

    In order of confidence, a kept slot is dropped when its centre lies within ``radius`` (m) of an
    already accepted slot; radius 0 keeps ``keep`` as it is.
    """
    close = jnp.sum(jnp.square(centres[:, None] - centres[None]), axis=-1) < jnp.square(radius)

    def accept(k, accepted):
        i = order[k]
        return accepted.at[i].set(keep[i] & ~jnp.any(accepted & close[i]))

    order = jnp.argsort(-confidence)
    return jax.lax.fori_loop(0, confidence.shape[0], accept, jnp.zeros_like(keep))


def inference_times(config: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(times, next_times) of the sampler, each (T,) int32: evenly spaced, descending, ending at -1.

    E.g. 100 training steps, T = 5: times (99, 79, 59, 39, 19), next (79, 59, 39, 19, -1).
    NonDM: times (0,), next (-1,), one pass.
    """
    if config.variant == "nondm":
        return np.zeros(1, np.int32), np.full(1, -1, np.int32)
    steps = config.diffusion_steps
    times = np.round(config.train_timesteps * (1.0 - np.arange(steps) / steps)).astype(np.int32) - 1
    return times, np.append(times[1:], -1).astype(np.int32)


def initial_state(params, key: jax.Array, config: EstimatorConfig) -> jax.Array:
    """The sampler's start (N, K): N(0, I) noise, or NonDM's learned queries."""
    if config.variant == "nondm":
        return learned_queries(params, config)
    return jax.random.normal(key, (config.num_slots, config.state_dim))


def _chain(params, key, features, cameras: Cameras, threshold, config: EstimatorConfig, start=None, first_step: int = 0):
    """One sample set: normalised x0_hat (N, K) and confidences (N,) after the last step.

    ``start`` (N, K): the state at DDIM step ``first_step`` (default: the sampler's own start at step 0)."""
    times, next_times = inference_times(config)
    times, next_times = times[first_step:], next_times[first_step:]
    init_key, key = jax.random.split(key)
    keys = jax.random.split(key, len(times))

    def step(x, inputs):
        t, t_next, step_key = inputs
        x0, logits = denoise_flat(params, features, cameras, x, t, config)
        confidence = jax.nn.sigmoid(logits)
        x_next = ddim_step(x, x0, t, t_next, config)
        x_next = jnp.where(t_next >= 0, renew_slots(step_key, x_next, confidence, threshold), x_next)
        return x_next, (x0, confidence)

    x_start = initial_state(params, init_key, config) if start is None else start
    _, (x0s, confidences) = jax.lax.scan(step, x_start, (times, next_times, keys))
    return x0s[-1], confidences[-1]


@functools.partial(jax.jit, static_argnames=("config", "num_samples", "first_step"))
def sample_from_seeds(params, key, rgb, intrinsics, extrinsics, seeds: ObjectState, seed_mask, config: EstimatorConfig,
                      num_samples: int = 1, first_step: int = 2) -> Estimate:
    """SDEdit from given states: the seeded slots (seeds with leading (N,), world frame; seed_mask (N,) bool)
    are noised to DDIM step ``first_step`` of ``inference_times`` (0 = pure noise, T - 1 = the last step), the
    other slots start from noise, and the remaining steps denoise them, B = ``num_samples`` sets in parallel.

    No slot is renewed on the way, and ``keep`` is the seed mask: the seeds say which slots hold objects,
    DEF how they look. rgb (V, H, W, 3) at the estimator's size, intrinsics (V, 4), extrinsics (V, 4, 4).
    """
    if not 0 <= first_step < config.diffusion_steps:
        raise ValueError(f"first_step must lie in [0, {config.diffusion_steps}), got {first_step}")
    cameras = make_cameras(intrinsics, extrinsics)
    features = image_features(params, rgb, cameras, config)
    x0 = flatten_state(seeds, cameras.center, config)
    t = inference_times(config)[0][first_step]

    def chain(k):
        noise_key, noisy_key, chain_key = jax.random.split(k, 3)
        start = jnp.where(seed_mask[:, None], q_sample(noisy_key, x0, t, config),
                          jax.random.normal(noise_key, x0.shape, x0.dtype))
        return _chain(params, chain_key, features, cameras, -1.0, config, start, first_step)

    x, confidence = jax.vmap(chain)(jax.random.split(key, num_samples))
    keep = jnp.broadcast_to(jnp.asarray(seed_mask, bool), confidence.shape)
    return Estimate(unflatten_state(x, cameras.center, config), confidence, keep)


@functools.partial(jax.jit, static_argnames=("config", "num_samples"))
def sample_from_features(params, key, features, cameras: Cameras, config: EstimatorConfig, num_samples: int = 1,
                         threshold=None) -> Estimate:
    """B = ``num_samples`` sample sets in parallel from precomputed ``image_features`` and ``cameras``.

    ``threshold`` (default ``config.conf_threshold``) is traced: changing it does not recompile.
    ``keep``: above the threshold and not a duplicate (``suppress_duplicates`` at ``config.nms_radius``).
    NonDM's sets are all the same single pass.
    """
    threshold = config.conf_threshold if threshold is None else threshold
    chain = functools.partial(_chain, features=features, cameras=cameras, threshold=threshold, config=config)
    if config.variant == "nondm":
        x0, confidence = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (num_samples, *a.shape)),
                                                chain(params, key))
    else:
        x0, confidence = jax.vmap(lambda k: chain(params, k))(jax.random.split(key, num_samples))
    states = unflatten_state(x0, cameras.center, config)
    keep = jax.vmap(suppress_duplicates, in_axes=(0, 0, 0, None))(states.c, confidence, confidence > threshold,
                                                                  config.nms_radius)
    return Estimate(states, confidence, keep)


@functools.partial(jax.jit, static_argnames=("config", "num_samples"))
def sample(params, key, rgb, intrinsics, extrinsics, view_mask, config: EstimatorConfig, num_samples: int = 1,
           scene_center=None, threshold=None) -> Estimate:
    """Algorithm 1 for one image set: rgb (V, H, W, 3), intrinsics (V, 4), extrinsics (V, 4, 4), view_mask (V,).

    Image features are computed once and shared by all steps and sample sets. Unvalidated: see :func:`estimate`.
    """
    cameras = make_cameras(intrinsics, extrinsics, view_mask, scene_center)
    features = image_features(params, rgb, cameras, config)
    return sample_from_features(params, key, features, cameras, config, num_samples, threshold)


def validate_inputs(rgb, intrinsics, extrinsics, view_mask, config: EstimatorConfig):
    """Numpy (rgb, intrinsics, extrinsics, view_mask) checked for the estimator; EstimatorInputError if bad.

    rgb must be (V, H, W, 3) at ``config.image_size``, uint8 or finite float; intrinsics (V, 4) and
    extrinsics (V, 4, 4) of the same V >= 1; view_mask (V,) bool (None: all valid) with at least one
    valid view, whose cameras must be finite with positive focal lengths and proper rotations.
    Padded views are not checked: the estimator ignores them.
    """
    rgb, intrinsics, extrinsics = np.asarray(rgb), np.asarray(intrinsics), np.asarray(extrinsics)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise EstimatorInputError(f"rgb must be (V, H, W, 3), got shape {rgb.shape}")
    if rgb.shape[1:3] != config.image_size:
        raise EstimatorInputError(f"images are {rgb.shape[1:3]}, the estimator expects {config.image_size} (H, W)")
    if rgb.dtype != np.uint8 and not np.issubdtype(rgb.dtype, np.floating):
        raise EstimatorInputError(f"rgb must be uint8 or float in [0, 1], got dtype {rgb.dtype}")
    if np.issubdtype(rgb.dtype, np.floating) and not np.all(np.isfinite(rgb)):
        raise EstimatorInputError("rgb contains NaN or inf")
    if intrinsics.ndim != 2 or intrinsics.shape[1] != 4 or extrinsics.ndim != 3 or extrinsics.shape[1:] != (4, 4):
        raise EstimatorInputError(f"intrinsics must be (V, 4) and extrinsics (V, 4, 4), got {intrinsics.shape} "
                                  f"and {extrinsics.shape}")
    num_views = rgb.shape[0]
    if not num_views == intrinsics.shape[0] == extrinsics.shape[0]:
        raise EstimatorInputError(f"{num_views} images but {intrinsics.shape[0]} intrinsics and "
                                  f"{extrinsics.shape[0]} extrinsics")
    view_mask = np.ones(num_views, bool) if view_mask is None else np.asarray(view_mask)
    if view_mask.shape != (num_views,) or view_mask.dtype != bool:
        raise EstimatorInputError(f"view_mask must be ({num_views},) bool, got {view_mask.shape} {view_mask.dtype}")
    if not view_mask.any():
        raise EstimatorInputError("no views: the estimator needs at least one valid image")
    try:
        validate_camera(intrinsics[view_mask], extrinsics[view_mask])
    except InvalidCameraError as exc:
        raise EstimatorInputError(f"bad camera: {exc}") from exc
    return rgb, intrinsics, extrinsics, view_mask


def estimate(params, rgb, intrinsics, extrinsics, view_mask=None, *, config: EstimatorConfig, key=None,
             num_samples: int = 1, scene_center=None, threshold=None) -> Estimate:
    """:func:`sample` after :func:`validate_inputs` and checks of ``num_samples`` and ``scene_center``.

    Raises EstimatorInputError on bad input; ``key`` None means PRNGKey(0).
    """
    rgb, intrinsics, extrinsics, view_mask = validate_inputs(rgb, intrinsics, extrinsics, view_mask, config)
    if not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
        raise EstimatorInputError(f"num_samples must be a positive int, got {num_samples!r}")
    if scene_center is not None:
        scene_center = np.asarray(scene_center, np.float32)
        if scene_center.shape != (3,) or not np.all(np.isfinite(scene_center)):
            raise EstimatorInputError(f"scene_center must be 3 finite numbers, got {scene_center}")
    key = jax.random.PRNGKey(0) if key is None else key
    return sample(params, key, rgb, intrinsics, extrinsics, view_mask, config, num_samples=int(num_samples),
                  scene_center=scene_center, threshold=threshold)
