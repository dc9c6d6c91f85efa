"""FER-VN primitives: spherical harmonics, Wigner matrices, frames and equivariant layers."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from defcorn_agent.oricorn.equivariant import (
    FERLift, VNGate, VNPool, VNResBlock, block_inner, block_norms, canonicalize, frame_from_vectors,
    rotate_features, spherical_harmonics, vn_linear, wigner, wigner_d2,
)

TOL = 1e-5


def _rotations(n, seed):
    return jnp.asarray(Rotation.random(n, random_state=seed).as_matrix(), jnp.float32)


def test_wigner_is_an_orthogonal_representation():
    r1, r2 = _rotations(16, 0), _rotations(16, 1)
    np.testing.assert_allclose(wigner(r1 @ r2), wigner(r1) @ wigner(r2), atol=TOL)
    d = wigner(r1)
    np.testing.assert_allclose(d @ jnp.swapaxes(d, -1, -2), np.broadcast_to(np.eye(8), d.shape), atol=TOL)
    np.testing.assert_allclose(np.linalg.det(wigner_d2(r1)), 1.0, atol=TOL)
    np.testing.assert_allclose(wigner(jnp.eye(3)), np.eye(8), atol=TOL)
    np.testing.assert_allclose(d[:, :3, :3], r1)  # D1(R) = R in this basis


def test_harmonics_rotate_with_wigner():
    v = jax.random.normal(jax.random.PRNGKey(0), (16, 3)) * jnp.logspace(-3, 1, 16)[:, None]
    r = _rotations(16, 2)
    np.testing.assert_allclose(spherical_harmonics(jnp.einsum("nij,nj->ni", r, v)),
                               jnp.einsum("nij,nj->ni", wigner(r), spherical_harmonics(v)), atol=TOL)
    np.testing.assert_allclose(jnp.linalg.norm(spherical_harmonics(v)[:, 3:], axis=-1), 1.0, atol=TOL)
    np.testing.assert_allclose(spherical_harmonics(jnp.zeros(3)), np.zeros(8))  # no NaN at 0


def test_l2_harmonics_are_the_textbook_real_harmonics():
    u = np.array(jax.random.normal(jax.random.PRNGKey(1), (32, 3)))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    x, y, z = u.T
    c15, c5 = 0.5 * np.sqrt(15 / np.pi), 0.25 * np.sqrt(5 / np.pi)
    textbook = np.stack([c15 * x * y, c15 * y * z, c5 * (3 * z * z - 1), c15 * x * z, 0.5 * c15 * (x * x - y * y)], -1)
    y_all = np.asarray(spherical_harmonics(jnp.asarray(u)))
    np.testing.assert_allclose(y_all[:, 3:], np.sqrt(4 * np.pi / 5) * textbook, atol=TOL)
    np.testing.assert_allclose(y_all[:, :3], u, atol=TOL)


def test_rotate_features_and_invariants():
    x = jax.random.normal(jax.random.PRNGKey(2), (4, 8, 5))
    r = _rotations(4, 3)
    rx = rotate_features(r, x)
    np.testing.assert_allclose(rx, wigner(r) @ x, atol=TOL)
    np.testing.assert_allclose(block_norms(rx), block_norms(x), atol=TOL)
    np.testing.assert_allclose(block_inner(rx, rotate_features(r, 2 * x + 1)), block_inner(x, 2 * x + 1), atol=1e-4)
    assert not np.allclose(block_inner(rx, x), block_inner(x, x), atol=1e-2)  # inner needs both rotated


def test_frame_is_an_equivariant_rotation_and_finite_when_degenerate():
    a, b = jax.random.normal(jax.random.PRNGKey(3), (2, 16, 3))
    r = _rotations(16, 4)
    frame = frame_from_vectors(a, b, 1e-3)  # orthonormal up to the O((eps/|v|)^2) shrinkage
    np.testing.assert_allclose(frame @ jnp.swapaxes(frame, -1, -2), np.broadcast_to(np.eye(3), frame.shape), atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(frame), 1.0, atol=1e-4)
    moved = frame_from_vectors(jnp.einsum("nij,nj->ni", r, a), jnp.einsum("nij,nj->ni", r, b), 1e-3)
    np.testing.assert_allclose(moved, r @ frame, atol=TOL)
    x = jax.random.normal(jax.random.PRNGKey(4), (16, 8, 5))
    np.testing.assert_allclose(canonicalize(rotate_features(r, x), moved), canonicalize(x, frame), atol=1e-4)
    degenerate = frame_from_vectors(a, 2 * a, 1e-3)
    assert np.all(np.isfinite(degenerate))
    np.testing.assert_allclose(degenerate[..., 1:], 0.0, atol=1e-2)
    assert np.all(np.isfinite(frame_from_vectors(jnp.zeros(3), jnp.zeros(3), 1e-3)))


class _Stack(nn.Module):
    """Every equivariant layer in a row: lift a cloud of vectors, gate, ResNet, pool, linear."""

    @nn.compact
    def __call__(self, v):
        lift = FERLift(6, 8, 0.1)
        x = lift(v) + lift(v[:, None, :] - v[None, :4, :], neighbour_mean=True)   # (N, 8, 6)
        x = VNResBlock()(VNGate()(vn_linear(6)(x)))
        return vn_linear(3)(VNPool()(x))                                           # (8, 3)


def test_layers_are_equivariant():
    v = jax.random.normal(jax.random.PRNGKey(5), (10, 3)) * 0.1
    model = _Stack()
    params = jax.jit(model.init)(jax.random.PRNGKey(6), v)
    apply = jax.jit(model.apply)
    out = apply(params, v)
    assert out.shape == (8, 3) and float(jnp.abs(out).max()) > 1e-3
    for r in _rotations(3, 7):
        np.testing.assert_allclose(apply(params, v @ r.T), wigner(r) @ out, atol=1e-5)


def test_neighbour_mean_lift_is_the_mean_of_the_lifts():
    """FERLift(neighbour_mean=True) takes the mean before the radial function's last layer (never
    forming the per-neighbour lifts): it must equal the mean of the per-neighbour lifts."""
    offsets = jax.random.normal(jax.random.PRNGKey(8), (10, 5, 3)) * 0.05      # (N, K, 3)
    lift = FERLift(6, 8, 0.1)
    params = lift.init(jax.random.PRNGKey(9), offsets, neighbour_mean=True)
    mean_first = lift.apply(params, offsets, neighbour_mean=True)                # (N, 8, 6)
    each = lift.apply(params, offsets)                                           # (N, K, 8, 6)
    assert mean_first.shape == (10, 8, 6) and float(jnp.abs(mean_first).max()) > 1e-3
    np.testing.assert_allclose(mean_first, each.mean(axis=1), atol=1e-6)
