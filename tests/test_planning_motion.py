"""RRT-Connect + shortcutting: edge resolution, a joint-space obstacle, errors, and a shelf path checked in MuJoCo."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import gymnasium as gym
import numpy as np
import pytest

from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.planning.collision import CollisionChecker, make_obstacles
from defcorn_agent.planning.errors import NoPathError, PlanningInputError
from defcorn_agent.planning.latent_robot import build_latent_robot
from defcorn_agent.planning.motion import MotionConfig, free_prefix, interpolate, plan_motion, segments_free
from defcorn_agent.planning.scene import oracle_states, split_boxes, true_objects
from defcorn_env.tasks.motion import OBS_BOXES, OBS_GOAL_QPOS, densify
from defcorn_env.tasks.reach import robot_contacts

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.0, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.0, 0.0])


def wall(qs):
    """A slab in joint space: |q1| < 0.3 is blocked unless q2 > 0.8 (a narrow gap)."""
    qs = np.atleast_2d(qs)
    return (np.abs(qs[:, 0]) < 0.3) & (qs[:, 1] < 0.8)


def test_interpolation_respects_the_resolution():
    qs = interpolate(START, GOAL, 0.05)
    assert np.array_equal(qs[0], START) and np.array_equal(qs[-1], GOAL)
    assert np.abs(np.diff(qs, axis=0)).max() <= 0.05 + 1e-12


def test_path_goes_through_the_gap_and_every_edge_is_free():
    plan = plan_motion(wall, START, GOAL, MotionConfig(seed=3))
    assert np.array_equal(plan.path[0], START) and np.array_equal(plan.path[-1], GOAL)
    assert not wall(densify(plan.path, 2000)).any()
    assert len(plan.path) >= 3 and plan.checked > 0 and len(plan.action()) == len(plan.path) - 1


def test_an_endpoint_the_checker_rejects_is_escaped_or_reported():
    inside = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.0, 0.0])  # in the wall, by q1 alone
    blob = lambda qs: wall(qs) & (np.abs(np.atleast_2d(qs)[:, 0]) < 0.1)  # noqa: E731  (a thin false positive)
    plan = plan_motion(blob, inside, GOAL, MotionConfig(endpoint_escape=0.2))
    assert plan.escaped == (True, False) and np.array_equal(plan.path[0], inside)
    nodes = densify(plan.path, 2000)
    assert not blob(nodes[np.linalg.norm(nodes - inside, axis=1) > 0.2]).any()
    with pytest.raises(PlanningInputError, match="start"):
        plan_motion(wall, inside, GOAL, MotionConfig(endpoint_escape=0.0))


class Counted:
    """The wall, counting the configurations it is asked about."""

    def __init__(self):
        self.checked = 0

    def __call__(self, qs):
        self.checked += len(qs)
        return wall(qs)


@pytest.mark.parametrize("stride", [2, 8, 1000])
def test_coarse_to_fine_checks_give_the_answers_of_checking_in_order(stride):
    rng = np.random.default_rng(0)
    ends = [(rng.uniform(-1.2, 1.2, 7), rng.uniform(-1.2, 1.2, 7)) for _ in range(40)]
    ends += [(START, GOAL), (GOAL, START), (START, START + 0.01), (START, START)]
    in_order, coarse = Counted(), Counted()
    for a, b in ends:
        np.testing.assert_array_equal(free_prefix(coarse, a, b, 0.02, 16, stride), free_prefix(in_order, a, b, 0.02, 16))
    np.testing.assert_array_equal(segments_free(coarse, ends, 0.02, stride), segments_free(in_order, ends, 0.02))
    assert 0 < segments_free(in_order, ends, 0.02).sum() < len(ends)  # both kinds of segment were asked about
    blocked, order = Counted(), Counted()  # a segment through the wall is rejected by the coarse pass alone
    assert not segments_free(blocked, [(GOAL, START)], 0.02, 8)[0] and not segments_free(order, [(GOAL, START)], 0.02)[0]
    assert (blocked.checked, order.checked) == (13, 100)  # every 8th of the 100 configurations, and the last
    with pytest.raises(PlanningInputError, match="coarse_stride"):
        MotionConfig(coarse_stride=0)


def test_errors():
    with pytest.raises(PlanningInputError):
        plan_motion(wall, START, GOAL + [0, 0, 0, 5.0, 0, 0, 0])
    closed = lambda qs: np.abs(np.atleast_2d(qs)[:, 0]) < 0.3  # noqa: E731  (no gap at all)
    with pytest.raises(NoPathError):
        plan_motion(closed, START, GOAL, MotionConfig(max_iters=30))


@pytest.fixture(scope="module")
def shelf():
    env = gym.make("defcorn/MotionPlan-v0", num_views=2, height=32, width=32).unwrapped
    obs, info = env.reset(seed=1)
    yield env, obs, info
    env.close()


def test_path_with_the_true_geometry_is_collision_free_in_mujoco(shelf):
    env, obs, _ = shelf
    truth = lambda qs: np.array([robot_contacts(env.built, env.data, q, margin=0.005).scene for q in qs])  # noqa: E731
    plan = plan_motion(truth, obs["qpos"][:7], obs[OBS_GOAL_QPOS], MotionConfig(seed=0))
    _, reward, terminated, _, info = env.step({"path": plan.action()})
    assert terminated and reward == 1.0 and info["report"]["nodes_in_collision"] == 0


def test_latent_plan_is_collision_free_in_mujoco(shelf):
    env, obs, info = shelf
    params, config, _ = load_weights()
    objects = true_objects(info["object_specs"], info["object_poses"])
    centres, halves = split_boxes(obs[OBS_BOXES])
    obstacles = make_obstacles(oracle_states(params, config, objects), objects.radius, box_centers=centres,
                               box_halves=halves, max_objects=7, max_solids=9)
    # the agent's threshold (AgentConfig.collision_threshold, -1): at 0 the plan grazes the shelf by 2.6 mm here
    checker = CollisionChecker(params, config, build_latent_robot(params, config, env.scene.robot_base), obstacles,
                               threshold=-1.0)
    # bounded by iterations alone: the same plan however loaded the machine is (a wall-clock budget is not)
    plan = plan_motion(checker, obs["qpos"][:7], obs[OBS_GOAL_QPOS], MotionConfig(seed=0, max_seconds=float("inf")))
    _, reward, _, _, info = env.step({"path": plan.action()})
    print("latent plan:", info["report"], f"{plan.seconds:.2f} s, {plan.checked} configurations checked")
    assert reward == 1.0
