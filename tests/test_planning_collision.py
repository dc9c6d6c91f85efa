"""The latent collision checker: radius rules, hypotheses, padding, and agreement with MuJoCo."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import itertools

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.model import init_params
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.planning.collision import CollisionChecker, box_faces, make_obstacles
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_agent.planning.latent_robot import build_latent_robot, link_states_batch
from defcorn_agent.planning.scene import oracle_states, split_boxes, true_objects
from defcorn_env import robot
from defcorn_env.tasks.motion import OBS_BOXES
from defcorn_env.tasks.reach import robot_contacts

CONFIG = small_config()


@pytest.fixture(scope="module")
def untrained():
    params = init_params(jax.random.PRNGKey(1), CONFIG)
    return params, build_latent_robot(params, CONFIG, (0.0, 0.0, 1.0))


def _objects_at(latent, centres) -> ObjectState:
    """Copies of the gripper's state (at HOME) moved to ``centres`` (K, 3): realistic z, known positions."""
    grip = jax.tree.map(lambda x: x[0, -1], link_states_batch(latent, jnp.asarray(robot.HOME_QPOS[None], jnp.float32)))
    shift = jnp.asarray(centres, jnp.float32) - grip.c
    return ObjectState(z=jnp.broadcast_to(grip.z, (len(centres),) + grip.z.shape), c=grip.c + shift,
                       p=grip.p[None] + shift[:, None])


def test_box_planes_support_the_box():
    half = np.array([0.1, 0.2, 0.3])
    points, normals = box_faces([[1.0, 2.0, 3.0]], [half])
    assert points.shape == normals.shape == (1, 26, 3)
    corners = np.array(list(itertools.product(*[(-h, h) for h in half]))) + [1.0, 2.0, 3.0]
    heights = np.einsum("cpd,pd->cp", corners[:, None] - points[0][None], normals[0])      # (8 corners, 26)
    assert np.all(heights <= 1e-6) and np.allclose(heights.max(axis=0), 0.0, atol=1e-6)  # every plane touches
    with pytest.raises(PlanningInputError):
        box_faces([[0.0, 0.0, 0.0]], [[0.1, 0.0, 0.1]])


def test_radius_rules_decide_far_and_buried_configurations(untrained):
    """Whatever the weights say: far objects and faces are free, a link deep inside a box collides."""
    params, latent = untrained
    far = _objects_at(latent, [[5.0, 5.0, 5.0]])
    home = robot.HOME_QPOS[None]
    free = CollisionChecker(params, CONFIG, latent, make_obstacles(far, [0.2]))
    assert not free(home)[0] and free.logits(home)[0] == -np.inf
    hand = jax.tree.map(lambda x: x[0, -1], link_states_batch(latent, jnp.asarray(home, jnp.float32))).c
    buried = make_obstacles(far, [0.2], box_centers=[np.asarray(hand)], box_halves=[[0.6, 0.6, 0.6]])
    assert CollisionChecker(params, CONFIG, latent, buried).logits(home)[0] == np.inf


def test_a_configuration_is_free_only_if_free_for_every_hypothesis(untrained):
    params, latent = untrained
    qs = np.random.default_rng(0).uniform(*robot.arm_joint_ranges().T, (16, 7))
    near = np.array([[0.3, 0.0, 1.4], [0.4, 0.1, 1.3]])
    hyp = [_objects_at(latent, near + d) for d in ([0, 0, 0], [0.05, -0.05, 0.02])]
    both = jax.tree.map(lambda *x: jnp.stack(x), *hyp)
    logits = [CollisionChecker(params, CONFIG, latent, make_obstacles(s, [0.15, 0.15])).logits(qs) for s in hyp]
    joint = CollisionChecker(params, CONFIG, latent, make_obstacles(both, np.full((2, 2), 0.15))).logits(qs)
    assert np.isfinite(joint).any()  # some pairs were decided by f_col, not by the radius rules
    np.testing.assert_allclose(joint, np.maximum(*logits), rtol=1e-5, atol=1e-5)


def test_padding_leaves_the_logits_unchanged(untrained):
    params, latent = untrained
    qs = np.random.default_rng(1).uniform(*robot.arm_joint_ranges().T, (8, 7))
    objects = _objects_at(latent, [[0.3, 0.0, 1.4], [0.4, 0.1, 1.2]])
    boxes = dict(box_centers=[[0.5, 0.0, 1.0]], box_halves=[[0.2, 0.3, 0.01]])
    plain = make_obstacles(objects, [0.15, 0.15], **boxes)
    padded = make_obstacles(objects, [0.15, 0.15], **boxes, max_objects=5, max_solids=4)
    a = CollisionChecker(params, CONFIG, latent, plain).logits(qs)
    b = CollisionChecker(params, CONFIG, latent, padded).logits(qs)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_agreement_with_mujoco_on_sampled_configurations():
    params, config, _ = load_weights()
    env = gym.make("defcorn/MotionPlan-v0", num_views=2, height=32, width=32).unwrapped
    rng = np.random.default_rng(0)
    lo, hi = robot.arm_joint_ranges().T
    truth, pred = [], []
    for seed in range(2):
        obs, info = env.reset(seed=seed)
        objects = true_objects(info["object_specs"], info["object_poses"])
        centres, halves = split_boxes(obs[OBS_BOXES])
        obstacles = make_obstacles(oracle_states(params, config, objects), objects.radius, box_centers=centres,
                                   box_halves=halves, max_objects=7, max_solids=9)
        checker = CollisionChecker(params, config, build_latent_robot(params, config, env.scene.robot_base), obstacles)
        qs = np.concatenate([rng.uniform(lo, hi, (96, 7)), np.clip(env.start + rng.normal(0, 0.3, (96, 7)), lo, hi)])
        pred.append(checker(qs))
        truth.append([robot_contacts(env.built, env.data, q).scene for q in qs])
    env.close()
    truth, pred = np.concatenate(truth), np.concatenate(pred)
    rate = float(np.mean(truth == pred))
    print(f"checker vs MuJoCo: agreement {rate:.3f}, collision recall {pred[truth].mean():.3f}, "
          f"free recall {(~pred[~truth]).mean():.3f} on {len(truth)} configurations")
    assert rate >= 0.9
