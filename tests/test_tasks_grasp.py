"""defcorn/Grasp-v0: five tabletop objects, the target's position, success = lifted 50 cm and held."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import gymnasium as gym
import numpy as np
import pytest

from defcorn_env.errors import InvalidActionError, InvalidSceneError

from defcorn_env.tasks.grasp import OBS_TARGET_POSITION
from defcorn_env.tasks.reach import Reacher

DOWN = np.diag([1.0, -1.0, -1.0])


def make(**overrides):
    return gym.make("defcorn/Grasp-v0", num_views=2, height=48, width=48, **overrides).unwrapped


@pytest.mark.parametrize("options, message", [
    ({"width": 0}, r"width must be an integer >= 16, got 0"),
    ({"height": -1}, r"height must be an integer >= 16, got -1"),
    ({"num_objects": 9}, r"num_objects must be an integer \[1, 7\], got 9"),
    ({"scene_kind": "shelves"}, r"scene_kind must be one of"),
    ({"num_views": 0}, r"num_views must be an integer \[2, 5\]"),
    ({"lift": 0.5}, r"unknown option lift; the options are"),
])
def test_options_are_checked_at_make(options, message):
    with pytest.raises(InvalidSceneError, match=message):
        gym.make("defcorn/Grasp-v0", **options)


def test_wrong_rank_and_fractional_gripper_actions_are_refused():
    env = make()
    env.reset(seed=2)
    q = env._qpos()[:7]
    with pytest.raises(InvalidActionError, match=r"path must have shape \(K, 7\).*got \(7,\)"):
        env.step({"path": q, "gripper": 1})
    with pytest.raises(InvalidActionError, match=r"gripper must be the integer 0 \(open\) or 1 \(close\), got 0\.5"):
        env.step({"path": q[None], "gripper": 0.5})
    assert env._actions_taken == 0
    env.close()


def test_observation_names_and_locates_the_target():
    env = make()
    obs, info = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    assert env.scene.kind == "table" and len(info["categories"]) == 5 and info["command"]["template"] == "fetch"
    k = env.command.target_index
    np.testing.assert_allclose(obs[OBS_TARGET_POSITION], env._built.world_centroids(env.data)[k], atol=1e-5)
    assert env.config.lift_height == 0.5 and env.config.split == "test"
    assert np.count_nonzero(np.any(obs["boxes"][:, 3:] > 0, axis=1)) == len(env.scene.boxes) == 5
    env.close()


def _scripted_grasp(env, lift):
    """Top-down grasp of the target with the true geometry, then a straight lift of ``lift`` metres."""
    k = env.command.target_index
    pos = env._built.object_poses(env.data)[0][k]
    top = env._built.assets[k].mesh.vertices[:, 2].max()
    grasp = pos + [0.0, 0.0, max(0.55 * top, 0.05)]
    reacher = Reacher(env.scene.robot_base)
    q = env._qpos()[:7].astype(float)
    q_pre = reacher.solve(DOWN, grasp + [0, 0, 0.15], q)
    q_grasp = reacher.solve(DOWN, grasp, q_pre)
    env.step({"path": np.stack([q_pre, q_grasp]), "gripper": 1})
    q_lift = reacher.solve(DOWN, grasp + [0, 0, lift], q_grasp)
    return env.step({"path": q_lift[None], "gripper": 1})


def test_lifting_50_cm_succeeds_and_20_cm_does_not():
    env = make(num_objects=1)
    for lift, expect in ((0.55, 1.0), (0.2, 0.0)):
        env.reset(seed=3)
        _, reward, _, _, info = _scripted_grasp(env, lift)
        assert info["held"] and reward == expect
    env.close()


def test_your_objects_on_the_table(user_mesh_folder):
    from pathlib import Path

    from defcorn_env.objects import load_mesh_folder

    meshes = load_mesh_folder(user_mesh_folder)
    env = make(objects=meshes)
    assert env.config.num_objects == 3  # the paper's 5, or all of yours where they are fewer
    for seed in (1, 2):
        obs, info = env.reset(seed=seed)
        assert env.scene.kind == "table"
        assert [Path(s["mesh_path"]).stem for s in info["object_specs"]] == ["can", "funnel", "milk"]
        k = info["command"]["target_index"]
        noun = info["phrases"][k].split()[-1]
        assert info["command"]["template"] == "fetch" and obs["command"] == f"Fetch the {noun}."
        np.testing.assert_allclose(obs[OBS_TARGET_POSITION], env._built.world_centroids(env.data)[k], atol=1e-5)
    env.close()
    two = make(objects=meshes, num_objects=2)
    _, info = two.reset(seed=1)
    assert len(info["object_specs"]) == 2
    two.close()
