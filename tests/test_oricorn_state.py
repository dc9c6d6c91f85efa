"""ObjectState rigid motions: fields move correctly, compose, invert, batch and jit."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from defcorn_agent.oricorn.equivariant import wigner
from defcorn_agent.oricorn.state import ObjectState

TOL = 1e-5


def _rotations(n, seed):
    return jnp.asarray(Rotation.random(n, random_state=seed).as_matrix(), jnp.float32)


def _states(n, seed=0) -> ObjectState:
    kz, kc, kp = jax.random.split(jax.random.PRNGKey(seed), 3)
    return ObjectState(z=jax.random.normal(kz, (n, 8, 32)), c=jax.random.normal(kc, (n, 3)),
                       p=jax.random.normal(kp, (n, 32, 3)))


def _close(a: ObjectState, b: ObjectState, atol=TOL):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, atol=atol)


def test_transform_moves_each_field():
    s = jax.tree_util.tree_map(lambda x: x[0], _states(1))
    r, t = _rotations(1, 1)[0], jnp.array([0.3, -0.2, 1.0])
    moved = s.transform(r, t)
    np.testing.assert_allclose(moved.z, wigner(r) @ s.z, atol=TOL)
    np.testing.assert_allclose(moved.c, r @ s.c + t, atol=TOL)
    np.testing.assert_allclose(moved.p, s.p @ r.T + t, atol=TOL)
    assert moved.z.shape == (8, 32) and moved.c.shape == (3,) and moved.p.shape == (32, 3)


def test_transform_composes_and_inverts():
    s = _states(4)
    r1, r2 = _rotations(2, 2)
    t1, t2 = jnp.array([0.1, 0.2, 0.3]), jnp.array([-1.0, 0.5, 0.0])
    _close(s.transform(r1, t1).transform(r2, t2), s.transform(r2 @ r1, r2 @ t1 + t2))
    _close(s.transform(r1, t1).transform(r1.T, -r1.T @ t1), s)


def test_transform_batches_by_broadcast_vmap_and_jit():
    s = _states(5, seed=3)
    r = _rotations(5, 4)
    t = jax.random.normal(jax.random.PRNGKey(5), (5, 3))
    one_by_one = [jax.tree_util.tree_map(lambda x: x[i], s).transform(r[i], t[i]) for i in range(5)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *one_by_one)
    _close(s.transform(r, t), stacked)                                           # broadcast
    _close(jax.vmap(ObjectState.transform)(s, r, t), stacked)                    # vmap
    _close(jax.jit(lambda s, r, t: s.transform(r, t))(s, r, t), stacked)         # jit
    shared = s.transform(r[0], t[0])                                             # one motion, many objects
    third = jax.tree_util.tree_map(lambda x: x[2], s)
    _close(jax.tree_util.tree_map(lambda x: x[2], shared), third.transform(r[0], t[0]))
