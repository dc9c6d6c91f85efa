"""Sharded dataset storage: npz shards written atomically, a JSON manifest, resumable generation.

A dataset is a folder::

    manifest.json        kind, seed, shard count and size, the generator's config
    shard-00000.npz      one dict of arrays, leading axis = items (shard_size of them)
    ...

Each shard is a pure function of (manifest, shard index), so a generator killed mid-run and
started again writes exactly the missing shards; a shard appears under its final name only once
it is complete (written to a temporary name, then renamed). Several generator processes (ranks)
share one folder: rank r of W writes shards r, r + W, r + 2W, ... (``rank_shards``).
"""
from __future__ import annotations

import json
import os
import queue
import threading
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from defcorn_env.errors import DefcornEnvError

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1


class DatasetError(DefcornEnvError):
    """A dataset folder is missing, corrupt, or does not match the requested generator."""


@dataclass(frozen=True)
class Manifest:
    """What a dataset folder holds and how it was generated (written once, checked on resume)."""

    kind: str
    seed: int
    num_shards: int
    shard_size: int
    config: dict[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION

    def __post_init__(self) -> None:  # as JSON stores it (tuples -> lists), so that resumes compare equal
        object.__setattr__(self, "config", json.loads(json.dumps(self.config)))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Manifest":
        try:
            return cls(**json.loads(text))
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"unreadable manifest: {exc}") from exc

    @property
    def num_items(self) -> int:
        return self.num_shards * self.shard_size


def shard_path(root: str | Path, index: int) -> Path:
    return Path(root) / f"shard-{index:05d}.npz"


def rank_shards(indices: Sequence[int], rank: int, world_size: int) -> list[int]:
    """The part of ``indices`` that process ``rank`` of ``world_size`` handles: every world_size-th, from rank."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise DatasetError(f"need 0 <= rank < world size, got rank {rank} of {world_size}")
    return list(indices)[rank::world_size]


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_shard(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays (equal leading axis) as an uncompressed npz under `path`, atomically."""
    sizes = {k: np.shape(v)[0] if np.ndim(v) else None for k, v in arrays.items()}
    if len(set(sizes.values())) != 1 or None in sizes.values():
        raise DatasetError(f"shard arrays need one common leading axis, got {sizes}")
    path = Path(path)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})

    _atomic_write(path, write)


def read_shard(path: str | Path, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Load a shard (all keys, or only `keys`); raises DatasetError if it is missing or corrupt."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in (keys if keys is not None else f.files)}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"cannot read shard {path}: {exc}") from exc


def shard_complete(path: Path) -> bool:
    """Whether `path` is a complete shard (a readable zip whose members pass their CRC check)."""
    try:
        with zipfile.ZipFile(path) as z:
            return bool(z.namelist()) and z.testzip() is None
    except (OSError, zipfile.BadZipFile):
        return False


def open_dataset(root: str | Path, manifest: Manifest, shards: Sequence[int] | None = None) -> Path:
    """Create `root` with `manifest`, or check that an existing one matches it (resume), and delete the
    temporary files left by killed writers of `shards` (default: all; other ranks' stay untouched).

    Raises DatasetError if `root` holds a different dataset (other kind, seed, config or sizes).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / MANIFEST_NAME
    if path.exists():
        existing = load_manifest(root)
        if existing != manifest:
            raise DatasetError(f"{root} holds another dataset ({existing.kind}, seed {existing.seed}, "
                               f"{existing.num_shards}x{existing.shard_size}); use a new folder")
    else:
        _atomic_write(path, lambda tmp: tmp.write_text(manifest.to_json()))
    mine = None if shards is None else {shard_path(root, i).name for i in shards}
    for stale in root.glob(".shard-*.npz.*.tmp"):  # ".<shard name>.<pid>.tmp" of _atomic_write
        if mine is None or stale.name[1:stale.name.index(".npz") + 4] in mine:
            stale.unlink(missing_ok=True)
    return root


def load_manifest(root: str | Path) -> Manifest:
    path = Path(root) / MANIFEST_NAME
    if not path.exists():
        raise DatasetError(f"no dataset at {root} ({MANIFEST_NAME} missing)")
    return Manifest.from_json(path.read_text())


def missing_shards(root: str | Path, manifest: Manifest, shards: Sequence[int] | None = None) -> list[int]:
    """Indices among `shards` (default: all) without a complete shard file."""
    indices = range(manifest.num_shards) if shards is None else shards
    return [i for i in indices if not shard_complete(shard_path(root, i))]


@dataclass(frozen=True)
class GenerationReport:
    written: int          # shards written by this call
    missing: int          # shards (of those asked for) still missing afterwards
    seconds: float
    items_per_second: float
    shards_written: tuple[int, ...] = ()


def generate_shards(
    root: str | Path,
    manifest: Manifest,
    make_shard: Callable[[int], Mapping[str, np.ndarray]],
    minutes: float | None = None,
    shards: Sequence[int] | None = None,
    unit: str = "items",
    progress: bool = True,
) -> GenerationReport:
    """Write every missing shard of `shards` (default all), in order, with `make_shard(index)`.

    Stops after the shard during which `minutes` ran out (None: no limit); run it again to resume.
    """
    from tqdm import tqdm

    root = open_dataset(root, manifest, shards)
    todo = missing_shards(root, manifest, shards)
    start, written = time.perf_counter(), []
    with tqdm(total=len(todo) * manifest.shard_size, unit=unit, unit_scale=True, disable=not progress,
              desc=f"{manifest.kind} -> {root.name}") as bar:
        for index in todo:
            write_shard(shard_path(root, index), make_shard(index))
            written.append(index)
            bar.update(manifest.shard_size)
            if minutes is not None and time.perf_counter() - start >= 60 * minutes:
                break
    seconds = time.perf_counter() - start
    return GenerationReport(len(written), len(todo) - len(written), seconds,
                            len(written) * manifest.shard_size / max(seconds, 1e-9), tuple(written))


class ShardLoader:
    """Streams complete shards of a dataset as batches of JAX arrays.

    Holds at most `buffer_shards` shards in memory, shuffles items within that buffer and the
    shard order per epoch (seeded), and loads the next shard on a background thread.

    Args:
        root: dataset folder; batch_size: items per batch; keys: arrays to load (default all);
        shuffle/seed: shuffling; repeat: cycle forever (a new order each epoch);
        buffer_shards: shards mixed together when shuffling; device_put: yield jax arrays
        (False: numpy); part: (rank, world size): read only ``rank_shards`` of the complete shards
        (each training process its own).
    """

    def __init__(self, root: str | Path, batch_size: int, keys: Sequence[str] | None = None,
                 shuffle: bool = True, seed: int = 0, repeat: bool = False, buffer_shards: int = 2,
                 device_put: bool = True, part: tuple[int, int] = (0, 1)):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.root, self.manifest = Path(root), load_manifest(root)
        complete = [i for i in range(self.manifest.num_shards) if shard_complete(shard_path(root, i))]
        self.shards = rank_shards(complete, *part)
        if not self.shards:
            raise DatasetError(f"{root} has no complete shards yet" if not complete else
                               f"{root} has {len(complete)} complete shards: none for part {part[0]} of {part[1]}")
        self.batch_size, self.keys, self.shuffle = batch_size, keys, shuffle
        self.seed, self.repeat, self.buffer_shards, self.device_put = seed, repeat, buffer_shards, device_put

    @property
    def num_items(self) -> int:
        return len(self.shards) * self.manifest.shard_size

    def _shard_order(self) -> Iterator[int]:
        epoch = 0
        while True:
            order = list(self.shards)
            if self.shuffle:
                np.random.default_rng([self.seed, epoch]).shuffle(order)
            yield from order
            epoch += 1
            if not self.repeat:
                return

    def _prefetched(self) -> Iterator[dict[str, np.ndarray]]:
        q: queue.Queue = queue.Queue(maxsize=2)
        done = object()

        def worker():
            try:
                for index in self._shard_order():
                    q.put(read_shard(shard_path(self.root, index), self.keys))
                q.put(done)
            except BaseException as exc:  # surfaced in the consumer thread
                q.put(exc)

        threading.Thread(target=worker, daemon=True).start()
        while (item := q.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rng = np.random.default_rng(self.seed)
        size = lambda arrays: len(next(iter(arrays.values()))) if arrays else 0  # noqa: E731
        buffer: dict[str, np.ndarray] = {}
        shards = self._prefetched()
        exhausted = False
        while True:
            while not exhausted and size(buffer) < self.buffer_shards * self.manifest.shard_size:
                shard = next(shards, None)
                if shard is None:
                    exhausted = True
                    break
                buffer = {k: np.concatenate([buffer[k], v]) if buffer else v for k, v in shard.items()}
                if self.shuffle:
                    perm = rng.permutation(size(buffer))
                    buffer = {k: v[perm] for k, v in buffer.items()}
            if size(buffer) < self.batch_size:
                return
            batch = {k: v[:self.batch_size] for k, v in buffer.items()}
            buffer = {k: v[self.batch_size:] for k, v in buffer.items()}
            yield self._to_device(batch)

    def _to_device(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        if not self.device_put:
            return batch
        import jax

        return {k: (jax.device_put(v) if v.dtype.kind in "biuf" else v) for k, v in batch.items()}
