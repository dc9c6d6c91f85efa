"""Success predicates: each relation on hand-placed poses, the frame convention, feasibility."""
import numpy as np
import pytest

from defcorn_env.errors import InvalidSceneError
from defcorn_env.tasks.commands import RELATIONS
from defcorn_env.tasks.predicates import (
    Placement,
    RelationConfig,
    feasible_relations,
    fetch_succeeded,
    relation_direction,
    relation_holds,
)

LATERAL = ("left", "right", "front", "behind")
FORWARDS = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]),
            np.array([1.0, 1.0]) / np.sqrt(2.0)]
TABLE_MIN, TABLE_MAX = np.array([0.2, -0.5]), np.array([1.0, 0.5])


def upright(x, y, radius, height, category="can", bottom=0.0):
    """An upright round object: footprint centre (x, y), AABB radius, height above ``bottom``."""
    return Placement(aabb_min=[x - radius, y - radius, bottom],
                     aabb_max=[x + radius, y + radius, bottom + height],
                     centroid=[x, y, bottom + height / 2], category=category)


GOAL = upright(0.5, 0.0, 0.04, 0.10, "mug")


def holding(target, goal=GOAL, forward=FORWARDS[0]):
    return {r for r in RELATIONS if relation_holds(r, target, goal, forward)}


def test_left_of_goal_from_robot_looking_along_x():
    assert holding(upright(0.5, 0.12, 0.03, 0.08)) == {"left"}


def test_right_front_behind_from_robot_looking_along_x():
    assert holding(upright(0.5, -0.12, 0.03, 0.08)) == {"right"}
    assert holding(upright(0.38, 0.0, 0.03, 0.08)) == {"front"}  # closer to the robot at x=0
    assert holding(upright(0.62, 0.0, 0.03, 0.08)) == {"behind"}


def test_lateral_fails_when_floating_too_far_overlapping_or_off_axis():
    assert holding(upright(0.5, 0.12, 0.03, 0.08, bottom=0.10)) == set()
    assert holding(upright(0.5, 0.60, 0.03, 0.08)) == set()
    assert holding(upright(0.5, 0.05, 0.03, 0.08)) == set()  # footprints overlap
    assert holding(upright(0.65, 0.12, 0.03, 0.08)) == {"behind"}  # more behind than left
    assert holding(upright(0.62, 0.13, 0.03, 0.08)) == {"left"}  # more left than behind


def test_small_support_step_is_tolerated():
    assert holding(upright(0.5, 0.12, 0.03, 0.08, bottom=0.015)) == {"left"}


@pytest.mark.parametrize("forward", FORWARDS)
@pytest.mark.parametrize("relation", LATERAL)
def test_each_lateral_relation_follows_a_rotated_forward(relation, forward):
    d = {"left": np.array([-forward[1], forward[0]]), "right": np.array([forward[1], -forward[0]]),
         "front": -forward, "behind": forward}[relation]
    np.testing.assert_allclose(relation_direction(relation, forward * 3.0), d, atol=1e-12)
    x, y = GOAL.centre_xy + 0.12 * d
    assert holding(upright(x, y, 0.03, 0.08), forward=forward) == {relation}


def test_rotated_forward_changes_the_meaning():
    target = upright(0.38, 0.0, 0.03, 0.08)  # along -x from the goal
    assert holding(target, forward=np.array([1.0, 0.0])) == {"front"}
    assert holding(target, forward=np.array([0.0, 1.0])) == {"left"}
    assert holding(target, forward=np.array([0.0, -1.0])) == {"right"}


BOWL = upright(0.5, 0.0, 0.08, 0.06, "bowl")


def test_inside_positive_and_negative():
    assert relation_holds("inside", upright(0.5, 0.0, 0.03, 0.08, bottom=0.01), BOWL, FORWARDS[0])
    assert relation_holds("inside", upright(0.55, 0.0, 0.03, 0.08, bottom=0.01), BOWL, FORWARDS[0])
    assert not relation_holds("inside", upright(0.57, 0.0, 0.03, 0.08, bottom=0.01), BOWL, FORWARDS[0])
    assert not relation_holds("inside", upright(0.5, 0.15, 0.03, 0.08), BOWL, FORWARDS[0])
    assert not relation_holds("inside", upright(0.5, 0.0, 0.03, 0.08, bottom=0.07), BOWL, FORWARDS[0])


def test_inside_a_mug_ignores_the_handle_in_its_bounding_box():
    mug = Placement(aabb_min=[0.46, -0.04, 0.0], aabb_max=[0.56, 0.04, 0.10],  # handle to +x
                    centroid=[0.505, 0.0, 0.05], category="mug")
    assert relation_holds("inside", upright(0.51, 0.0, 0.02, 0.05, bottom=0.01), mug, FORWARDS[0])
    assert not relation_holds("inside", upright(0.54, 0.0, 0.02, 0.05, bottom=0.01), mug, FORWARDS[0])


CAN = upright(0.5, 0.0, 0.035, 0.12, "can")


def test_up_positive_and_negative():
    assert relation_holds("up", upright(0.5, 0.0, 0.03, 0.05, bottom=0.12), CAN, FORWARDS[0])
    assert relation_holds("up", upright(0.52, 0.01, 0.03, 0.05, bottom=0.14), CAN, FORWARDS[0])
    assert not relation_holds("up", upright(0.5, 0.0, 0.03, 0.05, bottom=0.20), CAN, FORWARDS[0])
    assert not relation_holds("up", upright(0.5, 0.0, 0.03, 0.05, bottom=0.05), CAN, FORWARDS[0])
    assert not relation_holds("up", upright(0.5, 0.06, 0.03, 0.05, bottom=0.12), CAN, FORWARDS[0])


def test_config_tolerances_are_used():
    target = upright(0.5, 0.0, 0.03, 0.05, bottom=0.16)
    assert not relation_holds("up", target, CAN, FORWARDS[0])
    assert relation_holds("up", target, CAN, FORWARDS[0], RelationConfig(up_above_tol=0.05))


def test_fetch_succeeded():
    start = upright(0.5, 0.0, 0.03, 0.08)
    lifted = upright(0.5, 0.0, 0.03, 0.08, bottom=0.12)
    assert fetch_succeeded(lifted, start, held=True)
    assert not fetch_succeeded(lifted, start, held=False)
    assert not fetch_succeeded(upright(0.5, 0.0, 0.03, 0.08, bottom=0.05), start, held=True)
    assert not fetch_succeeded(lifted, start, held=True, lift_height=0.5)


def feasible(target, goal, forward=FORWARDS[0]):
    return feasible_relations(target, goal, TABLE_MIN, TABLE_MAX, forward)


def test_feasible_relations_by_goal_category():
    small = upright(0.8, 0.3, 0.03, 0.08)
    assert feasible(small, BOWL) == ("left", "right", "front", "behind", "inside")
    assert feasible(small, CAN) == ("left", "right", "front", "behind", "up")
    bottle = upright(0.5, 0.0, 0.035, 0.25, "bottle")
    assert feasible(small, bottle) == ("left", "right", "front", "behind")


def test_inside_needs_a_target_that_fits():
    wide = upright(0.8, 0.3, 0.07, 0.05)
    tall = upright(0.8, 0.3, 0.03, 0.20, "bottle")
    assert "inside" not in feasible(wide, BOWL)
    assert "inside" not in feasible(tall, BOWL)


def test_up_rejects_a_target_much_wider_than_the_goal():
    assert "up" not in feasible(upright(0.8, 0.3, 0.09, 0.06, "bowl"), CAN)


def test_lateral_needs_room_on_the_support():
    near_left_edge = upright(0.5, 0.44, 0.04, 0.10, "mug")
    relations = feasible(upright(0.8, -0.3, 0.03, 0.08), near_left_edge)
    assert "left" not in relations and "right" in relations
    # the same scene seen by a robot looking along -y: the edge is now behind the goal
    relations = feasible(upright(0.8, -0.3, 0.03, 0.08), near_left_edge, np.array([0.0, -1.0]))
    assert "front" not in relations and "behind" in relations
    near_robot_edge = upright(0.26, 0.0, 0.04, 0.10, "mug")  # table starts at x = 0.2
    relations = feasible(upright(0.8, -0.3, 0.03, 0.08), near_robot_edge)
    assert "front" not in relations and "behind" in relations


def test_relations_that_already_hold_are_not_feasible():
    already_left = upright(0.5, 0.12, 0.03, 0.08)
    assert relation_holds("left", already_left, GOAL, FORWARDS[0])
    assert "left" not in feasible(already_left, GOAL) and "right" in feasible(already_left, GOAL)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="unknown relation"):
        relation_holds("under", GOAL, BOWL, FORWARDS[0])
    with pytest.raises(InvalidSceneError, match="forward"):
        relation_holds("left", GOAL, BOWL, np.zeros(2))
    with pytest.raises(InvalidSceneError, match="aabb_min"):
        Placement(aabb_min=[0.0, 0.0], aabb_max=[1.0, 1.0, 1.0], centroid=[0.5] * 3, category="can")
    with pytest.raises(InvalidSceneError, match="exceeds"):
        Placement(aabb_min=[1.0, 0.0, 0.0], aabb_max=[0.0, 1.0, 1.0], centroid=[0.5] * 3, category="can")
    with pytest.raises(InvalidSceneError, match="support"):
        feasible_relations(GOAL, BOWL, TABLE_MAX, TABLE_MIN, FORWARDS[0])
