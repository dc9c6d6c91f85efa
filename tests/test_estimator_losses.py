"""DEF losses: the state distance, Hungarian matching, the set loss, augmentation and the recurrent train step.

The train step runs with tiny stand-in model functions defined here (not the real estimator), on
generated 16x28 scenes whose target z come from a randomly initialised small oriCORN encoder.
"""
from __future__ import annotations

import dataclasses
import itertools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from defcorn_agent.estimator.data import training_batch
from defcorn_agent.estimator.losses import (
    DISTANCE_FORMS, augment_views, confidence_targets, create_train_state, distance_penalty, distance_terms, huber,
    hungarian, make_estimator_loss, make_train_step, matching_cost, set_loss,
)
from defcorn_agent.oricorn import ObjectState, small_config
from defcorn_agent.oricorn.model import Oricorn
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record, stack_records

D, M = 4, 6


def random_states(rng: np.random.Generator, n: int, d: int = D, m: int = M) -> ObjectState:
    return ObjectState(z=jnp.asarray(rng.normal(size=(n, 8, d)), jnp.float32),
                       c=jnp.asarray(rng.uniform(-0.3, 0.3, (n, 3)), jnp.float32),
                       p=jnp.asarray(rng.uniform(-0.3, 0.3, (n, m, 3)), jnp.float32))


def encoder_params(config, num_points: int):
    """Random parameters of f_enc only (initialising all five oriCORN networks compiles 2-3x longer)."""
    points = jax.random.normal(jax.random.PRNGKey(0), (num_points, 3)) * 0.1
    init = jax.jit(lambda key: Oricorn(config).init(key, points, jnp.zeros(3), points[:M], method="encode"))
    return init(jax.random.PRNGKey(0))["params"]


def brute_force_cost(cost: np.ndarray, mask: np.ndarray) -> float:
    """Least total cost of a one-to-one matching of min(N, #valid) slots to valid targets."""
    n, valid = cost.shape[0], np.flatnonzero(mask)
    if len(valid) <= n:
        return min(sum(cost[s, t] for s, t in zip(slots, valid))
                   for slots in itertools.permutations(range(n), len(valid)))
    return min(sum(cost[s, t] for s, t in enumerate(ts)) for ts in itertools.permutations(valid, n))


def check_assignment(target, matched, cost, mask) -> float:
    """Asserts the assignment is one-to-one onto valid targets; returns its total cost."""
    target, matched = np.asarray(target), np.asarray(matched)
    assert matched.sum() == min(cost.shape[0], mask.sum())
    assert mask[target[matched]].all() and len(set(target[matched])) == matched.sum()
    return float(cost[np.flatnonzero(matched), target[matched]].sum())


# ------------------------------------------------------------------------------------- matching
def test_hungarian_equals_brute_force_and_respects_mask():
    rng = np.random.default_rng(0)
    for n, g in itertools.product(range(1, 6), range(1, 6)):
        cost = rng.uniform(0, 1, (n, g)).astype(np.float32)
        mask = rng.uniform(size=g) < 0.7
        target, matched = hungarian(jnp.asarray(cost), jnp.asarray(mask))
        assert target.shape == matched.shape == (n,) and target.dtype == jnp.int32 and matched.dtype == jnp.bool_
        total = check_assignment(target, matched, cost, mask)
        best = brute_force_cost(cost, mask) if mask.any() else 0.0
        assert total == pytest.approx(best, abs=1e-5), (n, g, mask)


def test_hungarian_under_jit_and_vmap():
    rng = np.random.default_rng(1)
    costs = rng.uniform(0, 1, (2, 3, 5, 4)).astype(np.float32)
    masks = rng.uniform(size=(2, 3, 4)) < 0.6
    masks[0, 0] = False  # a scene without objects
    nested = jax.jit(jax.vmap(jax.vmap(hungarian)))(costs, masks)
    shared_mask = jax.jit(jax.vmap(hungarian, in_axes=(0, None)))(costs[0], masks[1, 1])
    for i, j in itertools.product(range(2), range(3)):
        single = hungarian(costs[i, j], masks[i, j])
        assert np.array_equal(nested.target[i, j], single.target)
        assert np.array_equal(nested.matched[i, j], single.matched)
        check_assignment(nested.target[i, j], nested.matched[i, j], costs[i, j], masks[i, j])
    for j in range(3):
        check_assignment(shared_mask.target[j], shared_mask.matched[j], costs[0, j], masks[1, 1])
    assert not np.asarray(nested.matched[0, 0]).any()


def test_hungarian_survives_nonfinite_costs():
    cost = jnp.array([[0.1, jnp.nan], [jnp.inf, 0.2], [0.3, 0.4]])
    target, matched = hungarian(cost, jnp.array([True, True]))
    assert np.array_equal(target[:2], [0, 1]) and np.array_equal(matched, [True, True, False])


# ------------------------------------------------------------------------------------- distance
def test_cost_zero_for_identical_states_and_positive_otherwise():
    states = random_states(np.random.default_rng(2), 5)
    cost = np.asarray(jax.jit(matching_cost)(states, states))
    assert cost.shape == (5, 5)
    np.testing.assert_allclose(np.diag(cost), 0.0, atol=1e-6)
    assert (cost[~np.eye(5, dtype=bool)] > 1e-3).all()
    shuffled = states.replace(p=states.p[:, ::-1])  # CD does not depend on the order of the points
    np.testing.assert_allclose(np.diag(matching_cost(states, shuffled)), 0.0, atol=1e-6)
    for field in ("z", "c", "p"):  # each term alone makes the cost positive
        moved = states.replace(**{field: getattr(states, field) + 0.01})
        assert (np.diag(matching_cost(states, moved)) > 1e-6).all(), field


def test_cost_weights_and_conventions():
    """dist = 90·CD + 200·|Δc|² + mean(Δz²), CD a sum of the two directional means of squared distances."""
    states = random_states(np.random.default_rng(3), 1)
    offset, dz = jnp.array([0.003, -0.002, 0.001]), 0.05   # offset far below the point spacing
    moved = ObjectState(z=states.z + dz, c=states.c + offset, p=states.p + offset)
    sq = float(jnp.sum(offset ** 2))
    expected = 90 * 2 * sq + 200 * sq + dz ** 2
    assert float(matching_cost(states, moved)[0, 0]) == pytest.approx(expected, rel=1e-3)


# ------------------------------------------------------------------------------------- set loss
def test_set_loss_matches_valid_targets_only():
    rng = np.random.default_rng(4)
    target, mask = random_states(rng, 3), jnp.array([True, False, True])
    pred = jax.tree_util.tree_map(lambda t, r: r.at[3].set(t[0]).at[1].set(t[2]), target, random_states(rng, 4))
    conf = jnp.array([-9.0, 9.0, -9.0, 9.0])
    loss, metrics = jax.jit(set_loss)(pred, conf, target, mask)
    assert float(metrics["num_matched"]) == 2 and float(metrics["conf_accuracy"]) == 1.0
    assert float(metrics["dist_loss"]) == pytest.approx(0.0, abs=1e-6)
    assert float(metrics["chamfer"]) == pytest.approx(0.0, abs=1e-6) and float(metrics["centre_error"]) < 1e-6
    assert 0 < float(loss) < 1e-3  # only the (small) BCE of confident, correct logits remains


def test_quality_confidence_targets_follow_the_nearest_object():
    cost = jnp.array([[0.0, 5.0, 0.1], [2.0, 9.0, 1.0], [0.5, 0.2, 3.0]])
    mask = jnp.array([True, False, True])              # column 1 is padding: never the nearest
    matched = jnp.array([True, False, True])
    q = np.asarray(confidence_targets(cost, mask, matched, "quality", quality_tau=0.5))
    np.testing.assert_allclose(q, np.exp(-np.array([0.0, 1.0, 0.5]) / 0.5), rtol=1e-6)
    np.testing.assert_array_equal(confidence_targets(cost, mask, matched, "matched"), [1.0, 0.0, 1.0])
    assert np.all(np.asarray(confidence_targets(cost, jnp.zeros(3, bool), matched, "quality")) == 0.0)
    with pytest.raises(ValueError, match="confidence target"):
        confidence_targets(cost, mask, matched, "iou")


def test_set_loss_falls_when_optimising_slots():
    rng = np.random.default_rng(5)
    target, mask = random_states(rng, 4), jnp.array([True, True, False, True])
    slots = dict(state=random_states(rng, 6), conf=jnp.zeros(6))
    opt = optax.adam(0.05)

    @jax.jit
    def step(slots, opt_state):
        (loss, metrics), grads = jax.value_and_grad(
            lambda s: set_loss(s["state"], s["conf"], target, mask), has_aux=True)(slots)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(slots, updates), opt_state, loss, metrics

    opt_state, losses = opt.init(slots), []
    for _ in range(50):
        slots, opt_state, loss, metrics = step(slots, opt_state)
        losses.append(float(loss))
    assert losses[-1] < 0.1 * losses[0], losses
    assert float(metrics["conf_accuracy"]) == 1.0 and float(metrics["num_matched"]) == 3
    assert float(metrics["centre_error"]) < 0.05


# ----------------------------------------------------------------------------------- augmentation
def test_augment_views_dropout_and_consistent_shifts():
    rng = np.random.default_rng(6)
    v, h, w = 5, 12, 16
    rgb = jnp.asarray(rng.integers(1, 256, (v, h, w, 3)), jnp.uint8)
    masks = jnp.asarray(rng.integers(0, 3, (v, h, w)), jnp.uint8)
    intrinsics = jnp.tile(jnp.array([20.0, 20.0, 8.0, 6.0]), (v, 1))
    view_mask = jnp.array([True, True, True, False, False])
    augment = jax.jit(jax.vmap(lambda k: augment_views(k, rgb, masks, intrinsics, view_mask, min_views=2, max_shift=2)))
    out = jax.device_get(augment(jax.random.split(jax.random.PRNGKey(0), 24)))
    rgb, masks, intrinsics = np.asarray(rgb), np.asarray(masks), np.asarray(intrinsics)
    counts = set()
    for out_rgb, out_masks, out_k, kept, pixels in zip(*out):
        assert not (kept & ~np.asarray(view_mask)).any() and kept.sum() >= 2
        counts.add(int(kept.sum()))
        assert out_rgb.dtype == np.float32 and out_rgb.max() <= 1.0
        assert not out_rgb[~kept].any() and not pixels[~kept].any()
        for j in np.flatnonzero(kept):
            dx, dy = (out_k[j, 2:] - intrinsics[j, 2:]).astype(int)
            assert max(abs(dx), abs(dy)) <= 2 and np.array_equal(out_k[j, :2], intrinsics[j, :2])
            ys, xs = np.nonzero(pixels[j])
            assert len(ys) == (h - abs(dy)) * (w - abs(dx))
            np.testing.assert_allclose(out_rgb[j, ys, xs], rgb[j, ys - dy, xs - dx] / 255.0)
            assert np.array_equal(out_masks[j, ys, xs], masks[j, ys - dy, xs - dx])
    assert counts == {2, 3}


# --------------------------------------------------------------------------------- train step
T = 10
ALPHA_BAR = jnp.cos((jnp.arange(T) + 1.0) / T * jnp.pi / 2) ** 2 * 0.98 + 0.01
NOISE_SCALE = (0.05, 0.3, 0.3)  # σ of z, c, p


def q_sample(key, x0: ObjectState, t, cameras) -> ObjectState:
    """Stand-in forward noising: sqrt(ᾱ_t) x⁰ + sqrt(1 − ᾱ_t) σ ε per field (one normal draw: compiles faster)."""
    leaves, tree = jax.tree_util.tree_flatten(x0)
    sizes = [x.size for x in leaves]
    eps = jnp.split(jax.random.normal(key, (sum(sizes),)), np.cumsum(sizes)[:-1])
    a = ALPHA_BAR[t]
    return jax.tree_util.tree_unflatten(tree, [jnp.sqrt(a) * x + jnp.sqrt(1 - a) * s * e.reshape(x.shape)
                                               for x, s, e in zip(leaves, NOISE_SCALE, eps)])


class StandIn(nn.Module):
    """A tiny stand-in for f_den / f_seg: per-pixel features, their scene mean, and an MLP per slot."""

    def setup(self):
        self.pixel, self.seg = nn.Dense(8), nn.Dense(1)
        self.hidden, self.out = nn.Dense(64), nn.Dense(8 * 16 + 3 + 3 * 32 + 1)

    def features(self, rgb, cameras):
        view_mask = cameras[2]
        pixels = nn.silu(self.pixel(rgb))
        weight = jnp.broadcast_to(view_mask[:, None, None, None], pixels.shape[:3] + (1,))
        return dict(pixels=pixels, scene=jnp.sum(pixels * weight, (0, 1, 2)) / jnp.maximum(jnp.sum(weight), 1.0))

    def segment(self, features):
        return self.seg(features["pixels"])[..., 0]

    def denoise(self, features, cameras, noisy: ObjectState, t):
        n = noisy.c.shape[0]
        rel = noisy.p - noisy.c[:, None]
        x = jnp.concatenate([noisy.z.reshape(n, -1), noisy.c, rel.reshape(n, -1),
                             jnp.broadcast_to(t / T, (n, 1)), jnp.broadcast_to(features["scene"], (n, 8))], -1)
        dz, dc, dp, conf = jnp.split(self.out(nn.silu(self.hidden(x))), [8 * 16, 8 * 16 + 3, 8 * 16 + 3 + 96], -1)
        c = noisy.c + dc
        state = ObjectState(z=noisy.z + dz.reshape(noisy.z.shape), c=c, p=c[:, None] + rel + dp.reshape(rel.shape))
        return state, conf[:, 0]

    def __call__(self, rgb, cameras, noisy, t):
        features = self.features(rgb, cameras)
        return self.segment(features), self.denoise(features, None, noisy, t)


MODEL = StandIn()


def model_fn(method):
    return lambda params, *args: MODEL.apply({"params": params}, *args, method=method)


@pytest.fixture(scope="module")
def batch():
    """Two 16x28 scenes of 1-2 objects, targets from a random small oriCORN encoder (z: (8, 16))."""
    config = dataclasses.replace(default_scene_config(), image_size=(16, 28), objects=(1, 2), num_surface_points=64)
    records = stack_records([generate_scene_record(config, seed) for seed in (2, 3)])
    oricorn = small_config()
    return training_batch(records, encoder_params(oricorn, records["points"].shape[2]), oricorn)


def test_train_step_runs_under_jit_and_loss_falls(batch):
    scene = jax.tree_util.tree_map(lambda x: x[0], batch)
    noisy = ObjectState(z=jnp.zeros((4, 8, 16)), c=jnp.zeros((4, 3)), p=jnp.zeros((4, 32, 3)))
    cameras = (scene["intrinsics"], scene["extrinsics"], scene["view_mask"])
    params = jax.jit(MODEL.init)(jax.random.PRNGKey(1), scene["rgb"] / 255.0, cameras, noisy, jnp.int32(0))["params"]
    step = jax.jit(make_train_step(model_fn(StandIn.denoise), model_fn(StandIn.features), model_fn(StandIn.segment),
                                   q_sample, T, recurrent_h=4, num_slots=4))
    state, losses = create_train_state(params, learning_rate=3e-3), []
    for i in range(30):
        state, metrics = step(state, batch, jax.random.PRNGKey(i))
        losses.append(float(metrics["loss"]))
    assert np.isfinite(losses).all()
    for key in ("loss", "set_loss", "seg_loss"):
        assert metrics[key].shape == ()
    for key in ("chamfer", "centre_error", "conf_accuracy", "num_matched", "dist_loss", "conf_loss"):
        assert metrics[key].shape == (4,), key
    np.testing.assert_allclose(metrics["num_matched"], float(np.mean(np.sum(batch["target_mask"], 1))))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses


def test_recurrent_rounds_feed_back_with_stop_gradient(batch):
    """With no noise and a denoiser that moves c by θ, round k is off by k·θ; the stop_gradient between
    rounds makes d(loss)/dθ = Σ_k 2·200·k·θ (without it, Σ_k 2·200·k²·θ)."""
    theta = jnp.array([0.01, 0.0, 0.0])
    denoise = lambda params, features, cameras, noisy, t: (  # noqa: E731
        noisy.replace(c=noisy.c + params["theta"]), jnp.full(noisy.c.shape[:1], 5.0))
    features = lambda params, rgb, cameras: rgb  # noqa: E731
    segment = lambda params, features: jnp.zeros(features.shape[:3])  # noqa: E731
    loss = make_estimator_loss(denoise, features, segment, lambda key, x0, t, cameras: x0, T, recurrent_h=4,
                               num_slots=4, max_shift=0)
    grads, metrics = jax.jit(jax.grad(loss, has_aux=True))(dict(theta=theta), batch, jax.random.PRNGKey(0))
    np.testing.assert_allclose(metrics["centre_error"], 0.01 * np.arange(1, 5), rtol=1e-4)
    np.testing.assert_allclose(grads["theta"], 400 * (1 + 2 + 3 + 4) * theta, rtol=1e-3, atol=1e-6)


# ------------------------------------------------------------------------ loss distance forms
def offset_pair(offset, dz: float = 0.0):
    """A random state and a copy moved rigidly by ``offset`` (far below the point spacing) and dz."""
    states = random_states(np.random.default_rng(7), 1)
    offset = jnp.asarray(offset, jnp.float32)
    moved = ObjectState(z=states.z + dz, c=states.c + offset, p=states.p + offset)
    return jax.tree_util.tree_map(lambda x: x[0], states), jax.tree_util.tree_map(lambda x: x[0], moved)


def test_huber_is_squared_over_two_delta_when_small_and_l1_when_large():
    delta = 0.01
    small, large = jnp.array([1e-4, 5e-4, 1e-3]), jnp.array([0.2, 0.5, 1.0])
    np.testing.assert_allclose(huber(small, delta), small ** 2 / (2 * delta), rtol=1e-6)
    np.testing.assert_allclose(huber(large, delta), large - delta / 2, rtol=1e-6)
    np.testing.assert_allclose(huber(large, delta) / large, 1.0, atol=0.03)   # ~|x| for large errors
    assert float(huber(jnp.float32(delta), delta)) == pytest.approx(delta / 2)  # continuous at δ
    slope = jax.vmap(jax.grad(lambda r: huber(r, delta)))(jnp.array([delta - 1e-6, delta + 1e-6, -0.3]))
    np.testing.assert_allclose(slope, [1.0, 1.0, -1.0], atol=1e-3)
    np.testing.assert_allclose(distance_penalty(jnp.square(large), "huber", delta), large - delta / 2, rtol=1e-5)
    with pytest.raises(ValueError, match="distance form"):
        distance_penalty(large, "cube")


@pytest.mark.parametrize("norm", [0.004, 0.05])
def test_distance_terms_of_each_form_on_a_rigid_offset(norm):
    """A rigid offset o: squared CD = 2|o|², centre |o|²; l1 CD = 2|o|, centre |o|; huber ρ_δ(|o|) per term."""
    direction = np.array([0.6, -0.8, 0.0])
    a, b = offset_pair(norm * direction, dz=0.1)
    if norm > 0.01:  # 5 cm is not far below the spacing of random points: move each point alone
        a = a.replace(p=a.p[:1])
        b = b.replace(p=b.p[:1])
    squared, l1, hub = (distance_terms(a, b, form, 0.01) for form in ("squared", "l1", "huber"))
    np.testing.assert_allclose([squared.chamfer, squared.centre_sq], [2 * norm ** 2, norm ** 2], rtol=1e-4)
    np.testing.assert_allclose([l1.chamfer, l1.centre_sq], [2 * norm, norm], rtol=1e-4)
    rho = float(huber(jnp.float32(norm), 0.01))
    np.testing.assert_allclose([hub.chamfer, hub.centre_sq], [2 * rho, rho], rtol=1e-4)
    for terms in (squared, l1, hub):  # the z term is the mean squared difference in every form
        assert float(terms.z_sq) == pytest.approx(0.01, rel=1e-4)
    assert jnp.array_equal(distance_terms(a, b).chamfer, squared.chamfer)  # the default stays the squared form


def test_set_loss_forms_values_weights_and_finite_gradients():
    rng = np.random.default_rng(8)
    target, mask = random_states(rng, 2), jnp.array([True, True])
    offset = jnp.array([0.001, 0.0, 0.0])  # 1 mm on slot 0's centre only: matching stays the identity
    pred = jax.tree_util.tree_map(lambda t, r: r.at[:2].set(t), target, random_states(rng, 3))
    pred = pred.replace(c=pred.c.at[0].add(offset))
    conf = jnp.array([9.0, 9.0, -9.0])
    centre_only = (0.0, 1.0, 0.0)
    losses = {}
    for form in DISTANCE_FORMS:
        fn = jax.jit(lambda p, c, f=form: set_loss(p, c, target, mask, distance_form=f, huber_delta=0.01,
                                                   loss_weights=centre_only))
        loss, metrics = fn(pred, conf)
        losses[form] = float(metrics["dist_loss"])
        assert float(metrics["chamfer"]) == pytest.approx(0.0, abs=1e-9)       # metrics stay squared
        assert float(metrics["centre_error"]) == pytest.approx(0.0005, rel=1e-3)  # (1 mm + 0) / 2 slots
        grads = jax.grad(lambda p, c: fn(p, c)[0], argnums=(0, 1))(pred, conf)    # slot 1 sits at distance 0
        assert all(bool(jnp.isfinite(g).all()) for g in jax.tree_util.tree_leaves(grads)), form
    np.testing.assert_allclose(losses["squared"], 1e-6 / 2, rtol=1e-3)           # |Δc|² / K
    np.testing.assert_allclose(losses["l1"], (1e-3 + 1e-6) / 2, rtol=1e-4)       # |Δc| / K (a 0 counts as 1 µm)
    np.testing.assert_allclose(losses["huber"], losses["squared"] / (2 * 0.01), rtol=1e-3)  # small error
    # default loss_weights are the matching's weights: the loss is the state distance
    _, metrics = set_loss(pred, conf, target, mask)
    assert float(metrics["dist_loss"]) == pytest.approx(200 * 1e-6 / 2, rel=1e-3)


def test_loss_gradient_at_cm_errors_is_larger_than_the_squared_forms():
    """The issue's point: at a 5 cm centre error, d(loss)/d(c) is 2·α·0.05 squared, α in the l1 / huber forms."""
    a, b = offset_pair([0.05, 0.0, 0.0])
    grad = lambda form: jax.grad(lambda c: 200 * distance_terms(a.replace(c=c), b, form, 0.01).centre_sq)(a.c)  # noqa: E731
    np.testing.assert_allclose(jnp.linalg.norm(grad("squared")), 200 * 2 * 0.05, rtol=1e-4)
    np.testing.assert_allclose(jnp.linalg.norm(grad("l1")), 200, rtol=1e-4)
    np.testing.assert_allclose(jnp.linalg.norm(grad("huber")), 200, rtol=1e-4)


def test_loss_form_settings_are_checked_and_hashable():
    from defcorn_agent.estimator.train import EstimatorTrainConfig

    identity = lambda *args: args[-2] if len(args) > 3 else args[0]  # noqa: E731
    with pytest.raises(ValueError, match="distance form"):
        make_estimator_loss(identity, identity, identity, identity, T, distance_form="l2")
    with pytest.raises(ValueError, match="huber_delta"):
        make_estimator_loss(identity, identity, identity, identity, T, distance_form="huber", huber_delta=0.0)
    with pytest.raises(ValueError, match="distance_form"):
        EstimatorTrainConfig(distance_form="cube")
    with pytest.raises(ValueError, match="loss_weights"):
        EstimatorTrainConfig(loss_weights=(1.0, 2.0))
    from_json = EstimatorTrainConfig(distance_form="huber", loss_weights=[90, 200, 0.1])  # as a stored meta has it
    assert from_json.loss_weights == (90.0, 200.0, 0.1)
    assert hash(from_json) == hash(EstimatorTrainConfig(distance_form="huber", loss_weights=(90.0, 200.0, 0.1)))
