"""MuJoCo as an independent reference for the JAX collision kernels (tests and benchmarks)."""
from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np


class PartsModel:
    """Static posed convex parts compiled into one MuJoCo model, grouped by object.

    Args: objects, a sequence of objects, each a sequence of (Ni, 3) part vertex arrays (world frame).
    """

    def __init__(self, objects: Sequence[Sequence[np.ndarray]]):
        spec, names = mujoco.MjSpec(), []
        for i, parts in enumerate(objects):
            names.append([])
            for j, part in enumerate(parts):
                name = f"o{i}_p{j}"
                spec.add_mesh(name=name, uservert=np.unique(np.asarray(part, float), axis=0).ravel().tolist())
                spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=0,
                                        conaffinity=0)
                names[-1].append(name)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, self.data)
        self.geoms = [[self.model.geom(n).id for n in object_names] for object_names in names]

    def distance(self, a: int, b: int, distmax: float = 2.0) -> float:
        """Smallest signed part-to-part distance of objects a and b (negative: penetrating), capped at distmax."""
        return min(mujoco.mj_geomDistance(self.model, self.data, ga, gb, distmax, None)
                   for ga in self.geoms[a] for gb in self.geoms[b])
