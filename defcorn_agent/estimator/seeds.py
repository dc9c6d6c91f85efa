"""Initial oriCORN states from the objects of a visual hull (``estimator.hull``): one slot per object.

Per object with voxel centres V (Q, 3) of edge ``voxel``:

- c: the mean of V, less ``centre_offset`` (the hull's mean offset from the true centroids, measured on
  TRAIN scenes; the surface cloud stays where the hull puts it, only the reference point moves);
- p: the M representative points, ``REP_CLUSTERS`` k-means centres of V repeated to M (the true p are
  the centroids of at most 8 convex parts, padded by repetition);
- z: f_enc of ``num_points`` points drawn uniformly on the faces of the surface voxels (those with an
  empty 6-neighbour), moved ``shrink`` metres inwards (a visual hull is larger than its object), centred
  at c, as the training targets encode a true surface cloud;
- confidence: 1 - exp(-volume / ``CONFIDENCE_VOLUME``), in [0, 1): phantoms and fragments are small.

``seed_states`` pads to a fixed slot count and encodes all slots in one jitted call, so any scene of
at most ``slots`` objects compiles once.
"""
from __future__ import annotations


import jax.numpy as jnp
import numpy as np

from defcorn_agent.estimator.hull import HullObject
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import encode_batch_jit
from defcorn_agent.oricorn.state import ObjectState

REP_CLUSTERS = 8
CONFIDENCE_VOLUME = 5e-5  # m³ (50 cm³): an object of this hull volume has confidence 1 - 1/e
_KMEANS_ITERS = 8


def kmeans_centres(points: np.ndarray, k: int, iters: int = _KMEANS_ITERS) -> np.ndarray:
    """(min(k, Q), 3) k-means centres of points (Q, 3), started from farthest-point samples (deterministic)."""
    points = np.asarray(points, np.float64)
    k = min(k, len(points))
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    centres = points[chosen]
    for _ in range(iters):
        owner = np.argmin(np.linalg.norm(points[:, None] - centres[None], axis=-1), axis=1)
        centres = np.stack([points[owner == j].mean(0) if np.any(owner == j) else centres[j] for j in range(k)])
    return centres.astype(np.float32)


def surface_samples(obj: HullObject, voxel: float, count: int, rng: np.random.Generator, shrink: float = 0.0
                    ) -> np.ndarray:
    """(count, 3) points drawn uniformly on the exposed faces of the object's voxels, each moved ``shrink``
    metres (at most one voxel) inwards along its face's normal."""
    lo = obj.index.min(0) - 1
    local = obj.index - lo
    volume = np.zeros(tuple(local.max(0) + 2), bool)
    volume[tuple(local.T)] = True
    steps = np.concatenate([np.eye(3, dtype=int), -np.eye(3, dtype=int)])             # (6, 3): +x +y +z -x -y -z
    exposed = ~volume[tuple((local[:, None] + steps[None]).reshape(-1, 3).T)].reshape(len(local), 6)
    voxels, faces = np.nonzero(exposed)
    if not len(voxels):
        return obj.points[rng.integers(len(obj.points), size=count)]
    pick = rng.integers(len(voxels), size=count)
    offset = rng.uniform(-0.5, 0.5, (count, 3))
    inset = 0.5 - min(shrink / voxel, 1.0)
    offset[np.arange(count), faces[pick] % 3] = inset * steps[faces[pick]].sum(axis=1)
    return (obj.points[voxels[pick]] + voxel * offset).astype(np.float32)


def seed_states(params, config: OricornConfig, objects: list[HullObject], voxel: float, slots: int,
                num_points: int = 512, seed: int = 0, shrink: float = 0.0, centre_offset=(0.0, 0.0, 0.0),
                fits: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] | None = None
                ) -> tuple[ObjectState, np.ndarray, np.ndarray]:
    """States with leading (slots,) of the hull's objects (module docstring), the first ``slots`` of them
    (``hull_objects`` orders them largest first); slot mask (slots,) bool and confidences (slots,).
    ``fits`` (one per object, or None) replace an object's cloud (num_points, 3), centroid (3,) and
    representative points (M, 3) by a fitted shape's (``shape_fit.fitted_geometry``).

    Padded slots repeat the last object's state (or a dummy at the origin) and are masked False.
    """
    rng = np.random.default_rng(seed)
    objects = list(objects)[:slots]
    m = config.num_rep_points
    clouds = np.zeros((slots, num_points, 3), np.float32)
    centroids = np.zeros((slots, 3), np.float32)
    reps = np.zeros((slots, m, 3), np.float32)
    fits = [None] * len(objects) if fits is None else list(fits)
    for k, obj in enumerate(objects):
        if fits[k] is not None:
            clouds[k], centroids[k], reps[k] = fits[k]
            continue
        centroids[k] = obj.points.mean(0) - np.asarray(centre_offset, np.float32)
        centres = kmeans_centres(obj.points, REP_CLUSTERS)
        reps[k] = np.resize(centres, (m, 3))
        clouds[k] = surface_samples(obj, voxel, num_points, rng, shrink)
    count = len(objects)
    if count and count < slots:
        clouds[count:], centroids[count:], reps[count:] = clouds[count - 1], centroids[count - 1], reps[count - 1]
    if not count:  # a dummy unit cloud, masked out
        clouds[:] = rng.normal(size=(1, num_points, 3)) * 0.02
    states = encode_batch_jit(params, jnp.asarray(clouds), jnp.asarray(centroids), jnp.asarray(reps), config)
    mask = np.arange(slots) < count
    volume = np.array([len(o.points) for o in objects] + [0] * (slots - count), np.float32) * voxel ** 3
    return states, mask, -np.expm1(-volume / CONFIDENCE_VOLUME)


__all__ = ["CONFIDENCE_VOLUME", "REP_CLUSTERS", "kmeans_centres", "seed_states", "surface_samples"]
