"""What the fingers and the target do during each env action of a PickPlace-v0 episode: the evidence of a
failure census (``defcorn-eval pickplace`` rows, ``benchmarks/pickplace_census.py``).

:class:`GripTrace` is installed as MuJoCo's control callback (``mujoco.set_mjcb_control``) for the length of
one action and samples every ``every``-th physics step: whether both fingers touch the target, the normal
force (N) the fingers press it with, the hand's linear acceleration (m/s^2, from its velocity between
samples) and the target's position in the hand's frame. :meth:`GripTrace.summary` condenses one action.
The callback is process-wide: the trace is only ever installed while an action runs in that process.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

from defcorn_env import robot

__all__ = ["GripTrace", "traced"]


@dataclass
class GripTrace:
    """Samples of one action (module docstring) for the target body ``target`` of ``model``."""

    model: mujoco.MjModel
    target: int  # body id of the commanded object
    every: int = 4  # physics steps between samples
    held: list[bool] = field(default_factory=list)
    force: list[float] = field(default_factory=list)  # N, both fingers with the target
    accel: list[float] = field(default_factory=list)  # m/s^2, the hand
    in_hand: list[np.ndarray] = field(default_factory=list)  # (3,) m, target centroid in the hand frame

    def __post_init__(self):
        self._fingers = {self.model.body(name).id for name in robot.FINGER_BODIES}
        self._hand = self.model.body(robot.HAND_BODY).id
        self._calls, self._velocity = 0, None
        self._force6 = np.zeros(6)
        self._twist = np.zeros(6)

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._calls += 1
        if self._calls % self.every:
            return
        touched, force = set(), 0.0
        for i in range(data.ncon):
            contact = data.contact[i]
            b1, b2 = model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2]
            other = b2 if b1 == self.target else b1 if b2 == self.target else None
            if other in self._fingers:
                touched.add(other)
                mujoco.mj_contactForce(model, data, i, self._force6)
                force += abs(self._force6[0])
        self.held.append(touched == self._fingers)
        self.force.append(force)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self._hand, self._twist, 0)
        velocity = self._twist[3:].copy()
        if self._velocity is not None:
            self.accel.append(float(np.linalg.norm(velocity - self._velocity)) / (self.every * model.opt.timestep))
        self._velocity = velocity
        rotation = data.xmat[self._hand].reshape(3, 3)
        self.in_hand.append(rotation.T @ (data.xipos[self.target] - data.xpos[self._hand]))

    def summary(self) -> dict:
        """One action: samples, share of samples held, the grip force while held (5th percentile and median,
        N: contacts within MuJoCo's margin touch with no force), the hand's largest acceleration (m/s^2) and
        how far the target moved in the hand while held (m)."""
        held = np.asarray(self.held, bool)
        out = {"samples": int(len(held)), "held_share": round(float(held.mean()), 3) if len(held) else None,
               "held_end": bool(held[-1]) if len(held) else None,
               "max_hand_accel": round(max(self.accel), 2) if self.accel else None}
        if held.any():
            force = np.asarray(self.force)[held]
            moved = np.asarray(self.in_hand)[held]
            out |= {"p05_grip_N": round(float(np.percentile(force, 5)), 1),
                    "median_grip_N": round(float(np.median(force)), 1),
                    "slip_m": round(float(np.linalg.norm(moved - moved[0], axis=1).max()), 4)}
        return out


@contextlib.contextmanager
def traced(trace: GripTrace):
    """Install ``trace`` as MuJoCo's control callback for the block."""
    mujoco.set_mjcb_control(trace)
    try:
        yield trace
    finally:
        mujoco.set_mjcb_control(None)
