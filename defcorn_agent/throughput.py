"""Training throughput without the compile: the first step of a run (which compiles) is timed apart."""
from __future__ import annotations

import time

import jax


class StepClock:
    """Wall clock of a training loop: ``tick(outputs)`` after every step (it waits for the first step's
    outputs, so that the compile ends inside the first step); :meth:`rate` and :meth:`summary` count the
    steps after the first one, at steady state."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.first_end: float | None = None
        self.steps = 0

    def tick(self, outputs) -> None:
        self.steps += 1
        if self.steps == 1:
            jax.block_until_ready(outputs)
            self.first_end = time.perf_counter()

    def rate(self, batch_size: int) -> float | None:
        """Samples per second over the steps after the first (None before a second step)."""
        if self.steps < 2:
            return None
        return (self.steps - 1) * batch_size / max(time.perf_counter() - self.first_end, 1e-9)

    def summary(self, batch_size: int, unit: str, outputs=None) -> dict:
        """``seconds`` (the whole run), ``first_step_s`` (with the compile) and ``<unit>_per_s`` (steady
        state); ``outputs`` of the last step are waited for first."""
        if outputs is not None:
            jax.block_until_ready(outputs)
        first = None if self.first_end is None else self.first_end - self.start
        return {"seconds": time.perf_counter() - self.start, "first_step_s": first, f"{unit}_per_s": self.rate(batch_size)}
