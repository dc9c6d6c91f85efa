"""The planning benchmarks: ``defcorn-eval motion`` (MotionPlan-v0) and ``defcorn-eval grasp`` (Grasp-v0).

Per scene the planner sees oriCORN states from oracle perception (f_enc of the true surface clouds,
H = 1) and, with ``--perception``, states estimated from the observation's images (``perception``:
the agent's settings, the visual hull by default); static boxes come from the observation. Motion: RRT-Connect + shortcutting with the
latent checker, scored by the env on the true geometry at 200 nodes (success, nodes in collision,
max penetration); the DEF-oriON checker (f_occ surface points) plans on the first
``--orion-scenes`` scenes with oracle states, for the time comparison. Grasp: the antipodal grasp
planner, a motion plan to the pre-grasp, then the env executes approach + close and the 50 cm lift.
Collisions count above a logit of ``threshold`` (default -1: with the shipped, undertrained weights
this margin raised oracle motion success from 0.6 to 0.7 on 10 scenes, 0.9 with the endpoint escape).
Times are wall-clock per stage on the default device, the first scene (compilation) left out.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import CollisionChecker
from defcorn_agent.planning.errors import NoGraspError, PlanningError
from defcorn_agent.planning.grasp import GraspConfig, plan_grasp
from defcorn_agent.planning.ik import PandaIK
from defcorn_agent.planning.latent_robot import build_latent_robot, robot_capsules
from defcorn_agent.planning.motion import MotionConfig, plan_motion
from defcorn_agent.planning.orion import OrionChecker
from defcorn_agent.planning.scene import oracle_states, scene_obstacles, true_objects
from defcorn_env.conventions import OBS_QPOS, OBS_ROBOT_BASE
from defcorn_env.tasks.grasp import OBS_TARGET_POSITION
from defcorn_env.tasks.motion import OBS_BOXES, OBS_GOAL_QPOS

PAPER = {"motion": {"success": 0.900, "total_s": 2.6, "orion_success": 0.735, "orion_total_s": 154.0},
         "grasp": {"success": 0.892, "total_s": 0.604}}
TARGETS = {"motion": {"success": 0.95, "total_s_gpu": 0.5}, "grasp": {"success": 0.90, "total_s_gpu": 0.2}}


@dataclass(frozen=True)
class SceneStates:
    """What a planner knows of the objects: states (H, K), radii (H, K), mask (H, K), and the time it took."""

    states: ObjectState
    radius: np.ndarray
    mask: np.ndarray
    seconds: float


StatesFn = Callable[[dict, dict], SceneStates]  # (observation, info) -> SceneStates


def oracle_fn(params, config: OricornConfig) -> StatesFn:
    """Oracle perception: f_enc of the true surface clouds (H = 1), radii from the meshes."""
    def states_fn(obs: dict, info: dict) -> SceneStates:
        start = time.perf_counter()
        objects = true_objects(info["object_specs"], info["object_poses"])
        states = jax.block_until_ready(oracle_states(params, config, objects))
        return SceneStates(jax.tree.map(lambda x: x[None], states), objects.radius[None],
                           np.ones((1, len(objects.radius)), bool), time.perf_counter() - start)
    return states_fn


def perception_fn(perception) -> StatesFn:
    """Estimated states from the observation alone (images, cameras, furniture boxes; the robot's links, from
    its joints and base, excluded) by a ``perception.Perception`` (the hull by default, DEF with its method
    "def"). A scene in which it sees nothing gives no object."""
    from defcorn_agent.perception import NothingSeenError, placeholder_states

    calls = [0]

    def states_fn(obs: dict, info: dict) -> SceneStates:
        calls[0] += 1
        start = time.perf_counter()
        try:
            robot = robot_capsules(obs[OBS_ROBOT_BASE], obs[OBS_QPOS])
            hyp = perception(obs["images"], obs["intrinsics"], obs["extrinsics"], obs[OBS_BOXES],
                             key=jax.random.PRNGKey(perception.config.seed + calls[0]), exclude=robot)
        except NothingSeenError:  # one masked placeholder slot
            return SceneStates(placeholder_states(perception.oricorn_config), np.zeros((1, 1), np.float32),
                               np.zeros((1, 1), bool), time.perf_counter() - start)
        return SceneStates(hyp.states, hyp.radius, hyp.mask, hyp.seconds)

    return states_fn


def _obstacles(scene: SceneStates, boxes: np.ndarray, solid_margin: float = 0.0):
    return scene_obstacles(scene.states, scene.radius, scene.mask, boxes, solid_margin)


def _summary(rows: list[dict], keys: tuple[str, ...]) -> dict:
    """Success rate and means over scenes; time means leave out the first scene (compilation). ``outcomes``: each
    scene's seed -> "success" or its failure (for paired comparisons of two runs); grasp rows also give
    ``categories``: seed -> the target's category."""
    timed = rows[1:] or rows
    out = {"scenes": len(rows), "success": float(np.mean([r["success"] for r in rows])) if rows else float("nan")}
    for key in keys:
        vals = [r[key] for r in (timed if key.endswith("_s") else rows) if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    failures: dict[str, int] = {}
    for r in rows:
        if r.get("failure"):
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    out["failures"] = failures
    out["outcomes"] = {str(r["seed"]): r.get("failure") or "success" for r in rows if "seed" in r}
    categories = sorted({r["category"] for r in rows if "category" in r})
    if categories:  # grasp: successes / scenes by the target's category, and each scene's target category
        out["by_category"] = {c: [sum(r["success"] for r in rows if r.get("category") == c),
                                  sum(r.get("category") == c for r in rows)] for c in categories}
        out["categories"] = {str(r["seed"]): r["category"] for r in rows if "seed" in r and "category" in r}
    return out


def _motion_row(env, checker, scene: SceneStates, motion: MotionConfig, obs: dict) -> dict:
    row = {"perception_s": scene.seconds}
    try:
        plan = plan_motion(checker, obs["qpos"][:7], obs[OBS_GOAL_QPOS], motion)
    except PlanningError as exc:
        return {**row, "success": False, "failure": type(exc).__name__, "plan_s": None}
    report = env.check_path(plan.action())
    return {**row, "success": report.success, "failure": None if report.success else "collision or goal",
            "nodes_in_collision": report.nodes_in_collision, "max_penetration_m": report.max_penetration,
            "search_s": plan.search_seconds, "shortcut_s": plan.shortcut_seconds, "plan_s": plan.seconds,
            "total_s": scene.seconds + plan.seconds, "checked": plan.checked, "waypoints": len(plan.path),
            "escaped": float(any(plan.escaped))}


SOLID_MARGIN = 0.003
"""MotionPlan-v0's boxes grow by 3 mm (m) for the planner: f_plane lets links reach 0.5-2 mm into the boards
at logits the planner takes for free (measured in benchmarks/results/cpu_2026-12-18)."""
MOTION_KEYS = ("nodes_in_collision", "max_penetration_m", "escaped", "perception_s", "search_s", "shortcut_s", "plan_s",
               "total_s", "checked", "waypoints", "setup_s")


def evaluate_motion(params, config: OricornConfig, scenes: int = 200, seed: int = 0, estimate: StatesFn | None = None,
                    motion: MotionConfig = MotionConfig(), threshold: float = -1.0, orion_scenes: int = 5,
                    image_size: tuple[int, int] = (64, 112), progress: bool = True, minutes: float | None = None,
                    solid_margin: float = SOLID_MARGIN) -> dict:
    """MotionPlan-v0 over ``scenes`` seeds: oracle, estimated (with ``estimate``) and DEF-oriON rows.

    ``minutes``: stop after the scene in which this much wall time runs out (the rows so far count).
    ``solid_margin``: the shelf's boxes grow by this much (m) for the planner (``scene_obstacles``; see
    SOLID_MARGIN).
    """
    from tqdm import tqdm

    env = gym.make("defcorn/MotionPlan-v0", height=image_size[0], width=image_size[1]).unwrapped
    latent = build_latent_robot(params, config)
    oracle = oracle_fn(params, config)
    rows: dict[str, list[dict]] = {"oracle": [], "estimated": [], "orion": []}
    deadline = _deadline(minutes)
    for i in tqdm(range(scenes), desc="motion", disable=not progress):
        if i and time.perf_counter() > deadline:
            break
        obs, info = env.reset(seed=seed + i)
        robot_here = latent.at(env.scene.robot_base)
        truth = oracle(obs, info)
        sources = [("oracle", truth)] + ([("estimated", estimate(obs, info))] if estimate is not None else [])
        for name, scene in sources:
            obstacles = _obstacles(scene, obs[OBS_BOXES], solid_margin)
            checker = CollisionChecker(params, config, robot_here, obstacles, threshold)
            rows[name].append({"seed": seed + i, **_motion_row(env, checker, scene, motion, obs)})
        if i < orion_scenes:
            start = time.perf_counter()
            checker = OrionChecker(params, config, robot_here, _obstacles(truth, obs[OBS_BOXES], solid_margin))
            row = _motion_row(env, checker, replace(truth, seconds=time.perf_counter() - start), motion, obs)
            row["setup_s"] = row.pop("perception_s")
            rows["orion"].append({"seed": seed + i, **row})
    env.close()
    return {"task": "motion", "seed": seed, **{k: _summary(v, MOTION_KEYS) for k, v in rows.items() if v},
            "device": _device(), "motion_config": motion.__dict__, "solid_margin": solid_margin, "paper": PAPER["motion"],
            "targets": TARGETS["motion"]}


def _grasp_row(env, params, config, latent, scene: SceneStates, grasp: GraspConfig, motion: MotionConfig,
               threshold: float, obs: dict) -> dict:
    row = {"perception_s": scene.seconds, "category": env.scene.objects[env.command.target_index].object.category}
    # The target is, in each hypothesis, the kept state nearest to the given target position (the paper's rule).
    dist = np.where(scene.mask, np.linalg.norm(np.asarray(scene.states.c) - obs[OBS_TARGET_POSITION], axis=-1), np.inf)
    k = np.argmin(dist, axis=1)                                                            # (H,)
    obstacles = _obstacles(scene, obs[OBS_BOXES])
    ik = PandaIK(env.scene.robot_base)
    q0 = obs["qpos"][:7].astype(np.float64)
    start = time.perf_counter()
    try:
        radius = float(scene.radius[np.arange(len(k)), k].max())
        checker = CollisionChecker(params, config, latent, obstacles, threshold)
        # The grasp planner checks the gripper against every object itself; the arm's approach is checked
        # without the target, which the open gripper comes within millimetres of.
        approach = CollisionChecker(params, config, latent, obstacles.without(k), threshold)
        chosen = plan_grasp(params, config, latent, obstacles, k, radius, ik, q0, grasp, approach)
        row["grasp_s"] = time.perf_counter() - start
        start = time.perf_counter()
        reach = plan_motion(checker, q0, chosen.configurations["pregrasp"], motion)
        row["motion_s"] = time.perf_counter() - start
    except PlanningError as exc:
        reason = getattr(exc, "reason", None) if isinstance(exc, NoGraspError) else None
        return {**row, "success": False, "failure": type(exc).__name__ + (f": {reason}" if reason else "")}
    path = np.concatenate([reach.action(), chosen.configurations["approach"]])
    if len(path) > env.config.max_waypoints:
        return {**row, "success": False, "failure": "path too long"}
    target = env.command.target_index
    before = _object_positions(env)[target]
    env.step({"path": path, "gripper": 0})  # the fingers close on an arm at rest, in an action of their own
    pushed = float(np.linalg.norm(_object_positions(env)[target] - before))
    _, _, _, _, info = env.step({"path": path[-1:], "gripper": 1})
    closed_on_target = bool(info["held"])
    _, reward, _, _, info = env.step({"path": chosen.configurations["lift_path"], "gripper": 1})
    # Evaluation only (the planner never sees it): the target moved > 1 cm while the open hand reached it.
    missed = "missed (pushed on approach)" if pushed > 0.01 else "missed"
    failure = None if reward else (missed if not closed_on_target else "dropped" if not info["held"] else "low")
    return {**row, "success": bool(reward), "failure": failure, "held_after_close": float(closed_on_target),
            "pushed_on_approach_m": pushed,
            "score": chosen.score, "pulled_lift": float(len(chosen.configurations["lift_path"]) > 1),
            "total_s": scene.seconds + row["grasp_s"] + row["motion_s"],
            "plan_s": row["grasp_s"] + row["motion_s"]}


def _object_positions(env) -> np.ndarray:
    """True object centres (K, 3) of a pick-and-place env now (evaluation only)."""
    return np.array([env.data.xpos[body] for body in env._built.object_bodies])


GRASP_KEYS = ("score", "pulled_lift", "held_after_close", "pushed_on_approach_m", "perception_s", "grasp_s", "motion_s",
              "plan_s", "total_s")


def evaluate_grasp(params, config: OricornConfig, scenes: int = 200, seed: int = 0, estimate: StatesFn | None = None,
                   grasp: GraspConfig = GraspConfig(), motion: MotionConfig = MotionConfig(), threshold: float = -1.0,
                   image_size: tuple[int, int] = (64, 112), progress: bool = True, minutes: float | None = None
                   ) -> dict:
    """Grasp-v0 over ``scenes`` seeds with oracle (and, with ``estimate``, estimated) states; ``minutes``
    as in :func:`evaluate_motion`."""
    from tqdm import tqdm

    grasp = replace(grasp, lift=max(grasp.lift, 0.55))  # the env wants the target 50 cm up
    env = gym.make("defcorn/Grasp-v0", height=image_size[0], width=image_size[1]).unwrapped
    latent = build_latent_robot(params, config)
    oracle = oracle_fn(params, config)
    rows: dict[str, list[dict]] = {"oracle": [], "estimated": []}
    deadline = _deadline(minutes)
    for i in tqdm(range(scenes), desc="grasp", disable=not progress):
        if i and time.perf_counter() > deadline:
            break
        for name, fn in [("oracle", oracle)] + ([("estimated", estimate)] if estimate is not None else []):
            obs, info = env.reset(seed=seed + i)
            rows[name].append({"seed": seed + i, **_grasp_row(env, params, config, latent.at(env.scene.robot_base),
                                                              fn(obs, info), grasp, motion, threshold, obs)})
    env.close()
    return {"task": "grasp", "seed": seed, **{k: _summary(v, GRASP_KEYS) for k, v in rows.items() if v},
            "device": _device(), "grasp_config": grasp.__dict__, "paper": PAPER["grasp"], "targets": TARGETS["grasp"]}


def _deadline(minutes: float | None) -> float:
    return time.perf_counter() + (np.inf if minutes is None else 60.0 * minutes)


def _device() -> str:
    device = jax.devices()[0]
    return f"{device.platform}:{device.device_kind}"


def add_arguments(parser: argparse.ArgumentParser, task: str) -> None:
    """The options of ``defcorn-eval motion`` (task "motion") or ``defcorn-eval grasp`` (task "grasp")."""
    if task not in ("motion", "grasp"):
        raise ValueError(f"task must be 'motion' or 'grasp', got {task!r}")
    parser.set_defaults(planning_task=task)
    parser.add_argument("--weights", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--perception", choices=("hull", "def", "hull+def"), default=None,
                        help="also plan on states estimated from the images this way (default: oracle states only)")
    parser.add_argument("--estimator", type=Path, default=None, help="DEF weights for --perception def / hull+def")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--minutes", type=float, default=None, help="stop after the scene in which this runs out")
    parser.add_argument("--seed", type=int, default=0, help="first scene seed")
    parser.add_argument("--hypotheses", type=int, default=None,
                        help="H: top sample sets the plan must be free in (default: the agent's)")
    parser.add_argument("--samples", type=int, default=None, help="B: sample sets (default: the agent's)")
    parser.add_argument("--threshold", type=float, default=-1.0,
                        help="collision logit threshold (< 0: more cautious; -1 did best with the shipped weights)")
    parser.add_argument("--resolution", type=float, default=MotionConfig.resolution, help="edge check step (rad)")
    parser.add_argument("--max-seconds", type=float, default=MotionConfig.max_seconds, help="planning budget per plan")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 112), metavar=("H", "W"),
                        help="camera image size")
    if task == "motion":
        parser.add_argument("--orion-scenes", type=int, default=5, help="scenes also planned with DEF-oriON (slow)")
        parser.add_argument("--solid-margin", type=float, default=SOLID_MARGIN,
                            help="grow the shelf's boxes by this much (m) for the planner")
    else:
        parser.add_argument("--grasp-samples", type=int, default=GraspConfig.num_samples)
        parser.add_argument("--gripper-check", choices=("col", "occ"), default=GraspConfig.gripper_check,
                            help="the open gripper against the objects: f_col (paper) or f_occ at its surface points")
        parser.add_argument("--contact-model", choices=("occ", "ray", "both"), default=GraspConfig.contact_model,
                            help="antipodal contacts from f_occ (paper), f_ray, or the better of the two")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def run(args: argparse.Namespace) -> dict:
    """``defcorn-eval motion`` / ``defcorn-eval grasp``: the benchmark numbers as a dict."""
    from defcorn_agent.oricorn.weights import load_weights

    params, config, meta = load_weights(args.weights)
    estimate = None
    if args.perception is not None:
        from defcorn_agent.agent import AgentConfig
        from defcorn_agent.perception import Perception

        perception = replace(AgentConfig().perception, method=args.perception, seed=args.seed)
        if args.samples is not None:
            perception = replace(perception, num_samples=args.samples, hypotheses=min(perception.hypotheses,
                                                                                      args.samples))
        if args.hypotheses is not None:
            perception = replace(perception, hypotheses=args.hypotheses)
        estimate = perception_fn(Perception(params, config, perception, args.estimator,
                                            oricorn_encoder_sha256=meta["encoder_sha256"]))
    size = tuple(args.size)
    motion = replace(MotionConfig(), resolution=args.resolution, max_seconds=args.max_seconds, seed=args.seed)
    common = dict(scenes=args.scenes, seed=args.seed, estimate=estimate, motion=motion, threshold=args.threshold,
                  image_size=size, progress=not args.no_progress, minutes=args.minutes)
    if args.planning_task == "motion":
        return evaluate_motion(params, config, orion_scenes=args.orion_scenes, solid_margin=args.solid_margin, **common)
    grasp = replace(GraspConfig(), num_samples=args.grasp_samples, gripper_check=args.gripper_check,
                    contact_model=args.contact_model, seed=args.seed)
    return evaluate_grasp(params, config, grasp=grasp, **common)
