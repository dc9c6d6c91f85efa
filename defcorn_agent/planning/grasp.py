"""Antipodal grasps from oriCORN states: sample hand poses, score contacts with f_occ / f_ray, keep free ones.

A candidate is a world pose of the hand frame (``panda0_link7``). Its approach axis (the hand's z)
is drawn uniformly within ``cone_deg`` of straight down (a share ``top_fraction`` of the samples)
or of the horizontal direction from the robot's base to the target (the rest: the way into a shelf);
its roll about that axis is uniform, and its fingertip midpoint uniform in a ball about the
target's centroid (for a share ``centred_fraction`` of them the fingers close across the centroid).

Contacts (``contact_model``): "occ" is the paper's -- on the segment between the open fingertip pads
(``num_points`` points) f_occ finds the two contacts, the inside points nearest each fingertip, and
-grad f_occ their outward normals; the fingertips themselves, points across the pads and a line under
the palm must be outside, or the fingers would close into the object. "ray" asks f_ray instead: a
ray from each pad towards the other gives that finger's contact (its first hit) and normal, and rays
along the approach through the palm line must meet the object beyond it. The shipped oriCORN's
f_occ misses the thin walls of cups, mugs and bowls (recall 0.1-0.2 inside them) but is good on
solid shapes, while f_ray sees those walls (hit accuracy ~1.0, depth within ~1 cm); "both" (the
default) keeps, per candidate, the better-scoring of the two. A contact is good when the
finger's push (along the closing direction) lies in the friction cone about the inward normal; the
score is 1 - (worse of the two angles) / atan(mu), clipped to [0, 1], minus a small penalty on the
contacts' offset from the centroid, averaged over the H hypotheses.

Optional thin-wall clearance (all off by default: they helped on one seed set and hurt on another,
docs/history.md): ``rep_radius`` > 0 makes clearance and the open-gripper check below use
:func:`shape_logits` (f_occ, plus "inside" within ``rep_radius`` of the state's representative points p,
which lie in the thin walls that f_occ misses), ``pad_margin`` > 0 adds probes that far in front of each
open pad, and ``ray_probes`` makes the "ray" contacts need those probes clear too.

The best candidates, ``keep`` at a time up to ``max_checked`` (until ``ik_tries`` are free), are then
checked against every object (the target too) and every static solid, at the grasp and along the
approach (``approach_checks`` poses backed off along -z), in one of two ways (``gripper_check``):

- ``"col"`` (the paper): f_col of the open gripper's latent state with every object, f_plane with the
  solids. The shipped, undertrained f_col cannot tell an object between the open fingers from one
  inside them (every oracle grasp was rejected or collided), so this is not the default.
- ``"occ"`` (default): f_occ of every object at ``gripper_points`` points on the open gripper's
  collision surface (half on the fingers, half on the hand), and the exact inside test of the same
  points against the solids' planes (dilated by ``solid_margin``): a DEF-oriON-style test, but only
  for the one rigid body that comes within millimetres of the target.

Free candidates with clearance (their worst logit at most ``clear_threshold``, -1) are tried first: checks
go down the ranking until ``ik_tries`` of those are found (more bowls are lifted than in plain score order).
Where no checked candidate is free, those whose worst logit is at most ``fallback_threshold`` (0.5) are
tried, least colliding first: f_occ's blur about flat faces puts the few truly free grasps of the cameras
(wider than the opening but for their depth) at small positive logits. The measurements behind both:
docs/history.md.
The best free candidate that IK reaches wins (IK with ``ik_restarts`` restarts per stage: candidates
are plentiful, unreachable ones should fail fast) and, given a whole-robot checker, only if the arm's
approach (pre-grasp -> grasp on the straight line, in IK steps of ``approach_step``) is free too.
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
from defcorn_agent.oricorn.model import RayPrediction, occupancy, ray
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import Obstacles, pair_logits, points_in_solids, sparse_pairs, worst_logit
from defcorn_agent.planning.errors import IKError, NoGraspError, PlanningInputError
from defcorn_agent.planning.ik import PandaIK, grasp_configurations
from defcorn_agent.planning.latent_robot import LatentRobot, surface_samples
from defcorn_agent.planning.motion import interpolate_path
from defcorn_env import robot

GRIPPER_CHECKS = ("col", "occ")
CONTACT_MODELS = ("occ", "ray", "both")


@dataclass(frozen=True)
class GraspConfig:
    """Sampling and scoring settings (metres, radians unless noted)."""

    num_samples: int = 37_500  # the paper's count
    chunk: int = 4096  # candidates scored per jitted call
    contact_model: str = "both"  # "occ" (the paper: f_occ on the segment) | "ray" (f_ray from each pad) | "both"
    num_points: int = 80  # "occ": f_occ queries between the fingertips
    ray_standoff: float = 0.6  # "ray": rays start this far behind the pads (f_ray's training rays start 0.5-1 m away)
    pad_clearance: float = 0.003  # "ray": the surface must lie this far beyond each open pad
    friction: float = 0.5  # mu of the friction cones
    centre_weight: float = 2.0  # score penalty per metre of contact-midpoint offset from c
    top_fraction: float = 0.5  # share of approach axes about straight down (the rest: away from the robot)
    cone_deg: float = 45.0  # half-angle (degrees) of both approach cones
    sample_radius: float = 0.8  # fingertip midpoints within this fraction of the target radius of c
    centred_fraction: float = 0.5  # share of them that close across c (the rest anywhere in the ball: rims)
    keep: int = 256  # best-scoring candidates that go on to the collision checks
    check_chunk: int = 64  # of those, checked per jitted call
    approach: float = 0.10  # pre-grasp distance along the hand's -z, checked at approach_checks poses
    approach_checks: int = 3
    approach_step: float = 0.02  # the arm follows the approach line in IK steps this long (m)
    gripper_check: str = "occ"  # "col" | "occ": how the open gripper is checked (module docstring)
    gripper_points: int = 256  # "occ": points on the gripper's surface
    occ_threshold: float = 0.0  # "occ": an f_occ logit above this at a gripper point is a collision
    clear_threshold: float | None = -1.0  # free grasps whose worst logit is at most this are tried first (None: off)
    fallback_threshold: float | None = 0.5  # none free: those at most this are tried, least logit first (None: off)
    solid_margin: float = 0.005  # "occ": gripper points this close to a solid touch it
    collision_threshold: float = 0.0  # "col": f_col / f_plane logit above this is a collision
    rep_radius: float = 0.0  # > 0: the state's representative points p count as occupied this far (docstring)
    pad_margin: float = 0.0  # > 0: the object must also keep this far from each open pad (probes in front of it)
    ray_probes: bool = False  # "ray" contacts also need the clearance probes outside (by shape_logits)
    max_checked: int = 1024  # ranked candidates checked for collisions, ``keep`` at a time, until ik_tries are free
    lift: float = 0.10
    ik_tries: int = 32
    ik_restarts: int = 1  # per IK stage of a candidate
    resolution: float = 0.02  # joint step of the approach check (with a checker)
    seed: int = 0

    def __post_init__(self):
        if self.gripper_check not in GRIPPER_CHECKS:
            raise PlanningInputError(f"gripper_check must be one of {GRIPPER_CHECKS}, got {self.gripper_check!r}")
        if self.contact_model not in CONTACT_MODELS:
            raise PlanningInputError(f"contact_model must be one of {CONTACT_MODELS}, got {self.contact_model!r}")
        if not 0.0 <= self.top_fraction <= 1.0 or self.keep < 1 or self.check_chunk < 1:
            raise PlanningInputError(f"need 0 <= top_fraction <= 1, keep >= 1 and check_chunk >= 1, got {self}")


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
    logit: float  # its worst collision logit (above the threshold: a fallback grasp)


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


def shape_logits(params, s: ObjectState, x: jax.Array, config: OricornConfig, rep_radius: float) -> jax.Array:
    """Occupancy logits (Q,) of one object at points x (Q, 3): f_occ, raised to "inside" within ``rep_radius`` of
    any of the state's representative points p (a logit of +1 per 5 mm inside that radius).

    The shipped f_occ is good on solid shapes but misses the thin walls of cups, mugs and bowls (on the
    Grasp-v0 targets of seeds 0-7: mean occupied width along lines through the centroid 0.0 / 1.2 / 1.0 cm
    against true 6.6 / 8.5 / 15.1 cm). Their p (the part centroids, part of the state and estimated
    by DEF as well) lie in those walls (extent 5.5 / 7.5 / 13.1 cm), and inside the solids, where they
    change nothing. ``rep_radius`` 0 leaves f_occ alone.
    """
    occ = occupancy(params, s, x, config)
    if rep_radius <= 0:
        return occ
    near = jnp.min(jnp.linalg.norm(x[:, None, :] - s.p[None], axis=-1), axis=1)
    return jnp.maximum(occ, (rep_radius - near) / 0.005)


def _frame_about(axis: jax.Array) -> jax.Array:
    """(n, 3, 3) rotations whose third column is the unit ``axis`` (n, 3)."""
    helper = jnp.where(jnp.abs(axis[:, :1]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    x = jnp.cross(helper, axis)
    x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    return jnp.stack([x, jnp.cross(axis, x), axis], axis=-1)                          # columns x, y, z


def sample_hand_poses(key: jax.Array, centre: jax.Array, radius: float, n: int, cone_deg: float = 180.0,
                      axis=(0.0, 0.0, -1.0), centred: float = 0.0, downward: bool = False):
    """n hand poses (n, 3, 3), (n, 3): approach axes uniform within ``cone_deg`` of the unit ``axis`` (3,)
    (default straight down; 180: the whole sphere), uniform rolls, fingertip midpoints uniform in the
    ball of ``radius`` about ``centre`` (3,) -- for the first ``centred`` share of them with the offset
    along the closing direction removed, so that the fingers close across ``centre``; ``downward``: axes
    pointing up are mirrored to point down."""
    k_cos, k_az, k_roll, k_dir, k_len = jax.random.split(key, 5)
    cos = 1.0 - jax.random.uniform(k_cos, (n,)) * (1.0 - np.cos(np.radians(cone_deg)))  # uniform area
    sin, azimuth = jnp.sqrt(jnp.maximum(1.0 - cos ** 2, 0.0)), jax.random.uniform(k_az, (n,), maxval=2 * np.pi)
    local = jnp.stack([sin * jnp.cos(azimuth), sin * jnp.sin(azimuth), cos], axis=-1)  # about +z
    axis = jnp.broadcast_to(jnp.asarray(axis, jnp.float32), (n, 3))
    approach = jnp.einsum("nij,nj->ni", _frame_about(axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)), local)
    if downward:  # a hand pointing up would come from below the support: mirror such axes to point down
        approach = approach.at[:, 2].set(-jnp.abs(approach[:, 2]))
    roll = jax.random.uniform(k_roll, (n,), maxval=2 * np.pi)
    rotations = _frame_about(approach) @ Rotation.from_rotvec(roll[:, None] * jnp.array([0.0, 0.0, 1.0])).as_matrix()
    direction = jax.random.normal(k_dir, (n, 3))
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    offset = direction * (radius * jax.random.uniform(k_len, (n, 1)) ** (1 / 3))
    left, right = finger_segment()
    closing = jnp.einsum("nij,j->ni", rotations, jnp.asarray((right - left) / np.linalg.norm(right - left)))
    along = jnp.where((jnp.arange(n) < round(centred * n))[:, None], jnp.sum(offset * closing, -1, keepdims=True), 0.0)
    midpoint = centre + offset - along * closing
    return rotations, midpoint - jnp.einsum("nij,j->ni", rotations, jnp.asarray(0.5 * (left + right)))


def segment_points(rotations: jax.Array, translations: jax.Array, num_points: int) -> jax.Array:
    """World points (n, P, 3) from the left to the right fingertip pad of hand poses (n, 3, 3), (n, 3)."""
    left, right = finger_segment()
    local = jnp.asarray(left) + jnp.linspace(0.0, 1.0, num_points)[:, None] * jnp.asarray(right - left)
    return jnp.einsum("nij,pj->npi", rotations, local) + translations[:, None]


def palm_points(rotations: jax.Array, translations: jax.Array, count: int = 9) -> jax.Array:
    """World points (n, count, 3) on a line between the fingers 5 cm towards the palm (5 mm short of it)."""
    left, right = (jnp.asarray(x) for x in finger_segment())
    local = left + jnp.linspace(0.0, 1.0, count)[:, None] * (right - left) - jnp.array([0.0, 0.0, 0.05])
    return jnp.einsum("nij,pj->npi", rotations, local) + translations[:, None]


def probe_points(rotations: jax.Array, translations: jax.Array, margin: float = 0.0) -> jax.Array:
    """World points (n, S, 3) the object must not occupy: across both pads (3 heights, on and 1 cm into
    each pad, and ``margin`` m in front of it when > 0) and the :func:`palm_points`."""
    left, right = (jnp.asarray(x) for x in finger_segment())
    across = (right - left) / jnp.linalg.norm(right - left)
    up = jnp.array([0.0, 0.0, 1.0])
    depths = (0.0, 0.01) + ((-margin,) if margin > 0 else ())
    pads = jnp.stack([end + dz * up + depth * side for end, side in ((left, -across), (right, across))
                      for dz in (-0.025, 0.0, 0.025) for depth in depths])
    world = jnp.einsum("nij,pj->npi", rotations, pads) + translations[:, None]
    return jnp.concatenate([world, palm_points(rotations, translations)], axis=1)


def contact_scores(contacts: jax.Array, normals: jax.Array, close: jax.Array, centre: jax.Array, clear: jax.Array,
                   friction: float, centre_weight: float) -> jax.Array:
    """Scores (n,) of contact pairs (n, 2, 3) with outward normals (n, 2, 3), the fingers closing along the unit
    ``close`` (n, 3) (left -> right): 1 - (worse friction-cone angle) / atan(mu), clipped to [0, 1], minus
    ``centre_weight`` times the contacts' midpoint offset from ``centre`` (3,); 0 where not ``clear`` (n,)."""
    # The left finger pushes along +close against an inward normal -n1; the right one along -close against -n2.
    cos = jnp.stack([-jnp.sum(normals[:, 0] * close, -1), jnp.sum(normals[:, 1] * close, -1)], axis=1)
    worst = jnp.arccos(jnp.clip(jnp.min(cos, axis=1), -1.0, 1.0))
    score = jnp.clip(1.0 - worst / jnp.arctan(friction), 0.0, 1.0)
    offset = jnp.linalg.norm(contacts.mean(axis=1) - centre, axis=-1)
    return jnp.where(clear, jnp.maximum(score - centre_weight * offset, 0.0), 0.0)


def antipodal_scores(occ_fn: Callable[[jax.Array], jax.Array], points: jax.Array, centre: jax.Array,
                     friction: float, centre_weight: float, probes: jax.Array | None = None,
                     probe_fn: Callable[[jax.Array], jax.Array] | None = None):
    """The paper's contacts: scores (n,), contacts (n, 2, 3) and outward normals (n, 2, 3) of fingertip
    segments (n, P, 3) from f_occ.

    ``occ_fn``: (Q, 3) -> (Q,) occupancy logits (positive inside). The contacts are the inside points nearest
    each end, the normals -grad f_occ there. A segment scores 0 when it has no inside point, when a
    fingertip end is inside, or when any of ``probes`` (n, S, 3) is by ``probe_fn`` (default ``occ_fn``).
    """
    n, p = points.shape[:2]
    inside = occ_fn(points.reshape(-1, 3)).reshape(n, p) > 0
    clear = inside.any(axis=1) & ~inside[:, 0] & ~inside[:, -1]
    if probes is not None:
        clear &= ~jnp.any((probe_fn or occ_fn)(probes.reshape(-1, 3)).reshape(n, -1) > 0, axis=1)
    first = jnp.argmax(inside, axis=1)
    last = p - 1 - jnp.argmax(inside[:, ::-1], axis=1)
    rows = jnp.arange(n)
    contacts = jnp.stack([points[rows, first], points[rows, last]], axis=1)              # (n, 2, 3)
    grad = jax.grad(lambda x: jnp.sum(occ_fn(x)))(contacts.reshape(-1, 3)).reshape(n, 2, 3)
    normals = -grad / jnp.maximum(jnp.linalg.norm(grad, axis=-1, keepdims=True), 1e-9)
    close = points[:, -1] - points[:, 0]
    close = close / jnp.linalg.norm(close, axis=-1, keepdims=True)                       # left -> right
    return contact_scores(contacts, normals, close, centre, clear, friction, centre_weight), contacts, normals


def ray_antipodal_scores(ray_fn: Callable[[jax.Array, jax.Array], RayPrediction], left: jax.Array,
                         right: jax.Array, approach: jax.Array, palm: jax.Array, centre: jax.Array, friction: float,
                         centre_weight: float, standoff: float, clearance: float,
                         occ_fn: Callable[[jax.Array], jax.Array] | None = None, probes: jax.Array | None = None):
    """Contacts from f_ray: scores (n,), contacts (n, 2, 3) and outward normals (n, 2, 3).

    From each pad's inner surface point (left, right (n, 3)) a ray runs towards the other pad, started
    ``standoff`` m behind the pad (where f_ray's training rays start); its first hit is that finger's
    contact, f_ray's normal its normal. ``ray_fn(origins (R, 3), directions (R, 3))``. A grasp scores 0
    unless both rays hit, each surface lies more than ``clearance`` m beyond its pad, the two contacts do
    not cross, and rays along the approach axis (n, 3) through the points under the palm (n, S, 3) meet
    the object only beyond them (it does not reach into the hand). With ``occ_fn`` ((Q, 3) -> (Q,) logits),
    none of ``probes`` (n, S, 3) may be inside either (f_ray under-estimates hollow shapes by ~1 cm a side).
    """
    n = left.shape[0]
    width = jnp.linalg.norm(right - left, axis=-1)
    close = (right - left) / width[:, None]
    hits = ray_fn(jnp.concatenate([left - standoff * close, right + standoff * close]),
                  jnp.concatenate([close, -close]))
    gap = (hits.depth - standoff).reshape(2, n)
    clear = jnp.all(hits.hit.reshape(2, n) > 0, axis=0) & jnp.all(gap > clearance, axis=0) & (gap.sum(0) < width)
    s = palm.shape[1]
    along = jnp.repeat(approach, s, axis=0)
    under = ray_fn(palm.reshape(-1, 3) - standoff * along, along)
    clear &= ~jnp.any(((under.hit > 0) & (under.depth < standoff)).reshape(n, s), axis=1)
    if occ_fn is not None and probes is not None:
        clear &= ~jnp.any(occ_fn(probes.reshape(-1, 3)).reshape(n, -1) > 0, axis=1)
    contacts = jnp.stack([left + gap[0][:, None] * close, right - gap[1][:, None] * close], axis=1)
    normals = jnp.stack(jnp.split(hits.normal, 2), axis=1)
    return contact_scores(contacts, normals, close, centre, clear, friction, centre_weight), contacts, normals


def _hypothesis_scores(params, config: OricornConfig, targets: ObjectState, rotations, translations,
                       grasp: GraspConfig):
    """Contact scores of hand poses (n, 3, 3), (n, 3) under each of H target hypotheses (leading (H,)) by
    ``grasp.contact_model``: scores (H, n), contacts, normals (H, n, 2, 3)."""
    points = segment_points(rotations, translations, grasp.num_points)
    probes = probe_points(rotations, translations, grasp.pad_margin)
    palm = palm_points(rotations, translations, 5)
    shape = lambda s: lambda x: shape_logits(params, s, x, config, grasp.rep_radius)  # noqa: E731

    def by_occ(s):
        # Contacts from f_occ itself (p's spheres have no surface normals worth the name); clearance from
        # shape_logits (f_occ alone while rep_radius is 0).
        return antipodal_scores(lambda x: occupancy(params, s, x, config), points, s.c, grasp.friction,
                                grasp.centre_weight, probes, shape(s))

    def by_ray(s):
        return ray_antipodal_scores(lambda o, d: ray(params, s, o, d, config), points[:, 0], points[:, -1],
                                    rotations[:, :, 2], palm, s.c, grasp.friction, grasp.centre_weight,
                                    grasp.ray_standoff, grasp.pad_clearance,
                                    shape(s) if grasp.ray_probes else None, probes)

    if grasp.contact_model != "both":
        return jax.vmap(by_occ if grasp.contact_model == "occ" else by_ray)(targets)
    occ, ray_ = jax.vmap(by_occ)(targets), jax.vmap(by_ray)(targets)
    use_ray = ray_[0] > occ[0]                                                        # (H, n)
    pick = lambda a, b: jnp.where(use_ray.reshape(use_ray.shape + (1,) * (a.ndim - 2)), b, a)  # noqa: E731
    return tuple(pick(a, b) for a, b in zip(occ, ray_))


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def score_grasps(params, config: OricornConfig, targets: ObjectState, rotations, translations, grasp: GraspConfig):
    """Hand poses (n, 3, 3), (n, 3) -> mean antipodal scores over the target hypotheses (H,) (n,), and the
    contacts and normals (n, 2, 3) of hypothesis 0."""
    scores, contacts, normals = _hypothesis_scores(params, config, targets, rotations, translations, grasp)
    return scores.mean(axis=0), contacts[0], normals[0]


@functools.cache
def gripper_points(count: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """Points (count, 3) on the open gripper's collision surface in the hand frame -- half on the two
    fingers, half on the hand -- and a bounding sphere of them: centre (3,), radius."""
    mesh = robot.collision_meshes()["gripper"]
    rng = np.random.default_rng(seed)
    dense = surface_samples(mesh, 16 * count, rng)
    finger_start = float(finger_segment()[0][2]) - 0.06   # the finger bodies begin below the pads (z up to the tips)
    on_fingers = dense[:, 2] > finger_start
    fingers, hand = dense[on_fingers], dense[~on_fingers]
    half = count // 2
    points = np.concatenate([fingers[rng.choice(len(fingers), half, replace=False)],
                             hand[rng.choice(len(hand), count - half, replace=False)]]).astype(np.float32)
    centre = 0.5 * (points.min(0) + points.max(0))
    return points, centre.astype(np.float32), float(np.linalg.norm(points - centre, axis=1).max())


def _approach_poses(rotations, translations, grasp: GraspConfig):
    """Each hand pose (n, 3, 3), (n, 3) and its approach_checks back-offs along -z: (n A, 3, 3), (n A, 3)."""
    back = jnp.linspace(0.0, grasp.approach, grasp.approach_checks)
    rot = jnp.repeat(rotations, len(back), axis=0)
    trans = (translations[:, None] - back[None, :, None] * rotations[:, None, :, 2]).reshape(-1, 3)
    return rot, trans


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def _gripper_collisions(params, config: OricornConfig, gripper: ObjectState, segment, capsule_radius, sphere_radius,
                        obstacles: Obstacles, rotations, translations, grasp: GraspConfig):
    """"col": largest collision logit (n,) of the open gripper (hand-frame state, capsule segment (2, 3) and
    radius, bounding sphere radius) at each pose and along its approach."""
    rot, trans = _approach_poses(rotations, translations, grasp)
    states = gripper.transform(rot, trans)
    segments = jnp.einsum("nij,ej->nei", rot, segment) + trans[:, None]
    budget = int(np.ceil(0.25 * rot.shape[0] * obstacles.object_mask.size))
    col, pln = pair_logits(params, config, obstacles, states, segments, jnp.full(rot.shape[0], capsule_radius), budget,
                           jnp.full(rot.shape[0], sphere_radius))
    return jnp.max(worst_logit(col, pln).reshape(-1, grasp.approach_checks), axis=-1)


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def _gripper_occupancy(params, config: OricornConfig, points, centre, radius, obstacles: Obstacles, rotations,
                       translations, grasp: GraspConfig):
    """"occ": largest f_occ logit (n,) of any object at the gripper points (P, 3) (hand frame; bounding sphere
    centre (3,), radius) at each pose and along its approach; +inf where a point is inside a solid."""
    rot, trans = _approach_poses(rotations, translations, grasp)
    world = jnp.einsum("nij,pj->npi", rot, points) + trans[:, None]                       # (n A, P, 3)
    centres = jnp.einsum("nij,j->ni", rot, centre) + trans
    h, k = obstacles.object_mask.shape
    objects = jax.tree.map(lambda x: x.reshape((h * k,) + x.shape[2:]), obstacles.objects)
    close = (jnp.linalg.norm(centres[:, None] - objects.c[None], axis=-1)
             <= radius + obstacles.object_radius.reshape(-1)[None]) & obstacles.object_mask.reshape(-1)
    inside = lambda s, x: jnp.max(shape_logits(params, s, x, config, grasp.rep_radius))  # noqa: E731
    take = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    budget = 2 * h * rot.shape[0]  # about the target and a neighbour per pose and hypothesis
    occ = sparse_pairs(lambda i, j: jax.vmap(inside)(take(objects, j), world[i]), close, budget)   # (n A, H K)
    worst = jnp.where(points_in_solids(world, obstacles, grasp.solid_margin), jnp.inf,
                      jnp.max(occ, axis=-1, initial=-jnp.inf))
    return jnp.max(worst.reshape(-1, grasp.approach_checks), axis=-1)


def gripper_logits(params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles, rotations, translations,
                   grasp: GraspConfig) -> np.ndarray:
    """Largest collision logit (n,) of the open gripper at hand poses (n, 3, 3), (n, 3) and along their
    approach, by ``grasp.gripper_check``; evaluated ``check_chunk`` poses per call (the last padded)."""
    n, size = len(rotations), grasp.check_chunk
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], -n % size, 0)])  # noqa: E731
    rotations, translations = pad(np.asarray(rotations, np.float32)), pad(np.asarray(translations, np.float32))
    if grasp.gripper_check == "occ":
        points, centre, radius = gripper_points(grasp.gripper_points)
        fn = lambda r, t: _gripper_occupancy(params, config, jnp.asarray(points), jnp.asarray(centre), radius,  # noqa: E731
                                             obstacles, r, t, grasp)
    else:
        gripper = jax.tree.map(lambda x: x[-1], latent.links)
        fn = lambda r, t: _gripper_collisions(params, config, gripper, latent.segments[-1],  # noqa: E731
                                              latent.capsule_radius[-1], latent.radius[-1], obstacles, r, t, grasp)
    out = [np.asarray(fn(jnp.asarray(rotations[i:i + size]), jnp.asarray(translations[i:i + size])))
           for i in range(0, len(rotations), size)]
    return np.concatenate(out)[:n] if out else np.zeros(0, np.float32)


@functools.partial(jax.jit, static_argnames=("config", "grasp"))
def _sample_and_score(params, config: OricornConfig, targets: ObjectState, key, radius, outward, grasp: GraspConfig):
    """One chunk: ``grasp.chunk`` hand poses about the targets' mean centroid (top and side cones) and their
    scores (:func:`score_grasps`): rotations, translations, scores, contacts, normals."""
    centre = jnp.mean(targets.c, axis=0)
    top = int(round(grasp.top_fraction * grasp.chunk))
    k_top, k_side = jax.random.split(key)
    parts = [sample_hand_poses(k_top, centre, radius, top, grasp.cone_deg, centred=grasp.centred_fraction),
             sample_hand_poses(k_side, centre, radius, grasp.chunk - top, grasp.cone_deg, outward,
                               grasp.centred_fraction, downward=True)]
    rot, trans = (jnp.concatenate([p[i] for p in parts if p[i].shape[0]]) for i in range(2))
    return (rot, trans) + tuple(score_grasps(params, config, targets, rot, trans, grasp))


def rank_grasps(params, config: OricornConfig, targets: ObjectState, target_radius: float, grasp: GraspConfig,
                base=(0.0, 0.0, 0.0)):
    """Sample ``num_samples`` hand poses about the target (hypotheses (H,)) and score them, ``chunk`` per jitted
    call; ``base`` (3,) is where the robot stands (the side cones point away from it).

    Returns rotations (n, 3, 3), translations (n, 3), scores (n,), contacts and normals (n, 2, 3) (numpy).
    """
    outward = (np.asarray(targets.c).mean(0) - np.asarray(base, np.float32)) * [1.0, 1.0, 0.0]
    outward = outward / np.linalg.norm(outward) if np.linalg.norm(outward) > 1e-6 else np.array([1.0, 0.0, 0.0])
    keys = jax.random.split(jax.random.PRNGKey(grasp.seed), -(-grasp.num_samples // grasp.chunk))
    radius = jnp.float32(grasp.sample_radius * target_radius)
    out = [_sample_and_score(params, config, targets, k, radius, jnp.asarray(outward, jnp.float32), grasp) for k in keys]
    return tuple(np.concatenate([np.asarray(o[i]) for o in out])[:grasp.num_samples] for i in range(5))


def clear_first(candidates: np.ndarray, logits: np.ndarray, threshold: float, clear: float,
                fallback: float | None = None) -> np.ndarray:
    """The candidates (n,) whose worst collision logit (n,) is at most ``threshold``: those at most ``clear``
    first, each group in the given order. Where none is, those at most ``fallback``, least logit first."""
    free = logits <= threshold
    if not free.any() and fallback is not None:
        return candidates[np.argsort(logits, kind="stable")][:np.sum(logits <= fallback)]
    return candidates[free][np.argsort(logits[free] > clear, kind="stable")]


def plan_grasp(params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles, target_slots,
               target_radius: float, ik: PandaIK, q_start, grasp: GraspConfig | None = None,
               checker: Callable[[np.ndarray], np.ndarray] | None = None) -> Grasp:
    """The best collision-free, IK-reachable antipodal grasp of the target.

    ``obstacles`` holds every object (the target among them) and the static solids; the target is slot
    ``target_slots[h]`` (H,) of hypothesis h. ``checker`` ((Q, 7) -> (Q,) bool, e.g. a CollisionChecker of
    the arm's links without the gripper, which is checked here) vets the arm along the approach.
    Raises NoGraspError.
    """
    grasp = grasp or GraspConfig()
    slots = np.asarray(target_slots).reshape(-1)
    if slots.shape != obstacles.object_mask.shape[:1]:
        raise PlanningInputError(f"need one target slot per hypothesis, got {slots.shape}")
    targets = jax.tree.map(lambda x: x[np.arange(len(slots)), slots], obstacles.objects)
    rot, trans, scores, contacts, normals = rank_grasps(params, config, targets, target_radius, grasp,
                                                        np.asarray(latent.base_pos))
    ranked = np.argsort(-scores)[:max(grasp.max_checked, grasp.keep)]
    ranked = ranked[scores[ranked] > 0]
    if not len(ranked):
        raise NoGraspError(f"none of {grasp.num_samples} sampled grasps has two antipodal contacts", "antipodal")
    threshold = grasp.occ_threshold if grasp.gripper_check == "occ" else grasp.collision_threshold
    clear = threshold if grasp.clear_threshold is None else min(grasp.clear_threshold, threshold)
    logits, checked = np.zeros(0, np.float32), 0
    while checked < len(ranked) and np.sum(logits <= clear) < grasp.ik_tries:  # the best first, ``keep`` at a time
        block = ranked[checked:checked + grasp.keep]
        logits = np.concatenate([logits, gripper_logits(params, config, latent, obstacles, rot[block], trans[block],
                                                        grasp)])
        checked += len(block)
    best = ranked[:checked]
    order = clear_first(np.arange(checked), logits, threshold, clear, grasp.fallback_threshold)  # into ``best``
    failures: dict[str, int] = {}
    for j in order[:grasp.ik_tries]:
        i = best[j]
        hand = np.eye(4)
        hand[:3, :3], hand[:3, 3] = rot[i], trans[i]
        try:
            stages = grasp_configurations(ik, hand, q_start, grasp.approach, grasp.lift, grasp.ik_restarts,
                                          grasp.approach_step)
        except IKError as exc:
            stage = str(exc).split(":")[0]
            failures[stage] = failures.get(stage, 0) + 1
            continue
        approach = np.concatenate([stages["pregrasp"][None], stages["approach"]])
        if checker is not None and np.any(checker(interpolate_path(approach, grasp.resolution))):
            failures["approach"] = failures.get("approach", 0) + 1
            continue
        return Grasp(pose=hand, score=float(scores[i]), contacts=contacts[i], normals=normals[i],
                     configurations=stages, candidates=grasp.num_samples, collision_free=len(order),
                     logit=float(logits[j]))
    raise NoGraspError(f"{len(order)} of the {len(best)} best grasps are collision-free; none of the first "
                       f"{min(len(order), grasp.ik_tries)} is reachable with a free approach (failures: {failures})",
                       "reach" if len(order) else "collision")
