"""Picture of the planners at work: a shelf motion plan as a strip of frames, and a chosen grasp.

    python examples/plan_motion.py --out report/plan.png                 # shipped oriCORN weights
    python examples/plan_motion.py --weights runs/oricorn/weights --out report/plan.png
    python examples/plan_motion.py --untrained --out report/plan_untrained.png   # smoke run: MuJoCo as the checker

Row 0: MotionPlan-v0 (oracle states, latent collision checker): frames along the planned path seen
by one of the scene's cameras, the end-effector trace of the whole path drawn in each (start green,
goal red, the current node white), and the env's verdict on the true geometry. Row 1: Grasp-v0: the
robot at the chosen grasp, the fingertip segment, the two f_occ contacts and their outward normals.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import gymnasium as gym
import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from defcorn_agent.oricorn.config import small_config  # noqa: E402
from defcorn_agent.oricorn.model import init_params  # noqa: E402
from defcorn_agent.oricorn.weights import load_weights  # noqa: E402
from defcorn_agent.planning.collision import CollisionChecker, make_obstacles  # noqa: E402
from defcorn_agent.planning.errors import PlanningError  # noqa: E402
from defcorn_agent.planning.grasp import GraspConfig, plan_grasp  # noqa: E402
from defcorn_agent.planning.ik import PandaIK  # noqa: E402
from defcorn_agent.planning.latent_robot import build_latent_robot  # noqa: E402
from defcorn_agent.planning.motion import plan_motion  # noqa: E402
from defcorn_agent.planning.scene import oracle_states, split_boxes, true_objects  # noqa: E402
from defcorn_agent.visualize import draw_grasp, draw_path, save_image_figure  # noqa: E402
from defcorn_env import robot  # noqa: E402
from defcorn_env.render import SceneRenderer  # noqa: E402
from defcorn_env.tasks.grasp import OBS_TARGET_POSITION  # noqa: E402
from defcorn_env.tasks.motion import OBS_BOXES, OBS_GOAL_QPOS, densify  # noqa: E402
from defcorn_env.tasks.reach import robot_contacts  # noqa: E402

H, W = 240, 320


def _obstacles(params, config, obs, info):
    objects = true_objects(info["object_specs"], info["object_poses"])
    centres, halves = split_boxes(obs[OBS_BOXES])
    return objects, make_obstacles(oracle_states(params, config, objects), objects.radius, box_centers=centres,
                                   box_halves=halves, max_objects=16, max_solids=9)


def _view(built, data, renderer: SceneRenderer, camera: str):
    mujoco.mj_forward(built.model, data)
    views = renderer.render(data, [camera])
    return views.rgb[0], views.intrinsics[0], views.extrinsics[0]


def motion_row(axes, params, config, args) -> str:
    """Frames along the planned path into ``axes``; returns the row's caption."""
    env = gym.make("defcorn/MotionPlan-v0", height=H, width=W, num_views=2).unwrapped
    obs, info = env.reset(seed=args.seed)
    if args.untrained:
        def checker(qs):
            return np.array([robot_contacts(env.built, env.data, q, margin=0.005).scene for q in qs])
        label = "checker: MuJoCo (smoke run)"
    else:
        _, obstacles = _obstacles(params, config, obs, info)
        checker = CollisionChecker(params, config, build_latent_robot(params, config, env.scene.robot_base), obstacles)
        label = "checker: oriCORN f_col / f_plane (oracle states)"
    plan = plan_motion(checker, obs["qpos"][:7], obs[OBS_GOAL_QPOS])
    report = env.check_path(plan.action())
    nodes = densify(plan.path, 200)
    built, data = env.built, env.data
    site = built.model.site(robot.EE_SITE).id
    trace = []
    for q in nodes:
        data.qpos[built.arm_qpos] = q
        mujoco.mj_kinematics(built.model, data)
        trace.append(data.site_xpos[site].copy())
    trace = np.array(trace)
    renderer = SceneRenderer(built.model, H, W, built.geom_instance)
    for ax, i in zip(axes, np.linspace(0, len(nodes) - 1, len(axes)).astype(int)):
        data.qpos[built.arm_qpos] = nodes[i]
        rgb, intr, extr = _view(built, data, renderer, built.camera_names[0])
        ax.imshow(rgb)
        draw_path(ax, trace, i, intr, extr)
        ax.set_title(f"node {i} / {len(nodes) - 1}", fontsize=7)
    renderer.close()
    env.close()
    return (f"MotionPlan-v0 seed {args.seed}, {label}: {len(plan.path)} waypoints in {plan.seconds:.1f} s; "
            f"true geometry: {'collision-free' if report.success else f'{report.nodes_in_collision} nodes hit'}")


def grasp_row(ax, params, config, args):
    env = gym.make("defcorn/Grasp-v0", height=H, width=W, num_views=2).unwrapped
    obs, info = env.reset(seed=args.seed)
    built, data = env._built, env.data
    objects, obstacles = _obstacles(params, config, obs, info)
    k = int(np.argmin(np.linalg.norm(objects.centroids - obs[OBS_TARGET_POSITION], axis=1)))
    renderer = SceneRenderer(built.model, H, W, built.geom_instance)
    latent = build_latent_robot(params, config, env.scene.robot_base)
    grasp = GraspConfig(num_samples=args.grasp_samples, gripper_check=args.gripper_check)
    approach = CollisionChecker(params, config, latent, obstacles.without([k]))  # the gripper: plan_grasp checks it
    try:
        chosen = plan_grasp(params, config, latent, obstacles, [k], float(objects.radius[k]),
                            PandaIK(env.scene.robot_base), obs["qpos"][:7], grasp, approach)
    except PlanningError as exc:
        rgb, _, _ = _view(built, data, renderer, built.camera_names[0])
        ax.imshow(rgb)
        ax.set_title(f"{env.command.text}  no grasp: {exc}", fontsize=7, loc="left")
    else:
        data.qpos[built.arm_qpos] = chosen.configurations["grasp"]
        rgb, intr, extr = _view(built, data, renderer, built.camera_names[0])
        ax.imshow(rgb)
        draw_grasp(ax, chosen.pose, chosen.contacts, chosen.normals, intr, extr)
        ax.set_title(f"{env.command.text}  grasp score {chosen.score:.2f} "
                     f"({chosen.collision_free} free of the best {grasp.keep})", fontsize=7, loc="left")
    renderer.close()
    env.close()


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--untrained", action="store_true", help="random small networks; MuJoCo checks the motion")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--grasp-samples", type=int, default=8192)
    parser.add_argument("--gripper-check", choices=("col", "occ"), default="occ",
                        help="open gripper vs objects by f_col (paper) or f_occ at its surface points (default)")
    parser.add_argument("--out", type=Path, default=Path("report/plan.png"))
    args = parser.parse_args(argv)
    if args.untrained:
        config = small_config()
        params = init_params(jax.random.PRNGKey(args.seed), config)
    else:
        params, config, _ = load_weights(args.weights)
    fig = plt.figure(figsize=(2.4 * args.frames, 4.6))
    grid = fig.add_gridspec(2, args.frames, height_ratios=(1, 1.6))
    caption = motion_row([fig.add_subplot(grid[0, i]) for i in range(args.frames)], params, config, args)
    fig.suptitle(caption, fontsize=8)
    grasp_row(fig.add_subplot(grid[1, :]), params, config, args)
    return save_image_figure(fig, args.out, H, W, dpi=130)


if __name__ == "__main__":
    print(main())
