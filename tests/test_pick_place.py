"""defcorn/PickPlace-v0: spaces, determinism, bad actions, and scripted episodes under physics."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import gymnasium as gym
import mink
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from defcorn_env import robot
from defcorn_env.errors import InvalidActionError, InvalidSceneError
from defcorn_env.tasks.commands import TEMPLATES
from defcorn_env.tasks.pick_place import PickPlaceConfig

DOWN = np.diag([1.0, -1.0, -1.0])  # end-effector z pointing down


def make(**overrides):
    return gym.make("defcorn/PickPlace-v0", **overrides).unwrapped


class ArmIK:
    """Scripted joint targets from ground truth: mink on a Panda-only model at the scene's base."""

    def __init__(self, base):
        spec = robot.panda_spec()
        spec.body(robot.BASE_BODY).pos = base
        self.model = spec.compile()
        self.config = mink.Configuration(self.model)

    def solve(self, position, q_start):
        q = np.concatenate([q_start, [robot.FINGER_OPEN] * 2])
        self.config.update(q)
        task = mink.FrameTask(robot.EE_SITE, "site", position_cost=1.0, orientation_cost=1.0)
        task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(DOWN), position))
        posture = mink.PostureTask(self.model, cost=1e-2)  # stay near the start: short, natural paths
        posture.set_target(q)
        for _ in range(300):
            velocity = mink.solve_ik(self.config, [task, posture], 0.05, "daqp", limits=[mink.ConfigurationLimit(self.model)])
            self.config.integrate_inplace(velocity, 0.05)
            if np.linalg.norm(task.compute_error(self.config)) < 1e-3:
                return self.config.q[:7].copy()
        raise AssertionError(f"IK did not reach {position}")


def grasp_point(env, index):
    pos = env.unwrapped._built.object_poses(env.unwrapped.data)[0][index]
    top = env.unwrapped._built.assets[index].mesh.vertices[:, 2].max()
    return pos + np.array([0.0, 0.0, max(0.55 * top, 0.05)])  # fingertips reach ~4 cm past the site


@pytest.fixture(scope="module")
def env():
    e = make(num_views=2, height=64, width=64)
    yield e
    e.close()


def test_check_env_passes():
    # 4 waypoints: the random paths that check_env steps through then need a 16th of the simulation
    e = gym.make("defcorn/PickPlace-v0", num_views=2, height=48, width=48, num_objects=2, scene_kind="table",
                 max_waypoints=4)
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_observation_matches_space_and_hides_ground_truth(env):
    obs, info = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    assert set(obs) == {"images", "intrinsics", "extrinsics", "command", "qpos", "boxes", "robot_base"}
    np.testing.assert_allclose(obs["robot_base"], env.scene.robot_base)
    assert np.count_nonzero(np.any(obs["boxes"][:, 3:] > 0, axis=1)) == len(env.scene.boxes)
    assert obs["images"].shape == (2, 64, 64, 3) and obs["images"].dtype == np.uint8
    assert info["masks"].shape == (2, 64, 64)
    assert info["object_poses"].shape == (len(info["categories"]), 7)
    assert obs["command"] == info["command"]["text"]


def test_a_given_command_replaces_the_sampled_one(env):
    from defcorn_env.errors import InvalidSceneError
    from defcorn_env.tasks.commands import Command

    _, info = env.reset(seed=5)
    command = Command("Fetch the thing.", "fetch", 0, "the thing", None, None, None)
    obs, info = env.reset(seed=5, options={"scene": env.scene, "command": command.to_dict()})
    assert obs["command"] == "Fetch the thing." and info["command"]["target_index"] == 0
    with pytest.raises(InvalidSceneError, match="names object 9"):
        env.reset(seed=5, options={"command": Command("Fetch it.", "fetch", 9, "it", None, None, None)})


def test_same_seed_same_scene_images_and_command():
    a, b = make(num_views=2, height=48, width=48), make(num_views=2, height=48, width=48)
    obs_a, info_a = a.reset(seed=11)
    obs_b, info_b = b.reset(seed=11)
    np.testing.assert_array_equal(obs_a["images"], obs_b["images"])
    assert obs_a["command"] == obs_b["command"]
    assert info_a["scene"] == info_b["scene"]
    obs_c, _ = b.reset(seed=12)
    assert not np.array_equal(obs_a["images"], obs_c["images"])
    a.close(), b.close()


def test_robot_starts_clear_of_the_scene(env):
    for seed in range(4):
        env.reset(seed=seed)
        model, data = env._built.model, env.data
        robot_bodies = {model.body(b).id for b in (robot.BASE_BODY, *[f"panda0_link{i}" for i in range(8)], *robot.FINGER_BODIES)}
        for c in data.contact[: data.ncon]:
            pair = {model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]}
            assert not (pair & robot_bodies) or c.dist > -1e-3, f"seed {seed}: robot touches the scene at reset"


@pytest.mark.parametrize(
    "action, message",
    [
        ({"path": np.zeros((3, 6)), "gripper": 0}, "shape"),
        ({"path": np.full((2, 7), np.nan), "gripper": 0}, "NaN"),
        ({"path": np.tile(robot.HOME_QPOS, (2, 1)) + [0, 0, 0, 5.0, 0, 0, 0], "gripper": 0}, "joint 4"),
        ({"path": robot.HOME_QPOS[None], "gripper": 3}, "gripper"),
        ({"path": robot.HOME_QPOS[None]}, "keys"),
        ({"path": robot.HOME_QPOS, "gripper": 0}, r"path must have shape \(K, 7\).*got \(7,\)"),
        ({"path": robot.HOME_QPOS[None], "gripper": 0.5}, r"gripper must be the integer 0 \(open\) or 1 \(close\)"),
        ({"path": [["up"] * 7], "gripper": 0}, "path must be a numeric"),
    ],
)
def test_bad_actions_are_clear_errors(env, action, message):
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=message):
        env.step(action)


def test_the_arm_settles_at_each_waypoint_of_a_path(env):
    # Joint 1 swings 0.8 rad out and back: the servos lag a moving target by ~0.1 s, so the arm must stop at
    # the far waypoint (a corner) and at the end, not cut the corner or still be moving when the step returns.
    env.reset(seed=0)
    out, back = robot.HOME_QPOS + [0.8, 0, 0, 0, 0, 0, 0], robot.HOME_QPOS + [0.1, 0, 0, 0, 0, 0, 0]
    farthest = []

    def record(m, d):  # the farthest joint 1 gets during the step
        farthest.append(d.qpos[env._built.arm_qpos][0])
    mujoco.set_mjcb_control(record)
    try:
        env.step({"path": np.stack([out, back]), "gripper": 0})
    finally:
        mujoco.set_mjcb_control(None)
    assert abs(max(farthest) - out[0]) < 2 * env.config.waypoint_tolerance, max(farthest)
    assert np.abs(env.data.qpos[env._built.arm_qpos] - back).max() < 2 * env.config.waypoint_tolerance
    assert env._built.model.opt.timestep * len(farthest) < 4.0  # simulated seconds


def test_a_joint_speed_the_servos_cannot_follow_is_rejected():
    with pytest.raises(InvalidSceneError, match="joint_speed"):
        make(joint_speed=1.2)


@pytest.mark.parametrize("option, value, message", [
    ("width", 0, r"width must be an integer >= 16, got 0"),
    ("height", -1, r"height must be an integer >= 16, got -1"),
    ("height", 15, r"height must be an integer >= 16"),
    ("width", 64.0, r"width must be an integer >= 16, got 64\.0"),
    ("width", "64", r"width must be an integer"),
    ("scene_kind", "kitchen", r"scene_kind must be one of \(None, 'table', 'shelf'\), got 'kitchen'"),
    ("num_objects", 0, r"num_objects must be an integer \[1, 7\], got 0"),
    ("num_objects", 8, r"num_objects must be an integer \[1, 7\]"),
    ("num_objects", 2.5, r"num_objects must be an integer"),
    ("num_objects", True, r"num_objects must be an integer"),
    ("num_views", 1, r"num_views must be an integer \[2, 5\], got 1"),
    ("num_views", 6, r"num_views must be an integer \[2, 5\]"),
    ("split", "user", r"split must be one of \('train', 'test'\)"),
    ("template", "place_under", r"template must be one of \(None, 'fetch', 'give'"),
    ("hand_camera", 1, r"hand_camera must be True or False"),
    ("max_waypoints", 0, r"max_waypoints must be an integer >= 1"),
    ("max_actions", -2, r"max_actions must be an integer >= 1"),
    ("joint_speed", 0.0, r"joint_speed must be a finite number in \(0, "),
    ("waypoint_seconds", float("nan"), r"waypoint_seconds must be a finite number"),
    ("lift_height", -0.1, r"lift_height must be a finite number in \(0, inf\]"),
    ("colour", "red", r"unknown option colour; the options are scene_kind, num_objects, num_views"),
])
def test_every_option_is_checked_at_make(option, value, message):
    with pytest.raises(InvalidSceneError, match=message):
        gym.make("defcorn/PickPlace-v0", **{option: value})


def test_numpy_integer_options_are_accepted():
    config = PickPlaceConfig(height=np.int64(32), width=np.int32(48), num_objects=np.int64(2), scene_kind="table")
    assert (config.height, config.width, config.num_objects) == (32, 48, 2)


def test_every_template_can_be_requested(env):
    seen = set()
    for template in TEMPLATES:
        for seed in range(20):
            try:
                _, info = env.reset(seed=seed, options={"template": template})
            except Exception:
                continue
            assert info["command"]["template"] == template
            seen.add(template)
            break
    assert seen == set(TEMPLATES)


def test_rgb_array_render():
    e = gym.make("defcorn/PickPlace-v0", num_views=2, height=48, width=48, render_mode="rgb_array")
    e.reset(seed=1)
    frame = e.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    e.close()


def test_scripted_fetch_lifts_and_holds_the_target():
    env = make(scene_kind="table", num_objects=1, template="fetch", num_views=2, height=48, width=48)
    obs, info = env.reset(seed=3)
    assert info["categories"] == ["can"]
    ik = ArmIK(env.scene.robot_base)
    grasp = grasp_point(env, 0)
    q_pre = ik.solve(grasp + [0, 0, 0.15], obs["qpos"][:7].astype(float))
    q_grasp = ik.solve(grasp, q_pre)
    obs, reward, terminated, _, info = env.step({"path": np.stack([q_pre, q_grasp]), "gripper": 1})
    assert info["held"] and reward == 0.0 and not terminated
    obs, reward, terminated, _, info = env.step({"path": ik.solve(grasp + [0, 0, 0.2], q_grasp)[None], "gripper": 1})
    assert info["held"] and reward == 1.0 and terminated


def test_scripted_place_left_succeeds_and_wrong_side_fails():
    for target_side, expect in ((0.16, 1.0), (-0.16, 0.0)):
        env = make(scene_kind="table", num_objects=1, template="fetch", num_views=2, height=48, width=48)
        obs, info = env.reset(seed=3)
        scene = env.scene
        # Re-use the scene with a second object next to the first and ask for "left of" it.
        from dataclasses import replace
        from defcorn_env.objects import ObjectSpec
        from defcorn_env.scenes import PlacedObject
        can = scene.objects[0]
        bowl = PlacedObject(ObjectSpec("bowl", 0, "train", 1.0, "blue", "matte"), (can.pos[0], can.pos[1] + 0.2, can.pos[2]))
        env.reset(seed=3, options={"scene": replace(scene, objects=(can, bowl)), "template": "place_left"})
        assert env.command.target_index == 0 and env.command.goal_index == 1
        ik = ArmIK(scene.robot_base)
        grasp = grasp_point(env, 0)
        q = ik.solve(grasp + [0, 0, 0.15], env._qpos()[:7].astype(float))
        q_grasp = ik.solve(grasp, q)
        env.step({"path": np.stack([q, q_grasp]), "gripper": 1})
        goal_xy = env._built.object_poses(env.data)[0][1][:2]
        drop = np.array([goal_xy[0], goal_xy[1] + target_side, grasp[2] + 0.005])
        q_up = ik.solve(grasp + [0, 0, 0.15], q_grasp)
        q_over = ik.solve(drop + [0, 0, 0.15], q_up)
        q_down = ik.solve(drop, q_over)
        _, reward, _, _, info = env.step({"path": np.stack([q_up, q_over, q_down]), "gripper": 0})
        assert reward == expect, (target_side, info["object_poses"])
        env.close()


# ---------------------------------------------------------------------------------------- your own objects
def _stem(spec: dict) -> str:
    from pathlib import Path

    return Path(spec["mesh_path"]).stem


def _named(info, index):
    """The noun of object ``index`` in info["phrases"] ("the matte blue milk" -> "milk")."""
    return info["phrases"][index].split()[-1]


def test_a_folder_of_your_meshes_is_the_scene_and_the_commands_name_them(user_mesh_folder):
    from defcorn_agent.grounding.commands import parse_command
    from defcorn_env.objects import load_mesh_folder

    meshes = load_mesh_folder(user_mesh_folder)
    env = make(objects=meshes, num_views=2, height=48, width=48, scene_kind="table")
    assert env.config.objects == tuple(m.spec for m in meshes)
    seen_templates = set()
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        # only the given objects, each once (num_objects None: all of them), in the folder's order
        assert [_stem(s) for s in info["object_specs"]] == ["can", "funnel", "milk"]
        assert all(s["split"] == "user" for s in info["object_specs"])
        assert info["categories"] == ["can", "object", "object"]
        assert [_named(info, k) for k in range(3)] == ["can", "funnel", "milk"]
        command = info["command"]
        parsed = parse_command(obs["command"])
        # the command names its objects by their stems, as info["phrases"] does
        assert parsed.target == _named(info, command["target_index"]) in ("can", "funnel", "milk")
        assert command["target_phrase"] == f"the {parsed.target}"
        if command["goal_index"] is not None:
            assert parsed.goal == _named(info, command["goal_index"]) != parsed.target
        assert "object" not in obs["command"]
        seen_templates.add(command["template"])
        assert obs["images"].std() > 5
    assert len(seen_templates) > 1
    obs, info = env.reset(seed=5, options={"template": "fetch"})
    assert info["command"]["template"] == "fetch" and parse_command(obs["command"]).target in ("can", "funnel", "milk")
    env.close()


def test_a_scene_holds_num_objects_of_your_objects_each_once(user_mesh_folder):
    from defcorn_env.objects import load_mesh_folder

    env = make(objects=load_mesh_folder(user_mesh_folder), num_objects=2, num_views=2, height=48, width=48)
    draws = set()
    for seed in range(4):
        _, info = env.reset(seed=seed)
        stems = [_stem(s) for s in info["object_specs"]]
        assert len(stems) == len(set(stems)) == 2 and set(stems) <= {"can", "funnel", "milk"}
        draws.add(tuple(stems))
    assert len(draws) > 1  # each scene draws its own pair
    env.close()


@pytest.mark.parametrize("objects, extra, message", [
    ([], {}, r"objects must hold at least one object, got an empty list"),
    ("meshes/", {}, r"objects must be a list of ObjectAssets or ObjectSpecs \(load a folder with "
                    r"defcorn_env\.objects\.load_mesh_folder\), got str"),
    (["milk.obj"], {}, r"objects\[0\] must be an ObjectAsset or ObjectSpec, got str"),
    (7, {}, r"objects must be a list of ObjectAssets or ObjectSpecs, got int"),
    ("folder", {"num_objects": 5}, r"num_objects is 5 but objects holds only 3"),
])
def test_your_objects_are_checked_at_make(user_mesh_folder, objects, extra, message):
    from defcorn_env.objects import load_mesh_folder

    if objects == "folder":
        objects = load_mesh_folder(user_mesh_folder)
    for task in ("defcorn/PickPlace-v0", "defcorn/Grasp-v0", "defcorn/MotionPlan-v0"):
        with pytest.raises(InvalidSceneError, match=message):
            gym.make(task, objects=objects, **extra)


def test_a_folder_whose_every_file_was_skipped_is_refused_at_make(tmp_path):
    from defcorn_env.errors import InvalidMeshError
    from defcorn_env.objects import ObjectSpec, load_mesh_folder

    (tmp_path / "broken.obj").write_text("not a mesh")
    loaded = load_mesh_folder(tmp_path, strict=False)
    with pytest.raises(InvalidSceneError, match=r"empty list: all 1 files were skipped \(see its \.reports\)"):
        gym.make("defcorn/PickPlace-v0", objects=loaded)
    gone = ObjectSpec("object", 0, "user", 1.0, "red", "matte", mesh_path=str(tmp_path / "gone.obj"))
    with pytest.raises(InvalidMeshError, match=r"gone\.obj: cannot read mesh"):  # at make, not at the first reset
        gym.make("defcorn/PickPlace-v0", objects=[gone])
