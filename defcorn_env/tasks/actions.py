"""Validation of the fields of the tasks' actions: the arm path and the gripper command."""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from defcorn_env.errors import InvalidActionError

GRIPPER_SPACE = spaces.Discrete(2)
"""The gripper field of an action: 0 = open, 1 = close."""


def validate_arm_path(path, arm_range: np.ndarray, max_waypoints: int) -> np.ndarray:
    """An action's joint path (K, 7) in rad as float64; one configuration is a (1, 7) path.

    arm_range (7, 2): the joint limits (lower, upper) in rad. InvalidActionError naming the field
    ``path`` unless it is numeric (ints or floats, not bools or strings), of rank 2 with
    1 <= K <= max_waypoints, every value finite and every joint within its limits (1e-6 slack).
    """
    path = _numeric(path)
    if path.ndim != 2 or path.shape[1] != 7 or not 1 <= len(path) <= max_waypoints:
        hint = " (one configuration is a (1, 7) path: add a leading axis)" if path.shape == (7,) else ""
        raise InvalidActionError(f"path must have shape (K, 7) with 1 <= K <= {max_waypoints}, got {path.shape}{hint}")
    if not np.all(np.isfinite(path)):
        raise InvalidActionError("path contains NaN or inf")
    lo, hi = arm_range[:, 0], arm_range[:, 1]
    bad = (path < lo - 1e-6) | (path > hi + 1e-6)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise InvalidActionError(
            f"path waypoint {k} joint {j + 1} = {path[k, j]:.4f} rad is outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]")
    return path


def _numeric(path) -> np.ndarray:
    """``path`` as a float64 array if it holds ints or floats (any shape); else InvalidActionError."""
    try:
        raw = np.asarray(path)
    except (TypeError, ValueError) as e:  # ragged nesting
        raise InvalidActionError(f"path must be a numeric (K, 7) array, got {type(path).__name__} ({e})") from e
    if raw.dtype.kind not in "iuf":
        raise InvalidActionError(f"path must be a numeric (K, 7) array, got dtype {raw.dtype} "
                                 f"from {type(path).__name__}")
    return raw.astype(np.float64)


def validate_gripper(gripper) -> bool:
    """The gripper command as a bool (True = close) if ``GRIPPER_SPACE`` contains it: an integer
    0 (open) or 1 (close), Python or numpy, a bool included; InvalidActionError naming the field
    ``gripper`` for anything else (0.5, 1.0, "1", [1], ...): it is binary, not a fraction to round."""
    if not GRIPPER_SPACE.contains(gripper):
        raise InvalidActionError(f"gripper must be the integer 0 (open) or 1 (close), got {gripper!r}")
    return bool(gripper)
