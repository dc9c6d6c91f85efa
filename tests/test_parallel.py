"""Data-parallel training (defcorn_agent.parallel): 2 CPU devices, and 2 processes, train as 1 device does.

The device count of a process is fixed when jax starts (XLA_FLAGS), so the several-device runs are
child processes (``_child``) that call the ``child_*`` functions below; the 1-device reference runs
in the same child on a 1-device mesh, which is the plain single-device program.
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np
import optax
import pytest

from defcorn_agent.parallel import DataParallel, ParallelError, initialize_distributed

REPO = Path(__file__).resolve().parents[1]
PAIRS_PER_SHARD = 2
GLOBAL_BATCH = 4


def _child(call: str, devices: int = 2, timeout: float = 600, wait: bool = True):
    """Run ``import test_parallel as t; t.<call>`` in a fresh python with ``devices`` CPU devices."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
    # Output goes to files, not pipes: a child blocked on a full pipe would stall its peer in a collective.
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    proc = subprocess.Popen([sys.executable, "-c", f"import test_parallel as t; t.{call}"], env=env, cwd=REPO,
                            stdout=out, stderr=err, text=True)
    proc.logs = (out, err)
    return _finish(proc, timeout) if wait else proc


def _finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    """Wait for a ``_child`` process; its stdout, after asserting it succeeded (else its stderr's end)."""
    proc.wait(timeout=timeout)
    stdout, stderr = (_drain(stream) for stream in proc.logs)
    assert proc.returncode == 0, f"child failed ({proc.returncode}):\n{stderr[-6000:]}"
    return stdout


def _drain(stream) -> str:
    stream.seek(0)
    text = stream.read()
    stream.close()
    return text


# ------------------------------------------------------------------------------ shared by the children
def pair_batch(num_pairs: int, seed: int, n: int = 64, m: int = 32, q: int = 16, r: int = 8, planes: int = 4) -> dict:
    """A synthetic batch of the pair format of ``defcorn_agent.oricorn.losses`` (random labels: only the
    arithmetic of a train step matters here, not what it learns)."""
    rng = np.random.default_rng(seed)
    normal = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    unit = lambda *s: (lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True))(normal(*s))  # noqa: E731
    b = num_pairs
    c = 0.1 * normal(b, 2, 3)
    points = c[:, :, None] + 0.05 * unit(b, 2, n, 3)
    return dict(points=points, centroid=c, rep_points=points[:, :, :m],
                occ_queries=c[:, :, None] + 0.05 * normal(b, 2, q, 3), occ_labels=rng.random((b, 2, q)) < 0.5,
                ray_origins=c[:, :, None] + 0.5 * unit(b, 2, r, 3),
                ray_dirs=unit(b, 2, r, 3), ray_hit=rng.random((b, 2, r)) < 0.5, ray_depth=np.abs(normal(b, 2, r)),
                ray_normal=unit(b, 2, r, 3), plane_points=c[:, :, None] + 0.05 * normal(b, 2, planes, 3),
                plane_normals=unit(b, 2, planes, 3), plane_labels=rng.random((b, 2, planes)) < 0.5,
                collision=rng.random(b) < 0.5)


def write_pair_folder(folder: Path) -> Path:
    """A ``defcorn-datagen pairs``-style folder of synthetic pairs (no generator compile): 2 shards, each one
    pair repeated. Every batch of GLOBAL_BATCH is then the same multiset {a, a, b, b}, whether one process
    reads both shards or each of 2 processes reads its own (``ShardLoader`` shuffles, and mixes epochs)."""
    from defcorn_env.datagen import Manifest, generate_shards

    manifest = Manifest("pairs", 0, 2, PAIRS_PER_SHARD, {"synthetic": True})

    def repeated(i):
        return {k: np.repeat(v, PAIRS_PER_SHARD, axis=0) for k, v in pair_batch(1, seed=i).items()}

    generate_shards(folder, manifest, repeated, progress=False)
    return folder


def _adam_mu(state):
    leaves = jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
    return next(s for s in leaves if isinstance(s, optax.ScaleByAdamState)).mu


def assert_same_training(one, two, learning_rate: float, steps: int, chaotic: str | None = None) -> None:
    """Two train states (host arrays) after ``steps`` Adam steps agree to float tolerance.

    The gradients (Adam's first moment mu) agree to 1e-5 of each leaf's largest entry, or to 1e-9 where
    they are zero up to rounding (e.g. the bias of a layer the loss does not depend on). Parameters
    agree to 0.1 % of the Adam steps where |mu| > 1e-7; Adam's step lr·m/(sqrt(v) + 1e-8) is not
    continuous in the gradient near 1e-8, so rounding moves the parameters of tinier gradients
    anywhere within the step bound (a few lr per step), in either run.

    ``chaotic``: a top-level module whose gradient the loss gives only to ~15 % even on one device
    (perturbing the parameters by 1e-7 changes it that much): there the two gradients need only
    point the same way (cosine > 0.9) and the parameters stay within the step bound. Its share of the
    global gradient norm then differs, so the clipped gradients elsewhere agree up to a common
    factor (within 5 % of 1; Adam's first step does not depend on it).
    """
    assert int(one.step) == int(two.step) == steps
    leaves = [(jax.tree_util.keystr(path), m1, m2, p1, p2) for (path, m1), m2, p1, p2 in zip(
        jax.tree_util.tree_leaves_with_path(_adam_mu(one)), jax.tree.leaves(_adam_mu(two)),
        jax.tree.leaves(one.params), jax.tree.leaves(two.params))]
    is_loose = lambda name: chaotic is not None and name.startswith(f"[{chaotic!r}]")  # noqa: E731
    tight_norm = lambda k: np.sqrt(sum(np.sum(leaf[k] ** 2) for leaf in leaves if not is_loose(leaf[0])))  # noqa: E731
    scale = 1.0 if chaotic is None else tight_norm(1) / tight_norm(2)
    assert abs(scale - 1) < 0.05, scale
    for name, m1, m2, p1, p2 in leaves:
        assert np.all(np.abs(p2 - p1) <= 4 * steps * learning_rate), name
        if is_loose(name):
            continue
        np.testing.assert_allclose(scale * m2, m1, rtol=0, atol=1e-5 * np.abs(m1).max() + 1e-9, err_msg=name)
        exact = np.abs(m1) > 1e-7
        np.testing.assert_allclose(p2[exact], p1[exact], rtol=0, atol=1e-3 * steps * learning_rate, err_msg=name)
    if chaotic is not None:
        a, b = (np.concatenate([leaf[k].ravel() for leaf in leaves if is_loose(leaf[0])]) for k in (1, 2))
        assert a @ b > 0.9 * np.linalg.norm(a) * np.linalg.norm(b), f"{chaotic} gradients point elsewhere"


def _tiny_model():
    """oriCORN's small config cut to one encoder block and one MLP layer (compiles faster)."""
    from defcorn_agent.oricorn.config import small_config

    return dataclasses.replace(small_config(), enc_blocks=1, mlp_depth=1)


def _tiny_pretrain_config():
    from defcorn_agent.oricorn.pretrain import PretrainConfig

    return PretrainConfig(batch_size=GLOBAL_BATCH, log_every=1, eval_pairs=0)


def child_oricorn(root: str) -> None:
    """pretrain (on a pair folder) for 2 steps on a 1-device mesh and on 2 devices: the same states."""
    from defcorn_agent.oricorn.pretrain import pretrain, restore_or_create

    root, model, config = Path(root), _tiny_model(), _tiny_pretrain_config()
    assert len(jax.devices()) == 2
    data = write_pair_folder(root / "pairs")
    one_device = DataParallel.create(jax.devices()[:1])
    assert not one_device.active and DataParallel.create().active
    runs = {name: pretrain(root / name, 5, 2, config, model, data=data, progress=False, dp=dp)
            for name, dp in (("one", one_device), ("two", None))}
    one, two = (restore_or_create(root / name / "checkpoint", model, config.seed)[0] for name in runs)
    assert_same_training(jax.device_get(one), jax.device_get(two), model.learning_rate, steps=2)
    assert abs(runs["one"]["train"]["loss"] - runs["two"]["train"]["loss"]) < 1e-5 * abs(runs["one"]["train"]["loss"])

    with pytest.raises(ParallelError, match="multiple of the 2 devices"):
        pretrain(root / "odd", 5, 1, dataclasses.replace(config, batch_size=3), model, data=data, progress=False)
    two_devices = DataParallel.create()
    sample = lambda key: jax.random.normal(key, (4, 3))  # noqa: E731
    generated = two_devices.jit_sharded(sample)(jax.random.PRNGKey(1))
    assert generated.sharding == two_devices.sharded
    np.testing.assert_array_equal(np.asarray(generated), np.asarray(sample(jax.random.PRNGKey(1))))


def child_two_processes(root: str, port: int, process_id: int) -> None:
    """One of 2 processes (1 CPU device each, joined by jax.distributed): a 2-step pretrain on the pair
    folder, each process reading its own shard, as in ``child_oricorn``."""
    from defcorn_agent.oricorn.pretrain import pretrain

    assert initialize_distributed(f"localhost:{port}", 2, process_id)
    dp = DataParallel.create()
    assert (dp.num_devices, jax.process_count(), len(jax.local_devices())) == (2, 2, 1)
    assert dp.is_main == (process_id == 0)
    summary = pretrain(Path(root) / "mp", 5, 2, _tiny_pretrain_config(), _tiny_model(), data=Path(root) / "pairs",
                       progress=False)
    assert summary["step"] == 2 and summary["pairs_per_s"] > 0


def child_estimator(root: str) -> None:
    """train_estimator for a step on a 1-device mesh and on 2 devices (1 scene each): the same loss and
    metrics, the same denoiser gradients and step, and U-Net gradients as alike as the loss makes them.
    The Hungarian matching (a host callback in the loss) runs on the sharded batch too.

    The estimator's loss is ill-conditioned at float32 resolution, on one device as on two: changing
    its parameters by 1e-7 (relative) changes the U-Net's gradient by ~15 % (the denoiser's: 1e-6), and
    recurrent rounds after the first (h > 1) feed back the previous prediction, whose matching is a
    near tie for an untrained network. Hence one step (afterwards the U-Net differs by Adam steps of
    those gradients) and one round (h = 1).
    """
    from test_estimator_train import TRAIN

    from defcorn_agent.checkpoint import restore
    from defcorn_agent.estimator import model
    from defcorn_agent.estimator.config import small_config
    from defcorn_agent.estimator.losses import create_train_state
    from defcorn_agent.estimator.train import train_estimator

    root, config = Path(root), small_config(num_blocks=1, unet_widths=(8, 16))  # compiles faster
    train = dataclasses.replace(TRAIN, recurrent_h=1)
    for name, dp in (("one", DataParallel.create(jax.devices()[:1])), ("two", None)):
        train_estimator(root / name, root / "scenes", 5, 1, config, train, root / "oricorn", progress=False, dp=dp)
    template = create_train_state(model.init_params(jax.random.PRNGKey(train.seed), config), train.learning_rate)
    one, two = (jax.device_get(restore(root / name / "checkpoint", template)[0]) for name in ("one", "two"))
    assert_same_training(one, two, train.learning_rate, steps=1, chaotic="unet")
    (a,), (b,) = ([json.loads(line) for line in (root / name / "metrics.jsonl").read_text().splitlines()]
                  for name in ("one", "two"))
    assert a.keys() == b.keys() and a["num_matched"] == b["num_matched"]
    for key in a.keys() - {"time"}:
        np.testing.assert_allclose(b[key], a[key], rtol=1e-5, atol=1e-7, err_msg=key)


# ------------------------------------------------------------------------------------------- tests
def test_one_device_is_the_plain_program_and_settings_are_checked(monkeypatch):
    dp = DataParallel.create()
    assert dp.num_devices == 1 and not dp.active and dp.is_main
    step = lambda s, b: (s, b)  # noqa: E731
    assert dp.jit_replicated(step) is step and dp.jit_sharded(step) is step
    tree = {"x": np.arange(3.0)}
    assert dp.replicate(tree) is tree
    assert isinstance(dp.shard(tree)["x"], jax.Array) and dp.local_batch_size(5) == 5
    with pytest.raises(ParallelError, match="positive multiple"):
        dp.local_batch_size(0)
    monkeypatch.delenv("DEFCORN_COORDINATOR", raising=False)
    assert initialize_distributed() is False
    with pytest.raises(ParallelError, match="need --coordinator"):
        initialize_distributed(num_processes=2, process_id=1)
    with pytest.raises(ParallelError, match="number of processes"):
        initialize_distributed("localhost:1")
    with pytest.raises(ParallelError, match="0 <= process id"):
        initialize_distributed("localhost:1", 2, 2)
    monkeypatch.setenv("DEFCORN_COORDINATOR", "localhost:1")
    monkeypatch.setenv("DEFCORN_NUM_PROCESSES", "two")
    with pytest.raises(ParallelError, match="must be an integer"):
        initialize_distributed()


@pytest.fixture(scope="module")
def oricorn_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("parallel_oricorn")
    _child(f"child_oricorn({str(root)!r})")
    return root


def test_two_devices_pretrain_oricorn_as_one_device(oricorn_runs):
    rows = [json.loads(line) for line in (oricorn_runs / "two" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(r["kind"] == "train" for r in rows)  # eval_pairs=0: none


def test_two_processes_train_oricorn_as_one_device(oricorn_runs):
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    procs = [_child(f"child_two_processes({str(oricorn_runs)!r}, {port}, {i})", devices=1, wait=False) for i in (0, 1)]
    try:
        for proc in procs:
            _finish(proc)
    finally:
        for proc in procs:  # one failed: the other would wait for it in a collective
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    from defcorn_agent.oricorn.pretrain import restore_or_create

    model = _tiny_model()
    one, two = (restore_or_create(oricorn_runs / name / "checkpoint", model, 0) for name in ("one", "mp"))
    assert one[1] == two[1] == 2
    assert_same_training(jax.device_get(one[0]), jax.device_get(two[0]), model.learning_rate, steps=2)
    rows = (oricorn_runs / "mp" / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 2, "only process 0 writes the metrics"


def test_two_devices_train_the_estimator_as_one_device(tmp_path):
    from test_estimator_train import tiny_scene_data

    tiny_scene_data(tmp_path, scenes=2)
    _child(f"child_estimator({str(tmp_path)!r})")
