"""The optimiser of the training drivers: Adam after global-norm gradient clipping."""
from __future__ import annotations

import functools

import optax


@functools.lru_cache(maxsize=None)
def clipped_adam(learning_rate: float, grad_clip: float) -> optax.GradientTransformation:
    """Adam at ``learning_rate`` after clipping the gradients' global norm to ``grad_clip``.

    One object per setting: the optimiser is static metadata of a flax TrainState pytree, so a new one
    would make a jitted train step retrace and recompile for a resumed state.
    """
    return optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(learning_rate))
