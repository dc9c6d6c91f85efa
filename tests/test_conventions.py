import mujoco
import numpy as np
import pytest

from defcorn_env import conventions as C
from defcorn_env.errors import InvalidCameraError


def _random_camera(rng):
    eye = rng.uniform(-1.5, 1.5, 3) + np.array([0, 0, 1.5])
    target = rng.uniform(-0.3, 0.3, 3)
    return eye, target


def test_look_at_is_a_proper_rotation_facing_the_target():
    rng = np.random.default_rng(0)
    for _ in range(20):
        eye, target = _random_camera(rng)
        rot = C.look_at_rotation(eye, target)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        forward = (target - eye) / np.linalg.norm(target - eye)
        np.testing.assert_allclose(rot[:, 2], forward, atol=1e-9)
        assert rot[2, 1] < 0  # image y (down) points down in the world


def test_mujoco_camera_matches_opencv_extrinsics():
    rng = np.random.default_rng(1)
    eye, target = _random_camera(rng)
    rot = C.look_at_rotation(eye, target)
    spec = mujoco.MjSpec()
    spec.worldbody.add_camera(name="cam", pos=eye, quat=C.mujoco_camera_quat(rot), fovy=50)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pose = C.extrinsics_from_mujoco(data.cam_xpos[0], data.cam_xmat[0])
    np.testing.assert_allclose(pose[:3, :3], rot, atol=1e-6)
    np.testing.assert_allclose(pose[:3, 3], eye, atol=1e-9)
    # MuJoCo's camera looks down its own -z: the OpenCV z axis is minus that.
    np.testing.assert_allclose(pose[:3, 2], -data.cam_xmat[0].reshape(3, 3)[:, 2], atol=1e-9)


def test_project_unproject_round_trip_and_centre():
    rng = np.random.default_rng(2)
    eye, target = _random_camera(rng)
    pose = np.eye(4)
    pose[:3, :3] = C.look_at_rotation(eye, target)
    pose[:3, 3] = eye
    K = C.intrinsics_from_fovy(50.0, 120, 160)
    uv, depth = C.project(target[None], K, pose)
    np.testing.assert_allclose(uv[0], [80.0, 60.0], atol=1e-6)
    pixels = rng.uniform([0, 0], [160, 120], (50, 2))
    z = rng.uniform(0.2, 3.0, 50)
    back_uv, back_z = C.project(C.unproject(pixels, z, K, pose), K, pose)
    np.testing.assert_allclose(back_uv, pixels, atol=1e-6)
    np.testing.assert_allclose(back_z, z, atol=1e-9)


def test_intrinsics_from_fovy_spans_the_field_of_view():
    fx, fy, cx, cy = C.intrinsics_from_fovy(60.0, 100, 200)
    assert fx == fy
    assert np.rad2deg(2 * np.arctan(50 / fy)) == pytest.approx(60.0)
    assert (cx, cy) == (100.0, 50.0)


def test_pixel_rays_are_unit_and_centre_ray_is_forward():
    pose = np.eye(4)
    pose[:3, :3] = C.look_at_rotation(np.array([1.0, 0, 1]), np.zeros(3))
    pose[:3, 3] = [1.0, 0, 1]
    origin, dirs = C.pixel_rays(C.intrinsics_from_fovy(50, 4, 4), pose, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    centre = dirs[1:3, 1:3].mean(axis=(0, 1))
    np.testing.assert_allclose(centre / np.linalg.norm(centre), pose[:3, 2], atol=1e-6)


@pytest.mark.parametrize(
    "intrinsics, extrinsics",
    [
        (np.array([np.nan, 1, 1, 1]), np.eye(4)),
        (np.array([100.0, 100, 64, 64]), np.diag([1.0, 1, np.inf, 1])),
        (np.array([-1.0, 100, 64, 64]), np.eye(4)),
        (np.array([100.0, 100, 64, 64]), np.diag([2.0, 1, 1, 1])),
        (np.array([100.0, 100, 64]), np.eye(4)),
    ],
)
def test_validate_camera_rejects_bad_parameters(intrinsics, extrinsics):
    with pytest.raises(InvalidCameraError):
        C.validate_camera(intrinsics, extrinsics)


def test_quaternion_helpers():
    yaw = 0.7
    rot = C.quat_to_matrix(C.yaw_quat(yaw))
    np.testing.assert_allclose(rot[:2, :2], [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]], atol=1e-12)
    mat = np.zeros(9)
    q = np.random.default_rng(3).normal(size=4)
    mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
    np.testing.assert_allclose(C.quat_to_matrix(q), mat.reshape(3, 3), atol=1e-12)
