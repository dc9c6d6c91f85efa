"""Fixed scene cameras: a serialisable spec and a seeded sampler within bounds."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defcorn_env.conventions import look_at_rotation, mujoco_camera_quat
from defcorn_env.errors import InvalidCameraError

MIN_VIEWS, MAX_VIEWS = 2, 5


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera at ``eye`` looking at ``target`` with vertical field of view ``fovy`` (deg)."""

    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 50.0

    def __post_init__(self):
        if not (np.all(np.isfinite(self.eye)) and np.all(np.isfinite(self.target)) and np.isfinite(self.fovy)):
            raise InvalidCameraError(f"camera {self.name!r} has non-finite parameters")

    def mujoco_quat(self) -> np.ndarray:
        """(4,) MuJoCo camera orientation (w, x, y, z)."""
        return mujoco_camera_quat(look_at_rotation(np.array(self.eye), np.array(self.target)))

    def to_dict(self) -> dict:
        return {"name": self.name, "eye": list(self.eye), "target": list(self.target), "fovy": self.fovy}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraSpec":
        return cls(d["name"], tuple(map(float, d["eye"])), tuple(map(float, d["target"])), float(d["fovy"]))


@dataclass(frozen=True)
class CameraBounds:
    """Where fixed cameras may stand, in spherical coordinates around the workspace centre.

    Azimuth 0 looks from the robot's side (-x) towards +x; cameras stay on the robot's half
    so that they see the faces of shelf compartments, and keep ``robot_gap_deg`` away from
    azimuth 0, where the arm would block the view.
    """

    distance: tuple[float, float] = (0.65, 1.05)
    azimuth_deg: tuple[float, float] = (-80.0, 80.0)
    robot_gap_deg: float = 22.0
    elevation_deg: tuple[float, float] = (20.0, 55.0)
    target_jitter: float = 0.05
    fovy_deg: tuple[float, float] = (45.0, 55.0)


def sample_cameras(
    rng: np.random.Generator, num_views: int, center: np.ndarray, bounds: CameraBounds = CameraBounds()
) -> tuple[CameraSpec, ...]:
    """``num_views`` cameras facing ``center`` (3,), spread in azimuth so that views differ."""
    if not MIN_VIEWS <= num_views <= MAX_VIEWS:
        raise InvalidCameraError(f"num_views must be in [{MIN_VIEWS}, {MAX_VIEWS}], got {num_views}")
    gap = bounds.robot_gap_deg
    lo, hi = bounds.azimuth_deg[0] + gap, bounds.azimuth_deg[1] - gap
    edges = np.linspace(lo, hi, num_views + 1)
    cameras = []
    for i in range(num_views):
        folded = rng.uniform(edges[i], edges[i + 1])  # an azimuth with the gap around 0 cut out
        azimuth = np.deg2rad(folded + np.sign(folded) * gap)
        elevation = np.deg2rad(rng.uniform(*bounds.elevation_deg))
        distance = rng.uniform(*bounds.distance)
        target = np.asarray(center, float) + rng.uniform(-bounds.target_jitter, bounds.target_jitter, 3)
        offset = distance * np.array(
            [-np.cos(elevation) * np.cos(azimuth), -np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        cameras.append(
            CameraSpec(
                f"view{i}",
                tuple(float(x) for x in target + offset),
                tuple(float(x) for x in target),
                float(rng.uniform(*bounds.fovy_deg)),
            )
        )
    return tuple(cameras)
