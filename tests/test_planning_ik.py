"""mink IK of the Panda: reachable poses are reached within the limits, unreachable ones are reported."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from defcorn_agent.planning.errors import IKError, PlanningInputError
from defcorn_agent.planning.ik import LIFT_PULLS, PandaIK, grasp_configurations, place_configurations, pose
from defcorn_agent.planning.motion import interpolate_path
from defcorn_env import robot

DOWN = np.diag([1.0, -1.0, -1.0])  # gripper z pointing down
TILTED = DOWN @ Rotation.from_euler("xz", [35, 60], degrees=True).as_matrix()  # approach 35 degrees off vertical


@pytest.fixture(scope="module")
def ik():
    return PandaIK((0.0, 0.0, 0.4))


def _assert_at(ik, q, target):
    lo, hi = robot.arm_joint_ranges().T
    assert np.all(q >= lo) and np.all(q <= hi)
    reached = ik.fk(q)
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= ik.config.position_tolerance + 1e-9
    cos = (np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2
    assert np.arccos(np.clip(cos, -1, 1)) <= ik.config.orientation_tolerance + 1e-9


def test_reaches_poses_of_random_configurations(ik):
    lo, hi = robot.arm_joint_ranges().T
    rng = np.random.default_rng(0)
    for _ in range(20):
        target = ik.fk(rng.uniform(lo, hi))
        _assert_at(ik, ik.solve(target, robot.HOME_QPOS), target)


def test_a_solve_does_not_depend_on_earlier_solves(ik):
    lo, hi = robot.arm_joint_ranges().T
    rng = np.random.default_rng(3)
    targets = [ik.fk(rng.uniform(lo, hi)) for _ in range(8)]
    needs_restarts = []
    for target in targets:
        try:
            ik.solve(target, robot.HOME_QPOS, restarts=0)
        except IKError:
            needs_restarts.append(target)
    assert needs_restarts  # the restarts' random seeds are what is tested
    fresh = [PandaIK((0.0, 0.0, 0.4)).solve(t, robot.HOME_QPOS) for t in needs_restarts]
    for target in targets:  # the shared solver has solved other problems in between
        ik.solve(target, robot.HOME_QPOS)
    for target, q in zip(needs_restarts, fresh):
        np.testing.assert_array_equal(ik.solve(target, robot.HOME_QPOS), q)


def test_unreachable_targets_raise(ik):
    far = pose(DOWN, [1.6, 0.0, 0.5])
    with pytest.raises(IKError, match="unreachable"):
        ik.solve(far, robot.HOME_QPOS, stage="far")
    with pytest.raises(PlanningInputError):
        ik.solve(np.full((4, 4), np.nan), robot.HOME_QPOS)
    with pytest.raises(PlanningInputError):
        ik.fk(np.zeros(6))


def test_pick_and_place_stages(ik):
    grasp = pose(DOWN, [0.5, 0.1, 0.65])
    qs = grasp_configurations(ik, grasp, robot.HOME_QPOS, approach=0.1, lift=0.15)
    assert list(qs) == ["pregrasp", "approach", "grasp", "lift", "lift_path"]
    np.testing.assert_array_equal(qs["lift_path"], qs["lift"][None])  # reachable straight up: one waypoint
    np.testing.assert_array_equal(qs["approach"][-1], qs["grasp"])
    _assert_at(ik, qs["grasp"], grasp)
    np.testing.assert_allclose(ik.fk(qs["pregrasp"])[:3, 3], [0.5, 0.1, 0.75], atol=3e-3)  # backed off along -z_gripper
    np.testing.assert_allclose(ik.fk(qs["lift"])[:3, 3], [0.5, 0.1, 0.80], atol=3e-3)
    placed = place_configurations(ik, pose(DOWN, [0.45, -0.2, 0.6]), qs["lift"])
    assert list(placed) == ["preplace", "descent", "place", "retreat"]
    np.testing.assert_allclose(ik.fk(placed["preplace"])[:3, 3], [0.45, -0.2, 0.7], atol=3e-3)
    with pytest.raises(IKError, match="grasp"):
        grasp_configurations(ik, pose(DOWN, [0.3, 0.0, -0.5]), robot.HOME_QPOS)


def test_a_lift_out_of_reach_straight_up_is_pulled_towards_the_base(ik):
    grasp = pose(DOWN, [0.75, 0.1, 0.55])  # 55 cm straight above this is beyond the arm
    with pytest.raises(IKError):
        ik.solve(pose(DOWN, [0.75, 0.1, 1.1]), robot.HOME_QPOS, orientation=False)
    qs = grasp_configurations(ik, grasp, robot.HOME_QPOS, lift=0.55)
    raised, lifted = (ik.fk(q)[:3, 3] for q in qs["lift_path"])
    np.testing.assert_allclose(raised, [0.75, 0.1, 0.65], atol=3e-3)  # first straight up
    np.testing.assert_allclose(lifted[2], 1.1, atol=3e-3)  # the whole rise, closer to the base
    inward = np.dot(grasp[:3, 3] - lifted, [0.75, 0.1, 0.0]) / np.linalg.norm([0.75, 0.1])
    assert inward == pytest.approx(LIFT_PULLS[0], abs=3e-3)
    np.testing.assert_array_equal(qs["lift_path"][-1], qs["lift"])


def test_line_keeps_the_hand_on_the_straight_line(ik):
    grasp = pose(TILTED, [0.55, -0.1, 0.55])
    qs = grasp_configurations(ik, grasp, robot.HOME_QPOS, approach=0.1, step=0.02)
    start, end = ik.fk(qs["pregrasp"])[:3, 3], grasp[:3, 3]
    assert len(qs["approach"]) == 5

    def worst_offset(path):  # the hand's largest distance from the line as the env moves the joints linearly
        points = np.array([ik.fk(q)[:3, 3] for q in interpolate_path(path, 0.002)])
        return np.linalg.norm(np.cross(points - start, end - start), axis=1).max() / np.linalg.norm(end - start)

    on_line = worst_offset(np.concatenate([qs["pregrasp"][None], qs["approach"]]))
    direct = worst_offset(np.stack([qs["pregrasp"], qs["grasp"]]))
    assert on_line < ik.config.position_tolerance and on_line < direct / 2, (on_line, direct)


def test_position_only_solve_ignores_the_orientation(ik):
    target = pose(DOWN, [0.5, 0.1, 0.65])
    tilted = pose(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]) @ DOWN, [0.5, 0.1, 0.65])
    q = ik.solve(tilted, robot.HOME_QPOS, orientation=False, restarts=2)
    assert np.linalg.norm(ik.fk(q)[:3, 3] - target[:3, 3]) <= ik.config.position_tolerance + 1e-9
