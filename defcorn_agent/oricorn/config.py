"""Hyper-parameters of the oriCORN representation, its decoders and its pre-training loss."""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class OricornConfig:
    """Sizes, scales and loss weights (hashable: it is a static argument of jitted functions).

    z has shape (F, D) = (8, ``z_channels``): rows 0-2 the l=1 block, rows 3-7 the l=2 block.
    Lengths (metres) enter the MLPs divided by ``length_scale``.
    """

    z_channels: int = 32          # D
    num_rep_points: int = 32      # M in the data (the networks accept any M)
    knn_k: int = 16               # neighbours of each surface point in the encoder graph (N > k)
    enc_width: int = 64           # channels of the encoder's equivariant features
    enc_blocks: int = 4           # equivariant ResNet blocks in the encoder
    radial_hidden: int = 32       # hidden width of the learned radial functions g(|x|)
    dec_width: int = 32           # channels of the decoders' equivariant map of z
    mlp_width: int = 128          # width of the invariant MLPs of the decoders
    mlp_depth: int = 3            # hidden layers of those MLPs
    length_scale: float = 0.1     # metres
    frame_eps: float = 1e-3       # metres: below this a frame axis shrinks to zero (never NaN)
    fallback_eps: float = 5e-3    # metres: weight of the z-derived axes in the f_col frame
    lambda_occ: float = 10.0
    lambda_ray: float = 1.0
    lambda_col: float = 1.0
    lambda_plane: float = 1.0
    lambda_depth: float = 0.1     # on hit rays only
    lambda_normal: float = 0.1    # on hit rays only
    learning_rate: float = 4e-4
    grad_clip: float = 1.0


def default_config() -> OricornConfig:
    """The configuration used for pre-training (paper: encoder width 64, F = 3 + 5)."""
    return OricornConfig()


def small_config() -> OricornConfig:
    """A narrow, shallow variant for CPU smoke runs and tests (same architecture, fewer channels)."""
    return dataclasses.replace(default_config(), z_channels=16, knn_k=8, enc_width=16, enc_blocks=2,
                               radial_hidden=16, dec_width=16, mlp_width=64, mlp_depth=2, learning_rate=2e-3)
