"""Data-parallel training on JAX's own distribution: a 1-D device mesh, replicated state, sharded batches.

``DataParallel.create()`` builds a ``jax.sharding.Mesh`` over every device of every process (axis
``"data"``). Parameters and optimiser state are replicated (``NamedSharding(mesh, P())``); a batch
is split on its leading axis (``NamedSharding(mesh, P("data"))``), and ``jit`` partitions the train
step from those shardings (GSPMD: the batch means of the losses become all-reduces). On a single
device nothing moves and nothing is re-jitted: a one-device run is the same program as before.

Several hosts: every process calls ``initialize_distributed`` (``jax.distributed.initialize``)
before touching a device, then runs the same script; ``shard`` then takes this process's rows of
the global batch (``jax.make_array_from_process_local_data``), and only process 0 writes files.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from defcorn_agent.errors import DefcornAgentError

DATA_AXIS = "data"
#: Environment variables read by ``initialize_distributed`` when its arguments are None.
ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = (
    "DEFCORN_COORDINATOR", "DEFCORN_NUM_PROCESSES", "DEFCORN_PROCESS_ID")


class ParallelError(DefcornAgentError, ValueError):
    """A batch does not split evenly over the devices or processes, or the distributed settings are wrong."""


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
    """Join a multi-process JAX job; returns whether this process is now part of one.

    ``coordinator`` is "host:port" of process 0 (or "auto": let ``jax.distributed.initialize``
    detect SLURM / Open MPI / Kubernetes); None reads DEFCORN_COORDINATOR, DEFCORN_NUM_PROCESSES and
    DEFCORN_PROCESS_ID. Without a coordinator nothing happens (a single-process run). Call it
    before anything touches a device.
    """
    env = os.environ
    coordinator = coordinator or env.get(ENV_COORDINATOR) or None
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise ParallelError("--num-processes / --process-id need --coordinator (host:port of process 0)")
        return False
    if jax.distributed.is_initialized():
        return True
    if coordinator == "auto":
        jax.distributed.initialize()
        return True
    num_processes = num_processes if num_processes is not None else _env_int(ENV_NUM_PROCESSES)
    process_id = process_id if process_id is not None else _env_int(ENV_PROCESS_ID)
    if num_processes is None or process_id is None:
        raise ParallelError(f"coordinator {coordinator!r} needs the number of processes and this process's id "
                            f"(--num-processes / --process-id, or {ENV_NUM_PROCESSES} / {ENV_PROCESS_ID})")
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ParallelError(f"need 0 <= process id < number of processes, got {process_id} of {num_processes}")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    return True


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    try:
        return None if value in (None, "") else int(value)
    except ValueError:
        raise ParallelError(f"{name} must be an integer, got {value!r}") from None


@dataclasses.dataclass(frozen=True)
class DataParallel:
    """A 1-D mesh over ``devices`` (default: all of them, every process) and the two shardings used.

    ``active`` is False on a single device: then ``shard`` / ``replicate`` / ``jit_*`` leave arrays
    and functions as they are, so that a one-device run is the same computation as without a mesh.
    """

    mesh: Mesh

    @classmethod
    def create(cls, devices: list | None = None) -> DataParallel:
        return cls(Mesh(np.asarray(devices if devices is not None else jax.devices()), (DATA_AXIS,)))

    @property
    def num_devices(self) -> int:
        return self.mesh.size

    @property
    def active(self) -> bool:
        return self.num_devices > 1

    @property
    def is_main(self) -> bool:
        """Whether this process writes checkpoints, logs and progress (process 0)."""
        return jax.process_index() == 0

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    @property
    def sharded(self) -> NamedSharding:
        """Leading axis split over the devices, the rest whole."""
        return NamedSharding(self.mesh, PartitionSpec(DATA_AXIS))

    def local_batch_size(self, global_batch: int) -> int:
        """Rows of a global batch that this process loads; ParallelError unless it splits over every device."""
        if global_batch < 1 or global_batch % self.num_devices:
            raise ParallelError(f"the global batch size {global_batch} must be a positive multiple of the "
                                f"{self.num_devices} devices it is split over")
        return global_batch // jax.process_count()

    def replicate(self, tree: Any) -> Any:
        """The same full value on every device (each process passes the whole of every leaf)."""
        return tree if not self.active else jax.tree.map(lambda x: self._place(x, self.replicated, local=False), tree)

    def shard(self, tree: Any) -> Any:
        """A batch split on its leading axis. With several processes each passes its own rows (a
        ``local_batch_size`` share, in process order); arrays that are already global are resharded."""
        if not self.active:
            return jax.device_put(tree)
        for x in jax.tree.leaves(tree):
            if not (isinstance(x, jax.Array) and not x.is_fully_addressable):
                self.local_batch_size(np.shape(x)[0] * jax.process_count())
        return jax.tree.map(lambda x: self._place(x, self.sharded, local=True), tree)

    def _place(self, x, sharding: NamedSharding, local: bool):
        if jax.process_count() == 1 or (isinstance(x, jax.Array) and not x.is_fully_addressable):
            return jax.device_put(x, sharding)
        data = np.asarray(x)
        shape = (data.shape[0] * jax.process_count(),) + data.shape[1:] if local else data.shape
        return jax.make_array_from_process_local_data(sharding, data, shape)

    def jit_replicated(self, fn: Callable, static_argnames: tuple[str, ...] = ()) -> Callable:
        """``jit(fn)`` whose outputs (a new train state, metrics) are replicated; ``fn`` itself on one device.
        The inputs keep their own shardings (``replicate`` / ``shard`` them); compiled once per (fn, mesh)."""
        return fn if not self.active else _jit(fn, self.replicated, tuple(static_argnames))

    def jit_sharded(self, fn: Callable, static_argnames: tuple[str, ...] = ()) -> Callable:
        """``jit(fn)`` whose outputs (a generated batch) are split on their leading axis; ``fn`` on one device."""
        return fn if not self.active else _jit(fn, self.sharded, tuple(static_argnames))

    def agree(self, flag: bool) -> bool:
        """Process 0's ``flag`` on every process (a stop decision must be the same everywhere)."""
        if jax.process_count() == 1:
            return flag
        from jax.experimental import multihost_utils

        return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


@functools.cache
def _jit(fn: Callable, out_shardings: NamedSharding, static_argnames: tuple[str, ...]) -> Callable:
    return jax.jit(fn, out_shardings=out_shardings, static_argnames=static_argnames)


def to_host(tree: Any) -> Any:
    """numpy copies of a pytree's arrays; a replicated global array gives this process's copy."""
    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.sharding.is_fully_replicated:
                raise ParallelError(f"cannot fetch a sharded global array of shape {x.shape} to one host")
            return np.asarray(x.addressable_data(0))
        return jax.device_get(x)

    return jax.tree.map(get, tree)
