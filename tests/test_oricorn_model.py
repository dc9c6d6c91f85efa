"""oriCORN networks: encoder equivariance, decoder invariance, symmetry, shapes, batching, jit."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from defcorn_agent.oricorn import (
    ObjectState, collision, default_config, encode, encode_batch, init_params, occupancy, pairwise_collision,
    plane, plane_batch, ray, small_config,
)
from defcorn_agent.oricorn.equivariant import wigner
from defcorn_agent.oricorn.model import Encoder

CFG = small_config()
TOL = 1e-4
ENCODE = jax.jit(functools.partial(encode, config=CFG))
OCC = jax.jit(functools.partial(occupancy, config=CFG))
RAY = jax.jit(functools.partial(ray, config=CFG))
COL = jax.jit(functools.partial(collision, config=CFG))
PLANE = jax.jit(functools.partial(plane, config=CFG))


def _motion(seed):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(Rotation.random(random_state=seed).as_matrix(), jnp.float32),
            jnp.asarray(rng.normal(size=3), jnp.float32))


def _cloud(seed, num_points=512):
    """An asymmetric blob: an ellipsoid surface with a bump, its mean, 32 interior points."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(num_points, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    radius = 1.0 + 0.5 * np.exp(-8 * np.sum((u - [0.6, 0.0, 0.8]) ** 2, -1))
    points = u * radius[:, None] * [0.08, 0.05, 0.03] + rng.normal(size=3) * 0.2
    centroid = points.mean(0)
    rep = centroid + (points[rng.choice(num_points, 32)] - centroid) * rng.uniform(0.2, 0.8, (32, 1))
    return tuple(jnp.asarray(x, jnp.float32) for x in (points, centroid, rep))


def _moved(points, centroid, rep, rotation, translation):
    return points @ rotation.T + translation, rotation @ centroid + translation, rep @ rotation.T + translation


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(0), CFG)


@pytest.fixture(scope="module")
def states(params):
    return ENCODE(params, *_cloud(0)), ENCODE(params, *_cloud(1))


def test_default_config_shapes_and_size():
    cfg = default_config()
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    assert 100_000 < count < 2_000_000, count                      # a few MB of float32
    s = jax.eval_shape(lambda p: encode(p, *_cloud(0), config=cfg), shapes)
    assert (s.z.shape, s.c.shape, s.p.shape) == ((8, 32), (3,), (32, 3))
    shape_of = lambda fn, *args: jax.eval_shape(functools.partial(fn, config=cfg), shapes, s, *args)
    q, v = jax.ShapeDtypeStruct((7, 3), jnp.float32), jax.ShapeDtypeStruct((3,), jnp.float32)
    assert shape_of(occupancy, q).shape == (7,)
    out = shape_of(ray, q, q)
    assert (out.hit.shape, out.depth.shape, out.normal.shape) == ((7,), (7,), (7, 3))
    assert shape_of(collision, s).shape == ()
    assert shape_of(plane, v, v).shape == ()

@pytest.mark.parametrize("seed", [1, 2])
def test_encoder_is_equivariant(params, states, seed):
    rotation, translation = _motion(seed)
    s = states[0]
    moved = ENCODE(params, *_moved(*_cloud(0), rotation, translation))
    expected = s.transform(rotation, translation)
    assert float(jnp.abs(s.z).max()) > 1e-2 and not np.allclose(moved.z, s.z, atol=1e-2)
    np.testing.assert_allclose(moved.z, expected.z, atol=TOL)
    np.testing.assert_allclose(moved.c, expected.c, atol=TOL)
    np.testing.assert_allclose(moved.p, expected.p, atol=TOL)
    shifted = ENCODE(params, *_moved(*_cloud(0), jnp.eye(3), translation))
    np.testing.assert_allclose(shifted.z, s.z, atol=TOL)             # z is translation-invariant


@pytest.mark.parametrize("seed", [3, 4])
def test_decoders_are_invariant(params, states, seed):
    rotation, translation = _motion(seed)
    a, b = states
    ma, mb = a.transform(rotation, translation), b.transform(rotation, translation)
    key = jax.random.PRNGKey(seed)
    queries = a.c + 0.08 * jax.random.normal(key, (64, 3))
    dirs = jax.random.normal(jax.random.fold_in(key, 1), (64, 3))
    dirs /= jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    move = lambda x: x @ rotation.T + translation

    np.testing.assert_allclose(OCC(params, ma, move(queries)), OCC(params, a, queries), atol=TOL)
    out, moved_out = RAY(params, a, queries, dirs), RAY(params, ma, move(queries), dirs @ rotation.T)
    np.testing.assert_allclose(moved_out.hit, out.hit, atol=TOL)
    np.testing.assert_allclose(moved_out.depth, out.depth, atol=TOL)
    np.testing.assert_allclose(moved_out.normal, out.normal @ rotation.T, atol=TOL)   # the normal rotates
    np.testing.assert_allclose(COL(params, ma, mb), COL(params, a, b), atol=TOL)
    normal = jnp.array([0.2, -0.3, 0.9])
    np.testing.assert_allclose(PLANE(params, ma, move(a.c), rotation @ normal), PLANE(params, a, a.c, normal), atol=TOL)
    assert np.std(np.asarray(out.hit)) > 1e-4 and np.std(np.asarray(OCC(params, a, queries))) > 1e-4


def test_collision_is_symmetric_and_defined_for_coincident_centres(params, states):
    a, b = states
    np.testing.assert_allclose(COL(params, a, b), COL(params, b, a), atol=TOL)
    nested = ObjectState(z=b.z, c=a.c, p=b.p - b.c + a.c)                # c_A == c_B
    rotation, translation = _motion(5)
    logit = COL(params, a, nested)
    assert np.isfinite(logit)
    np.testing.assert_allclose(COL(params, a.transform(rotation, translation), nested.transform(rotation, translation)),
                               logit, atol=TOL)
    single_part = ObjectState(z=b.z, c=b.c, p=jnp.broadcast_to(b.c, b.p.shape))   # p all at c
    both_single = ObjectState(z=a.z, c=a.c, p=jnp.broadcast_to(a.c, a.p.shape))
    single_logit = COL(params, both_single, single_part)
    np.testing.assert_allclose(COL(params, both_single.transform(rotation, translation),
                                   single_part.transform(rotation, translation)), single_logit, atol=TOL)
    np.testing.assert_allclose(COL(params, single_part, both_single), single_logit, atol=TOL)


def test_batched_helpers_match_single_calls(params, states):
    clouds = [_cloud(seed, num_points=128) for seed in range(3)]
    batch = jax.jit(functools.partial(encode_batch, config=CFG))(params, *(jnp.stack(x) for x in zip(*clouds)))
    assert batch.z.shape == (3, 8, CFG.z_channels)
    np.testing.assert_allclose(batch.z[1], ENCODE(params, *clouds[1]).z, atol=TOL)
    others = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    logits = jax.jit(functools.partial(pairwise_collision, config=CFG))(params, batch, others)
    assert logits.shape == (3, 2)
    np.testing.assert_allclose(logits[2, 1], COL(params, jax.tree_util.tree_map(lambda x: x[2], batch), states[1]),
                               atol=TOL)
    points, normals = jnp.zeros((4, 3)), jnp.eye(3)[jnp.array([2, 2, 0, 1])]
    heights = jax.jit(functools.partial(plane_batch, config=CFG))(params, batch, points, normals)
    assert heights.shape == (3, 4)
    np.testing.assert_allclose(heights[0, 3], PLANE(params, jax.tree_util.tree_map(lambda x: x[0], batch),
                                                    points[3], normals[3]), atol=TOL)


def test_default_width_encoder_is_equivariant():
    encoder = Encoder(default_config())
    points, centroid, _ = _cloud(6)
    variables = jax.jit(encoder.init)(jax.random.PRNGKey(1), points, centroid)
    apply = jax.jit(encoder.apply)
    rotation, translation = _motion(7)
    z = apply(variables, points, centroid)
    moved = apply(variables, points @ rotation.T + translation, rotation @ centroid + translation)
    assert z.shape == (8, 32)
    np.testing.assert_allclose(moved, wigner(rotation) @ z, atol=TOL)
