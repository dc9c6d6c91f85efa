"""Oracle pick-and-place on a user's own meshes beside the procedural library, same seeds and templates.

    python benchmarks/user_objects.py                          # 8 + 8 episodes on the demo meshes below
    python benchmarks/user_objects.py --meshes my_meshes/ --episodes 6 --out results/user_objects.json

Both arms run ``defcorn/PickPlace-v0`` table scenes of ``--objects`` objects, 3 views of 64 x 112, the
episodes of ``defcorn-eval pickplace`` (episode i: seed ``seed + i``, templates cycled, a template that
fits no object of the scene gives way to the next), planned by ``DefCornAgent`` on the oracle states
(``perception.oracle_hypotheses``: f_enc of the true objects; slot k is object k) with the vocabulary
check off (``AgentConfig(vocabulary=None)``: the shipped CLIP knows no "milk" or "funnel") and executed
by the env. Per episode: success, the failed stage and its message (``Plan.failure``), and whether
grounding picked the commanded target (and goal). For a placement failure, the ``reach_order``-ed best
``place_tries`` candidates are re-tried as the agent tries them, recording for each whether IK failed
or the descent collided (the evidence behind "none of the 8 best of N placements is reachable").

Grounding is also scored on its own, per scene: for every object, its referring phrase in the command's
words (e.g. "funnel") and its full phrase ("matte green funnel", ``info["phrases"]``) are grounded among
the oracle states; a hit is the argmax slot being the object.

``--meshes`` absent: five demo meshes written with trimesh (a milk carton, a soup can, a funnel, a toy
block, a donut; sizes in metres).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

MESHES = {  # the demo meshes: file name -> trimesh recipe (metres)
    "milk_carton.obj": ("box", {"extents": [0.065, 0.065, 0.15]}),
    "soup_can.stl": ("cylinder", {"radius": 0.033, "height": 0.10, "sections": 32}),
    "funnel.stl": ("cone", {"radius": 0.045, "height": 0.09, "sections": 32}),
    "toy_block.ply": ("box", {"extents": [0.05, 0.05, 0.05]}),
    "donut.glb": ("torus", {"major_radius": 0.035, "minor_radius": 0.015, "major_sections": 32,
                            "minor_sections": 16}),
}


ARMS = ("user", "user_full", "procedural")


def write_demo_meshes(folder: Path) -> Path:
    """The demo meshes of :data:`MESHES` in ``folder``."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    for name, (kind, kwargs) in MESHES.items():
        getattr(trimesh.creation, kind)(**kwargs).export(folder / name)
    return folder


def split_logits(checker, qs, goal_slots) -> dict:
    """The largest collision logit along configurations ``qs`` of the carrying checker (the arm with the held
    object as its last link), split by who hits what (the checker's threshold says what collides)."""
    import jax.numpy as jnp

    from defcorn_agent.planning.collision import CollisionChecker

    links = len(checker.latent.body)
    held, arm = (False,) * (links - 1) + (True,), checker.link_mask[:-1] + (False,)
    obstacles = checker.obstacles
    solids = obstacles.replace(object_mask=jnp.zeros_like(obstacles.object_mask))
    objects = obstacles.replace(face_mask=jnp.zeros_like(obstacles.face_mask))
    goal_mask = np.zeros(obstacles.object_mask.shape, bool)
    goal_mask[np.arange(len(goal_mask)), np.asarray(goal_slots)] = True
    goal = objects.replace(object_mask=objects.object_mask & jnp.asarray(goal_mask))
    others = objects.replace(object_mask=objects.object_mask & ~jnp.asarray(goal_mask))

    def worst(obs, mask):
        logits = CollisionChecker(checker.params, checker.config, checker.latent, obs, checker.threshold,
                                  checker.chunks, mask).logits(qs)
        return {"max": round(float(np.max(logits)), 2), "last": round(float(logits[-1]), 2),
                "nodes_over": int(np.sum(logits > checker.threshold))}
    return {"threshold": checker.threshold, "nodes": len(qs),
            **{f"{who}_vs_{what}": worst(obs, mask) for who, mask in (("held", held), ("arm", arm))
               for what, obs in (("furniture", solids), ("goal", goal), ("other_objects", others))}}


def carrying_checker(agent, plan, obs):
    """The agent's checker of a placement's descent (``DefCornAgent._placement``): the arm holding the
    target against every other object (all but the goal for "up" / "inside") and the furniture."""
    latent, _, obstacles = agent._scene(plan, obs)
    others = obstacles.without(plan.target_slots)
    onto = plan.command.relation in ("up", "inside")
    return agent._carry_checker(plan, latent, others.without(plan.goal_slots) if onto else others)


def descent_of(agent, stages) -> np.ndarray:
    """The descent configurations the agent checks: pre-place to the node before the place pose."""
    from defcorn_agent.planning.motion import interpolate_path

    return interpolate_path(np.concatenate([stages["preplace"][None], stages["descent"]]),
                            agent.config.grasp.resolution)[:-1]


def true_clearance(truth, plan, motion, obs) -> dict:
    """On the TRUE meshes, before anything moved: the planned target (the grounded one: slot k of the oracle
    is object k) moved by a placement's ``motion`` (4, 4) -- where the oracle state's placement puts the
    real object -- its bottom above the support and its gap to the planned goal (m)."""
    from scipy.spatial import cKDTree

    from defcorn_agent.planning.scene import support_height
    from defcorn_env import conventions as C

    built, data = truth._built, truth.data
    positions, quats = built.object_poses(data)

    def surface(k):
        local = built.assets[k].sample_surface(4000, seed=k)
        return local @ C.quat_to_matrix(quats[k]).T + positions[k]
    target = surface(int(plan.target_slots[0])) @ motion[:3, :3].T + motion[:3, 3]
    goal = surface(int(plan.goal_slots[0]))
    support = support_height(obs[C.OBS_BOXES], goal.mean(axis=0))
    return {"bottom_above_support": round(float(target[:, 2].min() - support), 4),
            "gap_to_goal": round(float(cKDTree(goal).query(target)[0].min()), 4)}


def placement_evidence(agent, plan, obs, truth=None) -> dict:
    """Why no placement was taken: the agent's ``_placement`` loop again, recording each tried candidate's
    outcome ("ik": a stage out of reach, "descent": the straight descent collides, "free"); for a colliding
    descent the largest logits by pair (``split_logits``) and, given the env (``truth``), the true clearances
    at the place pose (``true_clearance``)."""
    import jax

    from defcorn_agent.planning.errors import NoPlacementError, PlanningError
    from defcorn_agent.planning.ik import place_configurations
    from defcorn_agent.planning.latent_robot import with_attached
    from defcorn_agent.planning.motion import interpolate_path
    from defcorn_agent.planning.place import plan_placements, reach_order, turn
    from defcorn_agent.planning.scene import support_height
    from defcorn_env import conventions as C
    from defcorn_env.tasks.pick_place import FORWARD

    latent, ik, obstacles = agent._scene(plan, obs)
    hyp, cfg = plan.hypotheses, agent.config
    pick = lambda slots: jax.tree.map(lambda x: x[np.arange(hyp.count), slots], hyp.states)  # noqa: E731
    radius = lambda slots: float(hyp.radius[np.arange(hyp.count), slots].max())  # noqa: E731
    others = obstacles.without(plan.target_slots)
    try:
        candidates = plan_placements(agent.params, agent.oricorn_config, pick(plan.target_slots),
                                     radius(plan.target_slots), pick(plan.goal_slots), radius(plan.goal_slots),
                                     plan.command.relation,
                                     support_height(obs[C.OBS_BOXES], np.asarray(pick(plan.goal_slots).c[0])),
                                     others, FORWARD, cfg.place, goal_slots=plan.goal_slots)
    except NoPlacementError as exc:
        return {"candidates": 0, "error": str(exc)}
    onto = plan.command.relation in ("up", "inside")
    carrying = agent._carry_checker(plan, latent, others.without(plan.goal_slots) if onto else others)
    arm = agent._checker(with_attached(latent), others) if onto else None
    tried = []
    for candidate in reach_order(candidates)[:cfg.place_tries]:
        entry = {"turn_deg": round(float(np.degrees(turn(candidate))), 1), "margin": round(candidate.margin, 3),
                 "hand_z": round(float(candidate.hand_pose(plan.grasp.pose)[2, 3]), 3)}
        try:
            stages = place_configurations(ik, candidate.hand_pose(plan.grasp.pose), plan.grasp.configurations["lift"],
                                          cfg.approach, cfg.ik_restarts)
        except PlanningError as exc:
            tried.append({**entry, "outcome": "ik", "why": str(exc)[:120]})
            continue
        descent = interpolate_path(np.concatenate([stages["preplace"][None], stages["descent"]]),
                                   cfg.grasp.resolution)[:-1]
        held_hits = np.asarray(carrying(descent))
        arm_hits = np.asarray(arm(descent)) if arm is not None else np.zeros(len(descent), bool)
        outcome = "descent" if held_hits.any() or arm_hits.any() else "free"
        entry |= {"outcome": outcome, "descent_nodes": len(descent),
                  "colliding_nodes": int((held_hits | arm_hits).sum()),
                  "first_colliding": int(np.argmax(held_hits | arm_hits)) if outcome == "descent" else None}
        if outcome == "descent":
            entry["max_logit"] = split_logits(carrying, descent, plan.goal_slots)
            if truth is not None:
                entry["truth_at_place"] = true_clearance(truth, plan, candidate.motion, obs)
        tried.append(entry)
    return {"candidates": len(candidates), "tried": tried,
            "outcomes": {k: sum(t["outcome"] == k for t in tried) for k in ("ik", "descent", "free")}}


def grounding_hits(agent, obs, info, hypotheses) -> dict:
    """Each object's short and full phrase grounded among the oracle states (slot k = object k)."""
    import jax

    from defcorn_agent.grounding.ground import ground
    from defcorn_env import conventions as C
    from defcorn_env.tasks.commands import referring_phrases

    class Named:  # an object as referring_phrases sees it, from the env's info
        def __init__(self, phrase, category):
            _, self.material, self.colour_name, *noun = phrase.split()
            self.noun, self.category = " ".join(noun), category

    objects = [Named(p, c) for p, c in zip(info["phrases"], info["categories"])]
    short = [p.removeprefix("the ") if p else None for p in referring_phrases(objects)]
    full = [p.removeprefix("the ") for p in info["phrases"]]
    usable = [k for k, p in enumerate(short) if p is not None]
    phrases = [short[k] for k in usable] + [full[k] for k in usable]
    features = np.asarray(agent.clip.dense_features(obs[C.OBS_IMAGES]))
    text = np.asarray(agent.clip.encode_text(phrases))
    first = jax.tree.map(lambda x: x[0], hypotheses.states)
    result = ground(agent.params, text, first, hypotheses.mask[0], features, obs[C.OBS_INTRINSICS],
                    obs[C.OBS_EXTRINSICS], config=agent.oricorn_config, options=agent.config.grounding)
    chosen = np.asarray(result.index)
    n = len(usable)
    return {"objects": n, "short_hits": int(sum(chosen[i] == k for i, k in enumerate(usable))),
            "full_hits": int(sum(chosen[n + i] == k for i, k in enumerate(usable))),
            "short": {short[k]: int(chosen[i]) == k for i, k in enumerate(usable)},
            "full": {full[k]: int(chosen[n + i]) == k for i, k in enumerate(usable)}}


def full_phrase_command(command: dict, phrases: list[str]):
    """The env's command with each object named by its full phrase ("the matte green funnel")."""
    from defcorn_env.tasks.commands import RELATION_PHRASES, Command

    target = phrases[command["target_index"]]
    if command["relation"] is None:
        verb = "Fetch" if command["template"] == "fetch" else "Give me"
        return Command(f"{verb} {target}.", command["template"], command["target_index"], target, None, None, None)
    goal = phrases[command["goal_index"]]
    text = f"{command['text'].split()[0]} {target} {RELATION_PHRASES[command['relation']]} {goal}."
    return Command(text, command["template"], command["target_index"], target, command["goal_index"], goal,
                   command["relation"])


def run_arm(agent, label: str, objects, args, full_phrases: bool = False) -> list[dict]:
    """The episodes of one arm (``objects`` None: the procedural library, TEST split); ``full_phrases``:
    the same commands with every object named by its full phrase (material, colour, noun)."""
    from defcorn_agent.perception import oracle_hypotheses
    from defcorn_agent.pickplace_eval import Outcome, PickPlaceEvalConfig, episode_row, make_episode_env
    from defcorn_env.tasks.pick_place import object_placements

    schedule = PickPlaceEvalConfig(episodes=args.episodes, seed=args.seed)
    env = make_episode_env(scene_kind="table", num_views=3, height=64, width=112, num_objects=args.objects,
                           split="test", objects=objects)
    rows = []
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            obs, info = env.reset(seed=seed, options={"episodes": {seed: schedule.template_order(i)}})
            start = info["episode"]
            truth = env.unwrapped
            scene_info = {"phrases": [a.phrase for a in truth._built.assets],
                          "categories": [a.category for a in truth._built.assets]}
            if start.command is None:
                rows.append({"arm": label, "seed": seed, "skipped": True})
                continue
            if full_phrases:
                command = full_phrase_command(start.command, scene_info["phrases"])
                obs, _ = env.env.reset(seed=seed, options={"scene": truth.scene, "command": command})
                start = replace(start, command=command.to_dict())
            hypotheses = oracle_hypotheses(agent.params, agent.oricorn_config, start.object_specs, start.object_poses)
            plan = agent.plan(obs, hypotheses)
            begin = time.perf_counter()
            before = object_placements(truth._built, truth.data)
            taken = None
            if plan.placement is not None:  # the taken placement's descent and true clearances, for comparison
                taken = {**split_logits(carrying_checker(agent, plan, obs), descent_of(agent, plan.place_configurations),
                                        plan.goal_slots),
                         "truth_at_place": true_clearance(truth, plan, plan.placement.motion, obs)}
            _, _, _, _, step_info = env.step(plan.actions if plan.ok else [])
            outcome: Outcome = step_info["outcome"]
            after = object_placements(truth._built, truth.data)
            row = episode_row(start, plan, outcome, time.perf_counter() - begin)
            command = start.command
            g = plan.grounding
            row |= {"arm": label, "objects": scene_info["phrases"], "failure_message": plan.failure,
                    "held": list(outcome.held),
                    "target_moved_m": np.round(after[command["target_index"]].centroid
                                               - before[command["target_index"]].centroid, 3).tolist(),
                    "target_rise_m": round(float(after[command["target_index"]].bottom
                                                 - before[command["target_index"]].bottom), 3),
                    "grounded_target": None if g is None else g.target == command["target_index"],
                    "grounded_goal": None if g is None or command["goal_index"] is None
                    else g.goal == command["goal_index"],
                    "grounding_scene": grounding_hits(agent, obs, scene_info, hypotheses),
                    "target_mass_kg": round(float(truth._built.model.body_mass[
                        truth._built.object_bodies[command["target_index"]]]), 3)}
            if plan.grasp is not None:  # where the fingers closed, as a fraction of the target's true height
                box = before[command["target_index"]]
                row["grasp_height_fraction"] = round(float((plan.grasp.contacts[:, 2].mean() - box.aabb_min[2])
                                                           / (box.aabb_max[2] - box.aabb_min[2])), 2)
                row["grasp_approach_z"] = round(float(plan.grasp.pose[2, 2]), 2)  # -1: straight down
            if plan.failure and plan.failure.startswith("placement"):
                row["placement_evidence"] = placement_evidence(agent, plan, obs, truth)
            if taken is not None:
                row["taken_descent"] = taken
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("arm", "seed", "command", "success", "failure", "failure_message",
                                                   "grounded_target", "grounded_goal", "held", "target_rise_m")}), flush=True)
    finally:
        env.close()
    return rows


def _grounded(row: dict) -> bool:
    """Whether grounding picked the commanded target (and goal)."""
    return bool(row["grounded_target"]) and row["grounded_goal"] is not False


def summary(rows: list[dict]) -> dict:
    """Successes, failure stages and grounding per arm."""
    out = {}
    for arm in dict.fromkeys(r["arm"] for r in rows):
        done = [r for r in rows if r["arm"] == arm and not r.get("skipped")]
        scenes = [r["grounding_scene"] for r in done]
        out[arm] = {"episodes": len(done), "successes": sum(r["success"] for r in done),
                    "failures": {f: sum(r["failure"] == f for r in done) for f in dict.fromkeys(
                        r["failure"] for r in done if r["failure"])},
                    "grounded_commands": f"{sum(_grounded(r) for r in done)} / {len(done)}",
                    "failures_after_wrong_grounding": sum(not r["success"] and not _grounded(r) for r in done),
                    "grounding_short_phrase": f"{sum(s['short_hits'] for s in scenes)} / {sum(s['objects'] for s in scenes)}",
                    "grounding_full_phrase": f"{sum(s['full_hits'] for s in scenes)} / {sum(s['objects'] for s in scenes)}"}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--meshes", type=Path, default=None, help="folder of mesh files (default: the demo meshes)")
    parser.add_argument("--scale", type=float, default=1.0, help="file units to metres (0.001 for mm)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--objects", type=int, default=5, help="objects per scene, both arms")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS),
                        help="user: the env's commands; user_full: the same with full phrases; procedural")
    parser.add_argument("--out", type=Path, default=None, help="write the rows and summary as JSON here")
    args = parser.parse_args(argv)

    import defcorn_env  # noqa: F401  (registers the envs)
    from defcorn_agent.agent import AgentConfig, DefCornAgent
    from defcorn_env.objects import load_mesh_folder

    clock = time.perf_counter()
    folder = args.meshes or write_demo_meshes(Path(tempfile.mkdtemp()) / "meshes")
    meshes = load_mesh_folder(folder, scale=args.scale, strict=False)
    print("meshes:", [(r.path.name, r.status, r.repairs) for r in meshes.reports], flush=True)
    agent = DefCornAgent(AgentConfig(vocabulary=None))
    rows = []
    for arm in args.arms:
        rows += run_arm(agent, arm, None if arm == "procedural" else meshes, args, full_phrases=arm == "user_full")
    result = {"meshes": [a.phrase for a in meshes], "episodes": args.episodes, "seed": args.seed,
              "objects_per_scene": args.objects, "summary": summary(rows), "rows": rows,
              "wall_s": round(time.perf_counter() - clock, 1)}
    print(json.dumps(result["summary"], indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    return result


if __name__ == "__main__":
    main()
