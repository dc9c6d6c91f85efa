"""RRT-Connect in joint space with batched edge checks, then shortcutting.

Every edge is checked at configurations at most ``resolution`` rad apart (in the largest joint),
coarse to fine: first every ``coarse_stride``-th of them, in one checker call, then the others up
to the first coarse collision, ``batch`` at a time (an edge of at most ``coarse_stride`` of them
is checked in order). A blocked shortcut thus costs about a ``coarse_stride``-th of its
configurations, an extend step those before its first collision and the coarse ones, and the
answers are those of checking every configuration in order: an extend or connect step keeps the
collision-free prefix, a shortcut the free segments. On the CPU, where a call costs about its number
of configurations, the default is a coarse pass of every 8th (``CPU_COARSE_STRIDE``; measured by
``benchmarks/motion_checks.py``, docs/results.md). It doubles the calls, and on an accelerator, where a
call of 1 or 64 configurations costs about the same, the calls are what costs: there edges are checked
in order by default.
The checker is any ``(Q, 7) -> (Q,) bool`` (True = collision), e.g. the
latent ``CollisionChecker`` or the DEF-oriON baseline. Shortcutting: greedily from the start, the
farthest waypoint reachable in a straight collision-free line (all candidates in one call), then
random pairs, a batch per round. The start (where the robot is) and the goal (given by the task)
are valid configurations; when the checker nonetheless reports one in collision -- a model error
near contact -- the configurations within ``endpoint_escape`` (rad, L2) of it count as free, so the
plan can leave the start and reach the goal (``escaped`` says so), and farther ones are checked.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import jax
import numpy as np

from defcorn_agent.planning.errors import NoPathError, PlanningInputError
from defcorn_env import robot

Checker = Callable[[np.ndarray], np.ndarray]
CPU_COARSE_STRIDE = 8


@dataclass(frozen=True)
class MotionConfig:
    """Planner settings (radians, seconds)."""

    resolution: float = 0.02  # largest joint step between checked configurations
    batch: int = 64  # configurations per checker call along one edge (a multiple of the checker's chunk)
    coarse_stride: int | None = None  # edges checked at every coarse_stride-th configuration first (1: in
    # order); None: CPU_COARSE_STRIDE on the CPU, 1 on an accelerator (module docstring)
    extend_step: float = 0.6  # L2 length of an extend step towards a sample
    max_iters: int = 3000
    max_seconds: float = 60.0
    shortcut_rounds: int = 8
    shortcut_batch: int = 4
    endpoint_escape: float = 0.2  # 0: raise when the checker says start or goal collides
    seed: int = 0

    def __post_init__(self):
        if self.resolution <= 0 or self.batch < 1 or (self.coarse_stride is not None and self.coarse_stride < 1):
            raise PlanningInputError(f"need resolution > 0, batch >= 1 and coarse_stride >= 1, got {self}")


@dataclass(frozen=True)
class MotionPlan:
    """A collision-free (for the checker) path: waypoints (K, 7) from start to goal, and its cost."""

    path: np.ndarray
    iterations: int
    checked: int  # configurations sent to the checker, in the search and in shortcutting
    shortcut_checked: int
    search_seconds: float
    shortcut_seconds: float
    raw_waypoints: int  # before shortcutting
    escaped: tuple[bool, bool] = (False, False)  # the checker said start / goal collide

    @property
    def seconds(self) -> float:
        return self.search_seconds + self.shortcut_seconds

    def action(self) -> np.ndarray:
        """The waypoints after the start: what the envs' ``path`` action takes."""
        return self.path[1:] if len(self.path) > 1 else self.path


def interpolate(a: np.ndarray, b: np.ndarray, resolution: float) -> np.ndarray:
    """Configurations from a to b inclusive (n, 7), at most ``resolution`` apart in every joint."""
    n = max(1, int(np.ceil(np.abs(b - a).max() / resolution)))
    return a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)


def interpolate_path(path: np.ndarray, resolution: float) -> np.ndarray:
    """Configurations along the waypoints (K, 7) in order, at most ``resolution`` apart in every joint."""
    pieces = [interpolate(a, b, resolution)[:-1] for a, b in zip(path[:-1], path[1:])]
    return np.concatenate(pieces + [path[-1:]])


class _Counter:
    """The checker, counting configurations; those within ``radius`` of an endpoint in ``escape`` are free."""

    def __init__(self, checker: Checker):
        self.checker, self.checked = checker, 0
        self.escape: list[np.ndarray] = []
        self.radius = 0.0

    def __call__(self, qs: np.ndarray) -> np.ndarray:
        self.checked += len(qs)
        hit = np.asarray(self.checker(qs), bool)
        for q in self.escape:
            hit &= np.linalg.norm(qs - q, axis=1) > self.radius
        return hit


def _coarse(n: int, stride: int) -> np.ndarray:
    """Indices of the coarse pass over n configurations: every stride-th, the last one included; none when
    stride is 1 or the edge is no longer than a stride (it is checked in order)."""
    if stride <= 1 or n <= stride:
        return np.zeros(0, int)
    return np.unique(np.append(np.arange(stride - 1, n, stride), n - 1))


def free_prefix(check: Checker, a: np.ndarray, b: np.ndarray, resolution: float, batch: int,
                stride: int = 1) -> np.ndarray:
    """The last collision-free configuration of the straight segment a -> b (a itself is assumed free);
    equals b when the whole segment is free. Coarse to fine: every ``stride``-th configuration first,
    then the others before the first coarse hit, ``batch`` per call from a onwards."""
    qs = interpolate(a, b, resolution)[1:]
    coarse = _coarse(len(qs), stride)
    hit = check(qs[coarse]) if len(coarse) else np.zeros(0, bool)
    end = int(coarse[np.argmax(hit)]) if hit.any() else len(qs)  # the first configuration known to collide
    fine = np.setdiff1d(np.arange(end), coarse)
    for lo in range(0, len(fine), batch):
        part = fine[lo:lo + batch]
        hit = check(qs[part])
        if hit.any():
            end = int(part[np.argmax(hit)])
            break
    if end == len(qs):
        return b
    return qs[end - 1] if end else a


def segments_free(check: Checker, pairs: list[tuple[np.ndarray, np.ndarray]], resolution: float,
                  stride: int = 1) -> np.ndarray:
    """Whether each straight segment (a, b) is collision-free (len(pairs),): every ``stride``-th
    configuration of all of them in one call, then the others of the segments still free in another."""
    chunks = [interpolate(a, b, resolution)[1:] for a, b in pairs]
    coarse = [_coarse(len(c), stride) for c in chunks]
    fine = [np.setdiff1d(np.arange(len(c)), idx) for c, idx in zip(chunks, coarse)]
    free = np.ones(len(chunks), bool)
    for picks in (coarse, fine):
        todo = [i for i in range(len(chunks)) if free[i] and len(picks[i])]
        if not todo:
            continue
        hit = check(np.concatenate([chunks[i][picks[i]] for i in todo]))
        bounds = np.cumsum([0] + [len(picks[i]) for i in todo])
        for i, lo, hi in zip(todo, bounds[:-1], bounds[1:]):
            free[i] = not hit[lo:hi].any()
    return free


class _Tree:
    def __init__(self, root: np.ndarray):
        self.nodes, self.parent = [root], [-1]

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(np.asarray(self.nodes) - q, axis=1)))

    def add(self, q: np.ndarray, parent: int) -> int:
        self.nodes.append(q)
        self.parent.append(parent)
        return len(self.nodes) - 1

    def branch(self, i: int) -> list[np.ndarray]:
        """Nodes from node i back to the root."""
        out = []
        while i >= 0:
            out.append(self.nodes[i])
            i = self.parent[i]
        return out


def _steer(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    d = np.linalg.norm(b - a)
    return b if d <= step else a + (b - a) * (step / d)


def shortcut(check: Checker, path: np.ndarray, config: MotionConfig, rng: np.random.Generator) -> np.ndarray:
    """A shorter path with the same ends: greedy farthest-visible waypoints, then random shortcuts."""
    out, i = [path[0]], 0
    while i < len(path) - 1:
        far = np.arange(len(path) - 1, i + 1, -1)          # candidates, farthest first, shortcut_batch a call
        j = i + 1
        for part in np.array_split(far, max(1, -(-len(far) // config.shortcut_batch))):
            ok = segments_free(check, [(path[i], path[k]) for k in part], config.resolution,
                               config.coarse_stride) if len(part) else ()
            if np.any(ok):
                j = int(part[np.argmax(ok)])
                break
        i = j
        out.append(path[i])
    path = np.asarray(out)
    for _ in range(config.shortcut_rounds):
        if len(path) < 3:
            break
        # Random points on two different segments; a free line between them drops the waypoints between.
        seg = np.sort(rng.integers(0, len(path) - 1, (config.shortcut_batch, 2)), axis=1)
        seg = seg[seg[:, 0] < seg[:, 1]]
        if not len(seg):
            continue
        t = rng.random((len(seg), 2))
        qa = path[seg[:, 0]] + t[:, :1] * (path[seg[:, 0] + 1] - path[seg[:, 0]])
        qb = path[seg[:, 1]] + t[:, 1:] * (path[seg[:, 1] + 1] - path[seg[:, 1]])
        ok = segments_free(check, list(zip(qa, qb)), config.resolution, config.coarse_stride)
        if not ok.any():
            continue
        old = np.linalg.norm(np.diff(path, axis=0), axis=1)
        gain = [old[s0:s1 + 1].sum() - np.linalg.norm(b - a) for (s0, s1), a, b in zip(seg, qa, qb)]
        k = max(np.flatnonzero(ok), key=lambda i: gain[i])
        s0, s1 = seg[k]
        path = np.concatenate([path[:s0 + 1], qa[k][None], qb[k][None], path[s1 + 1:]])
    return path


def plan_motion(checker: Checker, start, goal, config: MotionConfig | None = None,
                joint_ranges: np.ndarray | None = None) -> MotionPlan:
    """A collision-free joint path start (7,) -> goal (7,) by RRT-Connect + shortcutting.

    Raises PlanningInputError for configurations outside the limits (or, with ``endpoint_escape`` 0,
    in collision), NoPathError when no path is found within ``max_iters`` / ``max_seconds``.
    """
    config = config or MotionConfig()
    if config.coarse_stride is None:
        config = replace(config, coarse_stride=CPU_COARSE_STRIDE if jax.default_backend() == "cpu" else 1)
    ranges = robot.arm_joint_ranges() if joint_ranges is None else np.asarray(joint_ranges)
    lo, hi = ranges[:, 0], ranges[:, 1]
    start, goal = (np.asarray(x, np.float64).reshape(-1) for x in (start, goal))
    for name, q in (("start", start), ("goal", goal)):
        if q.shape != (7,) or not np.all(np.isfinite(q)) or np.any(q < lo - 1e-6) or np.any(q > hi + 1e-6):
            raise PlanningInputError(f"{name} must be 7 finite joint angles within the limits, got {q}")
    check = _Counter(checker)
    clock = time.perf_counter()
    hit = check(np.stack([start, goal]))
    if hit.any() and config.endpoint_escape <= 0:
        raise PlanningInputError(f"{'start' if hit[0] else 'goal'} configuration is in collision for the checker")
    check.escape, check.radius = [q for q, h in zip((start, goal), hit) if h], config.endpoint_escape
    rng = np.random.default_rng(config.seed)
    done = lambda path, it: _finish(check, path, it, clock, config, rng, tuple(bool(h) for h in hit))  # noqa: E731
    if np.array_equal(free_prefix(check, start, goal, config.resolution, config.batch, config.coarse_stride), goal):
        return done(np.stack([start, goal]), 0)
    trees = (_Tree(start), _Tree(goal))
    for it in range(1, config.max_iters + 1):
        if time.perf_counter() - clock > config.max_seconds:
            break
        grow, other = trees if it % 2 else trees[::-1]
        sample = rng.uniform(lo, hi)
        near = grow.nearest(sample)
        q_new = free_prefix(check, grow.nodes[near], _steer(grow.nodes[near], sample, config.extend_step),
                            config.resolution, config.batch, config.coarse_stride)
        if np.allclose(q_new, grow.nodes[near]):
            continue
        new = grow.add(q_new, near)
        # Connect: the other tree's nearest node heads straight for q_new as far as it is free.
        near_other = other.nearest(q_new)
        reached = free_prefix(check, other.nodes[near_other], q_new, config.resolution, config.batch,
                              config.coarse_stride)
        if np.allclose(reached, other.nodes[near_other]):
            continue
        joined = other.add(reached, near_other)
        if np.array_equal(reached, q_new):
            a, b = grow.branch(new)[::-1], other.branch(joined)[1:]
            path = np.asarray(a + b) if grow is trees[0] else np.asarray(a + b)[::-1]
            return done(path, it)
    raise NoPathError(f"no path after {it} iterations, {time.perf_counter() - clock:.1f} s, "
                      f"{len(trees[0].nodes) + len(trees[1].nodes)} nodes")


def _finish(check, path, iterations, clock, config, rng, escaped) -> MotionPlan:
    searched, before = time.perf_counter(), check.checked
    smooth = shortcut(check, path, config, rng) if len(path) > 2 else path
    return MotionPlan(path=smooth, iterations=iterations, checked=check.checked,
                      shortcut_checked=check.checked - before, search_seconds=searched - clock,
                      shortcut_seconds=time.perf_counter() - searched, raw_waypoints=len(path), escaped=escaped)
