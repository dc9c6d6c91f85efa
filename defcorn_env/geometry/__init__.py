"""Jittable, vmappable geometry kernels in JAX (float32) for oriCORN labels.

Imported on demand only: `import defcorn_env` does not pull in jax.
"""
from defcorn_env.geometry.convex import (
    COLLISION_TOL, convex_collision, convex_distance, pad_parts, parts_collide, parts_distance,
)
from defcorn_env.geometry.mesh import points_inside_mesh, ray_mesh, winding_number
from defcorn_env.geometry.plane import object_below_plane

__all__ = [
    "COLLISION_TOL", "convex_collision", "convex_distance", "object_below_plane", "pad_parts",
    "parts_collide", "parts_distance", "points_inside_mesh", "ray_mesh", "winding_number",
]
