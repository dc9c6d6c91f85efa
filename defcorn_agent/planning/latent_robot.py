"""The Panda as latent objects: each collision link encoded once in its body frame, moved by JAX FK.

Forward kinematics is read from the MuJoCo model (body offsets, hinge axes, anchors, reference
positions) of the chain panda_base -> link0 -> ... -> link7, so it matches ``mj_kinematics``.
At a configuration q (7,), link l's state is its body-frame state moved by the body's world pose
(``ObjectState.transform``): no re-encoding. Rows of the link axis L: link0..link7 and the
gripper (hand + both fingers open, in link7's frame) -- the shapes of the oriCORN shape pool.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.equivariant import EXACT
from defcorn_agent.oricorn.model import encode_batch_jit
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_env import robot
from defcorn_env.objects import convex_parts, representative_points

LINK_NAMES = tuple(f"panda/link{i}" for i in range(8)) + ("gripper",)
"""Rows of the link axis, named as in the shape pool."""
NUM_SURFACE_POINTS = 512  # the encoder's cloud size in pre-training (PairConfig.num_surface_points)


@struct.dataclass
class Kinematics:
    """A serial chain of B bodies with at most one hinge each, root first (the base's world pose).

    parent: (B,) static index of each body's parent (-1 for the root); joint: (B,) static index into
    q of its hinge (-1: welded). offset_rot (B, 3, 3), offset_pos (B, 3): body frame in the parent's
    at q = q0; axis (B, 3) unit hinge axis and anchor (B, 3) its point, both in the body frame;
    q0 (B,) reference joint positions.
    """

    offset_rot: jax.Array
    offset_pos: jax.Array
    axis: jax.Array
    anchor: jax.Array
    q0: jax.Array
    parent: tuple[int, ...] = struct.field(pytree_node=False)
    joint: tuple[int, ...] = struct.field(pytree_node=False)


@struct.dataclass
class LatentRobot:
    """The Panda's L link states in their body frames and what moves them.

    links: ObjectState with leading (L,) in body frames; radius (L,) bounding radius (m) about each
    link's centroid; segments (L, 2, 3) and capsule_radius (L,): a capsule holding each link (body
    frame), a tighter bound for elongated links; body (L,) static index of each link's body in
    ``kinematics``; base_pos (3,) and base_rot (3, 3): the panda_base pose in the world.
    """

    links: ObjectState
    radius: jax.Array
    segments: jax.Array
    capsule_radius: jax.Array
    kinematics: Kinematics
    base_pos: jax.Array
    base_rot: jax.Array
    body: tuple[int, ...] = struct.field(pytree_node=False)

    def at(self, base_pos, base_rot=None) -> "LatentRobot":
        """The same robot with its base moved to base_pos (3,), base_rot (3, 3) (default identity)."""
        rot = jnp.eye(3) if base_rot is None else jnp.asarray(base_rot, jnp.float32)
        return self.replace(base_pos=jnp.asarray(base_pos, jnp.float32), base_rot=rot)


def with_attached(latent: LatentRobot, state: ObjectState | None = None, radius: float = 0.0) -> LatentRobot:
    """The robot with one more link moving with the hand: a held object's ``state`` in the hand frame (no
    leading axes; see :func:`in_hand_frame`) bounded by a sphere of ``radius`` about its c. ``state`` None
    attaches a copy of the gripper instead, which changes no answer: robots with and without a held
    object then have the same L + 1 links and share one compiled checker."""
    if state is None:
        extra = jax.tree.map(lambda x: x[-1], latent.links)
        segment, capsule, sphere = latent.segments[-1], latent.capsule_radius[-1], latent.radius[-1]
    else:
        extra, segment = state, jnp.stack([state.c, state.c])
        capsule = sphere = jnp.asarray(radius, jnp.float32)
    grow = lambda a, b: jnp.concatenate([a, jnp.asarray(b, a.dtype)[None]])  # noqa: E731
    return latent.replace(links=jax.tree.map(grow, latent.links, extra), radius=grow(latent.radius, sphere),
                          segments=grow(latent.segments, segment), capsule_radius=grow(latent.capsule_radius, capsule),
                          body=latent.body + (latent.body[-1],))


def in_hand_frame(state: ObjectState, hand_pose: np.ndarray) -> ObjectState:
    """A world state (no leading axes) expressed in the frame of the hand at world pose ``hand_pose`` (4, 4)."""
    rot, pos = np.asarray(hand_pose, np.float64)[:3, :3], np.asarray(hand_pose, np.float64)[:3, 3]
    return state.transform(jnp.asarray(rot.T, jnp.float32), jnp.asarray(-rot.T @ pos, jnp.float32))


def _quat_matrix(quat: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return out.reshape(3, 3)


def _chain(model: mujoco.MjModel) -> list[int]:
    """Body ids from the world's child down to the hand body."""
    chain, body = [], model.body(robot.HAND_BODY).id
    while body != 0:
        chain.append(body)
        body = model.body_parentid[body]
    return chain[::-1]


@functools.cache
def panda_kinematics() -> Kinematics:
    """The Kinematics of panda_base -> link0..link7 from the Panda MJCF (base at the origin)."""
    model = robot.panda_spec().compile()
    chain = _chain(model)
    arm_joints = [model.joint(j).id for j in robot.ARM_JOINTS]
    rows = []
    for b in chain:
        if model.body_jntnum[b] > 1:
            raise PlanningInputError(f"body {model.body(b).name} has {model.body_jntnum[b]} joints; one at most")
        j = model.body_jntadr[b] if model.body_jntnum[b] else -1
        hinge = j >= 0
        if hinge and model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise PlanningInputError(f"joint {model.joint(j).name} is not a hinge")
        rows.append((
            _quat_matrix(model.body_quat[b]), model.body_pos[b], model.jnt_axis[j] if hinge else np.array([0., 0., 1.]),
            model.jnt_pos[j] if hinge else np.zeros(3), model.qpos0[model.jnt_qposadr[j]] if hinge else 0.0,
            chain.index(model.body_parentid[b]) if model.body_parentid[b] in chain else -1,
            arm_joints.index(j) if hinge else -1,
        ))
    stack = lambda i: np.array([r[i] for r in rows], np.float32)  # noqa: E731  (numpy: cached outside any trace)
    return Kinematics(offset_rot=stack(0), offset_pos=stack(1), axis=stack(2), anchor=stack(3), q0=stack(4),
                      parent=tuple(int(r[5]) for r in rows), joint=tuple(int(r[6]) for r in rows))


def chain_body_names() -> tuple[str, ...]:
    """Names of the Kinematics bodies, root first (panda_base, panda0_link0, ..., panda0_link7)."""
    model = robot.panda_spec().compile()
    return tuple(model.body(b).name for b in _chain(model))


def _axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues: unit axis (3,), angle () -> (3, 3)."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * jnp.matmul(k, k, precision=EXACT)


def forward_kinematics(kin: Kinematics, q: jax.Array, base_pos: jax.Array, base_rot: jax.Array):
    """World poses of the chain's bodies at q (7,): rotations (B, 3, 3), positions (B, 3)."""
    mm = functools.partial(jnp.matmul, precision=EXACT)
    rots, poss = [], []
    for b, (parent, joint) in enumerate(zip(kin.parent, kin.joint)):
        pr, pp = (base_rot, base_pos) if parent < 0 else (rots[parent], poss[parent])
        r, p = mm(pr, kin.offset_rot[b]), pp + mm(pr, kin.offset_pos[b])
        if joint >= 0:
            hinge = _axis_angle(kin.axis[b], q[joint] - kin.q0[b])
            p = p + mm(r, kin.anchor[b] - mm(hinge, kin.anchor[b]))  # rotate about the anchor
            r = mm(r, hinge)
        rots.append(r)
        poss.append(p)
    return jnp.stack(rots), jnp.stack(poss)


def link_poses(latent: LatentRobot, q: jax.Array):
    """World poses of the L links at q (7,): rotations (L, 3, 3), positions (L, 3)."""
    rots, poss = forward_kinematics(latent.kinematics, q, latent.base_pos, latent.base_rot)
    idx = np.asarray(latent.body)
    return rots[idx], poss[idx]


def robot_capsules(base_pos, q) -> tuple[np.ndarray, np.ndarray]:
    """World capsules holding the links of the robot whose base stands at base_pos (3,), at arm joints q (7,)
    (the first 7 of an observation's qpos): segments (L, 2, 3) and radii (L,) in metres, numpy (e.g. what
    perception must not take for an object). Geometry alone: no encoder, no LatentRobot needed."""
    segments, radii = link_geometry()[4:]
    rots, poss = forward_kinematics(panda_kinematics(), jnp.asarray(np.asarray(q, np.float32).reshape(-1)[:7]),
                                    jnp.asarray(base_pos, jnp.float32), jnp.eye(3))
    idx = np.asarray(link_bodies())
    world = jnp.einsum("lij,lej->lei", rots[idx], jnp.asarray(segments)) + poss[idx][:, None]
    return np.asarray(world, np.float32), np.asarray(radii, np.float32)


def link_states(latent: LatentRobot, q: jax.Array) -> ObjectState:
    """The L link states in the world at q (7,) (leading (L,)); vmap over q for (Q, L)."""
    rots, poss = link_poses(latent, q)
    return latent.links.transform(rots, poss)


def link_states_batch(latent: LatentRobot, qs: jax.Array) -> ObjectState:
    """link_states over configurations (Q, 7) -> ObjectState with leading (Q, L)."""
    return jax.vmap(link_states, in_axes=(None, 0))(latent, qs)


def surface_samples(mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) area-weighted surface samples, as the pre-training pairs draw them."""
    area = mesh.area_faces
    face = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    tri = mesh.triangles[face]
    return ((1 - r1) * tri[:, 0] + r1 * (1 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]).astype(np.float32)


def bounding_capsule(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """A capsule holding every vertex (V, 3): its segment (2, 3) along the principal axis, and radius."""
    mean = vertices.mean(0)
    axis = np.linalg.svd(vertices - mean, full_matrices=False)[2][0]
    t = (vertices - mean) @ axis
    radial = np.linalg.norm(vertices - mean - t[:, None] * axis, axis=1)
    return np.stack([mean + t.min() * axis, mean + t.max() * axis]), float(radial.max())


@functools.cache
def link_geometry(num_points: int = NUM_SURFACE_POINTS, seed: int = 0):
    """Encoder inputs of the L links in their body frames: points (L, N, 3), centroids (L, 3), rep points
    (L, M, 3), bounding radii (L,), capsule segments (L, 2, 3) and radii (L,) (numpy; parts from the
    coacd cache of the shape pool)."""
    meshes = robot.collision_meshes()
    rng = np.random.default_rng(seed)
    points, centroids, reps, radii, segments, capsule_radii = [], [], [], [], [], []
    for name in LINK_NAMES:
        mesh = meshes[name]
        c = np.asarray(mesh.center_mass, np.float32)
        points.append(surface_samples(mesh, num_points, rng))
        centroids.append(c)
        reps.append(representative_points(convex_parts(mesh)))
        radii.append(np.linalg.norm(mesh.vertices - c, axis=1).max())
        segment, r = bounding_capsule(np.asarray(mesh.vertices))
        segments.append(segment)
        capsule_radii.append(r)
    return (np.stack(points), np.stack(centroids), np.stack(reps), np.asarray(radii, np.float32),
            np.asarray(segments, np.float32), np.asarray(capsule_radii, np.float32))


ENCODE_BATCH = 16  # f_enc runs on batches padded to a multiple of this: links and scenes share one compile


def encode_padded(params, config: OricornConfig, points, centroids, rep_points) -> ObjectState:
    """``encode_batch`` of K clouds (K, N, 3), centroids (K, 3), rep points (K, M, 3), run on K padded up to a
    multiple of ENCODE_BATCH (repeating the last cloud) so that any K <= ENCODE_BATCH compiles once."""
    k = len(points)
    size = max(ENCODE_BATCH, -(-k // ENCODE_BATCH) * ENCODE_BATCH)
    pad = lambda x: jnp.concatenate([jnp.asarray(x), jnp.repeat(jnp.asarray(x)[-1:], size - k, 0)])  # noqa: E731
    states = encode_batch_jit(params, pad(points), pad(centroids), pad(rep_points), config)
    return jax.tree.map(lambda x: x[:k], states)


def build_latent_robot(params, config: OricornConfig, base_pos=(0.0, 0.0, 0.0), num_points: int = NUM_SURFACE_POINTS,
                       seed: int = 0) -> LatentRobot:
    """Encode the Panda's links once with f_enc (``params`` of ``config``); base at base_pos (3,)."""
    points, centroids, reps, radii, segments, capsule_radii = link_geometry(num_points, seed)
    links = encode_padded(params, config, points, centroids, reps)
    return LatentRobot(links=links, radius=jnp.asarray(radii), segments=jnp.asarray(segments),
                       capsule_radius=jnp.asarray(capsule_radii), kinematics=panda_kinematics(),
                       base_pos=jnp.asarray(base_pos, jnp.float32), base_rot=jnp.eye(3), body=link_bodies())


def link_bodies() -> tuple[int, ...]:
    """(L,) the index in the kinematic chain (``chain_body_names``) of each of LINK_NAMES' bodies."""
    names = chain_body_names()
    return tuple(names.index(f"panda0_link{i}") for i in range(8)) + (names.index(robot.HAND_BODY),)
