"""Compile a :class:`SceneSpec` into a MuJoCo model with ``mujoco.MjSpec``."""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from defcorn_env import robot
from defcorn_env.conventions import quat_to_matrix
from defcorn_env.objects import ObjectAsset, build_object, material_params
from defcorn_env.scenes.spec import SceneSpec

TIMESTEP = 0.002
OBJECT_DENSITY = 400.0  # kg/m^3 of the convex parts
OBJECT_FRICTION = (1.2, 0.01, 0.001)
IMPRATIO = 10.0
_VISUAL_GROUP, _COLLISION_GROUP = 1, 3


@dataclass(frozen=True)
class SceneModel:
    """A compiled scene and the indices into it that the env and renderer need."""

    model: mujoco.MjModel
    assets: tuple[ObjectAsset, ...]
    object_bodies: np.ndarray  # (K,) body id of object k (instance id k + 1)
    object_qpos: np.ndarray  # (K,) qpos address of each object's free joint
    geom_instance: np.ndarray  # (ngeom,) 0 for background and robot, k + 1 for object k
    camera_names: tuple[str, ...]  # the fixed cameras, in spec order
    has_robot: bool
    arm_qpos: np.ndarray | None = None  # (7,)
    finger_qpos: np.ndarray | None = None  # (2,)
    arm_actuators: np.ndarray | None = None  # (7,)
    finger_actuators: np.ndarray | None = None  # (2,)

    def object_poses(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """World positions (K, 3) and quaternions (K, 4) of the object frames."""
        qpos = data.qpos[self.object_qpos[:, None] + np.arange(7)]
        return qpos[:, :3].copy(), qpos[:, 3:7].copy()

    def world_vertices(self, data: mujoco.MjData) -> list[np.ndarray]:
        """Each object's mesh vertices (Nk, 3) in the world frame."""
        positions, quats = self.object_poses(data)
        return [a.mesh.vertices @ quat_to_matrix(q).T + p for a, p, q in zip(self.assets, positions, quats)]

    def world_centroids(self, data: mujoco.MjData) -> np.ndarray:
        """(K, 3) volumetric centroids c in the world frame."""
        positions, quats = self.object_poses(data)
        return np.array([quat_to_matrix(q) @ a.centroid + p for a, p, q in zip(self.assets, positions, quats)]).reshape(-1, 3)


def _add_object(spec: mujoco.MjSpec, index: int, asset: ObjectAsset, pos, quat) -> None:
    name = f"obj{index}"
    params = material_params(asset.material)
    spec.add_material(
        name=f"{name}_mat",
        rgba=asset.rgba,
        specular=params["specular"],
        shininess=params["shininess"],
        reflectance=params["reflectance"],
    )
    mesh = asset.mesh
    spec.add_mesh(name=f"{name}_visual", uservert=mesh.vertices.astype(np.float32).ravel(), userface=mesh.faces.astype(np.int32).ravel())
    body = spec.worldbody.add_body(name=name, pos=pos, quat=quat)
    body.add_freejoint(name=f"{name}_joint")
    body.add_geom(
        name=f"{name}_visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{name}_visual",
        material=f"{name}_mat",
        contype=0,
        conaffinity=0,
        density=0.0,
        group=_VISUAL_GROUP,
    )
    for j, part in enumerate(asset.parts):
        spec.add_mesh(name=f"{name}_part{j}", uservert=np.asarray(part, np.float32).ravel())
        body.add_geom(
            name=f"{name}_part{j}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}_part{j}",
            density=OBJECT_DENSITY,
            friction=OBJECT_FRICTION,
            condim=4,
            group=_COLLISION_GROUP,
            rgba=(0.8, 0.2, 0.2, 0.5),
        )


def _add_world(spec: mujoco.MjSpec, scene: SceneSpec, render_size: tuple[int, int]) -> None:
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # Elliptic friction cones with friction 10x stiffer than the normal force: under MuJoCo's soft contacts
    # at the defaults (pyramidal, impratio 1) a held object creeps out of the fingers within seconds.
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = IMPRATIO
    spec.visual.global_.offheight = max(render_size[0], 240)  # also fits the 240x320 rgb_array view
    spec.visual.global_.offwidth = max(render_size[1], 320)
    spec.visual.headlight.ambient = (0.35, 0.35, 0.35)
    spec.visual.headlight.diffuse = (0.4, 0.4, 0.4)
    spec.visual.headlight.specular = (0.5, 0.5, 0.5)  # a highlight facing each camera tells shiny from matte
    spec.add_texture(name="floor_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=(0.32, 0.34, 0.36), rgb2=(0.26, 0.28, 0.3), width=256, height=256)
    spec.add_material(name="floor_mat", textures=["", "floor_tex"], texrepeat=(6, 6))
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(4, 4, 0.1), material="floor_mat")
    world.add_light(name="key", pos=(0.6, -1.0, 2.5), dir=(0.0, 0.4, -1.0), diffuse=(0.6, 0.6, 0.6), specular=(0.9, 0.9, 0.9))
    world.add_light(name="fill", pos=(0.6, 1.0, 2.5), dir=(0.0, -0.4, -1.0), diffuse=(0.4, 0.4, 0.4), specular=(0.6, 0.6, 0.6))
    for box in scene.boxes:
        world.add_geom(name=box.name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=box.pos, size=box.half, rgba=box.rgba, friction=(1.0, 0.01, 0.001))
    for cam in scene.cameras:
        world.add_camera(name=cam.name, pos=cam.eye, quat=cam.mujoco_quat(), fovy=cam.fovy)


def build_scene(scene: SceneSpec, include_robot: bool = True, render_size: tuple[int, int] = (480, 640)) -> SceneModel:
    """Compile ``scene``; objects sit at their spec poses. The robot can be left out (for settling)."""
    spec = robot.panda_spec() if include_robot else mujoco.MjSpec()
    if include_robot:
        spec.body(robot.BASE_BODY).pos = scene.robot_base
    _add_world(spec, scene, render_size)
    assets = tuple(build_object(placed.object) for placed in scene.objects)
    for k, (placed, asset) in enumerate(zip(scene.objects, assets)):
        _add_object(spec, k, asset, placed.pos, placed.quat)
    model = spec.compile()

    object_bodies = np.array([model.body(f"obj{k}").id for k in range(len(assets))], dtype=np.int32)
    object_qpos = np.array([model.jnt_qposadr[model.body_jntadr[b]] for b in object_bodies], dtype=np.int32)
    geom_instance = np.zeros(model.ngeom, np.int32)
    for k, body in enumerate(object_bodies):
        geom_instance[model.geom_bodyid == body] = k + 1
    indices = {}
    if include_robot:
        indices = dict(
            arm_qpos=np.array([model.jnt_qposadr[model.joint(j).id] for j in robot.ARM_JOINTS]),
            finger_qpos=np.array([model.jnt_qposadr[model.joint(j).id] for j in robot.FINGER_JOINTS]),
            arm_actuators=np.array([model.actuator(a).id for a in robot.ARM_ACTUATORS]),
            finger_actuators=np.array([model.actuator(a).id for a in robot.FINGER_ACTUATORS]),
        )
    return SceneModel(
        model=model,
        assets=assets,
        object_bodies=object_bodies,
        object_qpos=object_qpos,
        geom_instance=geom_instance,
        camera_names=tuple(c.name for c in scene.cameras),
        has_robot=include_robot,
        **indices,
    )
