"""Resumable training of the project's CLIP on ``clip_data`` crops and views, and export to ``local-dir:`` form.

Each step draws ``batch_size`` crops (jittered: random scale / shift, horizontal flip) with fresh captions
and ``view_batch`` whole views. Losses, both symmetric InfoNCE over the batch with soft targets that
spread over every caption an image fits (``clip_data.matches``):

- crop loss: ``encode_image`` of each crop against the captions;
- region loss: MaskCLIP dense tokens (``clip.dense_tokens``) of each view, unit-normalised and averaged
  over each visible object's mask (as grounding pools them), against captions of those objects.

A work folder holds ``checkpoint/`` (``model.safetensors``, ``optimizer.safetensors``, ``meta.json`` with
the configs, step and sha256 of both files: no pickle) and ``metrics.jsonl``; calling ``train_clip``
again on it resumes. Held-out metrics (``evaluate_clip``) use TEST-split scenes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save, save_file

from defcorn_agent.checkpoint import CheckpointError
from defcorn_agent.grounding import clip
from defcorn_agent.grounding.clip_data import (
    attribute_prompts, caption, full_phrase, load_clip_data, matches,
)
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS
from defcorn_env.tasks.commands import referring_phrases

MODEL_STATE, OPTIMIZER_STATE, META = "model.safetensors", "optimizer.safetensors", "meta.json"


@dataclasses.dataclass(frozen=True)
class ClipTrainConfig:
    """How to train (the network itself is an open_clip model config dict)."""

    batch_size: int = 256  # crops per step
    view_batch: int = 32  # whole views per step for the region loss (0: crops only)
    region_weight: float = 1.0
    min_region_pixels: int = 6  # mask pixels (at view size) an object needs to count as visible
    jitter: float = 0.15  # crop jitter: scale in [1 - jitter, 1], shift up to jitter / 2 of the side
    learning_rate: float = 5e-4
    weight_decay: float = 0.1
    warmup_steps: int = 200
    seed: int = 0
    log_every: int = 50
    eval_every: int = 1000
    eval_crops: int = 1024
    eval_views: int = 256
    checkpoint_minutes: float = 5.0


# ------------------------------------------------------------------------------------------- losses
def soft_clip_loss(a: torch.Tensor, b: torch.Tensor, positives: torch.Tensor, logit_scale: torch.Tensor) -> torch.Tensor:
    """Symmetric InfoNCE of unit rows a (I, D) and b (T, D); ``positives`` (I, T) bool spreads each row's
    (and column's) target uniformly over its positives (the diagonal must be among them)."""
    logits = logit_scale.exp() * a @ b.T
    pos = positives.float()
    rows = -(pos / pos.sum(1, keepdim=True) * F.log_softmax(logits, dim=1)).sum(1).mean()
    cols = -(pos / pos.sum(0, keepdim=True) * F.log_softmax(logits, dim=0)).sum(0).mean()
    return (rows + cols) / 2


def jitter_crops(x: torch.Tensor, amount: float, generator: torch.Generator) -> torch.Tensor:
    """(B, 3, S, S) -> the same size, each zoomed in by a random factor in [1 - amount, 1], shifted by up to
    ``amount / 2`` of the side, and flipped left-right with probability 1/2 (bilinear resampling)."""
    b = x.shape[0]
    rand = torch.rand(b, 4, generator=generator, device=generator.device).to(x.device)
    scale = 1 - amount * rand[:, 0]
    flip = torch.where(rand[:, 3] < 0.5, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3, device=x.device)
    theta[:, 0, 0], theta[:, 1, 1] = scale * flip, scale
    theta[:, :, 2] = amount * (rand[:, 1:3] - 0.5)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def region_features(tokens: torch.Tensor, masks: torch.Tensor, num_objects: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask-pooled dense features: tokens (B, gh, gw, D), masks (B, h, w) int (k + 1 = object k) ->
    ((B, N, D) unit means of the unit token features weighted by each object's share of each patch,
    (B, N) pixel counts)."""
    b, gh, gw, _ = tokens.shape
    onehot = F.one_hot(masks.long(), num_objects + 1)[..., 1:].permute(0, 3, 1, 2).float()  # (B, N, h, w)
    weights = F.adaptive_avg_pool2d(onehot, (gh, gw)).flatten(2)  # (B, N, gh * gw)
    feats = F.normalize(tokens.flatten(1, 2), dim=-1)
    pooled = weights @ feats / weights.sum(-1, keepdim=True).clamp_min(1e-6)
    return F.normalize(pooled, dim=-1), onehot.sum((2, 3))


class _Captions:
    """Draws captions and tokenises them, caching the token rows of every caption seen."""

    def __init__(self, tokenizer):
        self.tokenizer, self.cache = tokenizer, {}

    def __call__(self, labels: np.ndarray, rng: np.random.Generator, device) -> tuple[torch.Tensor, np.ndarray]:
        texts, keys = zip(*(caption(row, rng) for row in labels))
        new = [t for t in set(texts) if t not in self.cache]
        if new:
            self.cache.update(zip(new, self.tokenizer(new)))
        return torch.stack([self.cache[t] for t in texts]).to(device), np.asarray(keys)


def make_step(model, train: ClipTrainConfig, data: dict[str, np.ndarray], device: torch.device):
    """``loss_fn(step) -> (loss, metrics)`` drawing batch ``step`` deterministically from (seed, step)."""
    crops = torch.from_numpy(data["crops"]).to(device)
    crop_labels = data["crop_labels"]
    views = torch.from_numpy(data["views"]).to(device)
    view_masks = torch.from_numpy(data["view_masks"]).to(device)
    view_labels = data["view_labels"]
    captions = _Captions(clip.tokenizer_for(model))
    image_size = tuple(model.visual.image_size)
    view_size = clip.dense_size(model, *views.shape[1:3])
    num_slots = view_labels.shape[1]

    def loss_fn(step: int):
        rng = np.random.default_rng([train.seed, step])
        gen = torch.Generator(device).manual_seed(int(rng.integers(2 ** 62)))
        idx = rng.integers(len(crops), size=train.batch_size)
        tokens, keys = captions(crop_labels[idx], rng, device)
        x = jitter_crops(clip.preprocess(model, crops[idx], image_size), train.jitter, gen)
        images = model.encode_image(x, normalize=True)
        texts = model.encode_text(tokens, normalize=True)
        positives = torch.from_numpy(matches(keys, crop_labels[idx])).to(device)
        crop_loss = soft_clip_loss(images, texts, positives, model.logit_scale)
        metrics = {"crop_loss": crop_loss}
        loss = crop_loss
        if train.view_batch:
            vidx = rng.integers(len(views), size=train.view_batch)
            dense = clip.dense_tokens(model, clip.preprocess(model, views[vidx], view_size))
            pooled, counts = region_features(dense, view_masks[vidx], num_slots)
            visible = (counts >= train.min_region_pixels).cpu().numpy() & (view_labels[vidx] >= 0).all(-1)
            if visible.sum() >= 2:
                labels = view_labels[vidx][visible]
                tokens, keys = captions(labels, rng, device)
                region = pooled[torch.from_numpy(visible).to(device)]
                texts = model.encode_text(tokens, normalize=True)
                positives = torch.from_numpy(matches(keys, labels)).to(device)
                region_loss = soft_clip_loss(region, texts, positives, model.logit_scale)
                loss = loss + train.region_weight * region_loss
                metrics["region_loss"] = region_loss
        metrics["loss"] = loss
        return loss, metrics

    return loss_fn


# --------------------------------------------------------------------------------------- evaluation
def evaluate_clip(model: clip.ClipModel, data: dict[str, np.ndarray], max_crops: int = 1024,
                  max_views: int = 256, min_region_pixels: int = 6) -> dict[str, float]:
    """Held-out metrics of ``model`` on a ``clip_data`` dataset:

    - ``retrieval_top1``: for each crop's full phrase ("the shiny red mug"), is the best-scoring crop
      among all of them one of that phrase;
    - ``category_acc`` / ``colour_acc`` / ``material_acc`` / ``attribute_acc`` (their mean): zero-shot
      crop -> attribute with ``attribute_prompts``;
    - ``region_top1``: in each view, for each visible object with a unique referring phrase in its scene
      (``referring_phrases``), does that phrase score highest on the object's mask-pooled dense features
      among the view's visible objects (the grounding rule, one view, ground-truth masks).
    """
    crops, labels = data["crops"][:max_crops], data["crop_labels"][:max_crops]
    images = np.concatenate([model.encode_image(crops[i:i + 256]) for i in range(0, len(crops), 256)])
    out = {}
    for a, (attr, prompts) in enumerate(attribute_prompts().items()):
        out[f"{attr}_acc"] = float(np.mean(np.argmax(images @ model.encode_text(prompts).T, 1) == labels[:, a]))
    out["attribute_acc"] = float(np.mean([out[f"{a}_acc"] for a in ("category", "colour", "material")]))
    phrases = sorted({full_phrase(row) for row in labels})
    queries = model.encode_text(phrases)
    best = np.argmax(queries @ images.T, axis=1)
    out["retrieval_top1"] = float(np.mean([full_phrase(labels[i]) == p for p, i in zip(phrases, best)]))
    hits = []
    for v in range(min(max_views, len(data["views"]))):
        slots = data["view_labels"][v]
        mask = data["view_masks"][v]
        present = np.flatnonzero((slots >= 0).all(-1))
        counts = np.bincount(mask.ravel(), minlength=len(slots) + 1)[1:]
        visible = [k for k in present if counts[k] >= min_region_pixels]
        named = dict(zip(present, referring_phrases([_Described(*slots[k]) for k in present])))
        targets = [k for k in visible if named[k] is not None]
        if len(visible) < 2 or not targets:
            continue
        dense = model.dense_features(data["views"][v:v + 1])[0]
        regions = np.stack([dense[mask == k + 1].mean(0) for k in visible])
        scores = model.encode_text([named[k] for k in targets]) @ regions.T  # (targets, visible)
        hits.extend(np.asarray(visible)[np.argmax(scores, 1)] == np.asarray(targets))
    out["region_top1"] = float(np.mean(hits)) if hits else float("nan")
    out["region_queries"] = len(hits)
    return out


@dataclasses.dataclass(frozen=True)
class _Described:
    """An object as ``referring_phrases`` sees it, from (category, colour, material) indices."""

    category_index: int
    colour_index: int
    material_index: int

    @property
    def category(self) -> str:
        return CATEGORIES[self.category_index]

    @property
    def colour_name(self) -> str:
        return tuple(COLOURS)[self.colour_index]

    @property
    def material(self) -> str:
        return MATERIALS[self.material_index]


# ------------------------------------------------------------------------------------- checkpoints
def _write(path: Path, payload: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(payload)
    os.replace(tmp, path)


def _save_tensors(tensors: dict[str, torch.Tensor]) -> bytes:
    return save({k: v.detach().contiguous().cpu() for k, v in tensors.items()})


def save_checkpoint(folder: Path, model, optimizer: torch.optim.Optimizer, config: dict, step: int) -> None:
    """Model and optimizer tensors as safetensors, and meta.json (config, step, param groups, hashes)."""
    folder.mkdir(parents=True, exist_ok=True)
    opt = optimizer.state_dict()
    opt_tensors = {f"{i}.{k}": v for i, s in opt["state"].items() for k, v in s.items()}
    blobs = {MODEL_STATE: _save_tensors(model.state_dict()), OPTIMIZER_STATE: _save_tensors(opt_tensors)}
    for name, blob in blobs.items():
        _write(folder / name, blob)
    meta = {"config": config, "step": int(step), "param_groups": opt["param_groups"],
            "sha256": {name: hashlib.sha256(blob).hexdigest() for name, blob in blobs.items()}}
    _write(folder / META, json.dumps(meta, indent=2).encode())


def load_meta(folder: Path) -> dict:
    """The meta.json of a CLIP checkpoint; CheckpointError if missing or unreadable."""
    try:
        return json.loads((folder / META).read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"no CLIP checkpoint at {folder} ({META} missing)") from exc
    except ValueError as exc:
        raise CheckpointError(f"corrupted {folder / META}: {exc}") from exc


def _load_tensors(folder: Path, name: str, meta: dict) -> dict[str, torch.Tensor]:
    path = folder / name
    if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != meta["sha256"].get(name):
        raise CheckpointError(f"{path} is missing or corrupted (sha256 does not match {META})")
    return load_file(path)


def load_checkpoint(folder: Path, model, optimizer: torch.optim.Optimizer | None = None) -> dict:
    """Restore ``model`` (and ``optimizer``) in place from a checkpoint folder; returns its meta."""
    meta = load_meta(folder)
    try:
        model.load_state_dict(_load_tensors(folder, MODEL_STATE, meta))
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {folder} does not fit this model: {exc}") from exc
    if optimizer is not None:
        state: dict[int, dict] = {}
        for key, value in _load_tensors(folder, OPTIMIZER_STATE, meta).items():
            i, name = key.split(".", 1)
            state.setdefault(int(i), {})[name] = value
        optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return meta


# ------------------------------------------------------------------------------------------ training
def _learning_rate(train: ClipTrainConfig, step: int, max_steps: int | None) -> float:
    """Linear warm-up, then constant, or cosine to 10 % at ``max_steps`` when that is given."""
    lr = train.learning_rate * min(1.0, (step + 1) / max(1, train.warmup_steps))
    if max_steps:
        lr *= 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, step / max_steps)))
    return lr


def train_clip(workdir: str | Path, minutes: float, max_steps: int | None = None,
               config: ClipTrainConfig = ClipTrainConfig(), model_cfg: dict | None = None, *,
               data: str | Path | dict, eval_data: str | Path | dict | None = None,
               device: str | None = None, progress: bool = True) -> dict:
    """Train until ``minutes`` of wall time or ``max_steps`` total steps, then checkpoint and evaluate.

    ``data`` / ``eval_data``: ``clip_data`` datasets (dicts or ``save_clip_data`` files; eval: TEST split).
    ``model_cfg``: an open_clip model config (default ``clip.default_model_cfg()``); on resume it must
    equal the checkpoint's (``config`` may change: it is stored anew). ``device``: default CUDA if available. Returns a summary.
    """
    from tqdm import tqdm

    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    data = data if isinstance(data, dict) else load_clip_data(data)
    eval_data = eval_data if eval_data is None or isinstance(eval_data, dict) else load_clip_data(eval_data)
    model_cfg = json.loads(json.dumps(model_cfg or clip.default_model_cfg()))
    meta_config = json.loads(json.dumps({"model": model_cfg, "train": dataclasses.asdict(config)}))
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    ckpt = workdir / "checkpoint"
    torch.manual_seed(config.seed)
    model = clip.create_clip(model_cfg, device=str(device)).train()
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embedding" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embedding" not in n)]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": config.weight_decay},
                                   {"params": rest, "weight_decay": 0.0}], lr=config.learning_rate)
    step = 0
    if (ckpt / META).exists():
        if load_meta(ckpt)["config"]["model"] != model_cfg:
            raise CheckpointError(f"checkpoint {ckpt} holds another model config than the one asked for")
        step = int(load_checkpoint(ckpt, model, optimizer)["step"])
    loss_fn = make_step(model, config, data, device)
    wrapper = clip.ClipModel(model, clip.tokenizer_for(model), device, "training")
    model.train()  # ClipModel puts it in eval mode
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    first, row, evaluation = step, {}, {}
    start = last_ckpt = last_log = time.perf_counter()

    def run_eval() -> dict:
        if eval_data is None:
            return {}
        model.eval()
        with autocast:
            result = evaluate_clip(wrapper, eval_data, config.eval_crops, config.eval_views, config.min_region_pixels)
        model.train()
        log.write(json.dumps({"step": step, "time": time.time(), "eval": result}) + "\n")
        log.flush()
        return result

    with (workdir / "metrics.jsonl").open("a") as log, \
            tqdm(desc="CLIP", unit="step", initial=step, total=max_steps, disable=not progress) as bar:
        while (max_steps is None or step < max_steps) and time.perf_counter() - start < 60 * minutes:
            for group in optimizer.param_groups:
                group["lr"] = _learning_rate(config, step, max_steps)
            with autocast:
                loss, metrics = loss_fn(step)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            with torch.no_grad():
                model.logit_scale.clamp_(0, math.log(100))
            step += 1
            bar.update(1)
            if step % config.log_every == 0 or step == max_steps:
                now = time.perf_counter()
                row = {k: v.item() for k, v in metrics.items()}
                row.update(logit_scale=model.logit_scale.exp().item(), lr=optimizer.param_groups[0]["lr"],
                           steps_per_s=config.log_every / max(now - last_log, 1e-9))
                last_log = now
                log.write(json.dumps({"step": step, "time": time.time(), **row}) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{row['loss']:.3f}")
            if step % config.eval_every == 0:
                evaluation = run_eval()
            if time.perf_counter() - last_ckpt > 60 * config.checkpoint_minutes:
                save_checkpoint(ckpt, model, optimizer, meta_config, step)
                last_ckpt = time.perf_counter()
        seconds = time.perf_counter() - start
        save_checkpoint(ckpt, model, optimizer, meta_config, step)
        if step % config.eval_every != 0 or not evaluation:
            evaluation = run_eval()
    return {"step": step, "steps_this_run": step - first, "seconds": seconds,
            "crops_per_s": (step - first) * config.batch_size / max(seconds, 1e-9), "last_metrics": row,
            "eval": evaluation}


# -------------------------------------------------------------------------------------------- export
MODEL_CARD = """# defcorn-vit-96: the DEF-oriCORN grounding CLIP

An open_clip model (`open_clip.create_model("local-dir:<this folder>")`, or
`defcorn_agent.grounding.clip.load_clip()`) trained from scratch by `defcorn_agent.grounding.train_clip`
on the env's own renders: object crops and whole views of table / shelf scenes (TRAIN-split shapes),
captioned from each object's category ({categories}), colour ({colours}) and material ({materials}),
with synonyms and templates. It knows nothing else: use an open_clip pretrained model for other vocabulary.

- architecture: {architecture}
- weights: {dtype}, step {step}
- held-out (TEST-split shapes) metrics at export: {metrics}
"""


def export_clip(workdir: str | Path, out_dir: str | Path, dtype: str = "float16") -> Path:
    """Write the checkpoint of ``workdir`` as an open_clip ``local-dir:`` folder (config, weights in
    ``dtype``, MODEL_CARD.md with the last held-out metrics of ``metrics.jsonl``)."""
    workdir, out_dir = Path(workdir), Path(out_dir)
    ckpt = workdir / "checkpoint"
    meta = load_meta(ckpt)
    model_cfg = meta["config"]["model"]
    state = _load_tensors(ckpt, MODEL_STATE, meta)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_file({k: v.to(getattr(torch, dtype)) if v.is_floating_point() else v for k, v in state.items()},
              out_dir / clip.WEIGHTS_FILE)
    (out_dir / clip.CONFIG_FILE).write_text(json.dumps({"model_cfg": model_cfg, "preprocess_cfg": clip.PREPROCESS_CFG},
                                                       indent=2))
    evals = [r["eval"] for r in map(json.loads, (workdir / "metrics.jsonl").read_text().splitlines()) if "eval" in r] \
        if (workdir / "metrics.jsonl").exists() else []
    (out_dir / "MODEL_CARD.md").write_text(MODEL_CARD.format(
        categories=", ".join(CATEGORIES), colours=", ".join(COLOURS), materials=", ".join(MATERIALS),
        architecture=json.dumps(model_cfg), dtype=dtype, step=meta["step"],
        metrics=json.dumps(evals[-1]) if evals else "none recorded"))
    return out_dir
