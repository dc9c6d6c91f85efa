"""Scene inputs of the planners: static boxes as padded obstacles, their margin, support heights."""
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import points_in_solids
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_agent.planning.scene import MAX_SLOTS, MAX_SOLIDS, scene_obstacles, split_boxes, support_height

BOXES = np.array([[0.5, 0.0, 0.2, 0.3, 0.2, 0.01],  # a board: top at z = 0.21
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)  # padding


def _states(h: int = 2, k: int = 3) -> ObjectState:
    return ObjectState(z=jnp.zeros((h, k, 8, 4)), c=jnp.zeros((h, k, 3)), p=jnp.zeros((h, k, 5, 3)))


def test_boxes_are_padded_and_grown_by_the_solid_margin():
    centres, halves = split_boxes(BOXES)
    assert centres.shape == halves.shape == (1, 3)
    plain = scene_obstacles(_states(), np.ones((2, 3)), None, BOXES)
    grown = scene_obstacles(_states(), np.ones((2, 3)), None, BOXES, solid_margin=0.005)
    assert plain.object_mask.shape == (2, MAX_SLOTS) and plain.face_mask.shape[0] == MAX_SOLIDS
    above = np.array([[[0.5, 0.0, 0.213]], [[0.5, 0.0, 0.216]], [[0.5, 0.204, 0.2]]], np.float32)  # 3, 6, 4 mm out
    assert not np.any(points_in_solids(above, plain))
    np.testing.assert_array_equal(points_in_solids(above, grown), [True, False, True])
    with pytest.raises(PlanningInputError, match="solid_margin"):
        scene_obstacles(_states(), np.ones((2, 3)), None, BOXES, solid_margin=-0.001)


def test_support_height_is_the_top_under_the_point():
    assert support_height(BOXES, [0.5, 0.1, 0.25]) == pytest.approx(0.21)
    assert support_height(BOXES, [0.5, 0.1, 0.1]) == 0.0  # below the board: the floor
    assert support_height(BOXES, [1.0, 0.0, 0.25]) == 0.0  # beside it
