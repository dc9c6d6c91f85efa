"""Resumable oriCORN pre-training on pairs generated on the fly, and its held-out evaluation.

Training pairs come from the TRAIN split of the object library (plus Panda links, gripper and
boards), drawn fresh each step by the jitted generator of ``defcorn_env.datagen.pairs`` (or read
from a shard folder written by ``defcorn-datagen pairs``). Evaluation uses a fixed set of pairs
from the TEST split: shapes the model never saw.

A work folder holds ``checkpoint/`` (``defcorn_agent.checkpoint``, with the ``training_log.json`` of
the runs behind it) and ``metrics.jsonl``; calling ``pretrain`` again on it resumes from the checkpoint.
A run started from a weights folder resumes the optimiser state and step count stored beside the
weights, where there is one that fits (``export_weights(..., optimizer=True)``), and continues its
training log.

Data parallel (``defcorn_agent.parallel``): over several devices the generated global batch comes out
split over the mesh and the train step runs on every device's rows; on one device nothing changes.
"""
from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterator
from pathlib import Path

import jax
import numpy as np

from defcorn_agent.checkpoint import (
    OPTIMIZER_DIR, CheckpointError, export_params, init_record, load_meta, restore, restore_optimizer, save,
)
from defcorn_agent.oricorn.config import OricornConfig, default_config
from defcorn_agent.oricorn.losses import TrainState, create_train_state, eval_step, train_step
from defcorn_agent.oricorn.training_log import TRAINING_LOG, read_log, run_record, start_log, with_run, write_log
from defcorn_agent.oricorn.weights import config_from_meta, load_weights, trains_encoder
from defcorn_agent.parallel import DataParallel, to_host
from defcorn_agent.throughput import StepClock

#: Accuracies of the official oriCORN after about a week on one RTX 3090, and this project's targets.
OFFICIAL_REFERENCE = {"occ_acc": 0.845, "col_acc": 0.905, "ray_acc": 0.965}
TARGETS = {"occ_acc": 0.92, "col_acc": 0.95, "ray_acc": 0.97}
EVAL_SEED = 1_000_003  # the held-out pairs never share a key with training batches


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """How to train (the model itself is an ``OricornConfig``).

    eval_pairs: held-out pairs per evaluation (0: no evaluation).
    eval_split: the library split of the held-out pairs ("test": shapes never trained on).
    shapes_per_category: cap on library shapes per category in the pools (None: the whole split).
    pair_overrides: ``PairConfig`` fields to change (e.g. {"num_occ_queries": 128}).
    checkpoint_minutes: wall time between checkpoints (one is always written at the end).
    train_encoder: False fine-tunes the decoders alone, f_enc frozen (``create_train_state``): an
        estimator trained on the starting weights' targets then stays valid for the new weights.
    warmup_steps: over this run's first N steps the parameters move by k / (N + 1) of Adam's update at
        its k-th step (a linear learning-rate warmup; the moments see every gradient). For a fresh
        optimiser on trained weights: Adam's first updates are a full learning rate in every
        parameter at once, which throws trained decoders far off (0: none, as the shipped run).
    """

    batch_size: int = 128
    seed: int = 0
    log_every: int = 50
    eval_every: int = 1000
    eval_pairs: int = 1024
    eval_split: str = "test"
    shapes_per_category: int | None = None
    checkpoint_minutes: float = 5.0
    pair_overrides: tuple[tuple[str, object], ...] = ()
    train_encoder: bool = True
    warmup_steps: int = 0


def _pair_config(config: PretrainConfig, batch_size: int):
    from defcorn_env.datagen.pairs import default_pair_config

    return default_pair_config(batch_size=batch_size, **dict(config.pair_overrides))


def _pool(split: str, config: PretrainConfig):
    from defcorn_env.datagen.pool import build_shape_pool

    return build_shape_pool(split=split, max_library_shapes_per_category=config.shapes_per_category)


def pair_generator(config: PretrainConfig, split: str, batch_size: int, dp: DataParallel | None = None):
    """``generate(key) -> batch``: ``make_pair_batch`` on ``split``'s pool. With an active ``dp`` the same
    global batch comes out split over its devices (the key and pool replicated, so every process agrees)."""
    from defcorn_env.datagen.pairs import make_pair_batch

    arrays, pair_config = _pool(split, config).arrays(), _pair_config(config, batch_size)
    if dp is None or not dp.active:
        return lambda key: make_pair_batch(key, arrays, pair_config)
    dp.local_batch_size(batch_size)
    arrays, generate = dp.replicate(arrays), dp.jit_sharded(make_pair_batch, static_argnames=("config",))
    return lambda key: generate(dp.replicate(key), arrays, config=pair_config)


def online_batches(config: PretrainConfig, start_step: int, split: str = "train",
                   dp: DataParallel | None = None) -> Iterator[dict]:
    """Fresh generated batches; step i uses fold_in(PRNGKey(seed), i), so a resumed run continues the stream."""
    generate = pair_generator(config, split, config.batch_size, dp)
    key, step = jax.random.PRNGKey(config.seed), start_step
    while True:
        yield generate(jax.random.fold_in(key, step))
        step += 1


def shard_batches(folder: str | Path, config: PretrainConfig, start_step: int,
                  dp: DataParallel | None = None) -> Iterator[dict]:
    """Batches streamed from a ``defcorn-datagen pairs`` folder, cycling with a new order each epoch
    (with several processes each reads its own shards: ``ShardLoader(part=...)``)."""
    from defcorn_env.datagen import ShardLoader

    if dp is None or not dp.active:
        return iter(ShardLoader(folder, config.batch_size, seed=config.seed + start_step, repeat=True))
    return map(dp.shard, ShardLoader(folder, dp.local_batch_size(config.batch_size), seed=config.seed + start_step,
                                     repeat=True, device_put=False, part=(jax.process_index(), jax.process_count())))


def held_out_pairs(config: PretrainConfig, num_pairs: int, split: str = "test", batch_size: int = 128,
                   dp: DataParallel | None = None) -> list[dict]:
    """A fixed, seeded list of labelled pair batches from ``split`` (the same on every call)."""
    batch_size = min(batch_size, num_pairs)
    generate, key = pair_generator(config, split, batch_size, dp), jax.random.PRNGKey(EVAL_SEED)
    return [generate(jax.random.fold_in(key, i)) for i in range(num_pairs // batch_size)]


def evaluate(params, model_config: OricornConfig, batches: list[dict]) -> dict[str, float]:
    """Mean metrics of ``eval_step`` over equally sized batches ({} for none)."""
    rows = [to_host(eval_step(params, b, model_config)) for b in batches]
    if not rows:
        return {}
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def _blend(old, new, factor):
    """old + factor * (new - old) over two parameter trees (equal leaves stay exactly equal)."""
    return jax.tree.map(lambda a, b: a + factor * (b - a), old, new)


def restore_or_create(folder: Path, model_config: OricornConfig, seed: int, init_weights: str | Path | None = None,
                      train_encoder: bool = True) -> tuple[TrainState, int, dict | None]:
    """The checkpointed train state in ``folder``, its step and the record of where its first run started
    (None: random parameters). Without a checkpoint: the parameters of the weights folder ``init_weights``
    or random ones, at step 0 with a fresh optimiser, except where ``init_weights`` holds an optimiser
    state that fits (the same ``train_encoder``): then its Adam moments and step count are resumed. The
    record's ``optimizer`` says which ("resumed at step N" or why fresh)."""
    state = create_train_state(jax.random.PRNGKey(seed), model_config, train_encoder)
    if (folder / "meta.json").exists():
        stored = load_meta(folder)["config"]
        if stored.get("model") != dataclasses.asdict(model_config):
            raise CheckpointError(f"checkpoint {folder} was trained with another model config: {stored.get('model')}")
        if trains_encoder(stored) != train_encoder:
            raise CheckpointError(f"checkpoint {folder} was trained with train_encoder={trains_encoder(stored)}: "
                                  "resume it with the same setting")
        restored, meta = restore(folder, state)
        return restored, int(meta["step"]), stored.get("init")
    if init_weights is None:
        if not train_encoder:
            raise ValueError("train_encoder=False needs init_weights (or a checkpoint): "
                             "a random encoder would stay random")
        return state, 0, None
    params, config, meta = load_weights(init_weights)
    if config != model_config:
        raise CheckpointError(f"{init_weights} holds weights of another model config: {dataclasses.asdict(config)}")
    state, init = state.replace(params=params), init_record(init_weights, meta)
    if not (Path(init_weights) / OPTIMIZER_DIR).exists():
        return state, 0, {**init, "optimizer": "fresh (the weights have no optimiser state)"}
    try:
        if trains_encoder(load_meta(Path(init_weights) / OPTIMIZER_DIR)["config"]) != train_encoder:
            raise CheckpointError(f"its run had train_encoder={not train_encoder}")
        state = restore_optimizer(init_weights, state)
    except (CheckpointError, KeyError) as exc:
        return state, 0, {**init, "optimizer": f"fresh (the stored optimiser state does not fit: {exc})"}
    step = int(state.step)
    return state, step, {**init, "optimizer": f"resumed at step {step}"}


def pretrain(workdir: str | Path, minutes: float, max_steps: int | None = None,
             config: PretrainConfig = PretrainConfig(), model_config: OricornConfig | None = None,
             data: str | Path | None = None, progress: bool = True, dp: DataParallel | None = None,
             init_weights: str | Path | None = None) -> dict:
    """Train until ``minutes`` of wall time or ``max_steps`` total steps, then checkpoint.

    ``init_weights``: a weights folder (e.g. ``assets/oricorn``) to start from instead of random
    parameters, with its optimiser state where it has one that fits (else a fresh optimiser); ignored
    when the work folder holds a checkpoint (that is resumed). The checkpoint's ``training_log.json``
    gets this run (steps, pairs, GPU minutes) after the runs before it: those of the work folder, or
    of ``init_weights``' log.

    ``config.batch_size`` is the global batch, split over ``dp`` (default: every device of every
    process); only process 0 writes the checkpoint and metrics. Returns a summary: steps, seconds,
    the first step's seconds (with the compile), pairs/s after it (global, ``throughput.StepClock``),
    the last training metrics and the held-out evaluation.
    """
    from tqdm import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    ckpt = workdir / "checkpoint"
    model_config = model_config or default_config()
    dp = dp or DataParallel.create()
    resuming = (ckpt / "meta.json").exists()
    state, step, init = restore_or_create(ckpt, model_config, config.seed, init_weights, config.train_encoder)
    history = (read_log(ckpt) or start_log(ckpt)) if resuming else start_log(init_weights)
    state, step_fn = dp.replicate(state), dp.jit_replicated(train_step)
    blend = dp.jit_replicated(_blend) if dp.active else jax.jit(_blend)
    meta_config = {"model": dataclasses.asdict(model_config), "pretrain": dataclasses.asdict(config)}
    if init is not None:
        meta_config["init"] = init
    batches = shard_batches(data, config, step, dp) if data else online_batches(config, step, dp=dp)
    eval_set = held_out_pairs(config, config.eval_pairs, split=config.eval_split, dp=dp) if config.eval_pairs else []
    log = (workdir / "metrics.jsonl").open("a") if dp.is_main else None

    def record(kind: str, values: dict) -> None:
        if log is not None:
            log.write(json.dumps({"kind": kind, "step": step, "time": time.time(), **values}) + "\n")
            log.flush()

    clock = StepClock()
    start = last_ckpt = clock.start
    first_step, train_metrics, evaluation = step, {}, {}
    run_info = {"train_encoder": config.train_encoder, "seed": config.seed,
                "pair_overrides": [list(kv) for kv in config.pair_overrides],
                "init": "the work folder's checkpoint" if resuming else init,
                "data": str(data) if data else "generated"}

    def checkpoint(**extra) -> None:
        save(ckpt, to_host(state), meta_config, step, **extra)
        run = run_record(first_step, step, config.batch_size, time.perf_counter() - start, **run_info)
        write_log(ckpt, with_run(history, run))

    bar = tqdm(desc="oriCORN pre-training", unit="step", initial=step, total=max_steps,
               disable=not (progress and dp.is_main))
    while (max_steps is None or step < max_steps) and not dp.agree(time.perf_counter() - start >= 60 * minutes):
        previous = state.params
        state, metrics = step_fn(state, next(batches))
        if step - first_step < config.warmup_steps:
            factor = (step - first_step + 1) / (config.warmup_steps + 1)
            state = state.replace(params=blend(previous, state.params, factor))
        clock.tick(metrics)
        step += 1
        bar.update(1)
        if step % config.log_every == 0:
            train_metrics = {k: float(v) for k, v in to_host(metrics).items()}
            record("train", {**train_metrics, "pairs_per_s": clock.rate(config.batch_size)})
            bar.set_postfix(loss=f"{train_metrics['loss']:.3f}", occ=f"{train_metrics['occ_acc']:.3f}",
                            col=f"{train_metrics['col_acc']:.3f}")
        if eval_set and step % config.eval_every == 0:
            evaluation = evaluate(state.params, model_config, eval_set)
            record("eval", evaluation)
        if time.perf_counter() - last_ckpt > 60 * config.checkpoint_minutes:
            if dp.is_main:
                checkpoint()
            last_ckpt = time.perf_counter()
    bar.close()
    timing = clock.summary(config.batch_size, "pairs", state)
    evaluation = evaluate(state.params, model_config, eval_set)
    if evaluation:
        record("eval", evaluation)
    if dp.is_main:
        checkpoint(eval=evaluation)
        log.close()
    return {"step": step, "steps_this_run": step - first_step, **timing, "train": train_metrics,
            "eval_test_split": evaluation}


def export_weights(checkpoint: str | Path, out: str | Path, optimizer: bool = False) -> Path:
    """Write the params of a pre-training checkpoint (a TrainState) as a weights folder, with the checkpoint's
    ``training_log.json`` beside them; ``optimizer``: also the optimiser state and step count
    (``checkpoint.OPTIMIZER_DIR``), from which a run started from these weights resumes."""
    meta = load_meta(checkpoint)
    config = config_from_meta(meta, Path(checkpoint))
    # Shapes only (traced, never compiled): the checkpoint supplies every value.
    template = jax.eval_shape(lambda: create_train_state(jax.random.PRNGKey(0), config, trains_encoder(meta["config"])))
    out = export_params(checkpoint, out, template, optimizer)
    log = read_log(checkpoint)
    if log is not None:
        write_log(out, log)
    else:
        (out / TRAINING_LOG).unlink(missing_ok=True)  # one left by an earlier export would not be of these params
    return out
