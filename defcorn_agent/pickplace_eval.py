"""``defcorn-eval pickplace``: language pick-and-place episodes of ``defcorn/PickPlace-v0`` with DefCornAgent.

Episode i is the scene of seed ``seed + i`` with the command template ``templates[i % T]``, or, where that
template fits no object of the scene, the next one of ``templates`` that does (none: the episode is listed
as skipped). The agent plans once from the reset's observation -- on DEF's estimate, or with ``oracle`` on
f_enc of the true objects -- and the env executes the whole plan: reach, close, lift (fetch / give) or carry,
open (place). A plan that fails is not executed and the episode fails.

An episode is therefore one reset and one step of :class:`EpisodeEnv`, whose action is the plan's list of
env actions. ``workers`` > 1 steps that many episodes at once in a ``gymnasium.vector.AsyncVectorEnv``
(processes started by "spawn"); 1 runs them in-process (``SyncVectorEnv``, the same loop). The agent
plans for each sub-env from its own observation, in this process.
"""
from __future__ import annotations

import argparse
import functools
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from defcorn_agent.errors import DefcornAgentError
import defcorn_env  # noqa: F401  (registers the envs; MUJOCO_GL before mujoco)
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from defcorn_agent.grip_trace import GripTrace, traced
from defcorn_env.errors import InfeasibleCommandError
from defcorn_env.tasks.commands import RELATIONS, TEMPLATES

if TYPE_CHECKING:
    from defcorn_agent.agent import AgentConfig, DefCornAgent, Plan

PAPER = {"episodes": 20, "successes": 15, "success": 0.75}
"""The paper's language pick-and-place trials (real robot)."""
SCENES = ("table", "shelf")


class PickPlaceEvalError(DefcornAgentError, ValueError):
    """Evaluation settings that cannot run (no episode, no worker, an unknown template or scene)."""


@dataclass(frozen=True)
class PickPlaceEvalConfig:
    """The episodes to run and how the agent perceives them (module docstring)."""

    episodes: int = 20
    seed: int = 0  # episode i: seed + i
    scene: str = "table"
    views: int = 3
    size: tuple[int, int] = (64, 112)  # camera images (H, W): the estimator's
    templates: tuple[str, ...] = TEMPLATES  # cycled over the episodes
    oracle: bool = False
    perception: str | None = None  # without oracle: PerceptionConfig.method (None: the agent's, the hull by default)
    estimator: Path | None = None  # DEF's weights (None: the agent's, the shipped ones by default)
    threshold: float | None = None  # the estimator's slot confidence to keep (None: its epsilon)
    minutes: float | None = None  # stop after the round of episodes in which this budget runs out
    workers: int = 1
    agent: AgentConfig | None = None  # None: AgentConfig()

    def __post_init__(self):
        if self.episodes < 1 or self.workers < 1:
            raise PickPlaceEvalError(f"episodes and workers must be >= 1, got {self.episodes}, {self.workers}")
        unknown = [t for t in self.templates if t not in TEMPLATES]
        if unknown or not self.templates:
            raise PickPlaceEvalError(f"templates must be a non-empty subset of {TEMPLATES}, got {self.templates}")
        if self.scene not in SCENES:
            raise PickPlaceEvalError(f"scene must be one of {SCENES}, got {self.scene!r}")

    def template_order(self, episode: int) -> tuple[str, ...]:
        """The templates episode ``episode`` tries, in order: its own first, then the rest of the cycle."""
        k = episode % len(self.templates)
        return self.templates[k:] + self.templates[:k]


# ---------------------------------------------------------------------------------------------- the env side
@dataclass(frozen=True)
class EpisodeStart:
    """What a reset tells the evaluation, apart from the observation: the command (None when no requested
    template fits the scene) and the ground truth the oracle encodes."""

    seed: int
    command: dict | None
    object_specs: list
    object_poses: np.ndarray


@dataclass(frozen=True)
class Outcome:
    """The executed plan: success, whether the fingers held the target after each action, and each action's
    :meth:`GripTrace.summary <defcorn_agent.grip_trace.GripTrace.summary>` (grip force, hand acceleration,
    slip in the hand)."""

    success: bool
    held: tuple[bool, ...]
    traces: tuple[dict, ...] = ()


class EpisodeEnv(gym.Wrapper):
    """A PickPlace-v0 episode as one reset and one step.

    ``reset(seed=s, options={"episodes": {s: templates}})`` starts the scene of seed s with the first of
    ``templates`` that fits it; a sub-env whose seed is not in ``episodes`` stays idle (its last observation
    again). ``step(actions)`` runs a whole plan (the env's actions in order) until the episode ends; ``info``
    holds an :class:`EpisodeStart` (``"episode"``) or :class:`Outcome` (``"outcome"``), None when idle.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.action_space = spaces.Sequence(env.action_space)  # paths of K <= max_waypoints, as the env takes them
        self._obs, self._active = None, False

    def reset(self, *, seed=None, options=None):
        templates = (options or {}).get("episodes", {}).get(seed)
        self._active = templates is not None
        if not self._active:
            return self._obs, {"episode": None}
        options, command = {}, None
        for template in templates:
            try:
                self._obs, info = self.env.reset(seed=seed, options={**options, "template": template})
                command = info["command"]
                break
            except InfeasibleCommandError:
                options = {"scene": self.env.unwrapped.scene}  # replay the sampled scene with the next template
        else:  # none fits: the env's own command, only to fill the batch
            self._obs, info = self.env.reset(seed=seed, options=options)
        return self._obs, {"episode": EpisodeStart(seed, command, info["object_specs"], info["object_poses"])}

    def step(self, actions):
        if not self._active:
            return self._obs, 0.0, False, False, {"outcome": None}
        self._active, success, held, traces = False, False, [], []
        env = self.env.unwrapped
        for action in actions:
            with traced(GripTrace(env.model, env.object_body(env.command.target_index))) as trace:
                self._obs, _, terminated, truncated, info = self.env.step(action)
            success = bool(info["success"])
            held.append(bool(info["held"]))
            traces.append(trace.summary())
            if terminated or truncated:
                break
        outcome = Outcome(success, tuple(held), tuple(traces))
        return self._obs, float(success), success, not success, {"outcome": outcome}


def make_episode_env(**kwargs) -> EpisodeEnv:
    """An :class:`EpisodeEnv` of ``gym.make("defcorn/PickPlace-v0", **kwargs)`` (picklable for the workers).
    Without gymnasium's passive checker: a reset that raises (a template that does not fit) breaks its state."""
    return EpisodeEnv(gym.make("defcorn/PickPlace-v0", disable_env_checker=True, **kwargs))


def vector_env(config: PickPlaceEvalConfig) -> gym.vector.VectorEnv:
    """``min(workers, episodes)`` EpisodeEnvs: AsyncVectorEnv for several (spawned: the parent holds JAX's
    threads; Text observations need ``shared_memory=False``), SyncVectorEnv for one. Autoreset is off: every
    round resets its envs itself (gymnasium 1.4 without shared memory would otherwise reset a finished env
    at the next step instead of stepping it)."""
    make = functools.partial(make_episode_env, scene_kind=config.scene, num_views=config.views,
                             height=config.size[0], width=config.size[1])
    count = min(config.workers, config.episodes)
    off = gym.vector.AutoresetMode.DISABLED
    if count == 1:
        return gym.vector.SyncVectorEnv([make], autoreset_mode=off)
    return gym.vector.AsyncVectorEnv([make] * count, shared_memory=False, context="spawn", autoreset_mode=off)


# ---------------------------------------------------------------------------------------------- evaluation
def execution_failure(held: tuple[bool, ...], place: bool) -> str:
    """Why an executed plan failed, from the target being held after each of its actions (reach, close,
    lift or carry, open)."""
    if len(held) < 2 or not held[1]:
        return "missed"  # the fingers closed without the target
    if len(held) < 3 or not held[2]:
        return "dropped"  # lost in the lift or the carry
    return "misplaced" if place else "not lifted"


def episode_row(start: EpisodeStart, plan: Plan, outcome: Outcome, execution_s: float) -> dict:
    """One episode's record: command, success, failure (planning stage and error, or execution), times."""
    command = start.command
    if not plan.ok:
        failure = f"{plan.failure.split(':')[0]}: {type(plan.error).__name__}"
    elif not outcome.success:
        failure = f"execution: {execution_failure(outcome.held, command['relation'] is not None)}"
    else:
        failure = None
    return {"seed": start.seed, "template": command["template"], "relation": command["relation"],
            "command": command["text"], "success": outcome.success, "failure": failure,
            "times_s": {k: round(v, 3) for k, v in plan.times.items()}, "plan_s": round(plan.total_seconds, 3),
            "execution_s": round(execution_s, 3) if plan.ok else None,
            "error": None if plan.ok else str(plan.error)[:400], **plan_evidence(start, plan),
            "held": list(outcome.held), "actions": list(outcome.traces)}


def plan_evidence(start: EpisodeStart, plan: Plan) -> dict:
    """What the plan chose, against the truth: the grounded target and goal slots (with oracle states, slot
    k is object k), the grasp's score and its contacts' midpoint offset (m) from the target's true centroid."""
    out = {"target_index": start.command["target_index"], "goal_index": start.command["goal_index"]}
    if plan.target_slots is not None:
        out["grounded_target"] = int(plan.target_slots[0])
    if plan.goal_slots is not None:
        out["grounded_goal"] = int(plan.goal_slots[0])
    if plan.grasp is not None:
        from defcorn_agent.planning.scene import true_objects

        centroid = true_objects(start.object_specs, start.object_poses).centroids[start.command["target_index"]]
        out["grasp"] = {"score": round(plan.grasp.score, 3),
                        "offset_m": round(float(np.linalg.norm(plan.grasp.contacts.mean(0) - centroid)), 4),
                        "height_above_centroid_m": round(float(plan.grasp.contacts.mean(0)[2] - centroid[2]), 4)}
    return out


def _rate(rows: list[dict]) -> dict:
    successes = sum(r["success"] for r in rows)
    return {"episodes": len(rows), "successes": successes, "success": successes / len(rows) if rows else float("nan")}


def _per(rows: list[dict], key: str, order: tuple[str, ...]) -> dict:
    """Success per value of ``key`` (None counted as "none"), in ``order``."""
    value = lambda r: r[key] or "none"  # noqa: E731
    return {k: _rate([r for r in rows if value(r) == k]) for k in order if any(value(r) == k for r in rows)}


def summarize(rows: list[dict]) -> dict:
    """Success overall, per template and per relation ("none": fetch / give), the median time of every plan
    stage, of the whole plan and of the execution, and failure counts."""
    from defcorn_agent.agent import STAGES

    times = {stage: [r["times_s"][stage] for r in rows if stage in r["times_s"]] for stage in STAGES}
    times |= {key.removesuffix("_s"): [r[key] for r in rows if r[key] is not None] for key in ("plan_s", "execution_s")}
    return {**_rate(rows), "per_template": _per(rows, "template", TEMPLATES),
            "per_relation": _per(rows, "relation", ("none",) + RELATIONS),
            "stage_median_s": {k: round(float(np.median(v)), 3) for k, v in times.items() if v},
            "failures": dict(Counter(r["failure"] for r in rows if r["failure"]).most_common())}


def paper_numbers() -> dict:
    """The paper's success (:data:`PAPER`) and its time per stage (one GPU), from the other benchmarks' constants."""
    from defcorn_agent.estimator.evaluate import PAPER as ESTIMATION
    from defcorn_agent.grounding.evaluate import PAPER as GROUNDING
    from defcorn_agent.planning.evaluate import PAPER as PLANNING

    return {**PAPER, "setting": "real robot", "stage_s": {
        "estimation": ESTIMATION["total_s"], "grounding": GROUNDING["ray_s"], "grasp": PLANNING["grasp"]["total_s"],
        "motion": PLANNING["motion"]["total_s"]}}


def make_agent(config: PickPlaceEvalConfig) -> DefCornAgent:
    """The agent of ``config`` (its ``perception``, ``estimator`` and ``threshold`` over ``config.agent``'s)."""
    from dataclasses import replace

    from defcorn_agent.agent import AgentConfig, DefCornAgent

    agent = (config.agent or AgentConfig()).with_estimator(config.estimator, config.threshold)
    if config.perception is not None:
        agent = replace(agent, perception=replace(agent.perception, method=config.perception))
    return DefCornAgent(agent)


def evaluate_pickplace(config: PickPlaceEvalConfig, agent: DefCornAgent | None = None,
                       progress: bool = True) -> dict:
    """Run the episodes of ``config`` (module docstring) in rounds of ``workers``; the numbers as a dict.

    ``agent``: used instead of :func:`make_agent` (``config.agent``, ``estimator`` and ``threshold`` then do
    nothing). Raises CommandError if the agent cannot read an env command (a bug, not an agent failure) and,
    without ``oracle``, EstimatorWeightsError when the estimator weights are missing. With ``workers`` > 1 a
    calling script needs the ``if __name__ == "__main__":`` guard (the workers are spawned).
    """
    import jax

    clock = time.perf_counter()
    agent = agent or make_agent(config)  # before any renderer: see defcorn_agent.agent's docstring
    if not config.oracle:
        agent.perception  # noqa: B018  (load now: missing weights fail before any episode)
    envs = vector_env(config)
    try:
        rows, skipped = _rounds(envs, agent, config, clock, progress)
    finally:
        envs.close()
    device = jax.devices()[0]
    return {"task": "pickplace", "perception": "oracle" if config.oracle else agent.perception.label,
            "scene": config.scene, "views": config.views, "image_size": list(config.size),
            "templates": list(config.templates), **summarize(rows),
            "seeds": sorted([r["seed"] for r in rows] + [s["seed"] for s in skipped]), "skipped": skipped,
            "workers": envs.num_envs, "wall_s": round(time.perf_counter() - clock, 2),
            "device": f"{device.platform}:{device.device_kind}", "paper": paper_numbers(), "rows": rows}


def _rounds(envs: gym.vector.VectorEnv, agent: DefCornAgent, config: PickPlaceEvalConfig, clock: float,
            progress: bool) -> tuple[list[dict], list[dict]]:
    """The episodes, ``envs.num_envs`` at a time: reset, plan each, execute all; (rows, skipped episodes)."""
    from tqdm import tqdm

    from defcorn_agent.perception import oracle_hypotheses

    deadline = clock + (np.inf if config.minutes is None else 60.0 * config.minutes)
    rows, skipped, k = [], [], envs.num_envs
    with tqdm(total=config.episodes, desc="pickplace", unit="episode", disable=not progress) as bar:
        for first in range(0, config.episodes, k):
            if first and time.perf_counter() > deadline:
                break
            episodes = range(first, min(first + k, config.episodes))
            seeds = [config.seed + i for i in episodes]
            obs, info = envs.reset(seed=seeds + [None] * (k - len(seeds)),
                                   options={"episodes": {config.seed + i: config.template_order(i) for i in episodes}})
            starts, plans = info["episode"][:len(seeds)], []
            for j, start in enumerate(starts):
                if start.command is None:
                    skipped.append({"seed": start.seed, "reason": f"none of {list(config.templates)} fits the scene"})
                    plans.append(None)
                    continue
                hypotheses = (oracle_hypotheses(agent.params, agent.oricorn_config, start.object_specs,
                                                start.object_poses) if config.oracle else None)
                plans.append(agent.plan({key: value[j] for key, value in obs.items()}, hypotheses))
            actions = [plan.actions if plan is not None and plan.ok else [] for plan in plans]
            begin = time.perf_counter()
            _, _, _, _, info = envs.step(actions + [[]] * (k - len(actions)))
            execution_s = time.perf_counter() - begin
            rows += [episode_row(start, plan, outcome, execution_s)
                     for start, plan, outcome in zip(starts, plans, info["outcome"]) if plan is not None]
            bar.update(len(seeds))
            bar.set_postfix(success=f"{sum(r['success'] for r in rows)}/{len(rows)}")
    return rows, skipped


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``defcorn-eval pickplace``."""
    d = PickPlaceEvalConfig()
    parser.add_argument("--episodes", type=int, default=d.episodes)
    parser.add_argument("--seed", type=int, default=d.seed, help="first episode's seed (episode i: seed + i)")
    parser.add_argument("--scene", choices=SCENES, default=d.scene)
    parser.add_argument("--views", type=int, default=d.views, help="fixed cameras, 2-5")
    parser.add_argument("--size", type=int, nargs=2, default=d.size, metavar=("H", "W"), help="camera image size")
    parser.add_argument("--templates", nargs="+", choices=TEMPLATES, default=list(d.templates), metavar="TEMPLATE",
                        help=f"command templates, cycled over the episodes (default all: {' '.join(TEMPLATES)})")
    parser.add_argument("--oracle", action="store_true", help="plan on ground-truth object states, not estimated ones")
    parser.add_argument("--perception", choices=("hull", "def", "hull+def"), default=None,
                        help="how objects are estimated from the images (default: the agent's, hull)")
    parser.add_argument("--estimator", type=Path, default=None, help="DEF weights (default assets/estimator)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="slot confidence the estimator must exceed (default: its epsilon)")
    parser.add_argument("--minutes", type=float, default=None, help="stop after the round in which this runs out")
    parser.add_argument("--workers", type=int, default=d.workers, help="episodes stepped at once (AsyncVectorEnv)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def run(args: argparse.Namespace) -> dict:
    """``defcorn-eval pickplace``: the numbers as a dict."""
    config = PickPlaceEvalConfig(episodes=args.episodes, seed=args.seed, scene=args.scene, views=args.views,
                                 size=tuple(args.size), templates=tuple(args.templates), oracle=args.oracle,
                                 perception=args.perception, estimator=args.estimator, threshold=args.threshold, minutes=args.minutes,
                                 workers=args.workers)
    return evaluate_pickplace(config, progress=not args.no_progress)
