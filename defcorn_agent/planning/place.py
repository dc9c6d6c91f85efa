"""Placements of a held object that satisfy a spatial relation to a goal object, from oriCORN states only.

Extents come from f_plane: the object reaches the half-space {(x - c) . d > h} for h below its
support value along d, so a sweep of h finds the extent along each world axis (an AABB, the union
over hypotheses). Candidate poses -- the held object turned about its centroid by a yaw and moved --
are drawn where the relation wants them (beside the goal at a gap, on its top, or dropped
into its opening), kept when the relation holds on the estimated boxes (the task's own predicate)
and when the moved state ``transform``-ed there is free of every other object (f_col) and of the
static solids (f_plane), in every hypothesis. The hand follows the object rigidly:
``candidate.hand_pose(grasp_hand)`` gives the place pose for IK.

For "up" and "inside" the goal itself is left out of the f_col check: the shipped f_col is
conservative by about 3 cm above a goal's top (a bottle 2 cm above a camera: logit +0.6) and calls
every pose inside an opening a collision (a can centred in a mug with 4 mm of true clearance:
+1.7 to +13), so no placement the predicate accepts would pass. The pose relative to the goal is
certified from its f_plane box instead: resting on its top, or a footprint inside the opening
(``inside_wall``) above its floor (``inside_floor``).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import plane
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import Obstacles, pair_logits, sphere_bounds, worst_logit
from defcorn_agent.planning.errors import NoPlacementError, PlanningInputError
from defcorn_env.tasks.commands import RELATIONS
from defcorn_env.tasks.predicates import Placement, relation_direction, relation_holds

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)


@dataclass(frozen=True)
class PlaceConfig:
    """Sampling settings (metres, radians)."""

    num_candidates: int = 256
    num_yaws: int = 8  # yaws of the held object, uniform in [-pi, pi)
    # Lateral clearance between footprints and the stray across the relation direction (x along): the
    # predicate allows gaps up to 0.15 and strays up to 1.0 x along; an object just beside the goal often
    # fills a narrower region (seed 13: a camera right behind the goal can).
    gap: tuple[float, float] = (0.02, 0.12)
    perp_ratio: float = 0.8
    drop: float = 0.005  # release height above the support (or the goal's top)
    inside_levels: int = 6  # release heights tried inside the goal, from its floor to just below its rim
    inside_floor: float = 0.012  # lowest release inside, above the goal's outer bottom (its floor's thickness)
    inside_wall: float = 0.006  # held footprint kept this far inside the goal's outer footprint (its wall)
    extent_steps: int = 48
    collision_threshold: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class PlacementCandidate:
    """A placement: the world motion (4, 4) that takes the held object there, and its collision margin."""

    motion: np.ndarray
    margin: float  # -(largest collision logit): larger is safer

    def hand_pose(self, grasp_hand: np.ndarray) -> np.ndarray:
        """The hand pose (4, 4) at the placement for a hand holding the object at ``grasp_hand`` (4, 4)."""
        return self.motion @ np.asarray(grasp_hand, np.float64)


@functools.partial(jax.jit, static_argnames=("config", "steps"))
def axis_extents(params, config: OricornConfig, states: ObjectState, radius, steps: int) -> jax.Array:
    """Extent of each state (leading (N,)) along the 6 world half-axes from its centroid (N, 6), by
    sweeping f_plane's half-space {(x - c) . d > h} over h in [0, radius]; radius () or (N,)."""
    radius = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), states.c.shape[:1])

    def one(s, r):
        hs = jnp.linspace(0.0, 1.0, steps) * r
        reach = jax.vmap(lambda d: jax.vmap(lambda h: plane(params, s, s.c + h * d, -d, config))(hs))(jnp.asarray(AXES))
        first_free = jnp.argmax(reach <= 0, axis=-1)                       # (6,), 0 if never reaching
        return jnp.where(jnp.all(reach > 0, axis=-1), r, hs[first_free])
    return jax.vmap(one)(states, radius)


def _placement(centroid: np.ndarray, ext: np.ndarray) -> Placement:
    """Placement of an object with centroid (3,) and half-axis extents (6,) = (+x, -x, +y, -y, +z, -z)."""
    lo = centroid - ext[[1, 3, 5]]
    hi = centroid + ext[[0, 2, 4]]
    return Placement(lo, hi, centroid, "object")


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sample_candidates(relation: str, held_ext: np.ndarray, goal: Placement, support_height: float, forward,
                      place: PlaceConfig, rng: np.random.Generator):
    """Where the relation wants the held object: yaw indices (n,), centroids (n, 3) and their extents (n, 6).

    ``held_ext`` (Y, 6): the held object's half-axis extents (+x, -x, +y, -y, +z, -z) at each yaw;
    ``goal``: the goal's (estimated) box. Lateral: beside the goal along the relation direction at a
    gap in ``place.gap``, straying across by up to ``perp_ratio``; up: centred over the goal's box,
    resting on its top; inside: centroid over the goal's, released at one of ``inside_levels``
    heights from the goal's floor to just below its rim.
    """
    n = place.num_candidates
    k = rng.integers(len(held_ext), size=n)
    ext = held_ext[k]
    box_offset = 0.5 * np.stack([ext[:, 0] - ext[:, 1], ext[:, 2] - ext[:, 3]], 1)   # AABB centre - c, in xy
    if relation in ("inside", "up"):
        jitter = rng.uniform(-1, 1, (n, 2)) * 0.2 * np.min(goal.half_xy)
        xy = (goal.centroid[:2] if relation == "inside" else goal.centre_xy - box_offset) + jitter
        if relation == "up":
            bottom = np.full(n, goal.top + place.drop)
        else:
            levels = np.linspace(goal.bottom + place.inside_floor, goal.top - place.drop, place.inside_levels)
            bottom = levels[rng.integers(len(levels), size=n)]
    else:
        d = relation_direction(relation, np.asarray(forward, np.float64))
        across = np.array([-d[1], d[0]])
        reach = (np.hypot(0.5 * (ext[:, 0] + ext[:, 1]) * d[0], 0.5 * (ext[:, 2] + ext[:, 3]) * d[1])
                 + np.hypot(goal.half_xy[0] * d[0], goal.half_xy[1] * d[1]) + rng.uniform(*place.gap, n))
        perp = rng.uniform(-1, 1, (n, 1)) * place.perp_ratio * reach[:, None] * across
        xy = goal.centre_xy + reach[:, None] * d + perp - box_offset
        bottom = np.full(n, support_height + place.drop)
    return k, np.concatenate([xy, (bottom + ext[:, 5])[:, None]], axis=1), ext


def fits_opening(held: Placement, goal: Placement, wall: float) -> bool:
    """Whether ``held``'s footprint (its box's, about its centroid) lies within ``goal``'s inner footprint: the
    goal's ellipse inscribed in its box, shrunk by ``wall`` (the min half-axis skips a mug's handle)."""
    inner = float(np.min(goal.half_xy)) - wall
    reach = float(np.max(np.abs(np.concatenate([held.aabb_min[:2], held.aabb_max[:2]]) - np.tile(held.centroid[:2], 2))))
    return bool(np.linalg.norm(held.centroid[:2] - goal.centroid[:2]) + reach <= inner)


def goal_slots_of(obstacles: Obstacles, goal: ObjectState) -> np.ndarray:
    """(H,) the obstacle slot of each hypothesis whose centroid is the goal's (the nearest kept one)."""
    c = np.asarray(obstacles.objects.c)                                            # (H, K, 3)
    dist = np.linalg.norm(c - np.asarray(goal.c)[:, None], axis=-1)
    return np.argmin(np.where(np.asarray(obstacles.object_mask), dist, np.inf), axis=1)


def plan_placements(params, config: OricornConfig, held: ObjectState, held_radius: float, goal: ObjectState,
                    goal_radius: float, relation: str, support_height: float, obstacles: Obstacles,
                    forward=(1.0, 0.0), place: PlaceConfig | None = None,
                    goal_slots=None) -> list[PlacementCandidate]:
    """Collision-free placements of ``held`` (hypotheses (H,)) in ``relation`` to ``goal`` (H,), best first.

    ``obstacles``: every object except the held one (the goal among them) and the static solids;
    ``support_height``: the z of the surface the goal stands on; ``goal_slots`` (H,): the goal's slot in
    ``obstacles`` (None: the slot at the goal's centroid), left out of f_col for "up" / "inside" (module
    docstring). Raises NoPlacementError.
    """
    place = place or PlaceConfig()
    if relation not in RELATIONS:
        raise PlanningInputError(f"unknown relation {relation!r}; expected one of {RELATIONS}")
    if held.c.ndim != 2 or goal.c.ndim != 2:
        raise PlanningInputError("held and goal states need a leading hypothesis axis (H,)")
    rng = np.random.default_rng(place.seed)
    forward = np.asarray(forward, np.float64)
    c_held = np.asarray(held.c).mean(0)
    yaws = np.linspace(-np.pi, np.pi, place.num_yaws, endpoint=False)
    rotations = np.stack([_yaw(t) for t in yaws])
    turned = jax.vmap(lambda r: held.transform(jnp.asarray(r, jnp.float32),
                                               jnp.asarray(c_held - r @ c_held, jnp.float32)))(rotations)
    h = held.c.shape[0]
    # One call for the turned held object (Y H) and the goal (H): one compiled sweep.
    both = jax.tree.map(lambda a, b: jnp.concatenate([a.reshape((-1,) + a.shape[2:]), b]), turned, goal)
    radii = np.concatenate([np.full(len(yaws) * h, held_radius), np.full(h, goal_radius)])
    ext = np.asarray(axis_extents(params, config, both, radii, place.extent_steps))
    held_ext = ext[:-h].reshape(len(yaws), h, 6).max(1)
    goal_ext = ext[-h:].max(0)
    c_goal = np.asarray(goal.c).mean(0)
    goal_ext[5] = c_goal[2] - support_height  # the goal stands on the support: its bottom is known
    goal_box = _placement(c_goal, goal_ext)

    k, centroids, ext = sample_candidates(relation, held_ext, goal_box, support_height, forward, place, rng)
    holds = np.array([relation_holds(relation, _placement(c, e), goal_box, forward) for c, e in zip(centroids, ext)])
    if relation == "inside":
        holds &= [fits_opening(_placement(c, e), goal_box, place.inside_wall) for c, e in zip(centroids, ext)]
    if not holds.any():
        raise NoPlacementError(f"no sampled pose satisfies {relation!r} on the estimated extents")
    if relation in ("up", "inside"):
        obstacles = obstacles.without(goal_slots_of(obstacles, goal) if goal_slots is None else goal_slots)

    keep = np.flatnonzero(holds)
    motions = np.tile(np.eye(4), (len(keep), 1, 1))
    motions[:, :3, :3] = rotations[k[keep]]
    motions[:, :3, 3] = centroids[keep] - np.einsum("nij,j->ni", rotations[k[keep]], c_held)
    # Padded to num_candidates (repeating the last) so that every scene shares one compiled check.
    padded = np.concatenate([motions, np.repeat(motions[-1:], place.num_candidates - len(keep), 0)])
    moved = jax.vmap(lambda m: held.transform(m[:3, :3], m[:3, 3]))(jnp.asarray(padded, jnp.float32))
    worst = np.asarray(_placement_logits(params, config, moved, held_radius, obstacles))[:len(keep)]
    free = worst <= place.collision_threshold
    if not free.any():
        raise NoPlacementError(f"all {len(keep)} placements satisfying {relation!r} collide")
    order = np.flatnonzero(free)[np.argsort(worst[free])]
    if relation == "inside":  # lowest release first among the free ones, then the safest
        order = order[np.lexsort((worst[order], centroids[keep][order, 2]))]
    return [PlacementCandidate(motion=motions[i], margin=float(-worst[i])) for i in order]


@functools.partial(jax.jit, static_argnames=("config",))
def _placement_logits(params, config: OricornConfig, moved: ObjectState, radius, obstacles: Obstacles) -> jax.Array:
    """Largest collision logit (n,) of moved states (n, H) against the obstacles of every hypothesis."""
    n, h = moved.c.shape[:2]
    flat = jax.tree.map(lambda x: x.reshape((n * h,) + x.shape[2:]), moved)
    budget = int(np.ceil(0.5 * n * h * obstacles.object_mask.size))
    col, pln = pair_logits(params, config, obstacles, flat, *sphere_bounds(flat, radius), budget)
    return jnp.max(worst_logit(col, pln).reshape(n, h), axis=-1)


def turn(candidate: PlacementCandidate) -> float:
    """The candidate's yaw (radians, in (-pi, pi]): how far it turns the held object, and the hand, about z."""
    return float(np.arctan2(candidate.motion[1, 0], candidate.motion[0, 0]))


def reach_order(candidates: list[PlacementCandidate], yaw_step: float = np.pi / 4) -> list[PlacementCandidate]:
    """``candidates`` (best first) in the order to try them for IK: the k-th best of a yaw goes at k plus its
    turn in ``yaw_step``s, ties to the smaller turn, then the larger margin. The hand reached the grasp at
    turn 0; a side grasp turned by 90 or 180 degrees points the hand sideways or back at the robot, and the
    safest candidates often share one such yaw (seeds 4 and 5: 26 of 26 tried at 90 to 180 degrees missed
    IK or the descent, while the turn-0 ones were never reached)."""
    turns = np.array([abs(turn(c)) for c in candidates])
    steps = np.round(turns / yaw_step)
    rank = np.zeros(len(candidates))
    for s in np.unique(steps):
        members = np.flatnonzero(steps == s)
        rank[members] = np.argsort(np.argsort([-candidates[i].margin for i in members], kind="stable"))
    order = np.lexsort((-np.array([c.margin for c in candidates]), steps, rank + steps))
    return [candidates[i] for i in order]
