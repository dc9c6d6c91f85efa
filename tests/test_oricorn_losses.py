"""oriCORN pre-training loss and steps on a tiny analytic data set of ellipsoid pairs."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from defcorn_agent.oricorn import small_config
from defcorn_agent.oricorn.losses import create_train_state, eval_step, train_step
from defcorn_env.geometry import object_below_plane

CFG = small_config()


def _unit(rng, *shape):
    v = rng.normal(size=shape + (3,))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ellipsoid_pair_batch(rng: np.random.Generator, num_pairs=8, num_points=64, queries=32, rays=16, planes=8,
                         rep_points=32) -> dict:
    """Pairs of randomly oriented ellipsoids near contact, with analytic labels.

    Ellipsoid {x : (x - c)^T A^-1 (x - c) <= 1}, A = R diag(axes^2) R^T. Its one convex part puts
    every representative point at c (as the data generator does), so the shape is only in z.
    Collision: the Perram-Wertheim contact function max_l l (1 - l) e^T ((1 - l) A + l B)^-1 e < 1.
    """
    shape = (num_pairs, 2)
    axes = rng.uniform(0.02, 0.1, shape + (3,))
    rot = Rotation.random(num_pairs * 2, random_state=rng).as_matrix().reshape(shape + (3, 3))
    half = rot * axes[..., None, :]                                   # x = c + half @ unit-sphere point
    a_mat = half @ np.swapaxes(half, -1, -2)
    a_inv = np.linalg.inv(a_mat)
    scale = np.cbrt(np.prod(axes, -1))                                # radius of the same volume
    gap = (scale[:, 0] + scale[:, 1]) * rng.uniform(0.6, 1.6, num_pairs)
    centre = rng.uniform(-0.2, 0.2, (num_pairs, 3))
    centre = np.stack([centre, centre + gap[:, None] * _unit(rng, num_pairs)], axis=1)     # (B, 2, 3)
    c = centre[:, :, None, :]
    to_world = lambda u: c + np.einsum("bkij,bknj->bkni", half, u)   # unit sphere -> surface
    points = to_world(_unit(rng, *shape, num_points))
    normals = np.einsum("bkij,bknj->bkni", a_inv, points - c)
    inside = lambda x: np.einsum("bkni,bkij,bknj->bkn", x - c, a_inv, x - c) < 1.0
    occ_q = to_world(_unit(rng, *shape, queries) * rng.uniform(0.4, 1.6, shape + (queries, 1)))
    dirs = _unit(rng, *shape, rays)
    origins = to_world(_unit(rng, *shape, rays) * rng.uniform(0.5, 1.5, shape + (rays, 1))) - 0.5 * dirs
    # Ray-ellipsoid: |o' + t d'|^2 = 1 in the unit-sphere coordinates o' = H^-1 (o - c), d' = H^-1 d.
    h_inv = np.linalg.inv(half)
    o_l, d_l = np.einsum("bkij,bknj->bkni", h_inv, origins - c), np.einsum("bkij,bknj->bkni", h_inv, dirs)
    qa, qb, qc = np.sum(d_l * d_l, -1), np.sum(o_l * d_l, -1), np.sum(o_l * o_l, -1) - 1.0
    disc = qb * qb - qa * qc
    hit = disc > 0
    depth = np.where(hit, (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa, 0.0)
    ray_normal = np.einsum("bkij,bknj->bkni", a_inv, origins + depth[..., None] * dirs - c) * hit[..., None]
    plane_n = _unit(rng, *shape, planes)
    support = np.sqrt(np.einsum("bkni,bkij,bknj->bkn", plane_n, a_mat, plane_n))   # max_x (x - c) . n
    offset = rng.uniform(-2.5, 0.5, shape + (planes,)) * support     # plane point = c + offset n
    lam = np.linspace(0.0, 1.0, 65)[1:-1]
    e = centre[:, 1] - centre[:, 0]
    mixed = (1 - lam)[:, None, None, None] * a_mat[None, :, 0] + lam[:, None, None, None] * a_mat[None, :, 1]
    contact = lam[:, None] * (1 - lam)[:, None] * np.einsum("bi,lbij,bj->lb", e, np.linalg.inv(mixed), e)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)
    batch = dict(
        points=points, normals=unit(normals), centroid=centre, rep_points=np.broadcast_to(c, shape + (rep_points, 3)),
        occ_queries=occ_q, occ_labels=inside(occ_q), ray_origins=origins, ray_dirs=dirs, ray_hit=hit,
        ray_depth=depth, ray_normal=np.where(hit[..., None], unit(ray_normal + 1e-12), 0.0),
        plane_points=c + offset[..., None] * plane_n, plane_normals=plane_n, plane_labels=offset > -support,
        collision=contact.max(0) < 1.0,
    )
    return {k: jnp.asarray(v) if v.dtype == bool else jnp.asarray(v, jnp.float32) for k, v in batch.items()}


def test_ellipsoid_labels_are_consistent():
    batch = {k: np.asarray(v) for k, v in ellipsoid_pair_batch(np.random.default_rng(0), num_pairs=64).items()}
    for key in ("occ_labels", "ray_hit", "plane_labels", "collision"):
        assert 0.2 < batch[key].mean() < 0.8, key
    hit = batch["ray_hit"]
    hit_points = batch["ray_origins"] + batch["ray_depth"][..., None] * batch["ray_dirs"]
    dist = np.linalg.norm(hit_points[:, :, :, None] - batch["points"][:, :, None], axis=-1).min(-1)
    assert np.median(dist[hit]) < 0.02                                    # hits lie on the surface
    np.testing.assert_allclose(np.linalg.norm(batch["ray_normal"][hit], axis=-1), 1.0, atol=1e-5)
    assert np.all(np.sum(batch["ray_normal"][hit] * batch["ray_dirs"][hit], -1) < 1e-6)    # facing the ray
    below = jax.vmap(jax.vmap(jax.vmap(object_below_plane, (None, 0, 0))))(
        batch["points"], batch["plane_points"], batch["plane_normals"])
    assert np.mean(np.asarray(below) == batch["plane_labels"]) > 0.9     # the env's label, on samples
    far = np.linalg.norm(batch["centroid"][:, 1] - batch["centroid"][:, 0], axis=-1) > 0.2
    assert not np.any(batch["collision"][far])


@pytest.fixture(scope="module")
def start():
    """A fresh train state and its metrics on a held-out batch."""
    state = create_train_state(jax.random.PRNGKey(0), CFG)
    held_out = ellipsoid_pair_batch(np.random.default_rng(1), num_pairs=32)
    return state, held_out, eval_step(state.params, held_out, CFG)


def test_loss_is_the_weighted_sum_of_finite_terms(start):
    _, _, metrics = start
    for key in ("occ", "ray", "col", "plane"):
        assert 0.0 <= metrics[key + "_acc"] <= 1.0 and 0.3 < metrics[key + "_loss"] < 1.5   # ~log 2 at init
    expected = sum(getattr(CFG, "lambda_" + k) * metrics[k + "_loss"]
                   for k in ("occ", "ray", "col", "plane", "depth", "normal"))
    np.testing.assert_allclose(metrics["loss"], expected, rtol=1e-5)


def test_smoke_training_reduces_loss(start):
    state, held_out, before = start
    rng = np.random.default_rng(2)
    for _ in range(150):
        state, metrics = train_step(state, ellipsoid_pair_batch(rng))
        assert np.isfinite(metrics["loss"])
    after = eval_step(state.params, held_out, CFG)
    assert after["loss"] < 0.7 * before["loss"], (before, after)
    assert after["occ_acc"] > 0.75 and after["plane_acc"] > 0.75, after
