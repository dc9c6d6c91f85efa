"""DEF-oriON (f_occ surface points): exact bound rules, clouds, and agreement / speed beside the latent checker."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.model import init_params
from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.planning.collision import CollisionChecker, make_obstacles
from defcorn_agent.planning.latent_robot import build_latent_robot, link_states_batch
from defcorn_agent.planning.orion import OrionChecker
from defcorn_agent.planning.scene import oracle_states, split_boxes, true_objects
from defcorn_env import robot
from defcorn_env.tasks.motion import OBS_BOXES
from defcorn_env.tasks.reach import robot_contacts

CONFIG = small_config()


def test_bound_rules_and_cloud_shapes():
    params = init_params(jax.random.PRNGKey(2), CONFIG)
    latent = build_latent_robot(params, CONFIG, (0.0, 0.0, 1.0))
    home = robot.HOME_QPOS[None]
    hand = jax.tree.map(lambda x: x[0, -1], link_states_batch(latent, jnp.asarray(home, jnp.float32)))
    far = jax.tree.map(lambda x: x[None], hand.transform(jnp.eye(3), jnp.array([5.0, 5.0, 5.0]) - hand.c))
    free = OrionChecker(params, CONFIG, latent, make_obstacles(far, [0.1]), num_points=64)
    assert free.link_clouds.shape == (9, 64, 3) and free.object_clouds.shape == (1, 64, 3)
    assert not free(home)[0] and free.logits(home)[0] == -np.inf
    buried = make_obstacles(far, [0.1], box_centers=[np.asarray(hand.c)], box_halves=[[0.6, 0.6, 0.6]])
    assert OrionChecker(params, CONFIG, latent, buried, num_points=64)(home)[0]


def test_agreement_and_time_beside_the_latent_checker():
    params, config, _ = load_weights()
    env = gym.make("defcorn/MotionPlan-v0", num_views=2, height=32, width=32).unwrapped
    obs, info = env.reset(seed=0)
    objects = true_objects(info["object_specs"], info["object_poses"])
    centres, halves = split_boxes(obs[OBS_BOXES])
    obstacles = make_obstacles(oracle_states(params, config, objects), objects.radius, box_centers=centres,
                               box_halves=halves, max_objects=7, max_solids=9)
    latent = build_latent_robot(params, config, env.scene.robot_base)
    lo, hi = robot.arm_joint_ranges().T
    rng = np.random.default_rng(0)
    qs = np.clip(env.start + rng.normal(0, 0.3, (128, 7)), lo, hi)
    truth = np.array([robot_contacts(env.built, env.data, q).scene for q in qs])
    rates, seconds = {}, {}
    for name, checker in (("oricorn", CollisionChecker(params, config, latent, obstacles)),
                          ("orion", OrionChecker(params, config, latent, obstacles))):
        checker(qs[:64])  # compile
        start = time.perf_counter()
        pred = checker(qs)
        seconds[name] = time.perf_counter() - start
        rates[name] = float(np.mean(pred == truth))
    env.close()
    print(f"agreement with MuJoCo {rates}, seconds per 128 configurations {seconds}")
    assert rates["orion"] >= 0.8 and seconds["orion"] > seconds["oricorn"]
