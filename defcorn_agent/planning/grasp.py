"""Antipodal grasps from oriCORN states: sample hand poses, score contacts with f_occ, drop collisions with f_col.

A candidate is a world pose of the hand frame (``panda0_link7``): its approach axis (the hand's z)
uniform on the part of the sphere that points at most ``max_approach_deg`` from straight down (a
robot on the table cannot reach under it), a uniform roll about it, and its fingertip midpoint
uniform in a ball about the target's centroid. On the
segment between the open fingertip pads (``num_points`` points) f_occ finds the two contacts --
the inside points nearest each fingertip -- and -grad f_occ their outward normals; the fingertips
themselves, points across the pads and a line under the palm must be outside (f_occ), or the
fingers would close into the object. ``target_check`` says how the open gripper is kept off the
target: "col" (the paper: f_col on the gripper-target pair too) or "occ" (the target is left to
these f_occ probes, and f_col checks the other objects only -- for weights whose f_col cannot
resolve an object between open fingers). A contact is
good when the finger's push (along the closing direction) lies in the friction cone about the
inward normal; the score is 1 - (worse of the two angles) / atan(mu), clipped to [0, 1], minus a
small penalty on the contacts' offset from the centroid, averaged over the H hypotheses. The best
scoring candidates are then checked for collisions of the open gripper (at the grasp and along
the approach) with every object and solid (f_col, f_plane); the best free one that IK reaches wins,
and, given a whole-robot checker, only if the arm's joint-space approach (pre-grasp -> grasp, as the
env executes it) is free too.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.spatial.transform import Rotation

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import occupancy
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import Obstacles, pair_logits, worst_logit
from defcorn_agent.planning.errors import IKError, NoGraspError, PlanningInputError
from defcorn_agent.planning.ik import PandaIK, grasp_configurations
from defcorn_agent.planning.latent_robot import LatentRobot
from defcorn_agent.planning.motion import interpolate
from defcorn_env import robot


@dataclass(frozen=True)
class GraspConfig:
    """Sampling and scoring settings (metres, radians)."""

    num_samples: int = 37_500  # the paper's count
    chunk: int = 4096  # candidates scored per jitted call
    num_points: int = 80  # f_occ queries between the fingertips
    friction: float = 0.5  # mu of the friction cones
    centre_weight: float = 2.0  # score penalty per metre of contact-midpoint offset from c
    max_approach_deg: float = 100.0  # approach directions within this angle of straight down
    sample_radius: float = 0.8  # fingertip midpoints within this fraction of the target radius of c
    keep: int = 512  # best-scoring candidates that go on to the collision checks
    approach: float = 0.10  # pre-grasp distance along the hand's -z, checked at approach_checks poses
    approach_checks: int = 3
    collision_threshold: float = 0.0
    target_check: str = "col"  # "col" | "occ": how the gripper is kept off the target (module docstring)
    lift: float = 0.10
    ik_tries: int = 16
    resolution: float = 0.02  # joint step of the approach check (with a checker)
    seed: int = 0


@dataclass(frozen=True)
class Grasp:
    """The chosen grasp: hand pose (4, 4), its score, contacts and outward normals of hypothesis 0
    (2, 3) each, and the joint configurations of its stages (pregrasp, grasp, lift)."""

    pose: np.ndarray
    score: float
    contacts: np.ndarray
    normals: np.ndarray
    configurations: dict
    candidates: int  # sampled
    collision_free: int  # of the ``keep`` best, how many passed the collision checks


@functools.cache
def finger_segment() -> tuple[np.ndarray, np.ndarray]:
    """Inner surface points (3,) of the left and right fingertip pads, fingers open, in the hand frame."""
    model = robot.panda_spec().compile()
    data = mujoco.MjData(model)
    for joint in robot.FINGER_JOINTS:
        data.joint(joint).qpos = robot.FINGER_OPEN
    mujoco.mj_kinematics(model, data)
    hand = model.body(robot.HAND_BODY).id
    rot, pos = data.xmat[hand].reshape(3, 3), data.xpos[hand]
    ends = []
    for finger in robot.FINGER_BODIES:
        pads = [g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(finger).id
                and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        centre = np.mean([rot.T @ (data.geom_xpos[g] - pos) for g in pads], axis=0)
        outward = centre * [1.0, 1.0, 0.0] / np.linalg.norm(centre[:2])
        ends.append(centre - np.mean([model.geom_size[g][0] for g in pads]) * outward)
    return ends[0].astype(np.float32), ends[1].astype(np.float32)


def sample_hand_poses(key: jax.Array, centre: jax.Array, radius: float, n: int, max_approach_deg: float = 180.0):
    """n hand poses (n, 3, 3), (n, 3): approach axes uniform within ``max_approach_deg`` of -z, uniform
    rolls, fingertip midpoints uniform in the ball of ``radius`` about ``centre`` (3,)."""
    k_cos, k_az, k_roll, k_dir, k_len = jax.random.split(key, 5)
    cos = 1.0 - jax.random.uniform(k_cos, (n,)) * (1.0 - np.cos(np.radians(max_approach_deg)))  # uniform area
    sin, azimuth = jnp.sqrt(jnp.maximum(1.0 - cos ** 2, 0.0)), jax.random.uniform(k_az, (n,), maxval=2 * np.pi)
    approach = jnp.stack([sin * jnp.cos(azimuth), sin * jnp.sin(azimuth), -cos], axis=-1)
    # Any frame with that z, then a uniform roll about it.
    helper = jnp.where(jnp.abs(approach[:, :1]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    x = jnp.cross(helper, approach)
    x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    frame = jnp.stack([x, jnp.cross(approach, x), approach], axis=-1)                  # columns x, y, z
    roll = jax.random.uniform(k_roll, (n,), maxval=2 * np.pi)
    rotations = frame @ Rotation.from_rotvec(roll[:, None] * jnp.array([0.0, 0.0, 1.0])).as_matrix()
    direction = jax.random.normal(k_dir, (n, 3))
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    midpoint = centre + direction * (radius * jax.random.uniform(k_len, (n, 1)) ** (1 / 3))
    left, right = finger_segment()
    return rotations, midpoint - jnp.einsum("nij,j->ni", rotations, jnp.asarray(0.5 * (left + right)))


def segment_points(rotations: jax.Array, translations: jax.Array, num_points: int) -> jax.Array:
    """World points (n, P, 3) from the left to the right fingertip pad of hand poses (n, 3, 3), (n, 3)."""
    left, right = finger_segment()
    local = jnp.asarray(left) + jnp.linspace(0.0, 1.0, num_points)[:, None] * jnp.asarray(right - left)
    return jnp.einsum("nij,pj->npi", rotations, local) + translations[:, None]


def probe_points(rotations: jax.Array, translations: jax.Array) -> jax.Array:
    """World points (n, S, 3) the object must not occupy: across both pads (3 heights, on and 1 cm into
    each pad) and a line between the fingers 5 cm towards the palm (5 mm short of it)."""
    left, right = (jnp.asarray(x) for x in finger_segment())
    across = (right - left) / jnp.linalg.norm(right - left)
    up = jnp.array([0.0, 0.0, 1.0])
    pads = [end + dz * up + depth * side for end, side in ((left, -across), (right, across))
            for dz in (-0.025, 0.0, 0.025) for depth in (0.0, 0.01)]
    palm = [left + t * (right - left) - 0.05 * up for t in np.linspace(0.0, 1.0, 9)]
    local = jnp.stack(pads + palm)
    return jnp.einsum("nij,pj->npi", rotations, local) + translations[:, None]


def antipodal_scores(occ_fn: Callable[[jax.Array], jax.Array], points: jax.Array, centre: jax.Array,
                     friction: float, centre_weight: float, probes: jax.Array | None = None):
    """Scores (n,), contacts (n, 2, 3) and outward normals (n, 2, 3) of fingertip segments (n, P, 3).

    ``occ_fn``: (Q, 3) -> (Q,) occupancy logits (positive inside). A segment scores 0 when it has no inside
    point, when a fingertip end is inside, or when any of ``probes`` (n, S, 3) is.
    """
    n, p = points.shape[:2]
    inside = occ_fn(points.reshape(-1, 3)).reshape(n, p) > 0
    clear = inside.any(axis=1) & ~inside[:, 0] & ~inside[:, -1]
    if probes is not None:
        clear &= ~jnp.any(occ_fn(probes.reshape(-1, 3)).reshape(n, -1) > 0, axis=1)
    first = jnp.argmax(inside, axis=1)
    last = p - 1 - jnp.argmax(inside[:, ::-1], axis=1)
    rows = jnp.arange(n)
    contacts = jnp.stack([points[rows, first], points[rows, last]], axis=1)              # (n, 2, 3)
    grad = jax.grad(lambda x: jnp.sum(occ_fn(x)))(contacts.reshape(-1, 3)).reshape(n, 2, 3)
    normals = -grad / jnp.maximum(jnp.linalg.norm(grad, axis=-1, keepdims=True), 1e-9)
    close = points[:, -1] - points[:, 0]
    close = close / jnp.linalg.norm(close, axis=-1, keepdims=True)                       # left -> right
    # The left finger pushes along +close against an inward normal -n1; the right one along -close against -n2.
    cos = jnp.stack([-jnp.sum(normals[:, 0] * close, -1), jnp.sum(normals[:, 1] * close, -1)], axis=1)
    worst = jnp.arccos(jnp.clip(jnp.min(cos, axis=1), -1.0, 1.0))
    score = jnp.clip(1.0 - worst / jnp.arctan(friction), 0.0, 1.0)
    offset = jnp.linalg.norm(contacts.mean(axis=1) - centre, axis=-1)
    score = jnp.where(clear, jnp.maximum(score - centre_weight * offset, 0.0), 0.0)
    return score, contacts, normals


def _hypothesis_scores(params, config: OricornConfig, targets: ObjectState, points, probes, friction, centre_weight):
    """antipodal_scores under each of H target hypotheses (leading (H,)): scores (H, n), contacts, normals."""
    def one(s):
        return antipodal_scores(lambda x: occupancy(params, s, x, config), points, s.c, friction, centre_weight,
                                probes)
    return jax.vmap(one)(targets)


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def score_grasps(params, config: OricornConfig, targets: ObjectState, rotations, translations, grasp: GraspConfig):
    """Hand poses (n, 3, 3), (n, 3) -> mean antipodal scores over the target hypotheses (H,) (n,), and the
    contacts and normals (n, 2, 3) of hypothesis 0."""
    points = segment_points(rotations, translations, grasp.num_points)
    probes = probe_points(rotations, translations)
    scores, contacts, normals = _hypothesis_scores(params, config, targets, points, probes, grasp.friction,
                                                   grasp.centre_weight)
    return scores.mean(axis=0), contacts[0], normals[0]


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def _gripper_collisions(params, config: OricornConfig, gripper: ObjectState, segment, capsule_radius, sphere_radius,
                        obstacles: Obstacles, rotations, translations, grasp: GraspConfig):
    """Largest collision logit (n,) of the open gripper (hand-frame state, capsule segment (2, 3) and
    radius, bounding sphere radius) at each pose and along its approach."""
    back = jnp.linspace(0.0, grasp.approach, grasp.approach_checks)
    rot = jnp.repeat(rotations, len(back), axis=0)
    trans = (translations[:, None] - back[None, :, None] * rotations[:, None, :, 2]).reshape(-1, 3)
    states = gripper.transform(rot, trans)
    segments = jnp.einsum("nij,ej->nei", rot, segment) + trans[:, None]
    budget = int(np.ceil(0.25 * rot.shape[0] * obstacles.object_mask.size))
    col, pln = pair_logits(params, config, obstacles, states, segments, jnp.full(rot.shape[0], capsule_radius), budget,
                           jnp.full(rot.shape[0], sphere_radius))
    return jnp.max(worst_logit(col, pln).reshape(-1, len(back)), axis=-1)


def rank_grasps(params, config: OricornConfig, targets: ObjectState, target_radius: float, grasp: GraspConfig):
    """Sample ``num_samples`` hand poses about the target (hypotheses (H,)) and score them.

    Returns rotations (n, 3, 3), translations (n, 3), scores (n,), contacts and normals (n, 2, 3) (numpy).
    """
    key = jax.random.PRNGKey(grasp.seed)
    centre = jnp.mean(targets.c, axis=0)
    out = []
    for start in range(0, grasp.num_samples, grasp.chunk):
        key, sub = jax.random.split(key)
        rot, trans = sample_hand_poses(sub, centre, grasp.sample_radius * target_radius, grasp.chunk,
                                       grasp.max_approach_deg)
        out.append((rot, trans) + tuple(score_grasps(params, config, targets, rot, trans, grasp)))
    merged = [np.concatenate([np.asarray(o[i]) for o in out])[:grasp.num_samples] for i in range(5)]
    return tuple(merged)


def plan_grasp(params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles, target_slots,
               target_radius: float, ik: PandaIK, q_start, grasp: GraspConfig | None = None,
               checker: Callable[[np.ndarray], np.ndarray] | None = None) -> Grasp:
    """The best collision-free, IK-reachable antipodal grasp of the target.

    ``obstacles`` holds every object and the static solids; the target is slot ``target_slots[h]``
    (H,) of hypothesis h. ``checker`` ((Q, 7) -> (Q,) bool, e.g. a CollisionChecker on the obstacles
    that the gripper is checked against) vets the arm along the approach. Raises NoGraspError.
    """
    grasp = grasp or GraspConfig()
    if grasp.target_check not in ("col", "occ"):
        raise PlanningInputError(f"target_check must be 'col' or 'occ', got {grasp.target_check!r}")
    slots = np.asarray(target_slots).reshape(-1)
    if slots.shape != obstacles.object_mask.shape[:1]:
        raise PlanningInputError(f"need one target slot per hypothesis, got {slots.shape}")
    targets = jax.tree.map(lambda x: x[np.arange(len(slots)), slots], obstacles.objects)
    blocking = obstacles.without(slots) if grasp.target_check == "occ" else obstacles
    rot, trans, scores, contacts, normals = rank_grasps(params, config, targets, target_radius, grasp)
    best = np.argsort(-scores)[:grasp.keep]
    best = best[scores[best] > 0]
    if not len(best):
        raise NoGraspError(f"none of {grasp.num_samples} sampled grasps has two antipodal contacts")
    gripper = jax.tree.map(lambda x: x[-1], latent.links)
    logits = np.asarray(_gripper_collisions(params, config, gripper, latent.segments[-1], latent.capsule_radius[-1],
                                            latent.radius[-1], blocking, jnp.asarray(rot[best]),
                                            jnp.asarray(trans[best]), grasp))
    free = best[logits <= grasp.collision_threshold]
    for i in free[:grasp.ik_tries]:
        hand = np.eye(4)
        hand[:3, :3], hand[:3, 3] = rot[i], trans[i]
        try:
            stages = grasp_configurations(ik, hand, q_start, grasp.approach, grasp.lift)
        except IKError:
            continue
        if checker is not None and np.any(checker(interpolate(stages["pregrasp"], stages["grasp"], grasp.resolution))):
            continue
        return Grasp(pose=hand, score=float(scores[i]), contacts=contacts[i], normals=normals[i],
                     configurations=stages, candidates=grasp.num_samples, collision_free=len(free))
    raise NoGraspError(f"{len(free)} of the {len(best)} best grasps are collision-free, none of the first "
                       f"{min(len(free), grasp.ik_tries)} is reachable with a free approach")
