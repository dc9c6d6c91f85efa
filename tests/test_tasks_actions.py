"""Arm path validation shared by the tasks' actions."""
from __future__ import annotations

import numpy as np
import pytest

from defcorn_env.errors import InvalidActionError
from defcorn_env.tasks.actions import validate_arm_path

LIMITS = np.stack([np.full(7, -1.0), np.full(7, 1.0)], axis=1)   # (7, 2)


def test_a_configuration_becomes_a_one_waypoint_path():
    path = validate_arm_path(np.zeros(7, np.float32), LIMITS, 4)
    assert path.shape == (1, 7) and path.dtype == np.float64
    assert validate_arm_path(np.full((4, 7), 1.0 + 5e-7), LIMITS, 4).shape == (4, 7)   # within the slack


@pytest.mark.parametrize("path, message", [
    (np.zeros((5, 7)), "1 <= K <= 4"),
    (np.zeros((0, 7)), "1 <= K <= 4"),
    (np.zeros((2, 6)), "shape"),
    (np.array([[0.0] * 6 + [np.nan]]), "NaN"),
    (np.array([[0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0]]), "waypoint 0 joint 3 = 1.5000"),
])
def test_bad_paths_are_refused_with_the_reason(path, message):
    with pytest.raises(InvalidActionError, match=message):
        validate_arm_path(path, LIMITS, 4)
