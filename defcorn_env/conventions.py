"""Frames, cameras and observation keys: the conventions every part of defcorn shares.

- World frame z-up, metres, float32 in observations. Quaternions are MuJoCo's (w, x, y, z).
- Cameras are OpenCV pinholes: x right, y down, z forward. ``extrinsics`` is the
  camera-to-world 4x4; ``intrinsics`` is (fx, fy, cx, cy) in pixels, where pixel (i, j)
  covers u in [j, j + 1), v in [i, i + 1) (so its centre is (j + 0.5, i + 0.5)).
- MuJoCo cameras look down their own -z with y up; :func:`extrinsics_from_mujoco` converts.
- Images are (V, H, W, 3) uint8; masks (V, H, W) int32 with 0 = background, k = object k.
"""
from __future__ import annotations

import numpy as np

from defcorn_env.errors import InvalidCameraError

OBS_IMAGES = "images"
OBS_INTRINSICS = "intrinsics"
OBS_EXTRINSICS = "extrinsics"
OBS_COMMAND = "command"
OBS_QPOS = "qpos"
OBS_BOXES = "boxes"  # (MAX_BOXES, 6) centre + half-sizes of the known static furniture; zero rows unused
OBS_ROBOT_BASE = "robot_base"  # (3,) world position of the robot's base (a calibrated robot knows it)
OBSERVATION_KEYS = (OBS_IMAGES, OBS_INTRINSICS, OBS_EXTRINSICS, OBS_COMMAND, OBS_QPOS, OBS_BOXES, OBS_ROBOT_BASE)
"""The keys of a ``defcorn/PickPlace-v0`` observation."""

# Columns: the OpenCV camera axes expressed in MuJoCo's camera axes (x same, y and z flipped).
_MUJOCO_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])


def extrinsics_from_mujoco(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """Camera-to-world (4, 4) in OpenCV axes from MuJoCo's ``data.cam_xpos`` (3,) / ``cam_xmat`` (9,)."""
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ _MUJOCO_FROM_OPENCV
    pose[:3, 3] = cam_xpos
    return pose


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(fx, fy, cx, cy) of a MuJoCo camera with vertical field of view ``fovy_deg``, square pixels."""
    if not 0.0 < fovy_deg < 180.0:
        raise InvalidCameraError(f"fovy must lie in (0, 180) degrees, got {fovy_deg}")
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([focal, focal, width / 2.0, height / 2.0])


def look_at_rotation(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 3) world-from-camera rotation (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    norm = np.linalg.norm(forward)
    if not np.isfinite(norm) or norm < 1e-9:
        raise InvalidCameraError(f"camera eye {eye} and target {target} must differ")
    forward /= norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        raise InvalidCameraError("camera looks straight along the up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def mujoco_camera_quat(rotation_opencv: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) for a world-from-camera rotation in OpenCV axes."""
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (rotation_opencv @ _MUJOCO_FROM_OPENCV).reshape(-1))
    return quat


def validate_camera(intrinsics: np.ndarray, extrinsics: np.ndarray) -> None:
    """Raise :class:`InvalidCameraError` unless ``intrinsics`` (..., 4) and ``extrinsics`` (..., 4, 4) are sane."""
    intrinsics = np.asarray(intrinsics)
    extrinsics = np.asarray(extrinsics)
    if intrinsics.shape[-1:] != (4,) or extrinsics.shape[-2:] != (4, 4):
        raise InvalidCameraError(
            f"intrinsics must be (..., 4) and extrinsics (..., 4, 4), got {intrinsics.shape} and {extrinsics.shape}"
        )
    if not (np.all(np.isfinite(intrinsics)) and np.all(np.isfinite(extrinsics))):
        raise InvalidCameraError("camera parameters contain NaN or inf")
    if np.any(intrinsics[..., :2] <= 0):
        raise InvalidCameraError("focal lengths must be positive")
    rot = extrinsics[..., :3, :3]
    should_be_eye = np.einsum("...ji,...jk->...ik", rot, rot)
    if not np.allclose(should_be_eye, np.eye(3), atol=1e-4) or np.any(np.linalg.det(rot) < 0):
        raise InvalidCameraError("extrinsics rotation is not a proper rotation")


def project(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixel coordinates (N, 2) as (u, v) and depth along the optical axis (N,)."""
    world_from_cam = np.asarray(extrinsics, float)
    in_cam = (np.asarray(points, float) - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    depth = in_cam[:, 2]
    fx, fy, cx, cy = intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([fx * in_cam[:, 0] / depth + cx, fy * in_cam[:, 1] / depth + cy], axis=1)
    return uv, depth


def unproject(pixels: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) as (u, v) with depth along the optical axis (N,) -> world points (N, 3)."""
    fx, fy, cx, cy = intrinsics
    pixels = np.asarray(pixels, float)
    depth = np.asarray(depth, float)
    in_cam = np.stack([(pixels[:, 0] - cx) / fx * depth, (pixels[:, 1] - cy) / fy * depth, depth], axis=1)
    world_from_cam = np.asarray(extrinsics, float)
    return in_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def pixel_rays(intrinsics: np.ndarray, extrinsics: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin (3,) and unit directions (H, W, 3) in the world through every pixel centre."""
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([jj.ravel(), ii.ravel()], axis=1)
    points = unproject(pixels, np.ones(len(pixels)), intrinsics, extrinsics)
    origin = np.asarray(extrinsics, float)[:3, 3]
    dirs = points - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origin, dirs.reshape(height, width, 3)


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a MuJoCo quaternion (w, x, y, z); it need not be normalised."""
    w, x, y, z = np.asarray(quat, float) / np.linalg.norm(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw_quat(yaw: float) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) of a rotation by ``yaw`` radians about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
