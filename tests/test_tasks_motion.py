"""defcorn/MotionPlan-v0: problems between shelf compartments, path scoring on the true geometry."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from defcorn_env.errors import InvalidActionError, InvalidSceneError
from defcorn_env.tasks.motion import OBS_BOXES, OBS_GOAL_QPOS, compartments, densify
from defcorn_env.tasks.reach import robot_contacts


@pytest.fixture(scope="module")
def env():
    e = gym.make("defcorn/MotionPlan-v0", num_views=2, height=48, width=48).unwrapped
    yield e
    e.close()


def test_densify_spaces_nodes_equally_along_the_path():
    path = np.array([[0.0] * 7, [1.0] + [0.0] * 6, [1.0, 3.0] + [0.0] * 5])
    nodes = densify(path, 9)
    assert nodes.shape == (9, 7)
    np.testing.assert_array_equal(nodes[[0, -1]], path[[0, -1]])
    np.testing.assert_allclose(np.linalg.norm(np.diff(nodes, axis=0), axis=1), 0.5)


def test_start_and_goal_are_clear_and_in_different_compartments(env):
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        heights = []
        for q in (env.start, obs[OBS_GOAL_QPOS]):
            assert not robot_contacts(env.built, env.data, q, margin=env.config.clearance).scene
            heights.append(env.data.site("end_effector").xpos[2])
        spaces = compartments(env.scene)
        inside = [[lo <= h <= hi for lo, hi in spaces] for h in heights]
        assert all(map(any, inside)) and inside[0] != inside[1]
        assert np.count_nonzero(np.any(obs[OBS_BOXES][:, 3:] > 0, axis=1)) == len(env.scene.boxes)


def test_same_seed_same_problem(env):
    obs_a, _ = env.reset(seed=4)
    start, goal = env.start.copy(), obs_a[OBS_GOAL_QPOS].copy()
    obs_b, _ = env.reset(seed=4)
    np.testing.assert_array_equal(start, env.start)
    np.testing.assert_array_equal(goal, obs_b[OBS_GOAL_QPOS])
    np.testing.assert_array_equal(obs_a["images"], obs_b["images"])


def test_straight_line_hits_the_shelf_and_a_short_path_misses_the_goal(env):
    obs, _ = env.reset(seed=0)
    _, reward, terminated, _, info = env.step({"path": obs[OBS_GOAL_QPOS][None]})
    report = info["report"]
    assert terminated and reward == 0.0 and report["reached_goal"] and report["nodes_in_collision"] > 0
    assert report["max_penetration"] > 0
    _, reward, _, _, info = env.step({"path": env.start[None]})
    assert reward == 0.0 and not info["report"]["reached_goal"] and info["report"]["nodes_in_collision"] == 0


@pytest.mark.parametrize("action, message", [({"path": np.zeros((3, 6))}, "shape"),
                                             ({"path": np.full((2, 7), np.nan)}, "NaN"),
                                             ({"path": np.full((1, 7), 9.0)}, "limits"),
                                             ({"path": np.zeros((1, 7)), "gripper": 1}, "key"),
                                             ({"path": np.zeros(7)}, r"shape \(K, 7\).*got \(7,\)"),
                                             ({"path": [["a"] * 7]}, "path must be a numeric")])
def test_bad_actions_are_clear_errors(env, action, message):
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=message):
        env.step(action)


@pytest.mark.parametrize("options, message", [
    ({"width": 0}, r"width must be an integer >= 16, got 0"),
    ({"height": -1}, r"height must be an integer >= 16, got -1"),
    ({"height": 32.5}, r"height must be an integer"),
    ({"num_objects": 0}, r"num_objects must be an integer \[1, 7\], got 0"),
    ({"num_views": 6}, r"num_views must be an integer \[2, 5\], got 6"),
    ({"split": "val"}, r"split must be one of \('train', 'test'\), got 'val'"),
    ({"check_nodes": 1}, r"check_nodes must be an integer >= 2"),
    ({"max_problem_tries": 0}, r"max_problem_tries must be an integer >= 1"),
    ({"goal_tolerance": 0.0}, r"goal_tolerance must be a finite number in \(0, inf\]"),
    ({"clearance": -0.01}, r"clearance must be a finite number in \[0, inf\]"),
    ({"insert_depth": (0.12, 0.03)}, r"insert_depth\[1\] must be a finite number in \[0\.12, inf\]"),
    ({"insert_depth": 0.05}, r"insert_depth must be a \(low, high\) pair"),
    ({"scene_kind": "shelf"}, r"unknown option scene_kind; the options are num_objects, num_views"),
])
def test_options_are_checked_at_make(options, message):
    with pytest.raises(InvalidSceneError, match=message):
        gym.make("defcorn/MotionPlan-v0", **options)


def test_check_env_passes():
    e = gym.make("defcorn/MotionPlan-v0", num_views=2, height=32, width=32, check_nodes=20)
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_your_objects_on_the_shelf(user_mesh_folder):
    from pathlib import Path

    from defcorn_env.objects import load_mesh_folder

    env = gym.make("defcorn/MotionPlan-v0", objects=load_mesh_folder(user_mesh_folder), num_views=2, height=48,
                   width=48).unwrapped
    obs, info = env.reset(seed=4)
    assert env.scene.kind == "shelf"
    assert [Path(s["mesh_path"]).stem for s in info["object_specs"]] == ["can", "funnel", "milk"]
    for placed in env.scene.objects:  # standing on a board, settled
        assert abs(placed.pos[2] - env.scene.surfaces[placed.surface].height) < 0.02
    assert not robot_contacts(env.built, env.data, env.start).scene
    assert not robot_contacts(env.built, env.data, env.goal).scene
    assert env.observation_space.contains(obs)
    env.close()
