"""Training and evaluation of the stand-alone segmentation U-Net on ``defcorn-datagen scenes`` folders.

The valid views of a scenes folder are loaded into memory (uint8; ~36 kB a view at 64 x 112) and
batches of ``batch_size`` views are drawn at random. Augmentation runs inside the jitted
``train_step``: horizontal flip and small shifts (image and mask together), colour jitter
(brightness, contrast, saturation, per-channel gain) and pixel noise. Loss = BCE + soft Dice on the
foreground, pos-weighted BCE on the instance boundary (``model.boundary_target``).

A work folder holds ``checkpoint/`` (the whole flax TrainState: params and Adam state, so any
machine can resume it) and ``metrics.jsonl``; calling ``train_segmenter`` again on it resumes.
``export_segmenter`` writes a weights folder that ``model.load_segmenter`` reads.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.training import train_state

from defcorn_agent.checkpoint import (CheckpointError, export_params, init_record, load_meta, restore, restore_params,
                                     save)
from defcorn_agent.optim import clipped_adam
from defcorn_agent.segmentation.model import (SegmentationConfig, apply_float, boundary_target, config_from_meta,
                                              init_params, segment)

CHECKPOINT_COPY_LIMIT = 5 * 2 ** 20  # export_segmenter also copies the training checkpoint when it is smaller


@dataclasses.dataclass(frozen=True)
class SegmentationTrainConfig:
    """How to train (the network itself is a ``SegmentationConfig``)."""

    batch_size: int = 16               # views per step
    seed: int = 0
    learning_rate: float = 2e-3
    grad_clip: float = 1.0
    dice_weight: float = 1.0
    boundary_weight: float = 1.0
    boundary_pos_weight: float = 30.0  # boundary pixels are ~0.1 % of a view (10: recall 0.02 after 4 min, 30: 0.65)
    flip: bool = True                  # horizontal flip (image and mask)
    shift: int = 4                     # random shifts of up to this many pixels (edge-padded)
    colour: float = 0.0                # strength of the colour jitter (0: off; 1 scored lower in a 4-minute A/B)
    noise: float = 0.0                 # std of the pixel noise (images in [0, 1]; off with the colour jitter)
    log_every: int = 50
    checkpoint_minutes: float = 5.0


def create_train_state(params, train: SegmentationTrainConfig) -> train_state.TrainState:
    state = train_state.TrainState.create(apply_fn=None, params=params,
                                          tx=clipped_adam(train.learning_rate, train.grad_clip))
    return state.replace(step=jnp.zeros((), jnp.int32))  # a strong int32, as a restored checkpoint has


# ------------------------------------------------------------------------------------ augmentation
def augment(key: jax.Array, images: jax.Array, masks: jax.Array, train: SegmentationTrainConfig):
    """images (B, H, W, 3) float in [0, 1], masks (B, H, W) int -> augmented (images, masks)."""
    b, h, w, _ = images.shape
    k_flip, k_shift, k_col, k_noise = jax.random.split(key, 4)
    if train.flip:
        flip = jax.random.bernoulli(k_flip, 0.5, (b,))
        images = jnp.where(flip[:, None, None, None], images[:, :, ::-1], images)
        masks = jnp.where(flip[:, None, None], masks[:, :, ::-1], masks)
    if train.shift > 0:
        s = train.shift
        offsets = jax.random.randint(k_shift, (b, 2), 0, 2 * s + 1)
        pad_i = jnp.pad(images, ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")
        pad_m = jnp.pad(masks, ((0, 0), (s, s), (s, s)), mode="edge")
        crop = lambda x, o: jax.lax.dynamic_slice(x, (o[0], o[1]) + (0,) * (x.ndim - 2), (h, w) + x.shape[2:])  # noqa: E731
        images, masks = jax.vmap(crop)(pad_i, offsets), jax.vmap(crop)(pad_m, offsets)
    if train.colour > 0:
        c = train.colour
        u = jax.random.uniform(k_col, (b, 6), minval=-1.0, maxval=1.0)
        brightness = 1.0 + 0.25 * c * u[:, 0]
        contrast = 1.0 + 0.25 * c * u[:, 1]
        saturation = 1.0 + 0.3 * c * u[:, 2]
        gain = 1.0 + 0.08 * c * u[:, 3:6]
        x = images * gain[:, None, None, :] * brightness[:, None, None, None]
        grey = jnp.mean(x, axis=-1, keepdims=True)
        x = grey + (x - grey) * saturation[:, None, None, None]
        mean = jnp.mean(x, axis=(1, 2, 3), keepdims=True)
        images = mean + (x - mean) * contrast[:, None, None, None]
    if train.noise > 0:
        images = images + train.noise * jax.random.normal(k_noise, images.shape)
    return jnp.clip(images, 0.0, 1.0), masks


# ------------------------------------------------------------------------------------ loss
def segmentation_loss(fg_logits, bd_logits, masks, train: SegmentationTrainConfig, valid=None):
    """(loss, metrics) for logits (B, H, W) against instance masks (B, H, W); ``valid`` (B,) weights views."""
    fg = (masks > 0).astype(jnp.float32)
    bd = boundary_target(masks).astype(jnp.float32)
    v = jnp.ones(fg.shape[0]) if valid is None else valid.astype(jnp.float32)
    vw = v[:, None, None]
    n = jnp.maximum(jnp.sum(v) * fg.shape[1] * fg.shape[2], 1.0)
    fg_bce = jnp.sum(optax.sigmoid_binary_cross_entropy(fg_logits, fg) * vw) / n
    p = jax.nn.sigmoid(fg_logits) * vw
    dice = 1.0 - (2.0 * jnp.sum(p * fg) + 1.0) / (jnp.sum(p) + jnp.sum(fg * vw) + 1.0)
    pos, neg = jax.nn.softplus(-bd_logits), jax.nn.softplus(bd_logits)
    bd_bce = jnp.sum((train.boundary_pos_weight * bd * pos + (1.0 - bd) * neg) * vw) / n
    loss = fg_bce + train.dice_weight * dice + train.boundary_weight * bd_bce
    pred = (fg_logits > 0) & (vw > 0)
    truth = (fg > 0) & (vw > 0)
    inter, union = jnp.sum(pred & truth), jnp.sum(pred | truth)
    return loss, {"loss": loss, "fg_bce": fg_bce, "dice": dice, "boundary_bce": bd_bce,
                  "fg_iou": inter / jnp.maximum(union, 1)}


@functools.lru_cache(maxsize=8)
def build_train_step(config: SegmentationConfig, train: SegmentationTrainConfig):
    """The jitted, pure ``train_step(state, batch, key) -> (state, metrics)``; batch = {"rgb" (B, H, W, 3) uint8,
    "masks" (B, H, W) uint8} (one compiled step per settings in a process)."""

    def train_step(state, batch, key):
        images = jnp.asarray(batch["rgb"]).astype(jnp.float32) / 255.0
        images, masks = augment(key, images, jnp.asarray(batch["masks"]).astype(jnp.int32), train)

        def loss_fn(params):
            fg, bd = apply_float(params, images, config)
            return segmentation_loss(fg, bd, masks, train)

        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return state.apply_gradients(grads=grads), metrics

    return jax.jit(train_step)


@functools.lru_cache(maxsize=8)
def build_eval_step(config: SegmentationConfig, train: SegmentationTrainConfig = SegmentationTrainConfig()):
    """The jitted, pure ``eval_step(params, batch) -> metrics`` (no augmentation); batch as for train_step, plus
    an optional "valid" (B,) bool of the views to score."""

    def eval_step(params, batch):
        fg, bd = segment(params, batch["rgb"], config)
        return segmentation_loss(fg, bd, jnp.asarray(batch["masks"]).astype(jnp.int32), train, batch.get("valid"))[1]

    return jax.jit(eval_step)


# ------------------------------------------------------------------------------------ data
def load_scenes(data, max_scenes: int | None = None,
                keys=("rgb", "masks", "view_mask", "material", "kind", "object_mask")) -> dict[str, np.ndarray]:
    """Stacked scene records (numpy, leading axis = scenes) of a scenes folder, or ``data`` itself when it is
    already such a dict (cut to ``max_scenes``)."""
    if isinstance(data, Mapping):
        out = {k: np.asarray(data[k]) for k in keys if k in data}
    else:
        from defcorn_env.datagen import ShardLoader, load_manifest

        # whole shards per batch (the loader drops a partial last batch)
        loader = ShardLoader(data, batch_size=load_manifest(data).shard_size, keys=list(keys), shuffle=False,
                             device_put=False)
        parts, total = [], 0
        for batch in loader:
            parts.append(batch)
            total += len(batch["rgb"])
            if max_scenes is not None and total >= max_scenes:
                break
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if max_scenes is not None:
        out = {k: v[:max_scenes] for k, v in out.items()}
    return out


def valid_views(scenes: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The valid views of stacked scene records as one pool: rgb (N, H, W, 3), masks (N, H, W)."""
    vm = np.asarray(scenes["view_mask"], bool)
    return {"rgb": np.asarray(scenes["rgb"])[vm], "masks": np.asarray(scenes["masks"])[vm]}


# ------------------------------------------------------------------------------------ training
def _meta_config(config: SegmentationConfig, train: SegmentationTrainConfig) -> dict:
    return json.loads(json.dumps({"segmentation": dataclasses.asdict(config), "train": dataclasses.asdict(train)}))


def train_segmenter(workdir: str | Path, data, minutes: float, steps: int | None = None, batch_size: int = 16,
                    init: str | Path | None = None, seed: int = 0, progress: bool = True,
                    config: SegmentationConfig | None = None,
                    train: SegmentationTrainConfig | None = None) -> dict:
    """Train until ``minutes`` of wall time or ``steps`` total steps, then checkpoint; returns a summary.

    ``data``: a scenes folder (or stacked records, ``load_scenes``). ``batch_size`` / ``seed`` override
    ``train``'s. ``init``: a segmentation weights folder (e.g. ``assets/segmentation``) to start from, with
    a fresh optimiser (its config is used when ``config`` is None); ignored when the work folder holds a
    checkpoint, which is resumed (params and optimiser state) and must have the same configs.
    """
    from tqdm import tqdm

    train = dataclasses.replace(train or SegmentationTrainConfig(), batch_size=batch_size, seed=seed)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    ckpt = workdir / "checkpoint"
    resume = (ckpt / "meta.json").exists()
    init_meta = None
    if resume:
        stored = load_meta(ckpt)["config"]
        config = config or config_from_meta({"config": stored}, ckpt)
    elif init is not None:
        init_meta = load_meta(init)
        config = config or config_from_meta(init_meta, init)
    config = config or SegmentationConfig()
    meta_config = _meta_config(config, train)
    make_params = lambda: init_params(jax.random.PRNGKey(train.seed), config)  # noqa: E731
    if not resume and init is not None:
        params, init_meta = restore_params(init, make_params)
        meta_config["init"] = init_record(init, init_meta)
    else:
        params = make_params()
    state = create_train_state(params, train)
    step = 0
    if resume:
        if stored.get("segmentation") != meta_config["segmentation"]:
            raise CheckpointError(f"checkpoint {ckpt} was trained with another segmentation config")
        if "init" in stored:
            meta_config["init"] = stored["init"]
        state, meta = restore(ckpt, state)
        step = int(meta["step"])

    t0 = time.perf_counter()
    views = valid_views(load_scenes(data, keys=("rgb", "masks", "view_mask")))
    load_seconds = time.perf_counter() - t0
    num_views = len(views["rgb"])
    train_step = build_train_step(config, train)
    key = jax.random.PRNGKey(train.seed + 1)
    rng = np.random.default_rng([train.seed, step])
    first, row, first_step_seconds = step, {}, None
    start = last_ckpt = time.perf_counter()
    with (workdir / "metrics.jsonl").open("a") as log, \
            tqdm(desc="segmentation", unit="step", initial=step, total=steps, disable=not progress) as bar:
        while (steps is None or step < steps) and time.perf_counter() - start < 60 * minutes:
            idx = rng.integers(0, num_views, train.batch_size)
            batch = {"rgb": views["rgb"][idx], "masks": views["masks"][idx]}
            state, metrics = train_step(state, batch, jax.random.fold_in(key, step))
            step += 1
            bar.update(1)
            if first_step_seconds is None:
                jax.block_until_ready(metrics)
                first_step_seconds = time.perf_counter() - start
            if step % train.log_every == 0 or step == steps:
                row = {k: float(v) for k, v in jax.device_get(metrics).items()}
                log.write(json.dumps({"step": step, "time": time.time(),
                                      "seconds": round(time.perf_counter() - start, 2), **row}) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{row['loss']:.3f}", iou=f"{row['fg_iou']:.3f}")
            if time.perf_counter() - last_ckpt > 60 * train.checkpoint_minutes:
                save(ckpt, jax.device_get(state), meta_config, step)
                last_ckpt = time.perf_counter()
    jax.block_until_ready(state)
    seconds = time.perf_counter() - start
    save(ckpt, jax.device_get(state), meta_config, step)
    done = step - first
    rate = (done - 1) * train.batch_size / max(seconds - (first_step_seconds or 0.0), 1e-9) if done > 1 else None
    return {"step": step, "steps_this_run": done, "seconds": round(seconds, 2),
            "first_step_seconds": first_step_seconds and round(first_step_seconds, 2),
            "views_per_second": rate and round(rate, 2), "train_views": num_views,
            "data_load_seconds": round(load_seconds, 2), "last_metrics": row}


def export_segmenter(workdir: str | Path, out: str | Path, with_checkpoint: bool = True) -> Path:
    """Write the params of ``workdir``'s checkpoint as a weights folder ``out`` (state.msgpack + meta.json), with
    the run's metrics.jsonl and, when under CHECKPOINT_COPY_LIMIT bytes, the full checkpoint (optimiser state
    included) as ``out/checkpoint`` so that another machine can resume it."""
    workdir, out = Path(workdir), Path(out)
    ckpt = workdir / "checkpoint" if (workdir / "checkpoint" / "meta.json").exists() else workdir
    stored = load_meta(ckpt)["config"]
    config = config_from_meta({"config": stored}, ckpt)
    train = SegmentationTrainConfig(**stored["train"])
    export_params(ckpt, out, create_train_state(init_params(jax.random.PRNGKey(0), config), train))
    if (workdir / "metrics.jsonl").exists():
        shutil.copyfile(workdir / "metrics.jsonl", out / "metrics.jsonl")
    size = sum(f.stat().st_size for f in ckpt.iterdir() if f.is_file())
    if with_checkpoint and size <= CHECKPOINT_COPY_LIMIT and ckpt.resolve() != (out / "checkpoint").resolve():
        shutil.rmtree(out / "checkpoint", ignore_errors=True)
        shutil.copytree(ckpt, out / "checkpoint")
    return out


# ------------------------------------------------------------------------------------ evaluation
def _dilate(x: np.ndarray) -> np.ndarray:
    """3x3 binary dilation over the last two axes."""
    p = np.pad(x, [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)])
    h, w = x.shape[-2:]
    out = np.zeros_like(x)
    for di in range(3):
        for dj in range(3):
            out |= p[..., di:di + h, dj:dj + w]
    return out


def _instances(fg: np.ndarray, bd: np.ndarray, gt: np.ndarray, min_pixels: int) -> tuple[int, int]:
    """(objects found at IoU >= 0.5, objects with >= min_pixels visible) in one view, instances = 4-connected
    components of fg & ~bd."""
    from scipy import ndimage

    labels, n = ndimage.label(fg & ~bd)
    found = total = 0
    for k in np.unique(gt[gt > 0]):
        obj = gt == k
        area = int(obj.sum())
        if area < min_pixels:
            continue
        total += 1
        hit = labels[obj]
        hit = hit[hit > 0]
        if hit.size == 0:
            continue
        best = np.bincount(hit).argmax()
        comp = labels == best
        if (comp & obj).sum() / (comp | obj).sum() >= 0.5:
            found += 1
    return found, total


def evaluate_segmenter(params, config: SegmentationConfig, scenes, max_scenes: int | None = None,
                       progress: bool = False, min_instance_pixels: int = 20) -> dict:
    """Scores on the valid views of ``scenes`` (a scenes folder or stacked records; at most ``max_scenes``).

    foreground_iou: sum of intersections / sum of unions over all valid views (prediction: logit > 0);
    mean_view_iou: per-view IoU averaged over views with a non-empty union; per_material: IoU restricted
    to each material's object pixels (pixels of objects of other materials ignored, background false
    positives counted); per_kind: foreground IoU of each scene kind; boundary precision / recall on the
    pixel targets of ``boundary_target`` (and within 1 pixel: ``*_tol1``); instance_recall: the share of
    objects with >= ``min_instance_pixels`` visible pixels that a component of fg & ~boundary covers at
    IoU >= 0.5; ms_per_view: the jitted network on one scene's view slots (compile excluded).
    """
    from tqdm import tqdm

    from defcorn_env.objects import MATERIALS
    from defcorn_env.scenes import SCENE_KINDS

    data = load_scenes(scenes, max_scenes)
    run = jax.jit(functools.partial(segment, config=config))
    counts = {"i": 0, "u": 0, **{f"{n}_{x}": 0 for n in MATERIALS + SCENE_KINDS for x in "iu"},
              "bd_tp": 0, "bd_pred": 0, "bd_true": 0, "bd_tp_p": 0, "bd_tp_r": 0}
    view_ious, found, total, seconds, timed_views = [], 0, 0, 0.0, 0
    n_scenes = len(data["rgb"])
    for s in tqdm(range(n_scenes), desc="segmentation eval", disable=not progress):
        rgb = data["rgb"][s]
        jax.block_until_ready(run(params, rgb)) if s == 0 else None  # compile outside the clock
        t = time.perf_counter()
        fg_l, bd_l = jax.block_until_ready(run(params, rgb))
        seconds += time.perf_counter() - t
        timed_views += len(rgb)
        vm = np.asarray(data["view_mask"][s], bool)
        fg = np.asarray(fg_l)[vm] > 0
        bd = (np.asarray(bd_l)[vm] > 0) & fg
        gt = np.asarray(data["masks"][s])[vm].astype(np.int32)
        truth = gt > 0
        inter, union = fg & truth, fg | truth
        counts["i"] += int(inter.sum())
        counts["u"] += int(union.sum())
        for v in range(len(gt)):
            if union[v].any():
                view_ious.append(inter[v].sum() / union[v].sum())
        kind = SCENE_KINDS[int(data["kind"][s])]
        counts[f"{kind}_i"] += int(inter.sum())
        counts[f"{kind}_u"] += int(union.sum())
        material = np.asarray(data["material"][s]).astype(np.int32)
        pixel_material = np.where(truth, np.concatenate([[-1], material])[gt], -1)
        for m, name in enumerate(MATERIALS):
            mine = truth & (pixel_material == m)
            keep = ~(truth & (pixel_material != m))
            counts[f"{name}_i"] += int((fg & mine).sum())
            counts[f"{name}_u"] += int(((fg | mine) & keep).sum())
        bt = np.asarray(boundary_target(gt))
        counts["bd_tp"] += int((bd & bt).sum())
        counts["bd_pred"] += int(bd.sum())
        counts["bd_true"] += int(bt.sum())
        counts["bd_tp_p"] += int((bd & _dilate(bt)).sum())
        counts["bd_tp_r"] += int((bt & _dilate(bd)).sum())
        for v in range(len(gt)):
            f, t_ = _instances(fg[v], bd[v], gt[v], min_instance_pixels)
            found, total = found + f, total + t_
    ratio = lambda a, b: float(a / b) if b else None  # noqa: E731
    return {
        "scenes": n_scenes, "views": int(np.asarray(data["view_mask"], bool).sum()),
        "foreground_iou": ratio(counts["i"], counts["u"]),
        "mean_view_iou": float(np.mean(view_ious)) if view_ious else None,
        "per_material": {n: ratio(counts[f"{n}_i"], counts[f"{n}_u"]) for n in MATERIALS},
        "per_kind": {n: ratio(counts[f"{n}_i"], counts[f"{n}_u"]) for n in SCENE_KINDS},
        "boundary": {"precision": ratio(counts["bd_tp"], counts["bd_pred"]),
                     "recall": ratio(counts["bd_tp"], counts["bd_true"]),
                     "precision_tol1": ratio(counts["bd_tp_p"], counts["bd_pred"]),
                     "recall_tol1": ratio(counts["bd_tp_r"], counts["bd_true"]),
                     "target_pixels": counts["bd_true"]},
        "instance_recall": ratio(found, total), "instances": total,
        "ms_per_view": ratio(1000.0 * seconds, timed_views),
    }
