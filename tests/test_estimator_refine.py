"""Silhouette refinement: soft IoU, the rigid correction, recovery of a displaced sphere, top-H, the real f_ray."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from defcorn_agent.estimator.refine import axis_angle_matrix, refine, rigid_correction, soft_iou
from defcorn_agent.estimator.render import pool_masks, render_masks
from defcorn_agent.oricorn import ObjectState
from defcorn_agent.oricorn import model as oricorn_model
from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.equivariant import block_norms
from test_estimator_render import HEIGHT, TARGET, WIDTH, cameras, sphere_ray, sphere_states

TRUE_CENTRE = TARGET + np.array([0.02, -0.01, 0.0])
RADIUS = 0.05
DIRECTIONS = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 1.0, -1.0]])
OFFSETS = 0.03 * DIRECTIONS / np.linalg.norm(DIRECTIONS, axis=1, keepdims=True)   # 3 cm off the truth


def test_soft_iou():
    iou = jax.jit(soft_iou)
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(size=(3, 8, 10)), jnp.float32)
    views = jnp.ones(3, bool)
    np.testing.assert_allclose(iou((a > 0.5) * 1.0, (a > 0.5) * 1.0, views), 1.0, atol=1e-6)
    left = jnp.zeros((3, 8, 10)).at[:, :, :5].set(1.0)
    assert float(iou(left, 1.0 - left, views)) < 1e-6
    np.testing.assert_allclose(iou(left, left.at[:, :4, :].set(0.0), views), 0.5, atol=1e-6)
    garbage = a.at[2].set(jnp.nan)
    masked = jnp.array([True, True, False])
    np.testing.assert_allclose(iou(a, garbage, masked), iou(a[:2], a[:2], jnp.ones(2, bool)), rtol=1e-6)
    grad = jax.grad(lambda p: iou(p, garbage, masked))(a)
    assert np.all(np.isfinite(grad)) and np.all(grad[2] == 0.0)


def test_axis_angle_and_rigid_correction():
    w = np.array([[0.3, -0.2, 0.5], [0.0, 0.0, 0.0], [1e-5, 0.0, -2e-5]])
    np.testing.assert_allclose(jax.jit(axis_angle_matrix)(jnp.asarray(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-6)
    jacobians = jax.jit(lambda x: (jax.jacfwd(axis_angle_matrix)(x), jax.jacrev(axis_angle_matrix)(x)))
    jac_fwd, jac_rev = jacobians(jnp.zeros(3))
    np.testing.assert_allclose(jac_fwd[..., 2], [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-6)   # skew generator
    np.testing.assert_allclose(jac_rev, jac_fwd, atol=1e-6)
    rng = np.random.default_rng(1)
    states = ObjectState(z=jnp.asarray(rng.normal(size=(2, 8, 4)), jnp.float32),
                         c=jnp.asarray(rng.normal(size=(2, 3)), jnp.float32),
                         p=jnp.asarray(rng.normal(size=(2, 5, 3)), jnp.float32))
    motion = jnp.asarray(np.concatenate([rng.normal(size=(2, 3)) * 0.1, w[:2]], axis=1), jnp.float32)
    rot = jnp.asarray(Rotation.from_rotvec(w[:2]).as_matrix(), jnp.float32)
    moved, same = jax.jit(lambda s, m: (rigid_correction(s, m), s.transform(rot, s.c + m[:, :3] - jnp.einsum(
        "nij,nj->ni", rot, s.c))))(states, motion)
    np.testing.assert_allclose(moved.c, states.c + motion[:, :3], atol=1e-6)       # rotation about c itself
    expected_p = np.einsum("nij,nmj->nmi", rot, states.p - states.c[:, None]) + (states.c + motion[:, :3])[:, None]
    np.testing.assert_allclose(moved.p, expected_p, atol=1e-5)
    np.testing.assert_allclose(moved.z, same.z, atol=1e-5)


def _sphere_sets(offsets):
    """Sets of two slots (B, 2): a sphere displaced by each offset, and a padded slot."""
    centres = np.stack([np.stack([TRUE_CENTRE + o, TARGET + [0.0, 0.0, 0.2]]) for o in offsets])
    states = jax.vmap(lambda c: sphere_states(c, jnp.array([RADIUS, 0.07])))(jnp.asarray(centres, jnp.float32))
    return states, jnp.tile(jnp.array([True, False]), (len(offsets), 1))


@pytest.fixture(scope="module")
def scene():
    intrinsics, extrinsics = cameras(3)
    truth = sphere_states([TRUE_CENTRE], [RADIUS])
    target = render_masks(sphere_ray, truth, jnp.array([True]), intrinsics, extrinsics, HEIGHT, WIDTH).foreground
    view_mask = jnp.array([True, True, True, False])                       # a padded fourth view of garbage
    intrinsics = np.concatenate([intrinsics, np.zeros((1, 4), np.float32)])
    extrinsics = np.concatenate([extrinsics, np.full((1, 4, 4), np.nan, np.float32)])
    target = jnp.concatenate([target, jnp.full((1, HEIGHT, WIDTH), jnp.nan)])
    return target, intrinsics, extrinsics, view_mask


def test_refine_recovers_displaced_sphere(scene):
    states, object_mask = _sphere_sets(OFFSETS)
    result = refine(sphere_ray, states, object_mask, *scene, steps=100, lr=4e-3, stride=2, top_h=3)
    assert result.states.c.shape == (4, 2, 3) and result.iou.shape == (4,) and result.history.shape == (4, 100)
    before = np.linalg.norm(states.c[:, 0] - TRUE_CENTRE, axis=1)
    after = np.linalg.norm(result.states.c[:, 0] - TRUE_CENTRE, axis=1)
    np.testing.assert_allclose(before, 0.03, rtol=1e-4)
    assert np.all(after < 0.3 * before), after
    # The pooled target has soft block edges, so even the truth scores below 1 against the stride-2 render.
    truth = render_masks(sphere_ray, sphere_states([TRUE_CENTRE], [RADIUS]), jnp.array([True]), *scene[1:3],
                         HEIGHT, WIDTH, 2)
    best = soft_iou(truth.foreground, pool_masks(scene[0], 2), scene[3])
    assert np.all(result.iou > result.history[:, 0] + 0.2) and np.all(result.iou > best - 0.01), (result.iou, best)
    radius = np.linalg.norm(result.states.p[:, 0, 0] - result.states.c[:, 0], axis=-1)
    np.testing.assert_allclose(radius, RADIUS, rtol=1e-5)                     # rigid: the radius is kept
    np.testing.assert_allclose(result.states.c[:, 1], states.c[:, 1], atol=1e-7)   # padded slot untouched
    np.testing.assert_array_equal(result.top, np.argsort(-np.asarray(result.iou))[:3])
    np.testing.assert_array_equal(result.best().c, result.states.c[result.top])


def test_top_h_ranks_sets_by_final_iou(scene):
    offsets = np.array([[0.0, 0.0, 0.25], [0.0, 0.02, 0.0], [0.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    states, object_mask = _sphere_sets(offsets)
    result = jax.jit(functools.partial(refine, sphere_ray, steps=2, top_h=2))(states, object_mask, *scene)
    assert np.all(np.diff(np.asarray(result.iou)[np.asarray(result.top)]) <= 0)
    np.testing.assert_array_equal(result.top, [2, 1])                          # nearest starts first
    assert result.best().c.shape == (2, 2, 3)
    with pytest.raises(ValueError, match="top_h"):
        refine(sphere_ray, states, object_mask, *scene, steps=2, top_h=5)


def test_refine_with_oricorn_ray_decoder():
    config = small_config()
    rng = np.random.default_rng(0)
    c = TARGET + rng.normal(scale=0.05, size=(2, 3, 3))
    states = ObjectState(z=jnp.asarray(rng.normal(size=(2, 3, 8, config.z_channels)), jnp.float32),
                         c=jnp.asarray(c, jnp.float32),
                         p=jnp.asarray(c[:, :, None] + rng.normal(scale=0.03, size=(2, 3, 6, 3)), jnp.float32))
    one = jax.tree.map(lambda x: x[0, 0], states)
    # Random parameters of f_ray only (init_params would also compile the encoder, for seconds).
    init = jax.jit(lambda key: oricorn_model.Oricorn(config).init(key, one, one.p, one.p, method="ray"))
    params = init(jax.random.PRNGKey(0))["params"]
    ray_fn = functools.partial(oricorn_model.ray, params, config=config)
    intrinsics, extrinsics = cameras(2)
    object_mask = jnp.array([[True, True, False], [True, False, True]])
    target = jnp.asarray(rng.uniform(size=(2, HEIGHT // 4, WIDTH // 4)), jnp.float32)       # 12 x 16 images
    result = refine(ray_fn, states, object_mask, target, intrinsics / 4, extrinsics, None, steps=3, z_lr=1e-3,
                    stride=2, top_h=1)
    assert result.states.z.shape == states.z.shape and result.states.p.shape == states.p.shape
    assert result.iou.shape == (2,) and result.top.shape == (1,) and result.history.shape == (2, 3)
    for leaf in jax.tree.leaves(result):
        assert np.all(np.isfinite(leaf))
    moved = np.abs(np.asarray(result.states.c - states.c)).max(axis=-1)
    assert np.all(moved[np.asarray(object_mask)] > 1e-4) and np.all(moved[~np.asarray(object_mask)] < 1e-7)
    shape_change = np.abs(np.asarray(block_norms(result.states.z) - block_norms(states.z))).max(axis=-1)
    assert np.all(shape_change[np.asarray(object_mask)] > 1e-4)               # z refined beyond rotation (z_lr)
    assert np.all(shape_change[~np.asarray(object_mask)] < 1e-5)
