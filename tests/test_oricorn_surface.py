"""Surface clouds sampled from f_occ: on the level set of an analytic occupancy, batched, and degenerate."""
import functools

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.estimator.metrics import oriented_box
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.oricorn.surface import occupancy_point_cloud


def _sphere_occ(radius):
    return lambda state, q: 40.0 * (radius - jnp.linalg.norm(q - state.c, axis=-1)) / radius


def test_occupancy_point_cloud_recovers_a_sphere():
    centre, radius = jnp.array([0.4, -0.1, 0.05]), 0.05
    state = ObjectState(z=jnp.zeros((8, 4)), c=centre, p=jnp.tile(centre, (4, 1)) + jnp.eye(4, 3) * 0.01)
    sample = jax.jit(functools.partial(occupancy_point_cloud, _sphere_occ(radius), num_points=2048))
    pts = np.asarray(sample(state, jax.random.PRNGKey(0)))
    assert pts.shape == (2048, 3) and np.isfinite(pts).all()
    np.testing.assert_allclose(np.linalg.norm(pts - np.asarray(centre), axis=1), radius, atol=1e-4)
    box = oriented_box(pts)
    np.testing.assert_allclose(box.centre, centre, atol=2e-3)
    np.testing.assert_allclose(box.extents, 2 * radius, atol=3e-3)
    # Without the Newton projection the points stay within a cell of the surface.
    raw = np.asarray(occupancy_point_cloud(_sphere_occ(radius), state, jax.random.PRNGKey(1),
                                             num_points=256, projection_steps=0))
    cell = 2 * 0.15 / 32
    assert np.abs(np.linalg.norm(raw - np.asarray(centre), axis=1) - radius).max() < 1.5 * np.sqrt(3) * cell
    assert np.abs(np.linalg.norm(raw - np.asarray(centre), axis=1) - radius).max() > 1e-3
    # Batched over states (vmap) inside the same jitted sampler.
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), state, state.transform(jnp.eye(3), jnp.ones(3)))
    both = np.asarray(jax.vmap(sample, in_axes=(0, None))(batch, jax.random.PRNGKey(2)))
    np.testing.assert_allclose(np.linalg.norm(both[1] - np.asarray(centre) - 1.0, axis=1), radius, atol=1e-4)


def test_occupancy_point_cloud_of_empty_occupancy_collapses_to_c():
    state = ObjectState(z=jnp.zeros((8, 4)), c=jnp.array([0.1, 0.2, 0.3]), p=jnp.zeros((4, 3)))
    pts = occupancy_point_cloud(lambda s, q: -jnp.ones(q.shape[0]), state, jax.random.PRNGKey(0), num_points=16)
    np.testing.assert_allclose(pts, np.tile([0.1, 0.2, 0.3], (16, 1)))
    assert oriented_box(pts).volume == 0.0
