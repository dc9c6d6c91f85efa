"""Success predicates of the pick-and-place commands, on true object poses.

Geometry is read from world-frame axis-aligned bounding boxes (AABBs). Directions come from
the robot's base frame: ``forward`` is a unit 2-vector in the world xy-plane pointing away from
the robot; "left" is ``forward`` rotated by +90° about z, "right" its opposite; "in front of"
means closer to the robot than the goal (along ``-forward``), "behind" farther (``+forward``).

Extents along a horizontal direction d are measured with the support function of the ellipse
inscribed in the AABB's footprint, ``hypot(hx·dx, hy·dy)``: exact for upright bodies of
revolution (bowls, bottles, cups, cans; mugs up to the handle) in any robot orientation,
where the box's own support ``|hx·dx| + |hy·dy|`` would overstate a cylinder by up to 41 %.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defcorn_env.errors import InvalidSceneError
from defcorn_env.tasks.commands import RELATIONS

INSIDE_GOAL_CATEGORIES = frozenset({"bowl", "cup", "mug"})
"""Goal categories with an opening that objects can be put inside."""

UP_GOAL_CATEGORIES = frozenset({"can", "camera"})
"""Goal categories with a roughly flat, closed top that an object can rest on. Bowls, cups and
mugs are open (an object on them goes "inside" or balances on a rim), bottles end in a narrow
neck, and user meshes ("object") are of unknown shape: none of them is a valid "up" goal."""

_LATERAL = ("left", "right", "front", "behind")


@dataclass(frozen=True)
class RelationConfig:
    """Tolerances of the spatial relations (metres unless noted).

    Lateral relations (left / right / front / behind), with ``along`` the offset of the target's
    footprint centre from the goal's along the relation direction and ``perp`` the offset
    across it:
      * same support: ``|target bottom − goal bottom| ≤ support_tol``;
      * clear of the goal: ``along ≥ r_target + r_goal − gap_tol`` (r = extent along d);
      * near the goal: ``along − r_target − r_goal ≤ max_gap``;
      * in the direction: ``|perp| < max_perp_ratio · along`` (a 45° cone for 1.0).
    Inside: the target's centroid xy lies within ``opening_fraction × min(goal hx, goal hy)`` of
    the goal's centroid xy (the min skips a mug's handle), and the target's bottom is below the
    goal's top (rim).
    Up: the target's centroid xy is over the goal's footprint and its bottom lies in
    ``[goal top − up_below_tol, goal top + up_above_tol]`` (resting on it, not hovering).
    Feasibility (``feasible_relations``) also uses: ``inside_height_ratio`` (target height below
    this × goal height), ``up_footprint_ratio`` (target footprint radius at most this × the
    goal's) and ``place_clearance`` (gap left between the footprints of a lateral placement).
    """

    support_tol: float = 0.02
    gap_tol: float = 0.01
    max_gap: float = 0.15
    max_perp_ratio: float = 1.0
    opening_fraction: float = 0.8
    up_below_tol: float = 0.01
    up_above_tol: float = 0.03
    inside_height_ratio: float = 1.5
    up_footprint_ratio: float = 1.5
    place_clearance: float = 0.02


@dataclass(frozen=True, eq=False)
class Placement:
    """Where an object is: world-frame AABB corners (3,), volumetric centroid (3,), category."""

    aabb_min: np.ndarray
    aabb_max: np.ndarray
    centroid: np.ndarray
    category: str

    def __post_init__(self) -> None:
        for name in ("aabb_min", "aabb_max", "centroid"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise InvalidSceneError(f"Placement.{name} must be 3 finite numbers, got {value}")
            object.__setattr__(self, name, value)
        if np.any(self.aabb_min > self.aabb_max):
            raise InvalidSceneError(f"Placement AABB min {self.aabb_min} exceeds max {self.aabb_max}")

    @property
    def bottom(self) -> float:
        """Lowest z of the object."""
        return float(self.aabb_min[2])

    @property
    def top(self) -> float:
        """Highest z of the object."""
        return float(self.aabb_max[2])

    @property
    def centre_xy(self) -> np.ndarray:
        """(2,) centre of the footprint (AABB xy)."""
        return (self.aabb_min[:2] + self.aabb_max[:2]) / 2

    @property
    def half_xy(self) -> np.ndarray:
        """(2,) half-extents of the footprint."""
        return (self.aabb_max[:2] - self.aabb_min[:2]) / 2


def _unit(forward: np.ndarray) -> np.ndarray:
    f = np.asarray(forward, dtype=np.float64)
    norm = float(np.linalg.norm(f)) if f.shape == (2,) else 0.0
    if not np.isfinite(norm) or norm < 1e-9:
        raise InvalidSceneError(f"forward must be a finite non-zero 2-vector, got {forward}")
    return f / norm


def relation_direction(relation: str, forward: np.ndarray) -> np.ndarray:
    """(2,) unit world-xy direction from the goal towards where the target should go.

    Defined for the lateral relations left / right / front / behind; ``forward`` is (2,).
    Raises ValueError for any other relation.
    """
    f = _unit(forward)
    left = np.array([-f[1], f[0]])
    directions = {"left": left, "right": -left, "front": -f, "behind": f}
    if relation not in directions:
        raise ValueError(f"relation {relation!r} has no direction; expected one of {_LATERAL}")
    return directions[relation]


def _extent(half_xy: np.ndarray, d: np.ndarray) -> float:
    """Extent of a footprint with half-extents (2,) along unit direction d (2,)."""
    return float(np.hypot(half_xy[0] * d[0], half_xy[1] * d[1]))


def _lateral_holds(d: np.ndarray, target: Placement, goal: Placement, config: RelationConfig) -> bool:
    if abs(target.bottom - goal.bottom) > config.support_tol:
        return False
    offset = target.centre_xy - goal.centre_xy
    along = float(offset @ d)
    perp = abs(float(offset @ np.array([-d[1], d[0]])))
    reach = _extent(target.half_xy, d) + _extent(goal.half_xy, d)
    return (reach - config.gap_tol <= along <= reach + config.max_gap
            and perp < config.max_perp_ratio * along)


def _opening_radius(goal: Placement, config: RelationConfig) -> float:
    return config.opening_fraction * float(np.min(goal.half_xy))


def relation_holds(
    relation: str,
    target: Placement,
    goal: Placement,
    forward: np.ndarray,
    config: RelationConfig = RelationConfig(),
) -> bool:
    """Whether ``target`` stands in ``relation`` (one of RELATIONS) to ``goal``.

    ``forward`` (2,) is the robot's forward direction in the world xy-plane; the tolerances are
    those of ``config`` (see RelationConfig). Raises ValueError for an unknown relation.
    """
    if relation not in RELATIONS:
        raise ValueError(f"unknown relation {relation!r}; expected one of {RELATIONS}")
    forward = _unit(forward)
    if relation == "inside":
        within = np.linalg.norm(target.centroid[:2] - goal.centroid[:2]) <= _opening_radius(goal, config)
        return bool(within and target.bottom < goal.top)
    if relation == "up":
        over = np.all((goal.aabb_min[:2] <= target.centroid[:2]) & (target.centroid[:2] <= goal.aabb_max[:2]))
        resting = goal.top - config.up_below_tol <= target.bottom <= goal.top + config.up_above_tol
        return bool(over and resting)
    return _lateral_holds(relation_direction(relation, forward), target, goal, config)


def fetch_succeeded(
    target_now: Placement, target_start: Placement, held: bool, lift_height: float = 0.10
) -> bool:
    """Whether the target is held with its bottom raised by at least ``lift_height`` metres."""
    return bool(held and target_now.bottom - target_start.bottom >= lift_height)


def _lateral_fits(
    d: np.ndarray,
    target: Placement,
    goal: Placement,
    support_min_xy: np.ndarray,
    support_max_xy: np.ndarray,
    config: RelationConfig,
) -> bool:
    """Whether the target's footprint fits on the support beside the goal along d."""
    reach = _extent(target.half_xy, d) + _extent(goal.half_xy, d) + config.place_clearance
    centre = goal.centre_xy + reach * d
    return bool(np.all(centre - target.half_xy >= support_min_xy)
                and np.all(centre + target.half_xy <= support_max_xy))


def feasible_relations(
    target: Placement,
    goal: Placement,
    support_min_xy: np.ndarray,
    support_max_xy: np.ndarray,
    forward: np.ndarray,
    config: RelationConfig = RelationConfig(),
) -> tuple[str, ...]:
    """The relations (in RELATIONS order) that a command may ask of ``target`` w.r.t. ``goal``.

    ``support_min_xy``/``support_max_xy`` (2,) bound the surface the goal stands on (table
    top or shelf board); ``forward`` (2,) is the robot's forward direction. A relation is
    feasible when it does not hold already (the command must ask for work) and:
      * inside: the goal is a bowl, cup or mug whose opening radius (RelationConfig) exceeds
        the target's footprint radius max(hx, hy), and the target is shorter than
        ``inside_height_ratio`` × the goal's height;
      * up: the goal is in UP_GOAL_CATEGORIES and the target's footprint radius is at most
        ``up_footprint_ratio`` × the goal's;
      * left / right / front / behind: the target's footprint, placed ``place_clearance``
        beyond the goal along that direction, lies on the support.
    Other objects on the support are not considered: avoiding them is the planner's job.
    """
    lo = np.asarray(support_min_xy, dtype=np.float64)
    hi = np.asarray(support_max_xy, dtype=np.float64)
    if lo.shape != (2,) or hi.shape != (2,) or np.any(lo >= hi):
        raise InvalidSceneError(f"support bounds must be (2,) with min < max, got {lo}, {hi}")
    target_radius = float(np.max(target.half_xy))
    target_height = target.top - target.bottom
    placeable = {
        "inside": goal.category in INSIDE_GOAL_CATEGORIES
        and target_radius < _opening_radius(goal, config)
        and target_height < config.inside_height_ratio * (goal.top - goal.bottom),
        "up": goal.category in UP_GOAL_CATEGORIES
        and target_radius <= config.up_footprint_ratio * float(np.min(goal.half_xy)),
    }
    for relation in _LATERAL:
        d = relation_direction(relation, forward)
        placeable[relation] = _lateral_fits(d, target, goal, lo, hi, config)
    return tuple(r for r in RELATIONS
                 if placeable[r] and not relation_holds(r, target, goal, forward, config))
