"""The training drivers' optimiser: clipped Adam, one object per setting."""
import jax.numpy as jnp
import numpy as np

from defcorn_agent.optim import clipped_adam


def test_one_object_per_setting():
    assert clipped_adam(1e-3, 1.0) is clipped_adam(1e-3, 1.0)
    assert clipped_adam(1e-3, 1.0) is not clipped_adam(1e-3, 0.5)


def test_gradients_are_clipped_before_adam():
    tx = clipped_adam(0.1, 1.0)
    params = {"w": jnp.zeros(3)}
    updates, _ = tx.update({"w": jnp.array([30.0, 40.0, 0.0])}, tx.init(params), params)
    np.testing.assert_allclose(updates["w"], [-0.1, -0.1, 0.0], atol=1e-6)  # Adam's first step: -lr * sign
