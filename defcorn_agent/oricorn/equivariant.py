"""SO(3)-equivariant building blocks (FER-VN): spherical harmonics, Wigner matrices, VN layers.

Features have layout (..., F, C): F = 8 rows (rows 0-2 the l=1 block, rows 3-7 the l=2 block), C
channels. A rotation R acts on the rows by ``wigner(R)`` = block-diag(D1(R), D2(R)); layers mix
channels only (no bias), so they commute with it. Basis: Y1(v) = v (so D1(R) = R) and Y2 the real
l=2 harmonics in the order m = -2..2 (xy, yz, 3z^2-1, xz, x^2-y^2), both scaled to unit norm on
the unit sphere (textbook real harmonics times sqrt(4 pi / (2l + 1))).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Contractions over the F rows or over coordinates run in full float32: with the GPU default
# (TF32) an H100 re-encoded a rotated cloud 3e-2 (relative) away from the rotated z, vs 1e-5.
EXACT = jax.lax.Precision.HIGHEST
BLOCKS = (slice(0, 3), slice(3, 8))

_S2, _S6 = np.sqrt(0.5), np.sqrt(1.0 / 6.0)
# Orthonormal (Frobenius) basis of symmetric traceless 3x3 matrices, in the order of Y2.
L2_BASIS = np.array([
    [[0, _S2, 0], [_S2, 0, 0], [0, 0, 0]],                 # xy
    [[0, 0, 0], [0, 0, _S2], [0, _S2, 0]],                 # yz
    [[-_S6, 0, 0], [0, -_S6, 0], [0, 0, 2 * _S6]],         # 3z^2 - 1
    [[0, 0, _S2], [0, 0, 0], [_S2, 0, 0]],                 # xz
    [[_S2, 0, 0], [0, -_S2, 0], [0, 0, 0]],                # x^2 - y^2
], dtype=np.float32)
_Y2_SCALE = np.sqrt(1.5)  # |v v^T - I/3|_F = sqrt(2/3) for a unit v


def safe_norm(v: jax.Array, eps: float = 1e-6) -> jax.Array:
    """sqrt(|v|^2 + eps^2) over the last axis: (..., 3) -> (...); smooth at 0."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + eps * eps)


def safe_normalize(v: jax.Array, eps: float = 1e-6) -> jax.Array:
    """v / sqrt(|v|^2 + eps^2): the unit vector for |v| >> eps, shrinking to 0 (never NaN) below."""
    return v / safe_norm(v, eps)[..., None]


def spherical_harmonics(v: jax.Array, eps: float = 1e-6) -> jax.Array:
    """[Y1(v^), Y2(v^)] of the direction of v: (..., 3) -> (..., 8); exactly Y(Rv) = wigner(R) Y(v)."""
    u = safe_normalize(v, eps)
    y2 = _Y2_SCALE * jnp.einsum("iab,...a,...b->...i", L2_BASIS, u, u, precision=EXACT)
    return jnp.concatenate([u, y2], axis=-1)


def wigner_d2(m: jax.Array) -> jax.Array:
    """(..., 3, 3) -> (..., 5, 5): D2(M)_ij = tr(B_i M B_j M^T), the action S -> M S M^T on Y2.

    Orthogonal for a rotation; defined (and continuous) for any matrix, which keeps degenerate
    frames finite. D2(M R) = D2(M) D2(R) holds for any M when R is orthogonal.
    """
    return jnp.einsum("iab,...bc,jcd,...ad->...ij", L2_BASIS, m, L2_BASIS, m, precision=EXACT)


def wigner(m: jax.Array) -> jax.Array:
    """Block-diagonal (..., 8, 8) action diag(D1(M) = M, D2(M)) on the F rows of a feature."""
    zeros = jnp.zeros(m.shape[:-2] + (3, 5), m.dtype)
    return jnp.concatenate([jnp.concatenate([m, zeros], axis=-1),
                            jnp.concatenate([jnp.swapaxes(zeros, -1, -2), wigner_d2(m)], axis=-1)], axis=-2)


def rotate_features(m: jax.Array, x: jax.Array) -> jax.Array:
    """wigner(m) @ x for m (..., 3, 3), x (..., F, C), applied block by block (no zero blocks)."""
    return jnp.concatenate([jnp.matmul(m, x[..., BLOCKS[0], :], precision=EXACT),
                            jnp.matmul(wigner_d2(m), x[..., BLOCKS[1], :], precision=EXACT)], axis=-2)


def canonicalize(x: jax.Array, frame: jax.Array) -> jax.Array:
    """Features (..., F, C) expressed in a frame (..., 3, 3) whose columns are its axes: D(U^T) x.

    Invariant when the frame is built equivariantly from the same inputs (U -> R U, x -> D(R) x).
    """
    return rotate_features(jnp.swapaxes(frame, -1, -2), x)


def frame_from_vectors(a: jax.Array, b: jax.Array, eps: float) -> jax.Array:
    """Gram-Schmidt frame (..., 3, 3) with columns [a^, b^ (a-orthogonal part), a^ x b^].

    Equivariant: frame(Ra, Rb) = R frame(a, b). Where a (or b's part orthogonal to a) is shorter
    than ``eps`` the corresponding axes shrink smoothly to zero instead of becoming NaN.
    """
    u1 = safe_normalize(a, eps)
    u2 = safe_normalize(b - jnp.sum(b * u1, axis=-1, keepdims=True) * u1, eps)
    return jnp.stack([u1, u2, jnp.cross(u1, u2)], axis=-1)


def block_inner(a: jax.Array, b: jax.Array) -> jax.Array:
    """Per-block inner products over the F rows: (..., F, C) x (..., F, C) -> (..., 2, C), invariant."""
    return jnp.stack([jnp.sum(a[..., s, :] * b[..., s, :], axis=-2) for s in BLOCKS], axis=-2)


def block_norms(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """Per-block, per-channel norms (..., F, C) -> (..., 2 C), invariant and smooth at 0."""
    sq = block_inner(x, x)
    return jnp.sqrt(sq + eps * eps).reshape(sq.shape[:-2] + (-1,))


def fer_lift(y: jax.Array, g: jax.Array) -> jax.Array:
    """FER lift [Y1 (x) g1, Y2 (x) g2]: y (..., 8), g (..., 2, C) -> (..., 8, C)."""
    return jnp.concatenate([jnp.einsum("...f,...c->...fc", y[..., s], g[..., l, :], precision=EXACT)
                            for l, s in enumerate(BLOCKS)], axis=-2)


def scale_blocks(x: jax.Array, scale: jax.Array) -> jax.Array:
    """Each block's rows of x (..., F, C) times that block's row of scale (..., 2, C), by broadcasting
    (a gather of the scale rows would make the backward pass a scatter-add)."""
    return jnp.concatenate([x[..., s, :] * scale[..., l:l + 1, :] for l, s in enumerate(BLOCKS)], axis=-2)


def vn_norm(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """Equivariant layer norm: (..., F, C) divided by its RMS over (F, C)."""
    return x * jax.lax.rsqrt(jnp.mean(x * x, axis=(-2, -1), keepdims=True) + eps)


def vn_linear(features: int, name: str | None = None) -> nn.Dense:
    """Channel-mixing linear map of (..., F, C) features: no bias, so it commutes with rotations."""
    return nn.Dense(features, use_bias=False, precision=EXACT, name=name)


class RadialOut(nn.Module):
    """The last (linear) layer of FERLift's radial function, with the lift and the neighbour mean.

    Holds the parameters of ``nn.Dense(2 C)`` (kernel (H, 2C), bias (2C,)). Without a neighbour axis:
    fer_lift(y, h W + b). With one, y (..., K, 8), h (..., K, H): the mean over K is taken before the
    layer, mean_k Y_l(k) (x) h_k W_l + mean_k Y_l(k) (x) b_l, which is the same sum without ever
    forming the (..., K, 2C) radial outputs.
    """

    channels: int

    @nn.compact
    def __call__(self, y: jax.Array, h: jax.Array, neighbour_mean: bool) -> jax.Array:
        c = self.channels
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (h.shape[-1], 2 * c))
        bias = self.param("bias", nn.initializers.zeros_init(), (2 * c,))
        if not neighbour_mean:
            g = jnp.matmul(h, kernel) + bias
            return fer_lift(y, g.reshape(g.shape[:-1] + (2, c)))
        k = y.shape[-2]
        blocks = []
        for l, s in enumerate(BLOCKS):
            yh = jnp.einsum("...kf,...kh->...fh", y[..., s], h, precision=EXACT) / k     # (..., dim_l, H)
            y_mean = jnp.mean(y[..., s], axis=-2)                                            # (..., dim_l)
            blocks.append(jnp.matmul(yh, kernel[:, l * c:(l + 1) * c], precision=EXACT)
                          + y_mean[..., None] * bias[l * c:(l + 1) * c])
        return jnp.concatenate(blocks, axis=-2)


class FERLift(nn.Module):
    """Lift 3-vectors x (..., 3) to (..., 8, C): [Y1(x^), Y2(x^)] scaled by a learned g(|x|) per block.

    With ``neighbour_mean`` x carries a neighbour axis, (..., K, 3), and the mean lift over it comes out.
    """

    channels: int
    hidden: int
    length_scale: float

    @nn.compact
    def __call__(self, x: jax.Array, neighbour_mean: bool = False) -> jax.Array:
        r = safe_norm(x)[..., None] / self.length_scale
        h = nn.silu(nn.Dense(self.hidden, name="Dense_1")(r))  # the names of the weights trained before RadialOut
        return RadialOut(self.channels, name="Dense_0")(spherical_harmonics(x), h, neighbour_mean)


class VNGate(nn.Module):
    """Norm-based nonlinearity: each (block, channel) is scaled by a sigmoid of all block norms."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        gate = nn.sigmoid(nn.Dense(2 * c)(block_norms(x)))
        return scale_blocks(x, gate.reshape(gate.shape[:-1] + (2, c)))


class VNResBlock(nn.Module):
    """Equivariant ResNet block on a point set (N, F, C), with the set mean as global context.

    The context enters through its own linear map (applied once, not per point).
    """

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        h = vn_linear(c)(x) + vn_linear(c)(jnp.mean(x, axis=-3, keepdims=True))
        h = vn_linear(c)(VNGate()(vn_norm(h)))
        h = vn_linear(c)(VNGate()(h))
        return x + h


class VNPool(nn.Module):
    """Pool a point set (N, F, C) -> (F, 2C): the mean and an invariant-softmax weighted mean."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weights = jax.nn.softmax(nn.Dense(x.shape[-1])(block_norms(x)), axis=-2)  # (N, C)
        attended = jnp.einsum("...nc,...nfc->...fc", weights, x, precision=EXACT)
        return jnp.concatenate([jnp.mean(x, axis=-3), attended], axis=-1)
