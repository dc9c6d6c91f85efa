"""Validation of the arm paths that the tasks' actions carry."""
from __future__ import annotations

import numpy as np

from defcorn_env.errors import InvalidActionError


def validate_arm_path(path, arm_range: np.ndarray, max_waypoints: int) -> np.ndarray:
    """An action's joint path as (K, 7) float64; a single (7,) configuration becomes (1, 7).

    arm_range (7, 2): the joint limits (lower, upper) in rad. InvalidActionError unless
    1 <= K <= max_waypoints, every value is finite and every joint lies within its limits (1e-6 slack).
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim == 1 and path.shape == (7,):
        path = path[None]
    if path.ndim != 2 or path.shape[1] != 7 or not 1 <= len(path) <= max_waypoints:
        raise InvalidActionError(f"path must have shape (K, 7) with 1 <= K <= {max_waypoints}, got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise InvalidActionError("path contains NaN or inf")
    lo, hi = arm_range[:, 0], arm_range[:, 1]
    bad = (path < lo - 1e-6) | (path > hi + 1e-6)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise InvalidActionError(
            f"waypoint {k} joint {j + 1} = {path[k, j]:.4f} rad is outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]")
    return path
