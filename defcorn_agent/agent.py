"""DefCornAgent: a ``defcorn/PickPlace-v0`` observation -> the env's actions (the paper's pipeline).

``plan(obs)`` runs every stage and returns a :class:`Plan` with its diagnostics:

1. **command**: parsed into target / goal phrases and a relation; phrases must use words the
   grounding model knows (``CommandError`` / ``UnknownPhraseError`` otherwise, raised at once).
2. **estimation**: H hypotheses of N oriCORN slots from the views and the furniture boxes, the robot's own
   links (from the joints and the base) excluded
   (``perception``: by default the visual hull of the segmentation net's masks, seeded and refined;
   DEF's diffusion with ``PerceptionConfig(method="def")``), or given ones (``plan(obs, hypotheses=...)``,
   e.g. the oracle's).
3. **grounding**: dense CLIP features pooled over the pixels f_ray gives each slot of the best
   hypothesis; target (and goal) by cosine with the phrases; in the other hypotheses the slot nearest
   to the chosen one's centroid.
4. **grasp**: an antipodal grasp of the target (``planning.grasp``) with its pre-grasp, grasp and
   lift configurations.
5. **placement** (place commands): collision-free poses of the target in the relation to the goal
   (``planning.place``), tried in order until IK reaches the pre-place, place and retreat of the
   hand holding the object rigidly and the straight descent is free.
6. **motion**: RRT-Connect from the current joints to the pre-grasp among every object and the
   furniture; with the target attached to the hand, from the lift to the pre-place.

Actions: (1) reach path + descent to the grasp, gripper open; (2) close there; (3) fetch / give: lift;
place: lift + carry + descent to the place pose, still closed; (4) place: open there. The gripper acts
on an arm at rest (the env lets a path settle for only 0.2 s). ``act(obs)`` returns the next action of
the current plan and plans when there is none: a new command, all actions given, or the arm not where
the last action left it.
Only the observation is used: images, cameras, command, joints, robot base and furniture boxes.
"""
from __future__ import annotations

import time
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import jax
import numpy as np

from defcorn_agent.grounding.clip import load_clip
from defcorn_agent.grounding.commands import VOCABULARY, CommandError, ParsedCommand, check_vocabulary, parse_command
from defcorn_agent.grounding.ground import GroundedCommand, GroundingConfig, GroundingError, ground_command
from defcorn_agent.perception import Hypotheses, NothingSeenError, Perception, PerceptionConfig
from defcorn_agent.planning.collision import MOVING_LINKS, CollisionChecker
from defcorn_agent.planning.errors import NoPlacementError, PlanningError
from defcorn_agent.planning.grasp import Grasp, GraspConfig, plan_grasp
from defcorn_agent.planning.ik import PandaIK, place_configurations
from defcorn_agent.planning.latent_robot import build_latent_robot, in_hand_frame, robot_capsules, with_attached
from defcorn_agent.planning.motion import MotionConfig, MotionPlan, interpolate_path, plan_motion
from defcorn_agent.planning.orion import OrionChecker
from defcorn_agent.planning.place import PlaceConfig, PlacementCandidate, plan_placements, reach_order
from defcorn_agent.planning.scene import scene_obstacles, support_height
from defcorn_env import conventions as C
from defcorn_env.tasks.pick_place import FORWARD

STAGES = ("estimation", "grounding", "grasp", "placement", "motion")
ON_FAILURE = ("hold", "raise")
CHECKERS = ("latent", "orion")


@dataclass(frozen=True)
class AgentConfig:
    """Everything the agent is made of. ``None`` weights mean the shipped ``assets/oricorn``,
    ``assets/clip``, ``assets/segmentation`` and ``assets/estimator``. The defaults fit a 2-core CPU (about
    a minute per episode); :meth:`paper` gives the paper's estimation and sample counts (a GPU)."""

    oricorn_weights: Path | None = None
    clip: str | Path | None = None  # anything ``load_clip`` takes
    estimator_weights: Path | None = None  # DEF (perception methods "def", "hull+def")
    segmenter_weights: Path | None = None  # the foreground masks of the hull methods
    perception: PerceptionConfig = PerceptionConfig()
    grounding: GroundingConfig = GroundingConfig()
    grasp: GraspConfig = GraspConfig(num_samples=4096, keep=128, lift=0.15)
    place: PlaceConfig = PlaceConfig()
    motion: MotionConfig = MotionConfig(max_iters=300, max_seconds=15.0, shortcut_rounds=4)
    checker: str = "latent"  # the arm's collision checker: "latent" (f_col / f_plane) or "orion" (DEF-oriON, f_occ)
    collision_threshold: float = -1.0  # f_col / f_plane logit above which the arm collides (planning.evaluate)
    check_chunks: tuple[int, ...] = (32,)  # batch sizes the collision checker is compiled for (one: one compile)
    approach: float = 0.10  # pre-place height above the place pose (m)
    place_tries: int = 8  # placements tried for IK and a free descent
    ik_restarts: int = 2  # per IK stage of a placement
    max_waypoints: int = 64  # the env's limit per action
    vocabulary: tuple[str, ...] | None = VOCABULARY  # None: any words (an open-vocabulary CLIP)
    on_failure: str = "hold"  # act() when planning fails: "hold" (stay, gripper open, warn) or "raise"

    def __post_init__(self):
        if self.on_failure not in ON_FAILURE:
            raise ValueError(f"on_failure must be one of {ON_FAILURE}, got {self.on_failure!r}")
        if self.checker not in CHECKERS:
            raise ValueError(f"checker must be one of {CHECKERS}, got {self.checker!r}")

    @classmethod
    def paper(cls, **overrides) -> "AgentConfig":
        """The paper's settings: DEF with B = 32 sample sets, top H = 2 after 100 refinement steps, 37,500 grasps."""
        return cls(perception=PerceptionConfig.paper(), grasp=GraspConfig(lift=0.15),
                   motion=MotionConfig(), **overrides)

    def with_estimator(self, weights: Path | None = None, threshold: float | None = None) -> "AgentConfig":
        """This config with other estimator ``weights`` and slot confidence ``threshold`` (None: keep its own)."""
        perception = self.perception if threshold is None else replace(self.perception, threshold=threshold)
        return replace(self, estimator_weights=weights or self.estimator_weights, perception=perception)


@dataclass
class Plan:
    """One plan and how it was made. ``actions`` are the env's, in order; ``failure`` names the stage that
    failed (``error`` holds the exception) or is None; ``times`` are wall seconds per stage (STAGES)."""

    command: ParsedCommand
    hypotheses: Hypotheses | None = None
    grounding: GroundedCommand | None = None
    target_slots: np.ndarray | None = None  # (H,)
    goal_slots: np.ndarray | None = None  # (H,), place commands
    grasp: Grasp | None = None
    placement: PlacementCandidate | None = None
    place_configurations: dict | None = None  # preplace, place, retreat (7,)
    reach: MotionPlan | None = None
    carry: MotionPlan | None = None
    actions: list[dict] = field(default_factory=list)
    times: dict[str, float] = field(default_factory=dict)
    failure: str | None = None
    error: Exception | None = None

    @property
    def ok(self) -> bool:
        return self.failure is None

    @property
    def total_seconds(self) -> float:
        return float(sum(self.times.values()))

    def summary(self) -> dict:
        """JSON-able diagnostics (no arrays larger than a pose)."""
        hyp, g = self.hypotheses, self.grounding
        out = {"command": self.command.text, "target_phrase": self.command.target, "goal_phrase": self.command.goal,
               "relation": self.command.relation, "ok": self.ok, "failure": self.failure,
               "times_s": {k: round(v, 3) for k, v in self.times.items()}, "total_s": round(self.total_seconds, 3)}
        if hyp is not None:
            out["perception"] = {"source": hyp.source, "hypotheses": hyp.count,
                                 "objects_per_hypothesis": hyp.mask.sum(1).tolist(),
                                 "hypothesis_scores": np.round(hyp.scores, 4).tolist()}
        if g is not None:
            slots = np.flatnonzero(hyp.mask[0])
            out["grounding"] = {"target_slot": g.target, "goal_slot": g.goal, "slots": slots.tolist(),
                                "scores": [[_finite(g.scores[t, k]) for k in slots] for t in range(len(g.scores))]}
        if self.target_slots is not None:
            out["target_slots"] = self.target_slots.tolist()
        if self.grasp is not None:
            out["grasp"] = {"pose": np.round(self.grasp.pose, 4).tolist(), "score": round(self.grasp.score, 4),
                            "contacts": np.round(self.grasp.contacts, 4).tolist(),
                            "candidates": self.grasp.candidates, "collision_free": self.grasp.collision_free}
        if self.placement is not None:
            out["placement"] = {"motion": np.round(self.placement.motion, 4).tolist(),
                                "margin": round(self.placement.margin, 3)}
        for name in ("reach", "carry"):
            plan = getattr(self, name)
            if plan is not None:
                out[name] = {"waypoints": len(plan.path), "iterations": plan.iterations, "checked": plan.checked,
                             "seconds": round(plan.seconds, 3), "escaped": list(plan.escaped)}
        out["actions"] = [{"waypoints": len(a["path"]), "gripper": int(a["gripper"])} for a in self.actions]
        return out


def _finite(x) -> float | None:
    return round(float(x), 4) if np.isfinite(x) else None


def hold_action(obs: dict) -> dict:
    """Stay where the arm is, gripper open."""
    return {"path": np.asarray(obs[C.OBS_QPOS][:7], np.float32)[None], "gripper": 0}


class DefCornAgent:
    """The DEF-oriCORN agent for ``defcorn/PickPlace-v0`` (module docstring)."""

    def __init__(self, config: AgentConfig | None = None):
        from defcorn_agent.oricorn.weights import load_weights

        self.config = config or AgentConfig()
        self.params, self.oricorn_config, self.oricorn_meta = load_weights(self.config.oricorn_weights)
        self.clip = load_clip(self.config.clip)
        self.latent = build_latent_robot(self.params, self.oricorn_config)
        self._perception: Perception | None = None
        self._iks: dict[tuple, PandaIK] = {}
        self.last_plan: Plan | None = None
        self._pending: list[dict] = []
        self._expected: tuple[str, np.ndarray] | None = None

    @property
    def perception(self) -> Perception:
        """The object estimator, loaded at first use (SegmentationWeightsError / EstimatorWeightsError if its
        weights are missing)."""
        if self._perception is None:
            cfg = self.config
            self._perception = Perception(self.params, self.oricorn_config, cfg.perception, cfg.estimator_weights,
                                          cfg.segmenter_weights, self.oricorn_meta["encoder_sha256"])
        return self._perception

    def reset(self) -> None:
        """Forget the current plan (call at the start of an episode)."""
        self._pending, self._expected = [], None

    # ------------------------------------------------------------------ acting
    def act(self, obs: dict, hypotheses: Hypotheses | None = None) -> dict:
        """The env action for ``obs``: the next one of the current plan, or the first of a new plan."""
        if not self._continues(obs):
            plan = self.last_plan = self.plan(obs, hypotheses)
            if not plan.ok:
                self.reset()
                if self.config.on_failure == "raise":
                    raise plan.error
                warnings.warn(f"DefCornAgent: planning failed ({plan.failure}); holding still", stacklevel=2)
                return hold_action(obs)
            self._pending = list(plan.actions)
        action = self._pending.pop(0)
        self._expected = (obs[C.OBS_COMMAND], action["path"][-1])
        return action

    def _continues(self, obs: dict) -> bool:
        """Whether the pending actions still apply: same command, arm where the last action left it."""
        if not self._pending or self._expected is None:
            return False
        command, q = self._expected
        return obs[C.OBS_COMMAND] == command and np.abs(np.asarray(obs[C.OBS_QPOS][:7]) - q).max() < 0.1

    # ------------------------------------------------------------------ planning
    def parse(self, text: str) -> ParsedCommand:
        """The parsed command; CommandError (UnknownPhraseError for words outside ``vocabulary``)."""
        parsed = parse_command(text)
        return parsed if self.config.vocabulary is None else check_vocabulary(parsed, self.config.vocabulary)

    def plan(self, obs: dict, hypotheses: Hypotheses | None = None, progress=None, until: str | None = None) -> Plan:
        """The whole plan for ``obs`` (module docstring), or its stages up to ``until`` (one of STAGES).

        Raises CommandError for a command it cannot read; a stage that fails is recorded in ``Plan.failure``.
        ``progress(stage)`` is called as each stage starts.
        """
        if until is not None and until not in STAGES:
            raise ValueError(f"until must be one of {STAGES}, got {until!r}")
        plan = Plan(self.parse(obs[C.OBS_COMMAND]))
        stage = "estimation"
        notify = progress or (lambda s: None)
        try:
            notify(stage)
            start = time.perf_counter()
            if hypotheses is None:
                robot = robot_capsules(obs[C.OBS_ROBOT_BASE], obs[C.OBS_QPOS])
                hypotheses = self.perception(obs[C.OBS_IMAGES], obs[C.OBS_INTRINSICS], obs[C.OBS_EXTRINSICS],
                                             obs[C.OBS_BOXES], exclude=robot)
            plan.hypotheses = hypotheses
            plan.times[stage] = hypotheses.seconds
            for stage in STAGES[1:STAGES.index(until or STAGES[-1]) + 1]:
                if stage == "placement" and plan.command.relation is None:
                    continue
                notify(stage)
                start = time.perf_counter()
                getattr(self, f"_{stage}")(plan, obs)
                plan.times[stage] = time.perf_counter() - start
        except (PlanningError, GroundingError, NothingSeenError) as exc:
            plan.times[stage] = time.perf_counter() - start
            plan.failure, plan.error = f"{stage}: {exc}", exc
        return plan

    def _ik(self, base) -> PandaIK:
        key = tuple(np.round(np.asarray(base, np.float64), 6))
        if key not in self._iks:
            self._iks[key] = PandaIK(key)
        return self._iks[key]

    def _scene(self, plan: Plan, obs: dict):
        """The robot at its base, its IK and the obstacles of every hypothesis."""
        base = np.asarray(obs[C.OBS_ROBOT_BASE], np.float32)
        hyp = plan.hypotheses
        return self.latent.at(base), self._ik(base), scene_obstacles(hyp.states, hyp.radius, hyp.mask,
                                                                     obs[C.OBS_BOXES])

    def _checker(self, latent, obstacles) -> CollisionChecker | OrionChecker:
        if self.config.checker == "orion":
            return OrionChecker(self.params, self.oricorn_config, latent, obstacles, chunks=self.config.check_chunks,
                                link_mask=MOVING_LINKS + (True,) * (len(latent.body) - len(MOVING_LINKS)))
        return CollisionChecker(self.params, self.oricorn_config, latent, obstacles, self.config.collision_threshold,
                                self.config.check_chunks)

    def _grounding(self, plan: Plan, obs: dict) -> None:
        hyp = plan.hypotheses
        first = jax.tree.map(lambda x: x[0], hyp.states)
        plan.grounding = ground_command(plan.command, self.clip, obs[C.OBS_IMAGES], obs[C.OBS_INTRINSICS],
                                        obs[C.OBS_EXTRINSICS], self.params, first, hyp.mask[0],
                                        config=self.oricorn_config, options=self.config.grounding)
        plan.target_slots = matching_slots(hyp, plan.grounding.target)
        if plan.grounding.goal is not None:
            plan.goal_slots = matching_slots(hyp, plan.grounding.goal, exclude=plan.target_slots)

    def _grasp(self, plan: Plan, obs: dict) -> None:
        latent, ik, obstacles = self._scene(plan, obs)
        hyp, slots = plan.hypotheses, plan.target_slots
        radius = float(hyp.radius[np.arange(hyp.count), slots].max())
        approach = self._checker(with_attached(latent), obstacles.without(slots))
        plan.grasp = plan_grasp(self.params, self.oricorn_config, latent, obstacles, slots, radius, ik,
                                np.asarray(obs[C.OBS_QPOS][:7], np.float64), self.config.grasp, approach)

    def _placement(self, plan: Plan, obs: dict) -> None:
        latent, ik, obstacles = self._scene(plan, obs)
        hyp, cfg = plan.hypotheses, self.config
        pick = lambda slots: jax.tree.map(lambda x: x[np.arange(hyp.count), slots], hyp.states)  # noqa: E731
        held, goal = pick(plan.target_slots), pick(plan.goal_slots)
        radius = lambda slots: float(hyp.radius[np.arange(hyp.count), slots].max())  # noqa: E731
        others = obstacles.without(plan.target_slots)
        candidates = plan_placements(self.params, self.oricorn_config, held, radius(plan.target_slots), goal,
                                     radius(plan.goal_slots), plan.command.relation,
                                     support_height(obs[C.OBS_BOXES], np.asarray(goal.c[0])), others, FORWARD,
                                     cfg.place, goal_slots=plan.goal_slots)
        carrying = self._carry_checker(plan, latent, others)
        onto = plan.command.relation in ("up", "inside")
        if onto:  # f_col of the held object against the goal is uninformative there (planning.place): the arm
            # is checked against everything, the held object against everything but the goal
            carrying = self._carry_checker(plan, latent, others.without(plan.goal_slots))
            arm = self._checker(with_attached(latent), others)
        failures: Counter[str] = Counter()
        for candidate in reach_order(candidates)[:cfg.place_tries]:
            try:
                stages = place_configurations(ik, candidate.hand_pose(plan.grasp.pose), plan.grasp.configurations["lift"],
                                              cfg.approach, cfg.ik_restarts)
            except PlanningError as exc:
                failures[f"IK {str(exc).split(':')[0]}"] += 1
                continue
            # The place pose itself is certified by plan_placements; the descent to it must be free.
            descent = interpolate_path(np.concatenate([stages["preplace"][None], stages["descent"]]),
                                       cfg.grasp.resolution)[:-1]
            if carrying(descent).any():
                failures["descent: held object or hand collides"] += 1
                continue
            if onto and arm(descent).any():
                failures["descent: arm collides"] += 1
                continue
            plan.placement, plan.place_configurations = candidate, stages
            return
        raise NoPlacementError(f"none of the {min(len(candidates), cfg.place_tries)} best of {len(candidates)} "
                               f"placements is reachable with a free descent ({dict(failures)})")

    def _carry_checker(self, plan: Plan, latent, others) -> CollisionChecker:
        """The arm with the target (hypothesis 0's state) held at the grasp, against everything else."""
        hyp = plan.hypotheses
        held = in_hand_frame(hyp.slot(0, int(plan.target_slots[0])), plan.grasp.pose)
        radius = float(hyp.radius[0, plan.target_slots[0]])
        return self._checker(with_attached(latent, held, radius), others)

    def _motion(self, plan: Plan, obs: dict) -> None:
        latent, _, obstacles = self._scene(plan, obs)
        cfg, stages = self.config, plan.grasp.configurations
        q0 = np.asarray(obs[C.OBS_QPOS][:7], np.float64)
        plan.reach = plan_motion(self._checker(with_attached(latent), obstacles), q0, stages["pregrasp"], cfg.motion)
        # The gripper closes (and opens) in an action of its own, on an arm at rest: the env gives a path only
        # 0.2 s to settle, and fingers closing on a still moving hand push the object aside.
        actions = [{"path": np.concatenate([plan.reach.action(), stages["approach"]]), "gripper": 0},
                   {"path": stages["grasp"][None], "gripper": 1}]
        if plan.command.relation is None:
            actions.append({"path": stages["lift_path"], "gripper": 1})
        else:
            place = plan.place_configurations
            carrying = self._carry_checker(plan, latent, obstacles.without(plan.target_slots))
            plan.carry = plan_motion(carrying, stages["lift"], place["preplace"], cfg.motion)
            actions.append({"path": np.concatenate([stages["lift_path"], plan.carry.action(), place["descent"]]),
                            "gripper": 1})
            actions.append({"path": place["place"][None], "gripper": 0})
        for action in actions:
            if len(action["path"]) > cfg.max_waypoints:
                raise PlanningError(f"a path of {len(action['path'])} waypoints exceeds the env's {cfg.max_waypoints}")
            action["path"] = action["path"].astype(np.float32)
        plan.actions = actions


def matching_slots(hyp: Hypotheses, slot: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """(H,) the chosen ``slot`` of hypothesis 0 and, in each other hypothesis, its kept slot nearest to that
    slot's centroid (other than ``exclude[h]``)."""
    c = np.asarray(hyp.states.c)                                                   # (H, N, 3)
    dist = np.linalg.norm(c - c[0, slot], axis=-1)
    dist = np.where(hyp.mask, dist, np.inf)
    if exclude is not None:
        dist[np.arange(hyp.count), exclude] = np.inf
    out = np.argmin(dist, axis=1)
    out[0] = slot
    return out


__all__ = ["AgentConfig", "CommandError", "DefCornAgent", "Plan", "STAGES", "VOCABULARY", "hold_action",
           "matching_slots"]
