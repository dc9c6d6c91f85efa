"""Settle objects under physics (plain MuJoCo, robot left out) and check the result."""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from defcorn_env.scenes.builder import build_scene
from defcorn_env.scenes.spec import PlacedObject, SceneSpec


@dataclass(frozen=True)
class SettleReport:
    """How settling went: the settled scene and the checks it passed."""

    scene: SceneSpec
    steps: int
    max_speed: float  # m/s, largest object speed at the end
    max_penetration: float  # m, deepest object contact at the end (positive = overlap)
    displacement: np.ndarray  # (K,) metres each object moved in xy
    dropped: np.ndarray  # (K,) bool, fell below its support surface
    floating: np.ndarray  # (K,) bool, touches nothing

    @property
    def ok(self) -> bool:
        return bool(self.max_speed < 0.02 and self.max_penetration < 0.004 and not self.dropped.any() and not self.floating.any())


def max_penetration(model: mujoco.MjModel, data: mujoco.MjData, bodies: np.ndarray) -> float:
    """Deepest overlap (m, >= 0) among active contacts that involve any body in ``bodies``."""
    deepest = 0.0
    body_set = set(int(b) for b in bodies)
    for i in range(data.ncon):
        c = data.contact[i]
        if model.geom_bodyid[c.geom1] in body_set or model.geom_bodyid[c.geom2] in body_set:
            deepest = max(deepest, -float(c.dist))
    return deepest


def touching(model: mujoco.MjModel, data: mujoco.MjData, bodies: np.ndarray) -> np.ndarray:
    """(K,) bool: each body has at least one contact with distance <= 1 mm."""
    hit = np.zeros(len(bodies), bool)
    index = {int(b): k for k, b in enumerate(bodies)}
    for i in range(data.ncon):
        c = data.contact[i]
        if c.dist > 1e-3:
            continue
        for g in (c.geom1, c.geom2):
            k = index.get(int(model.geom_bodyid[g]))
            if k is not None:
                hit[k] = True
    return hit


def settle(scene: SceneSpec, seconds: float = 1.0, max_seconds: float = 3.0) -> SettleReport:
    """Drop the objects onto their supports and step until they rest (or ``max_seconds`` pass)."""
    built = build_scene(scene, include_robot=False)
    model, data = built.model, mujoco.MjData(built.model)
    mujoco.mj_forward(model, data)
    start, _ = built.object_poses(data)
    dofs = np.array([model.jnt_dofadr[model.body_jntadr[b]] for b in built.object_bodies])
    steps, speed = 0, np.inf
    min_steps, max_steps = int(seconds / model.opt.timestep), int(max_seconds / model.opt.timestep)
    while steps < max_steps:
        mujoco.mj_step(model, data)
        steps += 1
        if steps >= min_steps and steps % 50 == 0:
            speed = float(np.abs(data.qvel[dofs[:, None] + np.arange(3)]).max()) if len(dofs) else 0.0
            if speed < 0.005:
                break
    mujoco.mj_forward(model, data)
    pos, quat = built.object_poses(data)
    surface_heights = np.array([scene.surfaces[p.surface].height for p in scene.objects])
    bottoms = np.array([verts[:, 2].min() for verts in built.world_vertices(data)])
    settled = scene.with_objects(
        tuple(
            PlacedObject(o.object, tuple(map(float, p)), tuple(map(float, q / np.linalg.norm(q))), o.surface)
            for o, p, q in zip(scene.objects, pos, quat)
        ),
        settled=True,
    )
    return SettleReport(
        scene=settled,
        steps=steps,
        max_speed=float(speed) if len(dofs) else 0.0,
        max_penetration=max_penetration(model, data, built.object_bodies),
        displacement=np.linalg.norm((pos - start)[:, :2], axis=1),
        dropped=bottoms < surface_heights - 0.01,
        floating=~touching(model, data, built.object_bodies),
    )

