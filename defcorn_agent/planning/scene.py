"""Scene inputs of the planners: oracle object states from an env's ground truth, and static boxes.

Oracle perception (the evaluation's upper bound) encodes each true object's surface cloud with
f_enc, as the estimator's training targets are made; the bounding radius comes from the mesh.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import Obstacles, make_obstacles
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_agent.planning.latent_robot import encode_padded
from defcorn_env.conventions import quat_to_matrix
from defcorn_env.objects import ObjectSpec, build_object
from defcorn_env.tasks.motion import MAX_BOXES

NUM_SURFACE_POINTS = 512
MAX_SLOTS = 16  # object slots of the obstacle sets: the estimator's N, and >= any scene's objects
MAX_SOLIDS = MAX_BOXES + 1  # the boxes and the floor


@dataclass(frozen=True)
class TrueObjects:
    """The true objects of a scene in the world: surface clouds (K, N, 3), centroids (K, 3), rep points
    (K, M, 3), bounding radii (K,) about the centroid; meshes (K trimesh, posed) for reference checks."""

    points: np.ndarray
    centroids: np.ndarray
    rep_points: np.ndarray
    radius: np.ndarray
    meshes: tuple


def true_objects(object_specs: list[dict], object_poses: np.ndarray, num_points: int = NUM_SURFACE_POINTS,
                 seed: int = 0) -> TrueObjects:
    """Posed ground truth from an env's ``info["object_specs"]`` and ``info["object_poses"]`` (K, 7)."""
    poses = np.asarray(object_poses, np.float64).reshape(-1, 7)
    if len(poses) != len(object_specs):
        raise PlanningInputError(f"{len(object_specs)} object specs but {len(poses)} poses")
    points, centroids, reps, radii, meshes = [], [], [], [], []
    for k, (spec, pose) in enumerate(zip(object_specs, poses)):
        asset = build_object(ObjectSpec.from_dict(spec))
        rot, pos = quat_to_matrix(pose[3:]), pose[:3]
        move = lambda x: (np.asarray(x, np.float64) @ rot.T + pos).astype(np.float32)  # noqa: E731
        points.append(move(asset.sample_surface(num_points, seed=seed * 1000 + k)))
        centroids.append(move(asset.centroid))
        reps.append(move(asset.rep_points))
        radii.append(np.linalg.norm(asset.mesh.vertices - asset.centroid, axis=1).max())
        mesh = asset.mesh.copy()
        mesh.vertices = move(mesh.vertices)
        meshes.append(mesh)
    if not points:
        return TrueObjects(np.zeros((0, num_points, 3), np.float32), np.zeros((0, 3), np.float32),
                           np.zeros((0, 32, 3), np.float32), np.zeros(0, np.float32), ())
    return TrueObjects(np.stack(points), np.stack(centroids), np.stack(reps), np.asarray(radii, np.float32),
                       tuple(meshes))


def oracle_states(params, config: OricornConfig, objects: TrueObjects) -> ObjectState:
    """f_enc of the true clouds: ObjectState with leading (K,)."""
    return encode_padded(params, config, objects.points, objects.centroids, objects.rep_points)


def split_boxes(boxes) -> tuple[np.ndarray, np.ndarray]:
    """Rows (P, 6) of centre and half-sizes (zero rows = padding) -> centres, halves (P', 3)."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    used = np.any(boxes[:, 3:] > 0, axis=1)
    return boxes[used, :3], boxes[used, 3:]


def state_radius(states: ObjectState, pad: float = 0.05) -> np.ndarray:
    """A bounding radius for states without a mesh (estimated ones): farthest rep point from c plus ``pad``."""
    return np.asarray(jnp.max(jnp.linalg.norm(states.p - states.c[..., None, :], axis=-1), axis=-1) + pad)


def scene_obstacles(states: ObjectState, radius, mask, boxes, solid_margin: float = 0.0) -> Obstacles:
    """Obstacles of H hypotheses (states, radius, mask with leading (H, K)) and an observation's ``boxes``
    (rows of centre and half-sizes, zero rows unused), padded to MAX_SLOTS objects and MAX_SOLIDS solids
    so that every scene shares the compiled checkers. ``solid_margin`` (m) grows every box by that much
    on each side: f_plane's answers then keep the links that far from the boards."""
    if solid_margin < 0:
        raise PlanningInputError(f"solid_margin must be >= 0, got {solid_margin}")
    centres, halves = split_boxes(boxes)
    return make_obstacles(states, radius, mask, centres, halves + solid_margin, max_objects=MAX_SLOTS,
                          max_solids=MAX_SOLIDS)


def support_height(boxes, point) -> float:
    """z of the surface under ``point`` (3,): the highest top, at most 2 cm above the point, of a box whose
    footprint holds the point's xy; 0 (the floor) if none."""
    centres, halves = split_boxes(boxes)
    point = np.asarray(point, np.float64)
    tops = centres[:, 2] + halves[:, 2]
    under = np.all(np.abs(point[:2] - centres[:, :2]) <= halves[:, :2], axis=1) & (tops <= point[2] + 0.02)
    return float(tops[under].max()) if under.any() else 0.0
