"""Shard storage: atomic writes, manifests, resuming after a kill, streaming batches."""
import numpy as np
import pytest

from defcorn_env.datagen import storage
from defcorn_env.datagen.storage import (
    DatasetError, Manifest, ShardLoader, generate_shards, missing_shards, rank_shards, read_shard, shard_path,
    write_shard,
)

MANIFEST = Manifest(kind="toy", seed=3, num_shards=5, shard_size=4, config={"size": (2, 3)})


def toy_shard(index: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([MANIFEST.seed, index])
    ids = index * MANIFEST.shard_size + np.arange(MANIFEST.shard_size)
    return {"id": ids, "x": rng.normal(size=(MANIFEST.shard_size, 2, 3)).astype(np.float32)}


def test_round_trip_and_common_leading_axis(tmp_path):
    arrays = toy_shard(0)
    write_shard(tmp_path / "a.npz", arrays)
    back = read_shard(tmp_path / "a.npz")
    assert set(back) == {"id", "x"} and np.array_equal(back["x"], arrays["x"])
    with pytest.raises(DatasetError, match="leading axis"):
        write_shard(tmp_path / "b.npz", {"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(DatasetError, match="cannot read"):
        read_shard(tmp_path / "missing.npz")


def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken_savez(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(storage.np, "savez", broken_savez)
    with pytest.raises(OSError):
        write_shard(tmp_path / "shard-00000.npz", toy_shard(0))
    assert list(tmp_path.iterdir()) == []


def test_manifest_json_round_trip_and_mismatch(tmp_path):
    assert Manifest.from_json(MANIFEST.to_json()) == MANIFEST
    storage.open_dataset(tmp_path, MANIFEST)
    storage.open_dataset(tmp_path, MANIFEST)  # same generator: resume is allowed
    with pytest.raises(DatasetError, match="another dataset"):
        storage.open_dataset(tmp_path, Manifest("toy", 4, 5, 4, {"size": [2, 3]}))
    with pytest.raises(DatasetError, match="no dataset"):
        ShardLoader(tmp_path / "nowhere", 2)


def test_resume_after_interruption_writes_only_missing_shards(tmp_path):
    calls = []

    def dies_at_third(index):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process is stopped in the middle of shard 2
        calls.append(index)
        return toy_shard(index)

    with pytest.raises(KeyboardInterrupt):
        generate_shards(tmp_path, MANIFEST, dies_at_third, progress=False)
    assert calls == [0, 1] and missing_shards(tmp_path, MANIFEST) == [2, 3, 4]
    shard_path(tmp_path, 3).write_bytes(b"PK\x03\x04 truncated")  # a corrupt file counts as missing
    (tmp_path / ".shard-00002.npz.999.tmp").write_bytes(b"left by a killed writer")

    resumed = []
    report = generate_shards(tmp_path, MANIFEST, lambda i: resumed.append(i) or toy_shard(i), progress=False)
    assert resumed == [2, 3, 4] and report.written == 3 and report.missing == 0
    assert not list(tmp_path.glob(".*.tmp"))
    for i in range(MANIFEST.num_shards):
        np.testing.assert_array_equal(read_shard(shard_path(tmp_path, i))["x"], toy_shard(i)["x"])


def test_time_budget_stops_between_shards(tmp_path):
    report = generate_shards(tmp_path, MANIFEST, toy_shard, minutes=0.0, progress=False)
    assert report.written == 1 and report.missing == MANIFEST.num_shards - 1


def test_loader_streams_every_item_once_per_epoch(tmp_path):
    generate_shards(tmp_path, MANIFEST, toy_shard, progress=False)
    loader = ShardLoader(tmp_path, batch_size=4, seed=1)
    batches = list(loader)
    assert len(batches) == 5 and batches[0]["x"].shape == (4, 2, 3)
    ids = np.concatenate([np.asarray(b["id"]) for b in batches])
    assert sorted(ids.tolist()) == list(range(20)) and ids.tolist() != list(range(20))
    again = np.concatenate([np.asarray(b["id"]) for b in ShardLoader(tmp_path, batch_size=4, seed=1)])
    np.testing.assert_array_equal(ids, again)
    ordered = np.concatenate([b["id"] for b in ShardLoader(tmp_path, 3, shuffle=False, device_put=False)])
    assert ordered.tolist() == list(range(18))  # the last partial batch is dropped
    endless = iter(ShardLoader(tmp_path, batch_size=8, keys=["x"], repeat=True))
    assert all(next(endless)["x"].shape == (8, 2, 3) for _ in range(7))


def test_ranks_split_the_shards_and_keep_out_of_each_others_files(tmp_path):
    assert rank_shards(range(5), 0, 2) == [0, 2, 4] and rank_shards(range(5), 1, 2) == [1, 3]
    with pytest.raises(DatasetError, match="rank"):
        rank_shards(range(5), 2, 2)
    storage.open_dataset(tmp_path, MANIFEST)
    mine, theirs = tmp_path / ".shard-00000.npz.998.tmp", tmp_path / ".shard-00001.npz.999.tmp"
    for path in (mine, theirs):
        path.write_bytes(b"half a shard")
    report = generate_shards(tmp_path, MANIFEST, toy_shard, shards=rank_shards(range(5), 0, 2), progress=False)
    assert report.shards_written == (0, 2, 4) and report.missing == 0
    assert not mine.exists() and theirs.exists(), "rank 0 may be writing while rank 1 starts, and the reverse"
    part = ShardLoader(tmp_path, 4, shuffle=False, device_put=False, part=(1, 2))  # a training process's share
    assert part.shards == [2] and [b["id"].tolist() for b in part] == [list(range(8, 12))]
    with pytest.raises(DatasetError, match="none for part 3 of 4"):
        ShardLoader(tmp_path, 4, part=(3, 4))
