"""DEF training: the state distance, Hungarian matching, the set loss and the recurrent train step.

States are oriCORN ``ObjectState``s in world units (metres). The distance between two states is

    dist(s, s') = 90·CD(p, p') + 200·|c − c'|² + 1·mean((z − z')²)

* CD(p, p') = mean_i min_j |p_i − p'_j|² + mean_j min_i |p_i − p'_j|² (m²): the two directional
  MEANS of squared nearest distances, summed. A rigid offset δ of p gives CD = 2|δ|², so with the
  paper's α_p = 90, α_c = 200 the point and centre terms weigh an offset alike (180 vs 200).
* |c − c'|² is the squared Euclidean distance (m²).
* the z term is the MEAN squared difference over the (8, D) entries, not the Frobenius sum, so
  α_z = 1 does not grow with D (with the sum, D = 32 would put 256 terms against a handful).

``state_distance`` is the Hungarian matching cost. The matched-slot LOSS may use another form of the
point and centre terms (``DISTANCE_FORMS``, a train setting; the matching keeps the squared form):

* "squared": the terms above (m²): gradients vanish as the error does (2·200·|Δc| at |Δc|).
* "l1": Euclidean distances in metres instead of their squares: CD_1 = mean_i min_j |p_i − p'_j| +
  mean_j min_i |p_i − p'_j| and |c − c'|; the gradient has the same size at any error.
* "huber": ρ_δ of those distances, ρ_δ(r) = r² / (2δ) for r < δ, r − δ/2 beyond (δ ~ 1-2 cm):
  l1 at cm errors and above, smooth (squared / (2δ)) at mm errors.

The z term stays the mean squared difference in every form, and the loss may weigh the three terms
otherwise than the matching (``loss_weights``).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state
from scipy.optimize import linear_sum_assignment

from defcorn_agent.estimator.config import CONFIDENCE_TARGETS
from defcorn_agent.optim import clipped_adam
from defcorn_agent.oricorn.state import ObjectState

#: (α_p, α_c, α_z) of the paper (Appendix: 90, 200, 1).
DIST_WEIGHTS = (90.0, 200.0, 1.0)
#: Forms of the point and centre terms of the matched-slot loss (module docstring).
DISTANCE_FORMS = ("squared", "l1", "huber")
_NORM_EPS = 1e-12  # m²: distances below 1 µm count as 1 µm in the l1 / huber forms (finite gradients at 0)
_NONFINITE_COST = 1e9  # what a NaN / inf cost counts as in the assignment


class DistanceTerms(NamedTuple):
    """Unweighted terms of ``state_distance`` (each with the leading axes of the states). In the "l1" /
    "huber" forms (``distance_terms``' ``form``) the first two are the distances in metres, or their ρ_δ."""

    chamfer: jax.Array    # CD(p, p'), m²
    centre_sq: jax.Array  # |c − c'|², m²
    z_sq: jax.Array       # mean over (8, D) of (z − z')²


class Assignment(NamedTuple):
    """For each of N slots: the matched target index (0 where unmatched) and whether it is matched."""

    target: jax.Array   # (..., N) int32
    matched: jax.Array  # (..., N) bool


def huber(r: jax.Array, delta: float) -> jax.Array:
    """ρ_δ(r) = r² / (2δ) for |r| < δ, |r| − δ/2 beyond (continuous, with a continuous gradient)."""
    r = jnp.abs(r)
    return jnp.where(r < delta, 0.5 * jnp.square(r) / delta, r - 0.5 * delta)


def distance_penalty(d2: jax.Array, form: str = "squared", delta: float = 0.01) -> jax.Array:
    """The penalty of squared distances d2 (m²) in a ``DISTANCE_FORMS`` form: d2, |d| or ρ_δ(|d|)."""
    if form == "squared":
        return d2
    r = jnp.sqrt(jnp.maximum(d2, _NORM_EPS))
    if form == "l1":
        return r
    if form == "huber":
        return huber(r, delta)
    raise ValueError(f"distance form must be one of {DISTANCE_FORMS}, got {form!r}")


def chamfer(p: jax.Array, q: jax.Array, form: str = "squared", delta: float = 0.01) -> jax.Array:
    """CD between point sets (M, 3) and (M', 3): sum of the two directional means of the nearest distances'
    penalty (``distance_penalty``; "squared": the squared distances, m²)."""
    d2 = jnp.sum(jnp.square(p[:, None, :] - q[None, :, :]), axis=-1)
    penalty = lambda x: distance_penalty(x, form, delta)  # noqa: E731  (monotone: min before it)
    return jnp.mean(penalty(jnp.min(d2, axis=1))) + jnp.mean(penalty(jnp.min(d2, axis=0)))


def distance_terms(a: ObjectState, b: ObjectState, form: str = "squared", delta: float = 0.01) -> DistanceTerms:
    """The three terms between two single states (no batch axes); ``form`` / ``delta``: of the point and
    centre terms (module docstring), the z term is always the mean squared difference."""
    return DistanceTerms(chamfer(a.p, b.p, form, delta), distance_penalty(jnp.sum(jnp.square(a.c - b.c)), form, delta),
                         jnp.mean(jnp.square(a.z - b.z)))


def weighted_distance(terms: DistanceTerms, weights=DIST_WEIGHTS) -> jax.Array:
    """α_p·CD + α_c·|Δc|² + α_z·mean(Δz²)."""
    return weights[0] * terms.chamfer + weights[1] * terms.centre_sq + weights[2] * terms.z_sq


def state_distance(a: ObjectState, b: ObjectState, weights=DIST_WEIGHTS) -> jax.Array:
    """dist(s, s') between two single states -> ()."""
    return weighted_distance(distance_terms(a, b), weights)


def matching_cost(pred: ObjectState, target: ObjectState, weights=DIST_WEIGHTS) -> jax.Array:
    """dist between every predicted state (N, ...) and every target (G, ...) -> (N, G)."""
    row = jax.vmap(lambda a, b: state_distance(a, b, weights), in_axes=(None, 0))
    return jax.vmap(row, in_axes=(0, None))(pred, target)


def _assign_host(cost: np.ndarray, target_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """numpy: optimal assignments for costs (..., N, G) with masks (..., G) of the same leading axes."""
    *lead, n, g = cost.shape
    costs = np.nan_to_num(np.asarray(cost, np.float64), nan=_NONFINITE_COST, posinf=_NONFINITE_COST,
                          neginf=-_NONFINITE_COST).reshape(-1, n, g)
    masks = np.asarray(target_mask, bool).reshape(-1, g)
    target, matched = np.zeros((len(costs), n), np.int32), np.zeros((len(costs), n), bool)
    for i, (c, m) in enumerate(zip(costs, masks)):
        cols = np.flatnonzero(m)
        rows, picked = linear_sum_assignment(c[:, cols])
        target[i, rows], matched[i, rows] = cols[picked], True
    return target.reshape(*lead, n), matched.reshape(*lead, n)


def hungarian(cost: jax.Array, target_mask: jax.Array) -> Assignment:
    """Minimum-cost one-to-one matching of N slots to the valid targets (scipy, on the host).

    cost (N, G), target_mask (G,) bool -> Assignment with (N,) fields; min(N, #valid) slots are
    matched, padded targets never. Works under jit and vmap (one host call per batch); not
    differentiable (pass a ``stop_gradient``-ed cost inside a loss).
    """
    shape = cost.shape[:-1]
    out = (jax.ShapeDtypeStruct(shape, jnp.int32), jax.ShapeDtypeStruct(shape, jnp.bool_))
    return Assignment(*jax.pure_callback(_assign_host, out, cost, target_mask, vmap_method="broadcast_all"))


def confidence_targets(cost: jax.Array, target_mask: jax.Array, matched: jax.Array, kind: str = "matched",
                       quality_tau: float = 1.0) -> jax.Array:
    """BCE targets (N,) of the confidence head from the slot-target costs (N, G), mask (G,), matched (N,)."""
    if kind == "matched":
        return matched.astype(jnp.float32)
    if kind == "quality":
        nearest = jnp.min(jnp.where(target_mask[None, :], cost, jnp.inf), axis=1)
        return jnp.where(jnp.isfinite(nearest), jnp.exp(-nearest / quality_tau), 0.0)
    raise ValueError(f"confidence target must be one of {CONFIDENCE_TARGETS}, got {kind!r}")


def set_loss(pred: ObjectState, conf_logits: jax.Array, target: ObjectState, target_mask: jax.Array,
             weights=DIST_WEIGHTS, confidence_target: str = "matched", quality_tau: float = 1.0,
             distance_form: str = "squared", huber_delta: float = 0.01, loss_weights=None
             ) -> tuple[jax.Array, dict]:
    """The paper's matched set loss for one scene, divided by the number of true objects K.

    pred (N, ...) and conf_logits (N,); target (G, ...) with target_mask (G,). Loss =
    (Σ_matched dist_loss + Σ_slots BCE(conf, q)) / max(K, 1), q from ``confidence_targets``. The
    matching (and q) use ``state_distance`` with ``weights``; dist_loss uses ``distance_form`` /
    ``huber_delta`` (module docstring) and ``loss_weights`` (None: ``weights``), which by default
    make it that same distance. Metrics over matched slots: ``chamfer`` (squared CD, m², in any
    form), ``centre_error`` (|c − c'|, m); ``conf_accuracy`` over all slots ((logit > 0) ==
    (q > 0.5)), ``num_matched``, and the two loss parts.
    """
    loss_weights = weights if loss_weights is None else tuple(loss_weights)
    cost = matching_cost(jax.lax.stop_gradient(pred), target, weights)
    match = hungarian(cost, target_mask)
    paired = jax.tree_util.tree_map(lambda x: x[match.target], target)
    terms = jax.vmap(distance_terms)(pred, paired)
    loss_terms = terms if distance_form == "squared" else jax.vmap(
        lambda a, b: distance_terms(a, b, distance_form, huber_delta))(pred, paired)
    matched = match.matched.astype(jnp.float32)
    conf_target = confidence_targets(cost, target_mask, match.matched, confidence_target, quality_tau)
    num_objects = jnp.maximum(jnp.sum(target_mask.astype(jnp.float32)), 1.0)
    dist_loss = jnp.sum(weighted_distance(loss_terms, loss_weights) * matched) / num_objects
    conf_loss = jnp.sum(optax.sigmoid_binary_cross_entropy(conf_logits, conf_target)) / num_objects
    num_matched = jnp.sum(matched)
    over_matched = lambda v: jnp.sum(jax.lax.stop_gradient(v) * matched) / jnp.maximum(num_matched, 1.0)  # noqa: E731
    metrics = dict(
        dist_loss=dist_loss, conf_loss=conf_loss, num_matched=num_matched,
        chamfer=over_matched(terms.chamfer),
        centre_error=over_matched(jnp.linalg.norm(pred.c - paired.c, axis=-1)),
        conf_accuracy=jnp.mean(((conf_logits > 0) == (conf_target > 0.5)).astype(jnp.float32)),
    )
    return dist_loss + conf_loss, metrics


# ------------------------------------------------------------------------------------ training
def augment_views(key: jax.Array, rgb: jax.Array, masks: jax.Array, intrinsics: jax.Array, view_mask: jax.Array,
                  min_views: int = 2, max_shift: int = 2):
    """View dropout and small image shifts for one scene.

    rgb (V, H, W, 3) uint8, masks (V, H, W), intrinsics (V, 4), view_mask (V,) ->
    (rgb float32 in [0, 1], masks, intrinsics, view_mask, pixel_mask (V, H, W) bool).
    Keeps a uniform number in [min(min_views, #valid), #valid] of the valid views (dropped views
    become zero images, as padded ones are). Each view moves by integer (dx, dy) in
    [-max_shift, max_shift]² and (cx, cy) moves with it, so projections stay consistent; pixel_mask
    marks the pixels that still come from the image (the zero-filled border is False).
    """
    v, h, w = masks.shape
    k_keep, k_order, k_shift = jax.random.split(key, 3)
    num_valid = jnp.sum(view_mask.astype(jnp.int32))
    keep_count = jax.random.randint(k_keep, (), jnp.minimum(min_views, num_valid), num_valid + 1)
    scores = jnp.where(view_mask, jax.random.uniform(k_order, (v,)), -1.0)
    rank = jnp.argsort(jnp.argsort(-scores))
    view_mask = view_mask & (rank < keep_count)

    shift = jax.random.randint(k_shift, (v, 2), -max_shift, max_shift + 1)   # (dx, dy)

    def move(image, d):  # content moves by d = (dx, dy); vacated pixels are zero
        pad = [(max_shift, max_shift), (max_shift, max_shift)] + [(0, 0)] * (image.ndim - 2)
        start = (max_shift - d[1], max_shift - d[0]) + (0,) * (image.ndim - 2)
        return jax.lax.dynamic_slice(jnp.pad(image, pad), start, image.shape)

    shifted = jax.vmap(move)
    keep = view_mask[:, None, None]
    rgb = shifted(rgb.astype(jnp.float32) / 255.0, shift) * keep[..., None]
    pixel_mask = shifted(jnp.ones((v, h, w), bool), shift) & keep
    intrinsics = intrinsics.at[:, 2:].add(shift.astype(intrinsics.dtype))
    return rgb, shifted(masks, shift), intrinsics, view_mask, pixel_mask


def _slot_states(key: jax.Array, target: ObjectState, target_mask: jax.Array, noise: ObjectState) -> ObjectState:
    """x⁰ of the N slots: the valid targets (the first N of them), the other slots ``noise``, randomly permuted."""
    num_slots = noise.c.shape[0]
    order = jnp.argsort(~target_mask, stable=True)[:num_slots]          # valid targets first
    count = order.shape[0]
    valid = jnp.zeros(num_slots, bool).at[:count].set(target_mask[order])
    perm = jax.random.permutation(key, num_slots)

    def place(t, n):
        t = jnp.concatenate([t[order], n[count:]])
        return jnp.where(valid.reshape((-1,) + (1,) * (t.ndim - 1)), t, n)[perm]

    return jax.tree_util.tree_map(place, target, noise)


def _camera_tuple(intrinsics, extrinsics, view_mask):
    return intrinsics, extrinsics, view_mask


def make_estimator_loss(denoise_fn: Callable, features_fn: Callable, segment_fn: Callable, q_sample_fn: Callable,
                        num_timesteps: int, recurrent_h: int = 4, num_slots: int = 16, min_views: int = 2,
                        max_shift: int = 2, seg_weight: float = 1.0, weights=DIST_WEIGHTS,
                        cameras_fn: Callable = _camera_tuple, confidence_target: str = "matched",
                        quality_tau: float = 1.0, distance_form: str = "squared", huber_delta: float = 0.01,
                        loss_weights=None) -> Callable:
    """The DEF training loss ``loss(params, batch, key) -> (loss, metrics)`` (pure; jit it).

    Model functions (one scene, configs bound; the loss vmaps them over the batch):
      cameras_fn(intrinsics (V,4), extrinsics (V,4,4), view_mask (V,)) -> cameras (default: that tuple)
      features_fn(params, rgb (V,H,W,3) float in [0, 1], cameras) -> features
      denoise_fn(params, features, cameras, x_t, t () int32) -> (x0_hat ObjectState (N,...), conf logits (N,))
      segment_fn(params, features) -> (V, H, W) foreground logits
      q_sample_fn(key, x0 ObjectState (N,...), t () int32, cameras) -> x_t as an ObjectState, 0 <= t < num_timesteps
    Batch (B scenes): rgb (B,V,H,W,3) uint8, masks (B,V,H,W), intrinsics, extrinsics, view_mask,
    target_z (B,G,8,D), target_c (B,G,3), target_p (B,G,M,3), target_mask (B,G) (any G).

    Per scene: augment (``augment_views``); place the valid targets (at most ``num_slots``) in
    random slots, the other slots holding q_sample(0, T − 1) (terminal noise); pick
    ``recurrent_h`` distinct timesteps, descending; round 1 denoises q_sample(x⁰, t₁), round k > 1
    denoises q_sample(x̂⁰ of round k − 1, t_k) with a stop_gradient between rounds; each round's
    x̂⁰ gets ``set_loss`` (with ``confidence_target``, ``quality_tau``, ``distance_form``, ``huber_delta``
    and ``loss_weights``), summed over rounds. Plus ``seg_weight`` × the pixel BCE of segment_fn
    against masks > 0 on kept views and pixels. Metrics (batch means): ``loss``, ``set_loss``
    (summed over rounds), ``seg_loss``, and the ``set_loss`` metrics as (h,) arrays, one per round.
    """
    if not 1 <= recurrent_h <= num_timesteps:
        raise ValueError(f"need 1 <= recurrent_h <= num_timesteps, got {recurrent_h}, {num_timesteps}")
    if confidence_target not in CONFIDENCE_TARGETS:
        raise ValueError(f"confidence target must be one of {CONFIDENCE_TARGETS}, got {confidence_target!r}")
    if distance_form not in DISTANCE_FORMS:
        raise ValueError(f"distance form must be one of {DISTANCE_FORMS}, got {distance_form!r}")
    if not huber_delta > 0:
        raise ValueError(f"huber_delta must be positive, got {huber_delta}")

    def scene_loss(params, scene: dict, key: jax.Array):
        k_aug, k_slots, k_pad, k_t, k_rounds = jax.random.split(key, 5)
        rgb, masks, intrinsics, view_mask, pixel_mask = augment_views(
            k_aug, scene["rgb"], scene["masks"], scene["intrinsics"], scene["view_mask"], min_views, max_shift)
        cameras = cameras_fn(intrinsics, scene["extrinsics"], view_mask)
        features = features_fn(params, rgb, cameras)
        target = ObjectState(z=scene["target_z"], c=scene["target_c"], p=scene["target_p"])
        blank = jax.tree_util.tree_map(lambda x: jnp.zeros((num_slots,) + x.shape[1:], x.dtype), target)
        noise = q_sample_fn(k_pad, blank, jnp.int32(num_timesteps - 1), cameras)
        x0 = _slot_states(k_slots, target, scene["target_mask"], noise)
        timesteps = jax.random.choice(k_t, num_timesteps, (recurrent_h,), replace=False)
        timesteps = -jnp.sort(-timesteps).astype(jnp.int32)                 # descending

        def one_round(x0_in, inputs):
            t, k = inputs
            x0_hat, conf = denoise_fn(params, features, cameras, q_sample_fn(k, x0_in, t, cameras), t)
            return jax.lax.stop_gradient(x0_hat), set_loss(x0_hat, conf, target, scene["target_mask"], weights,
                                                             confidence_target, quality_tau, distance_form,
                                                             huber_delta, loss_weights)

        round_keys = jax.random.split(k_rounds, recurrent_h)
        _, (round_losses, round_metrics) = jax.lax.scan(one_round, x0, (timesteps, round_keys))
        bce = optax.sigmoid_binary_cross_entropy(segment_fn(params, features), (masks > 0).astype(jnp.float32))
        pixels = pixel_mask.astype(jnp.float32)
        seg_loss = jnp.sum(bce * pixels) / jnp.maximum(jnp.sum(pixels), 1.0)
        set_total = jnp.sum(round_losses)
        return set_total + seg_weight * seg_loss, dict(set_loss=set_total, seg_loss=seg_loss, **round_metrics)

    keys = ("rgb", "masks", "intrinsics", "extrinsics", "view_mask", "target_z", "target_c", "target_p", "target_mask")

    def loss(params, batch: dict, key: jax.Array) -> tuple[jax.Array, dict]:
        scenes = {k: batch[k] for k in keys}
        losses, metrics = jax.vmap(scene_loss, in_axes=(None, 0, 0))(
            params, scenes, jax.random.split(key, scenes["rgb"].shape[0]))
        metrics = jax.tree_util.tree_map(lambda m: jnp.mean(m, axis=0), metrics)
        return jnp.mean(losses), dict(loss=jnp.mean(losses), **metrics)

    return loss


def make_train_step(denoise_fn: Callable, features_fn: Callable, segment_fn: Callable, q_sample_fn: Callable,
                    num_timesteps: int, recurrent_h: int = 4, **options: Any) -> Callable:
    """Pure ``train_step(state, batch, key) -> (state, metrics)``: one optimiser step on ``make_estimator_loss``.

    ``options``: the other keyword arguments of ``make_estimator_loss``; ``state``: a flax
    ``TrainState`` (``create_train_state``).
    """
    loss_fn = make_estimator_loss(denoise_fn, features_fn, segment_fn, q_sample_fn, num_timesteps, recurrent_h,
                                  **options)

    def train_step(state: train_state.TrainState, batch: dict, key: jax.Array):
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, batch, key)
        return state.apply_gradients(grads=grads), metrics

    return train_step


def create_train_state(params, learning_rate: float = 4e-4, grad_clip: float = 1.0) -> train_state.TrainState:
    """Adam (paper: 4e-4) after global-norm clipping, over the estimator's ``params``."""
    state = train_state.TrainState.create(apply_fn=None, params=params, tx=clipped_adam(learning_rate, grad_clip))
    return state.replace(step=jnp.zeros((), jnp.int32))  # a strong int32, as a restored checkpoint has
