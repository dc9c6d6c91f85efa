"""DEF diffusion: schedule, forward noising vs DDIM, slot renewal, the batched sampler, NonDM, ``estimate`` errors."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_estimator_model import CENTRE, CONFIGS, forward, inputs, params_for  # shared helpers, compiles, inits

from defcorn_agent.estimator import diffusion, model
from defcorn_agent.estimator.config import EstimatorInputError, default_config, flatten_state, unflatten_state

CFG = CONFIGS["def"]
B = 3
NO_NMS = {v: dataclasses.replace(c, nms_radius=0.0) for v, c in CONFIGS.items()}  # keep == confidence > threshold


@functools.lru_cache(maxsize=None)
def scene():
    rgb, intrinsics, extrinsics, _, _ = inputs(CFG, seed=4)
    return rgb, intrinsics, extrinsics, np.array([True, True, False])


def run(key, threshold=0.5, variant="def", configs=NO_NMS):
    rgb, intrinsics, extrinsics, mask = scene()
    return diffusion.sample(params_for(variant), key, rgb, intrinsics, extrinsics, mask, configs[variant],
                            num_samples=B, scene_center=CENTRE, threshold=threshold)


def test_cosine_schedule_and_times():
    a = diffusion.alphas_cumprod(default_config())
    assert a.shape == (100,) and np.all(np.diff(a) < 0) and a[0] > 0.999 and a[-1] < 1e-6
    times, next_times = diffusion.inference_times(default_config())
    np.testing.assert_array_equal(times, [99, 79, 59, 39, 19])
    np.testing.assert_array_equal(next_times, [79, 59, 39, 19, -1])
    times, next_times = diffusion.inference_times(default_config(variant="nondm"))
    np.testing.assert_array_equal(times, [0])
    np.testing.assert_array_equal(next_times, [-1])


def test_q_sample_and_ddim_step_agree():
    key = jax.random.PRNGKey(3)
    x0 = jax.random.normal(jax.random.PRNGKey(0), (CFG.num_slots, CFG.state_dim))
    eps = jax.random.normal(key, x0.shape)
    a = diffusion.alphas_cumprod(CFG)
    x_t = diffusion.q_sample(key, x0, 12, CFG)
    np.testing.assert_allclose(x_t, np.sqrt(a[12]) * x0 + np.sqrt(1 - a[12]) * eps, atol=1e-5)
    # Given the true x0, one DDIM step lands on the same noise at the lower level; t_next = -1 is x0.
    np.testing.assert_allclose(diffusion.ddim_step(x_t, x0, 12, 4, CFG), np.sqrt(a[4]) * x0 + np.sqrt(1 - a[4]) * eps,
                               atol=1e-4)
    np.testing.assert_allclose(diffusion.ddim_step(x_t, x0, 12, -1, CFG), x0, atol=1e-5)
    # The same on world states, in the cameras' normalised frame (T - 1 forgets the state).
    cameras = model.make_cameras(*scene()[1:], center=CENTRE)
    s0 = unflatten_state(x0, CENTRE, CFG)
    noisy = diffusion.q_sample_state(key, s0, 12, cameras, CFG)
    np.testing.assert_allclose(noisy.c, CENTRE + CFG.scene_scale * x_t[:, :3], atol=1e-5)
    far = diffusion.q_sample_state(key, s0, CFG.train_timesteps - 1, cameras, CFG)
    np.testing.assert_allclose(far.c, CENTRE + CFG.scene_scale * eps[:, :3], atol=1e-4)
    # Per-element times broadcast over the slots.
    per_slot = diffusion.q_sample(key, x0, jnp.array([12, 0, 12, 0]), CFG)
    np.testing.assert_allclose(per_slot[0], x_t[0], atol=1e-6)
    np.testing.assert_allclose(per_slot[1], np.sqrt(a[0]) * x0[1] + np.sqrt(1 - a[0]) * eps[1], atol=1e-5)


def test_renew_slots_replaces_only_low_confidence():
    key = jax.random.PRNGKey(5)
    x = jnp.full((4, 7), 3.0)
    out = np.asarray(diffusion.renew_slots(key, x, jnp.array([0.9, 0.1, 0.5, 0.7]), 0.5))
    noise = np.asarray(jax.random.normal(key, x.shape))
    np.testing.assert_array_equal(out[[0, 3]], 3.0)
    np.testing.assert_array_equal(out[[1, 2]], noise[[1, 2]])


def test_suppress_duplicates_keeps_the_most_confident_of_close_slots():
    centres = jnp.array([[0.0, 0, 0], [0.01, 0, 0], [0.1, 0, 0], [0.105, 0, 0], [0.3, 0, 0]])
    confidence = jnp.array([0.6, 0.9, 0.7, 0.8, 0.2])
    keep = jnp.array([True, True, True, True, False])
    out = np.asarray(jax.jit(diffusion.suppress_duplicates)(centres, confidence, keep, 0.02))
    np.testing.assert_array_equal(out, [False, True, False, True, False])   # slot 4 was not kept to begin with
    np.testing.assert_array_equal(diffusion.suppress_duplicates(centres, confidence, keep, 0.0), keep)


def test_estimate_ranks_sets_by_the_mean_confidence_of_their_kept_slots():
    confidence = np.array([[0.9, 0.2, 0.1], [0.6, 0.7, 0.0], [0.95, 0.0, 0.0]], np.float32)
    keep = np.array([[True, True, False], [True, True, False], [False, False, False]])
    states = jax.tree.map(lambda x: jnp.broadcast_to(jnp.arange(3.0).reshape(3, *([1] * x.ndim)), (3, *x.shape)),
                          unflatten_state(jnp.zeros((3, CFG.state_dim)), CENTRE, CFG))
    est = diffusion.Estimate(states, confidence, keep)
    np.testing.assert_allclose(est.set_scores(), [0.55, 0.65, 0.0], rtol=1e-6)   # a set keeping nothing scores 0
    best = est.ranked(2)
    np.testing.assert_array_equal(best.keep, keep[[1, 0]])
    np.testing.assert_array_equal(np.asarray(best.states.c)[:, 0, 0], [1.0, 0.0])


def test_sampler_keeps_no_two_slots_within_the_nms_radius():
    est = run(jax.random.PRNGKey(0), threshold=-1.0, configs=CONFIGS)      # every slot is above the threshold
    for c, keep in zip(np.asarray(est.states.c), np.asarray(est.keep)):
        kept = c[keep]
        gaps = np.linalg.norm(kept[:, None] - kept[None], axis=-1)[np.triu_indices(len(kept), 1)]
        assert keep.any() and np.all(gaps >= CFG.nms_radius)


def test_sampler_shapes_keep_and_determinism():
    est = run(jax.random.PRNGKey(0))
    n, m, d = CFG.num_slots, CFG.num_rep_points, CFG.z_channels
    assert est.states.z.shape == (B, n, 8, d) and est.states.c.shape == (B, n, 3) and est.states.p.shape == (B, n, m, 3)
    assert est.confidence.shape == est.keep.shape == (B, n)
    assert all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves(est))
    np.testing.assert_array_equal(est.keep, est.confidence > 0.5)
    again = run(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree_util.tree_leaves(est), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(run(jax.random.PRNGKey(1)).states.c, est.states.c)
    assert not np.allclose(est.states.c[0], est.states.c[1])   # the B sets are independent samples


def _reference(key, renew_all: bool):
    """The sampler written out step by step for set 0 of B: DDIM, and (renew_all) every slot renewed each step."""
    rgb, intrinsics, extrinsics, mask = scene()
    init_key, key = jax.random.split(jax.random.split(key, B)[0])
    x = jax.random.normal(init_key, (CFG.num_slots, CFG.state_dim))
    times, next_times = diffusion.inference_times(CFG)
    for t, t_next, step_key in zip(times, next_times, jax.random.split(key, len(times))):
        state = unflatten_state(x, CENTRE, CFG)
        x0 = forward(params_for("def"), rgb, intrinsics, extrinsics, mask, state, int(t), CFG)[2]
        x = diffusion.ddim_step(x, flatten_state(x0, CENTRE, CFG), t, t_next, CFG)
        if renew_all and t_next >= 0:
            x = jax.random.normal(step_key, x.shape)
    return x0


def test_sampler_is_ddim_with_low_confidence_slots_renewed():
    key = jax.random.PRNGKey(2)
    never = run(key, threshold=-1.0)    # every confidence is above: no slot is renewed, all kept
    always = run(key, threshold=2.0)    # none is: every slot restarts from noise each step, none kept
    assert never.keep.all() and not always.keep.any()
    assert not np.allclose(never.states.c, always.states.c)
    for est, renew in ((never, False), (always, True)):
        ref = _reference(key, renew)
        np.testing.assert_allclose(est.states.c[0], ref.c, atol=1e-4)
        np.testing.assert_allclose(est.states.z[0], ref.z, atol=1e-4)


def test_nondm_is_one_pass_from_learned_queries():
    est = run(jax.random.PRNGKey(0), variant="nondm")
    np.testing.assert_array_equal(est.states.c[0], est.states.c[1])
    cfg, params = CONFIGS["nondm"], params_for("nondm")
    queries = unflatten_state(model.learned_queries(params, cfg), CENTRE, cfg)
    _, _, x0, logits = forward(params, *scene(), queries, 0, cfg)
    np.testing.assert_allclose(est.states.c[0], x0.c, atol=1e-4)
    np.testing.assert_allclose(est.confidence[0], jax.nn.sigmoid(logits), atol=1e-5)


def test_estimate_matches_sample_and_ignores_padded_cameras():
    rgb, intrinsics, extrinsics, mask = scene()
    intrinsics, extrinsics = intrinsics.copy(), extrinsics.copy()
    intrinsics[2] = np.nan                                   # a padded view: not validated, not used
    est = diffusion.estimate(params_for("def"), rgb, intrinsics, extrinsics, mask, config=CFG,
                             key=jax.random.PRNGKey(0), num_samples=B, scene_center=CENTRE, threshold=0.5)
    np.testing.assert_allclose(est.states.c, run(jax.random.PRNGKey(0)).states.c, atol=1e-6)


def _bad_inputs():
    rgb, intrinsics, extrinsics, mask = scene()
    nan_k, inf_e, skew = intrinsics.copy(), extrinsics.copy(), extrinsics.copy()
    nan_k[0, 0] = np.nan
    inf_e[1, 0, 3] = np.inf
    skew[0, :3, :3] *= 2.0
    return {
        "no batch axis": ((rgb[0], intrinsics, extrinsics, mask), "rgb must be"),
        "wrong size": ((rgb[:, :8], intrinsics, extrinsics, mask), "expects"),
        "grey": ((rgb[..., :1], intrinsics, extrinsics, mask), "rgb must be"),
        "int32": ((rgb.astype(np.int32), intrinsics, extrinsics, mask), "dtype"),
        "nan pixels": ((np.full(rgb.shape, np.nan, np.float32), intrinsics, extrinsics, mask), "NaN"),
        "fewer cameras": ((rgb, intrinsics[:2], extrinsics[:2], mask), "3 images but 2"),
        "intrinsics shape": ((rgb, intrinsics[:, :3], extrinsics, mask), r"\(V, 4\)"),
        "extrinsics shape": ((rgb, intrinsics, extrinsics[:, :3], mask), r"\(V, 4, 4\)"),
        "nan intrinsics": ((rgb, nan_k, extrinsics, mask), "NaN or inf"),
        "inf extrinsics": ((rgb, intrinsics, inf_e, mask), "NaN or inf"),
        "not a rotation": ((rgb, intrinsics, skew, mask), "rotation"),
        "zero views": ((rgb[:0], intrinsics[:0], extrinsics[:0], None), "no views"),
        "all padded": ((rgb, intrinsics, extrinsics, np.zeros(3, bool)), "no views"),
        "mask shape": ((rgb, intrinsics, extrinsics, mask[:2]), "view_mask"),
        "mask dtype": ((rgb, intrinsics, extrinsics, mask.astype(np.float32)), "view_mask"),
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
def test_estimate_rejects_bad_inputs(case):
    args, message = _bad_inputs()[case]
    with pytest.raises(EstimatorInputError, match=message):
        diffusion.estimate(None, *args, config=CFG)


def test_estimate_rejects_bad_options():
    rgb, intrinsics, extrinsics, mask = scene()
    assert issubclass(EstimatorInputError, ValueError)
    with pytest.raises(EstimatorInputError, match="num_samples"):
        diffusion.estimate(None, rgb, intrinsics, extrinsics, mask, config=CFG, num_samples=0)
    with pytest.raises(EstimatorInputError, match="scene_center"):
        diffusion.estimate(None, rgb, intrinsics, extrinsics, mask, config=CFG, scene_center=[0.0, np.nan, 1.0])


def test_sampling_from_seeds_keeps_the_seeded_slots_and_starts_near_them():
    rgb, intrinsics, extrinsics, _ = scene()
    cameras = model.make_cameras(intrinsics[:2], extrinsics[:2])
    x0 = jax.random.normal(jax.random.PRNGKey(5), (CFG.num_slots, CFG.state_dim)) * 0.3
    seeds = unflatten_state(x0, cameras.center, CFG)
    seed_mask = jnp.arange(CFG.num_slots) < 2
    est = diffusion.sample_from_seeds(params_for("def"), jax.random.PRNGKey(0), rgb[:2], intrinsics[:2], extrinsics[:2],
                                      seeds, seed_mask, CFG, num_samples=B, first_step=CFG.diffusion_steps - 1)
    assert est.states.c.shape == (B, CFG.num_slots, 3) and np.all(np.isfinite(np.asarray(est.states.z)))
    np.testing.assert_array_equal(np.asarray(est.keep), np.broadcast_to(np.asarray(seed_mask), (B, CFG.num_slots)))
    with pytest.raises(ValueError, match="first_step"):
        diffusion.sample_from_seeds(params_for("def"), jax.random.PRNGKey(0), rgb[:2], intrinsics[:2], extrinsics[:2],
                                    seeds, seed_mask, CFG, num_samples=1, first_step=CFG.diffusion_steps)
