"""Validation of the action fields shared by the tasks: the arm path and the gripper command."""
from __future__ import annotations

import numpy as np
import pytest

from defcorn_env.errors import InvalidActionError
from defcorn_env.tasks.actions import validate_arm_path, validate_gripper

LIMITS = np.stack([np.full(7, -1.0), np.full(7, 1.0)], axis=1)   # (7, 2)


def test_paths_come_back_as_float64_waypoints():
    path = validate_arm_path(np.zeros((1, 7), np.float32), LIMITS, 4)
    assert path.shape == (1, 7) and path.dtype == np.float64
    assert validate_arm_path(np.full((4, 7), 1.0 + 5e-7), LIMITS, 4).shape == (4, 7)   # within the slack
    assert validate_arm_path([[0] * 7, [1] * 7], LIMITS, 4).dtype == np.float64   # nested lists of ints


@pytest.mark.parametrize("path, message", [
    (np.zeros((5, 7)), "1 <= K <= 4"),
    (np.zeros((0, 7)), "1 <= K <= 4"),
    (np.zeros((2, 6)), "shape"),
    (np.zeros(7), r"shape \(K, 7\) with 1 <= K <= 4, got \(7,\) \(one configuration is a \(1, 7\) path"),
    (np.zeros((1, 1, 7)), r"got \(1, 1, 7\)$"),
    (np.float64(0.0), r"got \(\)$"),
    (np.array([[0.0] * 6 + [np.nan]]), "NaN"),
    (np.array([[0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0]]), "path waypoint 0 joint 3 = 1.5000"),
    ([["0"] * 7], "path must be a numeric"),
    ([[0.0] * 7, [0.0] * 6], "path must be a numeric"),   # ragged
    (np.zeros((1, 7), bool), "path must be a numeric .* dtype bool"),
    ("home", "path must be a numeric"),
    (None, "path must be a numeric"),
    ({"q": np.zeros(7)}, "path must be a numeric"),
])
def test_bad_paths_are_refused_with_the_reason(path, message):
    with pytest.raises(InvalidActionError, match=message):
        validate_arm_path(path, LIMITS, 4)


@pytest.mark.parametrize("gripper, close", [(0, False), (1, True), (np.int64(1), True), (np.array(0), False),
                                            (True, True)])
def test_the_gripper_is_an_integer_zero_or_one(gripper, close):
    assert validate_gripper(gripper) is close


@pytest.mark.parametrize("gripper", [0.5, 1.0, np.float32(0.0), 2, -1, "1", None, [1], np.array([1])])
def test_any_other_gripper_value_is_refused_by_name(gripper):
    with pytest.raises(InvalidActionError, match=r"^gripper must be the integer 0 \(open\) or 1 \(close\), got "):
        validate_gripper(gripper)
