"""The latent Panda: JAX forward kinematics against MuJoCo, and link states moved without re-encoding."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.model import encode, init_params
from defcorn_agent.planning.latent_robot import (
    LINK_NAMES, build_latent_robot, chain_body_names, forward_kinematics, link_geometry, link_states_batch,
    panda_kinematics, robot_capsules,
)
from defcorn_env import robot

BASE = np.array([0.1, -0.2, 0.4])


@pytest.fixture(scope="module")
def mujoco_panda():
    spec = robot.panda_spec()
    spec.body(robot.BASE_BODY).pos = tuple(BASE)
    model = spec.compile()
    return model, mujoco.MjData(model)


def test_forward_kinematics_matches_mujoco(mujoco_panda):
    model, data = mujoco_panda
    ids = [model.body(n).id for n in chain_body_names()]
    base = jnp.asarray(BASE, jnp.float32)
    fk = jax.jit(jax.vmap(lambda q: forward_kinematics(panda_kinematics(), q, base, jnp.eye(3))))
    lo, hi = robot.arm_joint_ranges().T
    qs = np.random.default_rng(0).uniform(lo, hi, (32, 7))
    rots, poss = fk(jnp.asarray(qs, jnp.float32))
    for q, r, p in zip(qs, np.asarray(rots), np.asarray(poss)):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(p, data.xpos[ids], atol=1e-5)
        np.testing.assert_allclose(r.reshape(-1, 9), data.xmat[ids], atol=1e-5)


def test_link_states_are_the_encoding_of_the_moved_links(mujoco_panda):
    """Moving the body-frame states by FK equals encoding each link's cloud where MuJoCo puts it."""
    model, data = mujoco_panda
    config = small_config()
    params = init_params(jax.random.PRNGKey(0), config)
    latent = build_latent_robot(params, config, BASE)
    q = np.array([0.4, -0.3, 0.2, -2.0, 0.5, 1.2, -0.6])
    states = jax.tree.map(lambda x: x[0], link_states_batch(latent, jnp.asarray(q[None], jnp.float32)))
    points, centroids, reps = link_geometry()[:3]
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    bodies = [f"panda0_link{i}" for i in range(8)] + [robot.HAND_BODY]
    assert len(bodies) == len(LINK_NAMES)
    for i, body in enumerate(bodies):
        b = model.body(body).id
        rot, pos = data.xmat[b].reshape(3, 3), data.xpos[b]
        world = lambda x: np.asarray(x) @ rot.T + pos  # noqa: E731
        np.testing.assert_allclose(np.asarray(states.c[i]), world(centroids[i]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(states.p[i]), world(reps[i]), atol=1e-5)
        as_world = lambda x: jnp.asarray(world(x), jnp.float32)  # noqa: E731
        direct = encode(params, as_world(points[i]), as_world(centroids[i]), as_world(reps[i]), config)
        scale = float(jnp.abs(direct.z).max())
        np.testing.assert_allclose(np.asarray(states.z[i]), np.asarray(direct.z), atol=2e-3 * scale)


def test_robot_capsules_hold_the_links_where_mujoco_puts_them(mujoco_panda):
    model, data = mujoco_panda
    q = np.array([0.4, -0.3, 0.2, -2.0, 0.5, 1.2, -0.6])
    segments, radii = robot_capsules(BASE, np.concatenate([q, [0.04, 0.04]]))   # an observation's qpos (9,)
    assert segments.shape == (len(LINK_NAMES), 2, 3) and radii.shape == (len(LINK_NAMES),)
    points = link_geometry()[0]
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    for i, body in enumerate([f"panda0_link{i}" for i in range(8)] + [robot.HAND_BODY]):
        b = model.body(body).id
        world = np.asarray(points[i]) @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
        a, ab = segments[i, 0], segments[i, 1] - segments[i, 0]
        t = np.clip((world - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
        distance = np.linalg.norm(world - (a + t[:, None] * ab), axis=1)
        assert distance.max() <= radii[i] + 1e-4, (body, distance.max(), radii[i])
