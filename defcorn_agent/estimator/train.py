"""Resumable DEF training on a ``defcorn-datagen scenes`` folder (variants def, detr3d and nondm).

Targets are oriCORN states of the true surface clouds, encoded with the given oriCORN weights
(``defcorn_agent.estimator.data``); the loss is the recurrent (h = 4) x0-prediction set loss with
Hungarian matching of ``defcorn_agent.estimator.losses``. A work folder holds ``checkpoint/`` and
``metrics.jsonl``; calling ``train_estimator`` again on it resumes. Over several devices (and
processes) the scene batch is split over a device mesh and the state replicated (``defcorn_agent.parallel``).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from defcorn_agent.checkpoint import (CheckpointError, export_params, init_record, load_meta, restore, restore_params,
                                     save)
from defcorn_agent.estimator import diffusion, model
from defcorn_agent.estimator.config import EstimatorConfig, default_config
from defcorn_agent.estimator.data import estimator_batches
from defcorn_agent.estimator.losses import DISTANCE_FORMS, create_train_state, make_train_step
from defcorn_agent.estimator.weights import check_targets, config_from_meta
from defcorn_agent.parallel import DataParallel, to_host
from defcorn_agent.throughput import StepClock


@dataclasses.dataclass(frozen=True)
class EstimatorTrainConfig:
    """How to train (the network itself is an ``EstimatorConfig``)."""

    batch_size: int = 16
    seed: int = 0
    log_every: int = 50
    recurrent_h: int = 4
    learning_rate: float = 4e-4
    checkpoint_minutes: float = 5.0
    # the matched-slot loss (``losses`` module docstring; the Hungarian matching keeps the squared distance):
    distance_form: str = "squared"   # of the point and centre terms: "squared" (m²), "l1" (m) or "huber"
    huber_delta: float = 0.01        # metres: δ of the "huber" form
    loss_weights: tuple[float, float, float] | None = None  # (α_p, α_c, α_z) of the loss; None: the matching's

    def __post_init__(self):
        if self.distance_form not in DISTANCE_FORMS:
            raise ValueError(f"distance_form must be one of {DISTANCE_FORMS}, got {self.distance_form!r}")
        if not self.huber_delta > 0:
            raise ValueError(f"huber_delta must be positive, got {self.huber_delta}")
        if self.loss_weights is not None:  # a tuple (hashable: build_train_step caches on it), also from JSON lists
            if len(self.loss_weights) != 3:
                raise ValueError(f"loss_weights must be (α_p, α_c, α_z), got {self.loss_weights}")
            object.__setattr__(self, "loss_weights", tuple(float(w) for w in self.loss_weights))


@functools.lru_cache(maxsize=8)
def build_train_step(config: EstimatorConfig, train: EstimatorTrainConfig):
    """The jitted ``train_step(state, batch, key) -> (state, metrics)`` for ``config`` (one per settings in a
    process: a resumed run in the same process reuses its compiled step).

    def / detr3d: recurrent x0-prediction from noised targets (h = ``train.recurrent_h`` rounds).
    nondm: the same set loss on one pass from the learned queries (no noise, one round), i.e. regression.
    """
    if config.variant == "nondm":
        start = jnp.zeros((), jnp.int32)
        denoise = lambda p, f, c, s, t: model.denoise(p, f, c, model.learned_queries(p, config), start, config)  # noqa: E731
        rounds = 1
    else:
        denoise = lambda p, f, c, s, t: model.denoise(p, f, c, s, t, config)  # noqa: E731
        rounds = train.recurrent_h
    step = make_train_step(
        denoise,
        lambda p, rgb, c: model.image_features(p, rgb, c, config),
        lambda p, f: model.segment(p, f, config),
        lambda k, s, t, c: diffusion.q_sample_state(k, s, t, c, config),
        config.train_timesteps, rounds, num_slots=config.num_slots, cameras_fn=model.make_cameras,
        confidence_target=config.confidence_target, quality_tau=config.quality_tau,
        distance_form=train.distance_form, huber_delta=train.huber_delta, loss_weights=train.loss_weights)
    return jax.jit(step)


def train_estimator(workdir: str | Path, data: str | Path, minutes: float, max_steps: int | None = None,
                    config: EstimatorConfig | None = None, train: EstimatorTrainConfig = EstimatorTrainConfig(),
                    oricorn_weights: str | Path | None = None, progress: bool = True,
                    dp: DataParallel | None = None, init_weights: str | Path | None = None) -> dict:
    """Train until ``minutes`` of wall time or ``max_steps`` total steps, then checkpoint; returns a summary
    (steps, seconds, the first step's seconds with the compile, scenes/s after it: ``throughput.StepClock``).

    ``train.batch_size`` is the global batch, split over ``dp`` (default: every device of every process);
    only process 0 writes the checkpoint and metrics. ``init_weights``: an estimator weights folder
    (e.g. ``assets/estimator``) to start from instead of random parameters, with a fresh optimiser;
    it must have ``config``'s parameter shapes and targets from the same oriCORN weights. Ignored when
    the work folder holds a checkpoint (that is resumed).
    """
    from tqdm import tqdm

    from defcorn_agent.oricorn.weights import load_weights

    oricorn_params, oricorn_config, oricorn_meta = load_weights(oricorn_weights)
    config = config or default_config(oricorn_config)
    if (config.z_channels, config.num_rep_points) != (oricorn_config.z_channels, oricorn_config.num_rep_points):
        raise ValueError("the estimator's z_channels / num_rep_points must match the oriCORN weights' "
                         f"({oricorn_config.z_channels}, {oricorn_config.num_rep_points})")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    ckpt = workdir / "checkpoint"
    meta_config = json.loads(json.dumps({"estimator": dataclasses.asdict(config), "train": dataclasses.asdict(train),
                                         "oricorn_sha256": oricorn_meta["sha256"],  # as stored: tuples -> lists
                                         "oricorn_encoder_sha256": oricorn_meta["encoder_sha256"]}))
    make_params = lambda: model.init_params(jax.random.PRNGKey(train.seed), config)  # noqa: E731
    step = 0
    if (ckpt / "meta.json").exists() or init_weights is None:
        params = make_params()
    else:
        params, init_meta = restore_params(init_weights, make_params)
        check_targets(init_weights, init_meta, oricorn_meta["encoder_sha256"])
        meta_config["init"] = init_record(init_weights, init_meta)
    state = create_train_state(params, train.learning_rate)
    if (ckpt / "meta.json").exists():
        stored = load_meta(ckpt)["config"]
        if (stored.get("estimator") != meta_config["estimator"]
                or stored.get("oricorn_encoder_sha256") != oricorn_meta["encoder_sha256"]):
            raise CheckpointError(f"checkpoint {ckpt} was trained with another estimator config or oriCORN encoder")
        if "init" in stored:  # where the first chunk started from stays on record
            meta_config["init"] = stored["init"]
        state, meta = restore(ckpt, state)
        step = int(meta["step"])
    dp = dp or DataParallel.create()
    state, train_step = dp.replicate(state), dp.jit_replicated(build_train_step(config, train))
    batches = estimator_batches(data, dp.local_batch_size(train.batch_size), dp.replicate(oricorn_params),
                                oricorn_config, seed=train.seed + step, dp=dp)
    key = jax.random.PRNGKey(train.seed + 1)
    first, metrics_row = step, {}
    clock = StepClock()
    start = last_ckpt = clock.start
    with (workdir / "metrics.jsonl" if dp.is_main else Path(os.devnull)).open("a") as log, \
            tqdm(desc=f"DEF ({config.variant})", unit="step", initial=step, total=max_steps,
                 disable=not (progress and dp.is_main)) as bar:
        while (max_steps is None or step < max_steps) and not dp.agree(time.perf_counter() - start >= 60 * minutes):
            state, metrics = train_step(state, next(batches), dp.replicate(jax.random.fold_in(key, step)))
            clock.tick(metrics)
            step += 1
            bar.update(1)
            if step % train.log_every == 0 or step == max_steps:
                metrics_row = {k: v.tolist() for k, v in to_host(metrics).items()}
                log.write(json.dumps({"step": step, "time": time.time(), **metrics_row}) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{metrics_row['loss']:.3f}")
            if time.perf_counter() - last_ckpt > 60 * train.checkpoint_minutes:
                if dp.is_main:
                    save(ckpt, to_host(state), meta_config, step)
                last_ckpt = time.perf_counter()
    timing = clock.summary(train.batch_size, "scenes", state)
    if dp.is_main:
        save(ckpt, to_host(state), meta_config, step)
    return {"step": step, "steps_this_run": step - first, **timing, "last_metrics": metrics_row}


def export_estimator(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the params of a training checkpoint as an estimator weights folder."""
    config = config_from_meta(Path(checkpoint))
    return export_params(checkpoint, out, create_train_state(model.init_params(jax.random.PRNGKey(0), config)))
