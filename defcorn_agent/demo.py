"""``defcorn-demo``: one language pick-and-place episode, offline on a CPU, with a report folder.

    defcorn-demo                                            # objects estimated from the 3 camera images
    defcorn-demo --command "Fetch the can." --seed 4 --scene table --views 3
    defcorn-demo --oracle                                   # ground-truth object states instead (labelled)
    defcorn-demo --perception def                           # the paper's diffusion estimator (DEF)
    python -m defcorn_agent.demo --help

It samples a ``defcorn/PickPlace-v0`` scene (``--seed``, ``--scene``, ``--views``), replaces its command
by ``--command`` if given (its phrases must name objects of the scene), lets ``DefCornAgent`` plan from
the observation alone (``--perception``: the visual hull of the segmentation net's masks by default) --
or, with ``--oracle``, from f_enc of the TRUE objects instead, labelled so everywhere -- executes the
actions under physics and writes to ``--out``:

    report.md      the command, the verdict, the time of every stage, scores, grasp, placement, paths
    summary.json   the same as data (``Plan.summary()`` plus the episode)
    views.png  estimate.png  grounding.png  grasp.png  path.png  outcome.png

JAX's compilation cache (``--cache-dir``, default ``~/.cache/defcorn/jax``) makes every run after the
first skip most compilation. The exit status is 0 when the episode succeeds, 1 when it fails (the report
says why: the stage that failed, or what the held flags show), 2 for bad options.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # XLA's C++ log lines (cache loads) off the console

import defcorn_env  # noqa: E402,F401  (MUJOCO_GL before mujoco)
import numpy as np  # noqa: E402

from defcorn_agent.errors import DefcornAgentError  # noqa: E402
from defcorn_agent.grounding.commands import VOCABULARY  # noqa: E402

if TYPE_CHECKING:
    from defcorn_agent.agent import AgentConfig

DEFAULT_CACHE = Path.home() / ".cache" / "defcorn" / "jax"
REPORT_SIZE = (240, 320)  # H, W of the report's renders
STEPS = ("models", "scene", "estimation", "grounding", "grasp", "placement", "motion", "execution", "report")


class DemoError(DefcornAgentError, ValueError):
    """Demo options that do not fit the scene (e.g. a command naming objects it does not hold)."""


@dataclass(frozen=True)
class DemoConfig:
    """One demo episode: the scene, the command, how objects are perceived and where the report goes."""

    out: Path = Path("report/demo")
    seed: int = 0  # with the env's own command for it, "Move the bottle to the right of the pink camera."
    scene: str = "table"
    views: int = 3
    command: str | None = None  # None: the env's sampled command
    template: str | None = None  # with command None: ask the env for this template (e.g. "place_left")
    objects: int | None = None
    oracle: bool = False
    perception: str = "hull"  # PerceptionConfig.method, without --oracle
    estimator: Path | None = None
    threshold: float | None = None  # the estimator's slot confidence to keep (default: its epsilon)
    size: tuple[int, int] = (64, 112)  # camera images (H, W): the estimator's
    cache_dir: Path | None = DEFAULT_CACHE
    progress: bool = True
    agent: AgentConfig | None = None  # the agent's settings (default AgentConfig(); ``estimator`` overrides its weights)


def enable_compilation_cache(folder: Path | None) -> None:
    """JAX's persistent compilation cache in ``folder`` (None: off)."""
    if folder is None:
        return
    import jax

    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def scene_command(text: str, info: dict):
    """The env Command for ``text`` in the scene of ``info``: each parsed phrase must name exactly one object
    (its words all among that object's material, colour and category). Raises DemoError otherwise."""
    from defcorn_agent.grounding.commands import parse_command
    from defcorn_env.tasks.commands import Command

    parsed = parse_command(text)
    names = [p.removeprefix("the ") for p in info["phrases"]]

    def index(phrase: str) -> int:
        hits = [k for k, name in enumerate(names) if set(phrase.split()) <= set(name.split())]
        if len(hits) != 1:
            raise DemoError(f"{phrase!r} names {len(hits)} objects of this scene; it holds: {', '.join(names)}")
        return hits[0]

    target = index(parsed.target)
    if parsed.relation is None:
        template = "give" if text.strip().lower().startswith("give") else "fetch"
        return Command(text, template, target, f"the {parsed.target}", None, None, None)
    goal = index(parsed.goal)
    if goal == target:
        raise DemoError(f"target and goal of {text!r} are the same object")
    return Command(text, f"place_{parsed.relation}", target, f"the {parsed.target}", goal, f"the {parsed.goal}",
                   parsed.relation)


def run_demo(config: DemoConfig) -> dict:
    """Run the episode and write the report; returns the summary (also in ``summary.json``)."""
    import gymnasium as gym
    from tqdm import tqdm

    check_config(config)
    enable_compilation_cache(config.cache_dir)
    clock, cpu = time.perf_counter(), time.process_time()
    bar = tqdm(total=len(STEPS), desc="demo", unit="step", disable=not config.progress,
               bar_format="{desc:<22} {bar:20} {n_fmt}/{total_fmt} [{elapsed}]")
    step = lambda name: (bar.set_description(name), bar.update(0))  # noqa: E731
    wall: dict[str, float] = {}

    def timed(name, fn, *args, **kwargs):
        step(name)
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        wall[name] = time.perf_counter() - start
        bar.update(1)
        return out

    agent = timed("models", _agent, config)  # before any renderer: see defcorn_agent.agent's docstring
    env = gym.make("defcorn/PickPlace-v0", scene_kind=config.scene, num_views=config.views, num_objects=config.objects,
                   height=config.size[0], width=config.size[1], render_mode="rgb_array").unwrapped
    obs, info = timed("scene", _reset, env, config)
    hypotheses = None
    if config.oracle:
        from defcorn_agent.perception import oracle_hypotheses

        hypotheses = oracle_hypotheses(agent.params, agent.oricorn_config, info["object_specs"], info["object_poses"])
        wall["oracle states"] = hypotheses.seconds
    else:
        agent.perception  # noqa: B018  (load now: a missing estimator fails before any planning)

    def progress(stage):
        done = STEPS.index(stage) - STEPS.index("estimation")
        bar.n = STEPS.index("scene") + 1 + done
        step(stage)

    plan_start = time.perf_counter()
    plan = agent.plan(obs, hypotheses, progress=progress)
    wall["plan"] = time.perf_counter() - plan_start
    bar.n = STEPS.index("execution")
    frames, episode = timed("execution", _execute, env, plan, obs, info)
    summary = {"mode": "ORACLE: ground-truth object states (f_enc of the true surface clouds), not estimated"
               if config.oracle else f"estimated from the {config.views} views: {agent.perception.label}",
               "oracle": config.oracle, "seed": config.seed, "scene": config.scene, "views": config.views,
               "image_size": list(config.size), "plan": plan.summary(), "episode": episode,
               "why": failure_reason(plan, episode)}
    timed("report", write_report, config, env, obs, plan, frames, summary)
    bar.close()
    summary["wall_s"] = {k: round(v, 3) for k, v in wall.items()}
    summary["total_wall_s"] = round(time.perf_counter() - clock, 2)
    summary["total_cpu_s"] = round(time.process_time() - cpu, 2)
    (config.out / "summary.json").write_text(json.dumps(summary, indent=1))
    _append_totals(config.out / "report.md", summary)
    env.close()
    return summary


def _reset(env, config: DemoConfig):
    options = {"template": config.template} if config.template else None
    obs, info = env.reset(seed=config.seed, options=options)
    if config.command is not None:
        command = scene_command(config.command, info)
        obs, info = env.reset(seed=config.seed, options={"scene": env.scene, "command": command})
    return obs, info


def _agent(config: DemoConfig):
    from dataclasses import replace

    from defcorn_agent.agent import AgentConfig, DefCornAgent

    agent = (config.agent or AgentConfig()).with_estimator(config.estimator, config.threshold)
    if config.perception != agent.perception.method:
        agent = replace(agent, perception=replace(agent.perception, method=config.perception))
    return DefCornAgent(agent)


PERCEPTION_METHODS = ("hull", "def", "hull+def")
"""``defcorn_agent.perception.METHODS`` (that module imports JAX; tests/test_cli.py checks that they agree)."""


def check_config(config: DemoConfig) -> None:
    """DemoError for options no episode can run with, before any model loads: nothing here imports JAX,
    torch or open_clip. ``config.command`` is parsed and its object words checked against the agent's
    vocabulary (whether they name objects of the scene is known only once the scene is sampled)."""
    from defcorn_agent.grounding.commands import CommandError, check_vocabulary, parse_command
    from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
    from defcorn_env.scenes import MAX_OBJECTS, SCENE_KINDS
    from defcorn_env.tasks.commands import TEMPLATES

    if config.scene not in SCENE_KINDS:
        raise DemoError(f"--scene must be one of {SCENE_KINDS}, got {config.scene!r}")
    if not MIN_VIEWS <= config.views <= MAX_VIEWS:
        raise DemoError(f"--views must lie in {MIN_VIEWS}..{MAX_VIEWS}, got {config.views}")
    if config.objects is not None and not 1 <= config.objects <= MAX_OBJECTS:
        raise DemoError(f"--objects must lie in 1..{MAX_OBJECTS}, got {config.objects}")
    if config.perception not in PERCEPTION_METHODS:
        raise DemoError(f"--perception must be one of {PERCEPTION_METHODS}, got {config.perception!r}")
    if min(config.size) < 8:
        raise DemoError(f"--size must be at least 8 x 8 pixels, got {config.size}")
    if config.template is not None and config.template not in TEMPLATES:
        raise DemoError(f"--template must be one of {TEMPLATES}, got {config.template!r}")
    if config.estimator is not None and not Path(config.estimator).is_dir():
        raise DemoError(f"--estimator {config.estimator} is not a folder")
    if config.command is not None:
        vocabulary = VOCABULARY if config.agent is None else config.agent.vocabulary
        try:
            parsed = parse_command(config.command)
            if vocabulary is not None:
                check_vocabulary(parsed, vocabulary)
        except CommandError as exc:
            raise DemoError(f"--command: {exc}") from exc


def failure_reason(plan, episode: dict) -> str | None:
    """Why the episode failed, in words (None if it succeeded): the planning stage that failed, else what the
    held flags after each action show (the actions: reach, close, lift / carry, release)."""
    if episode["success"]:
        return None
    if not plan.ok:
        return f"planning failed at {plan.failure}"
    held = [step["held"] for step in episode["steps"]]
    if len(held) < 2:
        return "the episode ended before the gripper closed"
    if not held[1]:
        return "the grasp held nothing: the fingers closed without the object (held = False after the close)"
    if len(held) > 2 and not held[2]:
        what = "lift" if len(plan.actions) == 3 else "carry"
        return f"dropped during the {what} (held = True after the close, False after the {what})"
    if len(plan.actions) == 3:
        return "held after the lift, but the object is not lifted 10 cm by both fingers"
    return "released at the place pose, but the relation does not hold on the true poses (misplaced or fell)"


def _execute(env, plan, obs, info):
    """Step the env through the plan's actions; the viewer's frame after each and the episode record."""
    frames = [env.render()]
    steps, success = [], bool(info["success"])
    for action in plan.actions:
        obs, reward, terminated, truncated, info = env.step(action)
        frames.append(env.render())
        steps.append({"gripper": int(action["gripper"]), "waypoints": len(action["path"]), "reward": reward,
                      "held": bool(info["held"])})
        success = bool(info["success"])
        if terminated or truncated:
            break
    return frames, {"success": success, "steps": steps, "command": info["command"]}


# ---------------------------------------------------------------------------------------------- report
def write_report(config: DemoConfig, env, obs, plan, frames, summary) -> None:
    """The PNGs and report.md of one episode into ``config.out``."""
    import matplotlib

    matplotlib.use("Agg")
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    label = "ORACLE (ground-truth states)" if config.oracle else f"estimated ({config.perception})"
    figures = {"views.png": _views_figure(obs), "outcome.png": _outcome_figure(frames, summary)}
    if plan.hypotheses is not None:
        figures["estimate.png"] = _estimate_figure(obs, plan, label)
    if plan.grounding is not None:
        figures["grounding.png"] = _grounding_figure(obs, plan, label)
    if plan.grasp is not None or plan.reach is not None:
        figures.update(_robot_figures(env, obs, plan))
    for name, fig in figures.items():
        fig.savefig(out / name, dpi=110, bbox_inches="tight")
        matplotlib.pyplot.close(fig)
    (out / "report.md").write_text(_markdown(config, plan, summary, sorted(figures)))


def _views_figure(obs):
    import matplotlib.pyplot as plt

    from defcorn_agent.visualize import image_axes

    images = obs["images"]
    fig, axes = plt.subplots(1, len(images), figsize=(2.8 * len(images), 2.0), squeeze=False)
    for v, ax in enumerate(axes[0]):
        image_axes(ax, images[v], f"view {v}")
    fig.suptitle(obs["command"], fontsize=9)
    return fig


def _estimate_figure(obs, plan, label: str):
    import jax
    import matplotlib.pyplot as plt

    from defcorn_agent.visualize import draw_states, image_axes, overlay_ownership, slot_colours

    hyp, images = plan.hypotheses, obs["images"]
    states, keep = jax.tree.map(lambda x: x[0], hyp.states), hyp.mask[0]
    colours = slot_colours(len(keep))
    fig, axes = plt.subplots(1, len(images), figsize=(2.8 * len(images), 2.2), squeeze=False)
    for v, ax in enumerate(axes[0]):
        if plan.grounding is not None:
            overlay_ownership(ax, images[v], plan.grounding.ownership[v], colours)
        else:
            image_axes(ax, images[v])
        draw_states(ax, states, keep, obs["intrinsics"][v], obs["extrinsics"][v], colours, labels=True)
        ax.set_title(f"view {v}", fontsize=7)
    tint = "tint = pixels f_ray gives each slot, " if plan.grounding is not None else ""
    fig.suptitle(f"{label}: {int(keep.sum())} objects (hypothesis 1 of {hyp.count}); {tint}dots = p, x = c",
                 fontsize=8)
    return fig


def _grounding_figure(obs, plan, label: str):
    import matplotlib.pyplot as plt

    from defcorn_agent.visualize import image_axes, score_bars

    g, slots = plan.grounding, np.flatnonzero(plan.hypotheses.mask[0])
    phrases = g.command.phrases
    chosen = (g.target, g.goal)
    fig, axes = plt.subplots(len(phrases), 2, figsize=(7.5, 2.2 * len(phrases)), squeeze=False,
                             gridspec_kw={"width_ratios": (1, 1.4)})
    for t, phrase in enumerate(phrases):
        labels = [f"slot {k}" for k in slots]
        pick = int(np.flatnonzero(slots == chosen[t])[0]) if chosen[t] in slots else None
        score_bars(axes[t, 0], g.scores[t, slots], labels, pick, f"cosine with {phrase!r}")
        image_axes(axes[t, 1], obs["images"][0], f"{'target' if t == 0 else 'goal'}: slot {chosen[t]}")
        axes[t, 1].contour(g.ownership[0] == chosen[t] + 1, levels=[0.5], colors="cyan", linewidths=1.0)
    fig.suptitle(f"Grounding on the {label}: CLIP features pooled over each slot's f_ray pixels", fontsize=8)
    fig.tight_layout()
    return fig


def _robot_figures(env, obs, plan) -> dict:
    """grasp.png (the arm at the grasp, segment and contacts) and path.png (frames along the planned paths)."""
    import matplotlib.pyplot as plt
    import mujoco

    from defcorn_agent.planning.motion import interpolate
    from defcorn_agent.visualize import draw_grasp, draw_path, image_axes
    from defcorn_env import robot
    from defcorn_env.render import SceneRenderer
    from defcorn_env.scenes import build_scene

    built = build_scene(env.scene, include_robot=True, render_size=REPORT_SIZE)  # objects at their start poses
    data = mujoco.MjData(built.model)
    data.qpos[built.finger_qpos] = robot.FINGER_OPEN
    renderer = SceneRenderer(built.model, *REPORT_SIZE, built.geom_instance)
    camera = built.camera_names[0]
    site = built.model.site(robot.EE_SITE).id

    def render(q):
        data.qpos[built.arm_qpos] = q
        mujoco.mj_forward(built.model, data)
        views = renderer.render(data, [camera])
        return views.rgb[0], views.intrinsics[0], views.extrinsics[0], data.site_xpos[site].copy()

    figures = {}
    if plan.grasp is not None:
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        rgb, intr, extr, _ = render(plan.grasp.configurations["grasp"])
        image_axes(ax, rgb)
        draw_grasp(ax, plan.grasp.pose, plan.grasp.contacts, plan.grasp.normals, intr, extr)
        ax.set_title(f"grasp: score {plan.grasp.score:.2f}; {plan.grasp.collision_free} of the best-scoring "
                     f"candidates collision-free ({plan.grasp.candidates} sampled)", fontsize=7)
        figures["grasp.png"] = fig
    if plan.actions:
        q0 = np.asarray(obs["qpos"][:7], np.float64)
        nodes = [q0] + [q for a in plan.actions for q in a["path"]]
        dense = np.concatenate([interpolate(a, b, 0.05)[1:] for a, b in zip(nodes[:-1], nodes[1:])])
        dense = np.concatenate([q0[None], dense])
        trace = np.array([render(q)[3] for q in dense[:: max(1, len(dense) // 60)]])
        shown = np.linspace(0, len(dense) - 1, 5).astype(int)
        fig, axes = plt.subplots(1, len(shown), figsize=(2.6 * len(shown), 2.3))
        for ax, i in zip(axes, shown):
            rgb, intr, extr, _ = render(dense[i])
            image_axes(ax, rgb, f"node {i} / {len(dense) - 1}")
            draw_path(ax, trace, min(i * len(trace) // len(dense), len(trace) - 1), intr, extr)
        fig.suptitle("planned joint path of all actions (objects drawn where they started); yellow: end-effector",
                     fontsize=8)
        figures["path.png"] = fig
    renderer.close()
    return figures


def _outcome_figure(frames, summary):
    import matplotlib.pyplot as plt

    from defcorn_agent.visualize import image_axes

    fig, axes = plt.subplots(1, len(frames), figsize=(2.8 * len(frames), 2.3), squeeze=False)
    for i, (ax, frame) in enumerate(zip(axes[0], frames)):
        image_axes(ax, frame, "start" if i == 0 else f"after action {i}")
    verdict = "SUCCEEDED" if summary["episode"]["success"] else "FAILED"
    fig.suptitle(f"{summary['episode']['command']['text']}  ->  {verdict}", fontsize=9)
    return fig


def _markdown(config: DemoConfig, plan, summary, pictures) -> str:
    p, episode = summary["plan"], summary["episode"]
    lines = [f"# defcorn demo: {p['command']}", "",
             f"**Result: {'SUCCEEDED' if episode['success'] else 'FAILED'}**", ""]
    if summary["why"]:
        lines += [f"**Why:** {summary['why']}", ""]
    lines += [f"- Perception: **{summary['mode']}**",
              f"- Scene: {config.scene}, seed {config.seed}, {config.views} views of {config.size[0]}x{config.size[1]}",
              f"- Parsed: target {p['target_phrase']!r}" + (f", relation {p['relation']!r}, goal {p['goal_phrase']!r}"
                                                            if p["relation"] else ""), ""]
    lines += ["## Time per stage (wall, this machine)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in p["times_s"].items()] + [f"| plan total | {p['total_s']:.2f} |", ""]
    if "grounding" in p:
        g = p["grounding"]
        lines += ["## Grounding scores (cosine, per kept slot)", "", "| slot | " + " | ".join(
            ["target"] + (["goal"] if len(g["scores"]) > 1 else [])) + " |", "|---" * (1 + len(g["scores"])) + "|"]
        for i, k in enumerate(g["slots"]):
            cells = [("**%.3f**" if k == (g["target_slot"], g["goal_slot"])[t] else "%.3f") % s if s is not None
                     else "-" for t, s in enumerate(row[i] for row in g["scores"])]
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
        lines.append("")
    if "grasp" in p:
        gr = p["grasp"]
        contacts = "; ".join(", ".join(f"{x:.3f}" for x in c) for c in gr["contacts"])
        lines += ["## Grasp", "", f"- score {gr['score']}, {gr['collision_free']} collision-free of the best "
                  f"candidates ({gr['candidates']} sampled)", f"- hand position {gr['pose'][0][3]:.3f}, "
                  f"{gr['pose'][1][3]:.3f}, {gr['pose'][2][3]:.3f} m; contacts ({contacts}) m", ""]
    if "placement" in p:
        lines += ["## Placement", "", f"- collision margin {p['placement']['margin']} (logit)", ""]
    for name in ("reach", "carry"):
        if name in p:
            r = p[name]
            lines += [f"- {name} path: {r['waypoints']} waypoints, {r['iterations']} RRT iterations, "
                      f"{r['checked']} configurations checked, {r['seconds']} s"]
    lines += ["", "## Actions", "", "| # | waypoints | gripper | reward | held |", "|---|---|---|---|---|"]
    lines += [f"| {i + 1} | {s['waypoints']} | {'close' if s['gripper'] else 'open'} | {s['reward']} | {s['held']} |"
              for i, s in enumerate(episode["steps"])]
    lines += ["", "## Pictures", ""] + [f"![{name}]({name})" for name in pictures] + [""]
    return "\n".join(lines)


def _append_totals(path: Path, summary: dict) -> None:
    rows = "\n".join(f"| {k} | {v:.2f} |" for k, v in summary["wall_s"].items())
    path.write_text(path.read_text() + f"\n## Demo wall time\n\n| step | seconds |\n|---|---|\n{rows}\n"
                    f"| **total** | **{summary['total_wall_s']:.2f}** (CPU {summary['total_cpu_s']:.1f} s) |\n")


DESCRIPTION = """\
Run one language pick-and-place episode of defcorn/PickPlace-v0, offline on a CPU, and write a report
folder (--out): report.md (the command, the verdict, the time of every stage, grounding scores, grasp,
placement, paths), summary.json (the same as data) and the pictures views.png, estimate.png,
grounding.png, grasp.png, path.png and outcome.png.

The agent plans from the camera images alone (--perception: by default the visual hull of the
segmentation net's masks), or with --oracle from the true object states (labelled so everywhere), and
the env executes the plan under physics. --command replaces the scene's own command: "Fetch / Give me
[object]" or "Place / Move [object] [relation] [object]", with relation one of left of, right of, in
front of, behind, inside, on top of; its objects must be objects of the scene, named by these words:
{words}.

examples (on a fresh clone):
  defcorn-demo
  defcorn-demo --command "Fetch the can." --seed 6 --views 3
  defcorn-demo --template place_left
  defcorn-demo --oracle
  defcorn-demo --perception def --threshold 0.1

JAX's compilation cache (--cache-dir) lets every run after the first skip most compilation. Exit
status: 0 when the episode succeeds, 1 when it fails (the report says why), 2 for a mistake in the
options or the command, found before any model loads where the scene is not needed to find it.
"""


def build_parser() -> argparse.ArgumentParser:
    """The options of ``defcorn-demo``, with their ranges checked while parsing (nothing here imports JAX)."""
    import textwrap

    from defcorn_agent.cli import fraction, image_side, int_range, seed_int
    from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
    from defcorn_env.scenes import MAX_OBJECTS, SCENE_KINDS
    from defcorn_env.tasks.commands import TEMPLATES

    words = textwrap.fill(", ".join(VOCABULARY), 100)
    parser = argparse.ArgumentParser(prog="defcorn-demo", description=DESCRIPTION.format(words=words),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    d = DemoConfig()
    command = parser.add_mutually_exclusive_group()
    command.add_argument("--command", default=None,
                         help="the language command, e.g. \"Fetch the can.\" (default: the scene's own)")
    command.add_argument("--template", choices=TEMPLATES, default=None, metavar="TEMPLATE",
                         help=f"the template of the scene's own command, one of: {', '.join(TEMPLATES)} "
                              "(default: drawn)")
    parser.add_argument("--seed", type=seed_int, default=d.seed,
                        help=f"the scene's seed: objects, cameras and command (default: {d.seed})")
    parser.add_argument("--scene", choices=SCENE_KINDS, default=d.scene,
                        help=f"the furniture the objects stand on (default: {d.scene})")
    parser.add_argument("--views", type=int_range(MIN_VIEWS, MAX_VIEWS), default=d.views,
                        help=f"fixed cameras, {MIN_VIEWS}-{MAX_VIEWS} (default: {d.views})")
    parser.add_argument("--objects", type=int_range(1, MAX_OBJECTS), default=None,
                        help=f"objects in the scene, 1-{MAX_OBJECTS} (default: drawn)")
    parser.add_argument("--oracle", action="store_true", help="plan on ground-truth object states, not estimated ones")
    parser.add_argument("--perception", choices=PERCEPTION_METHODS, default=d.perception,
                        help=f"how objects are estimated from the views (default: {d.perception})")
    parser.add_argument("--estimator", type=Path, default=None,
                        help="DEF weights for --perception def / hull+def (default: the shipped assets/estimator)")
    parser.add_argument("--threshold", type=fraction, default=None,
                        help="slot confidence, 0-1, the estimator must exceed (default: its epsilon; the shipped, "
                             "undertrained weights keep nothing at 0.5)")
    parser.add_argument("--size", type=image_side, nargs=2, default=d.size, metavar=("H", "W"),
                        help=f"camera image size, at least 8 x 8 (default: {d.size[0]} {d.size[1]})")
    parser.add_argument("--out", type=Path, default=d.out, help=f"report folder (default: {d.out})")
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE,
                        help="JAX compilation cache (default: ~/.cache/defcorn/jax)")
    parser.add_argument("--no-cache", action="store_true", help="compile everything afresh")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``defcorn-demo``: mistakes in the options or the command exit with status 2 and a one-line error,
    before any model loads (or, for a command that names no object of the scene, once the scene is drawn)."""
    from defcorn_agent.cli import usage_error, user_errors

    parser = build_parser()
    args = parser.parse_args(argv)
    config = DemoConfig(out=args.out, seed=args.seed, scene=args.scene, views=args.views, command=args.command,
                        template=args.template, objects=args.objects, oracle=args.oracle, perception=args.perception,
                        estimator=args.estimator, threshold=args.threshold,
                        size=tuple(args.size), cache_dir=None if args.no_cache else args.cache_dir,
                        progress=not args.no_progress)
    try:
        check_config(config)
    except DemoError as exc:
        usage_error(parser.prog, str(exc))
    try:
        summary = run_demo(config)
    except user_errors() as exc:
        usage_error(parser.prog, str(exc))
    success = summary["episode"]["success"]
    why = summary["why"]
    print(f"{summary['plan']['command']} -> {'SUCCEEDED' if success else 'FAILED'}{f' ({why})' if why else ''} in "
          f"{summary['total_wall_s']:.1f} s; report: {config.out / 'report.md'}")
    return 0 if success else 1


if __name__ == "__main__":
    raise SystemExit(main())
