"""CLIP training data from the env's renders: object crops and whole views, with captions drawn from
each object's category, colour and material (with synonyms and templates).

A dataset is a dict of numpy arrays (C crops, V views, N = ``MAX_OBJECTS`` object slots)::

    crops        (C, S, S, 3) uint8  a square box around one object's instance mask in one view (margin kept
                                     for crop jitter), S = ``crop_size``
    crop_labels  (C, 3)       int8   (category, colour, material) indices into CATEGORIES / COLOURS / MATERIALS
    views        (V, h, w, 3) uint8  whole views resized to ``view_size``
    view_masks   (V, h, w)    uint8  0 background, k + 1 = object k (nearest-resized instance masks)
    view_labels  (V, N, 3)    int8   labels of the scene's objects; -1 on padded slots

Labels, not captions, are stored: ``caption`` draws a fresh phrasing every time. A caption's ``key`` is
its (category, colour, material) with -1 for what it leaves out ("a shiny object" -> (-1, -1, 1)); an
image matches every caption whose key agrees with its labels where the key says something.
"""
from __future__ import annotations

import functools
import itertools
import json
import multiprocessing
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from defcorn_agent.errors import DefcornAgentError
from defcorn_env.datagen.scenes import SceneDataConfig, generate_scene_record, shard_seeds
from defcorn_env.errors import InvalidSceneError
from defcorn_env.objects import CATEGORIES, COLOURS, MATERIALS
from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
from defcorn_env.scenes import MAX_OBJECTS

COLOUR_NAMES = tuple(COLOURS)
CATEGORY_WORDS = {"bowl": ("bowl", "dish"), "bottle": ("bottle", "flask"), "cup": ("cup", "tumbler"),
                  "can": ("can", "tin", "soda can"), "mug": ("mug", "coffee mug"), "camera": ("camera", "photo camera")}
COLOUR_WORDS = {**{c: (c,) for c in COLOUR_NAMES}, "grey": ("grey", "gray"), "purple": ("purple", "violet")}
MATERIAL_WORDS = {"matte": ("matte", "dull"), "shiny": ("shiny", "glossy"), "transparent": ("transparent", "clear", "see-through")}
GENERIC_WORDS = ("object", "thing", "item")
TEMPLATES = ("a photo of {a}.", "a photo of the {}.", "a rendering of {a}.", "a picture of the {}.", "the {}", "{a}",
             "{}", "a close-up photo of {a}.")
KEYS = ("crops", "crop_labels", "views", "view_masks", "view_labels")


class ClipDataError(DefcornAgentError, ValueError):
    """A CLIP dataset file is missing or lacks arrays."""


@dataclass(frozen=True)
class ClipDataConfig:
    """What is rendered and cut out per scene (data: ``asdict`` is JSON-safe)."""

    render_size: tuple[int, int] = (192, 336)  # H, W of the renders crops are cut from
    view_size: tuple[int, int] = (96, 168)  # H, W whole views are stored at (the estimator's 64 x 112, as dense features see it)
    crop_size: int = 96
    views: tuple[int, int] = (MIN_VIEWS, MAX_VIEWS)
    objects: tuple[int, int] = (1, MAX_OBJECTS)
    min_crop_pixels: int = 64  # mask pixels (at render_size) an object needs in a view to be cropped there
    crop_margin: float = 0.3  # the square box side is (1 + margin) x the mask's longer box side
    split: str = "train"

    def scene_config(self) -> SceneDataConfig:
        return SceneDataConfig(image_size=self.render_size, views=self.views, objects=self.objects, split=self.split,
                               num_surface_points=1)


# ------------------------------------------------------------------------------------------ captions
def _with_article(phrase: str) -> str:
    return ("an " if phrase[0] in "aeiou" else "a ") + phrase


def caption(labels: Sequence[int], rng: np.random.Generator) -> tuple[str, tuple[int, int, int]]:
    """A random caption of an object with (category, colour, material) ``labels``, and its key.

    The noun is a category synonym (90 %) or a generic word ("object"); colour and material are
    each named with probability 0.7 and 0.5 (at least one of them with a generic noun).
    """
    category, colour, material = (int(v) for v in labels)
    generic = rng.random() < 0.1
    say_colour, say_material = rng.random() < 0.7, rng.random() < 0.5
    if generic and not (say_colour or say_material):
        say_colour = True
    words = [rng.choice(GENERIC_WORDS) if generic else rng.choice(CATEGORY_WORDS[CATEGORIES[category]])]
    adjectives = ([str(rng.choice(MATERIAL_WORDS[MATERIALS[material]]))] if say_material else []) + \
                 ([str(rng.choice(COLOUR_WORDS[COLOUR_NAMES[colour]]))] if say_colour else [])
    if len(adjectives) == 2 and rng.random() < 0.2:
        adjectives.reverse()
    phrase = " ".join(adjectives + [str(w) for w in words])
    template = TEMPLATES[int(rng.integers(len(TEMPLATES)))]
    text = template.replace("{a}", _with_article(phrase)).replace("{}", phrase)
    key = (-1 if generic else category, colour if say_colour else -1, material if say_material else -1)
    return text, key


def matches(keys: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(I, T) bool: image i (labels (I, 3)) fits caption t (keys (T, 3), -1 = not said)."""
    keys, labels = np.asarray(keys)[None], np.asarray(labels)[:, None]
    return np.all((keys == -1) | (keys == labels), axis=-1)


def full_phrase(labels: Sequence[int]) -> str:
    """The env's phrase for an object: "the shiny red mug"."""
    category, colour, material = (int(v) for v in labels)
    return f"the {MATERIALS[material]} {COLOUR_NAMES[colour]} {CATEGORIES[category]}"


def attribute_prompts() -> dict[str, list[str]]:
    """Zero-shot prompts per attribute, in index order: {"category": [...6], "colour": [...11], "material": [...3]}."""
    return {"category": [f"a photo of {_with_article(c)}." for c in CATEGORIES],
            "colour": [f"a photo of {_with_article(c)} object." for c in COLOUR_NAMES],
            "material": [f"a photo of {_with_article(m)} object." for m in MATERIALS]}


# --------------------------------------------------------------------------------------- rendering
def _square_crop(image: np.ndarray, mask: np.ndarray, margin: float, size: int) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    cy, cx = (rows.min() + rows.max() + 1) / 2, (cols.min() + cols.max() + 1) / 2
    half = (1 + margin) * max(rows.max() + 1 - rows.min(), cols.max() + 1 - cols.min()) / 2
    box = tuple(int(round(v)) for v in (cx - half, cy - half, cx + half, cy + half))
    return np.asarray(Image.fromarray(image).crop(box).resize((size, size), Image.Resampling.BILINEAR))


def scene_samples(config: ClipDataConfig, seed: int) -> dict[str, np.ndarray]:
    """The crops and views of one rendered scene (keys and shapes: module docstring), deterministic for ``seed``."""
    record = generate_scene_record(config.scene_config(), seed)
    labels = np.stack([record["category"], record["colour"], record["material"]], axis=1).astype(np.int8)
    labels[~record["object_mask"]] = -1
    h, w = config.view_size
    crops, crop_labels, views, view_masks = [], [], [], []
    for v in range(int(record["num_views"])):
        rgb, masks = record["rgb"][v], record["masks"][v]
        counts = np.bincount(masks.ravel(), minlength=MAX_OBJECTS + 1)
        for k in np.flatnonzero(record["object_mask"]):
            if counts[k + 1] >= config.min_crop_pixels:
                crops.append(_square_crop(rgb, masks == k + 1, config.crop_margin, config.crop_size))
                crop_labels.append(labels[k])
        views.append(np.asarray(Image.fromarray(rgb).resize((w, h), Image.Resampling.BILINEAR)))
        view_masks.append(np.asarray(Image.fromarray(masks).resize((w, h), Image.Resampling.NEAREST)))
    s = config.crop_size
    return {"crops": np.asarray(crops, np.uint8).reshape(-1, s, s, 3),
            "crop_labels": np.asarray(crop_labels, np.int8).reshape(-1, 3),
            "views": np.stack(views), "view_masks": np.stack(view_masks),
            "view_labels": np.repeat(labels[None], len(views), axis=0)}


def _worker_init() -> None:
    import defcorn_env  # noqa: F401  (sets MUJOCO_GL before mujoco in a spawned process)


def _samples_or_none(config: ClipDataConfig, seed: int) -> dict[str, np.ndarray] | None:
    try:
        return scene_samples(config, seed)
    except InvalidSceneError:  # a seed whose scene never settles is skipped
        return None


def generate_clip_data(config: ClipDataConfig, scenes: int | None = None, minutes: float | None = None,
                       workers: int = 1, seed: int = 0, chunk: int = 64, progress: bool = False) -> dict[str, np.ndarray]:
    """Render scenes (seeds ``shard_seeds(seed, i, chunk)`` for chunk i = 0, 1, ...) until ``scenes`` are
    done or ``minutes`` have passed (checked per chunk), with ``workers`` spawned processes; returns the
    concatenated arrays plus ``scenes`` () int64 (how many scenes they came from)."""
    if scenes is None and minutes is None:
        raise ValueError("give scenes or minutes (or both)")
    from tqdm import tqdm

    fn = functools.partial(_samples_or_none, config)
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init) if workers > 1 else None
    parts, done, start = [], 0, time.perf_counter()
    try:
        with tqdm(desc=f"clip data ({config.split})", unit="scene", total=scenes, disable=not progress) as bar:
            for index in itertools.count():
                if (scenes is not None and done >= scenes) or \
                        (minutes is not None and time.perf_counter() - start >= 60 * minutes):
                    break
                seeds = shard_seeds(seed, index, chunk if scenes is None else min(chunk, scenes - done))
                results = pool.map(fn, seeds) if pool else map(fn, seeds)
                parts.extend(r for r in results if r is not None)
                done += len(seeds)
                bar.update(len(seeds))
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    data = {key: np.concatenate([p[key] for p in parts]) for key in KEYS}
    data["scenes"] = np.asarray(done, np.int64)
    return data


# ------------------------------------------------------------------------------------------- files
def save_clip_data(path: str | Path, data: dict[str, np.ndarray], config: ClipDataConfig) -> Path:
    """Write ``data`` and its ``config`` (as JSON) to one uncompressed ``.npz``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, config=np.asarray(json.dumps(asdict(config))), **data)
    tmp.replace(path)
    return path


def load_clip_data(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a ``save_clip_data`` file (``config`` as a JSON string array); ClipDataError if unusable."""
    path = Path(path)
    if not path.is_file():
        raise ClipDataError(f"no CLIP dataset at {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {key: f[key] for key in f.files}
    except (OSError, ValueError) as exc:
        raise ClipDataError(f"cannot read CLIP dataset {path}: {exc}") from exc
    missing = [k for k in KEYS if k not in data]
    if missing:
        raise ClipDataError(f"CLIP dataset {path} lacks {missing}")
    return data
