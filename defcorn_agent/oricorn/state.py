"""The oriCORN object state s = (z, c, p) and its rigid motion (no re-encoding needed)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from defcorn_agent.oricorn.equivariant import EXACT, rotate_features


@struct.dataclass
class ObjectState:
    """One object (leading batch axes allowed on every field, the same on all three).

    z: (..., 8, D) equivariant shape embedding (rows: l=1 block, then l=2 block).
    c: (..., 3) volumetric centroid, world frame, metres.
    p: (..., M, 3) representative points (convex-part centroids), world frame, metres.
    """

    z: jax.Array
    c: jax.Array
    p: jax.Array

    def transform(self, rotation: jax.Array, translation: jax.Array) -> "ObjectState":
        """The state of the object moved by x -> R x + t; rotation (..., 3, 3), translation (..., 3).

        z rows rotate by block-diag(D1(R), D2(R)); c and p move as points. Leading axes of the
        motion broadcast against the state's.
        """
        return ObjectState(
            z=rotate_features(rotation, self.z),
            c=jnp.einsum("...ij,...j->...i", rotation, self.c, precision=EXACT) + translation,
            p=jnp.einsum("...ij,...mj->...mi", rotation, self.p, precision=EXACT) + translation[..., None, :],
        )
