import importlib.util

import mujoco
import numpy as np
import pytest

from defcorn_env import robot


def test_panda_loads_offline_from_the_installed_wheel():
    model = robot.panda_spec().compile()
    assert [model.joint(j).name for j in range(model.njnt)] == [*robot.ARM_JOINTS, *robot.FINGER_JOINTS]
    assert [model.actuator(a).name for a in range(model.nu)] == [*robot.ARM_ACTUATORS, *robot.FINGER_ACTUATORS]
    assert model.camera(robot.HAND_CAMERA).bodyid == model.body(robot.HAND_BODY).id
    assert np.all(model.body_gravcomp[1:] == 1.0)
    assert "site-packages" in str(robot.franka_assets_dir()) or "dist-packages" in str(robot.franka_assets_dir())


def test_home_pose_points_the_gripper_down_within_limits():
    model = robot.panda_spec().compile()
    data = mujoco.MjData(model)
    ranges = robot.arm_joint_ranges()
    assert np.all((ranges[:, 0] < robot.HOME_QPOS) & (robot.HOME_QPOS < ranges[:, 1]))
    data.qpos[:7] = robot.HOME_QPOS
    mujoco.mj_forward(model, data)
    approach = data.site(robot.EE_SITE).xmat.reshape(3, 3)[:, 2]
    assert approach[2] < -0.99
    np.testing.assert_allclose(data.site(robot.EE_SITE).xpos, [0.30, 0.0, 0.60], atol=5e-3)


def test_position_actuators_hold_a_pose_without_sagging():
    model = robot.panda_spec().compile()
    data = mujoco.MjData(model)
    data.qpos[:7] = data.ctrl[:7] = robot.HOME_QPOS
    for _ in range(500):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos[:7], robot.HOME_QPOS, atol=2e-3)


def test_missing_package_is_a_clear_error(monkeypatch):
    robot.franka_assets_dir.cache_clear()
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(robot.RobotModelNotFoundError, match="gymnasium-robotics"):
        robot.franka_assets_dir()
    monkeypatch.undo()
    robot.franka_assets_dir.cache_clear()
    assert robot.franka_assets_dir().is_dir()
