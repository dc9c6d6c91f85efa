"""Object-versus-half-space collision (tables, shelf boards, the floor)."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def object_below_plane(points: jax.Array, plane_point: jax.Array, plane_normal: jax.Array) -> jax.Array:
    """Whether any point lies strictly on the back side of the plane (inside the solid half-space).

    Args: points (N, 3), e.g. the flattened vertices of the convex parts (the hull test reduces to
    its vertices); plane_point (3,); plane_normal (3,) pointing out of the solid (any length).
    Returns: () bool.
    """
    side = (jnp.asarray(points, jnp.float32) - jnp.asarray(plane_point, jnp.float32)) @ jnp.asarray(plane_normal, jnp.float32)
    return jnp.any(side < 0)
