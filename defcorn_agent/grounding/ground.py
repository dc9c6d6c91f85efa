"""Ground object phrases to oriCORN states: f_ray pixel ownership, CLIP features pooled per object.

For every pixel of every view a camera ray; object i owns the pixel where it is the nearest of the
objects the ray hits (``estimator.render.render_masks`` + ``instance_map``). The dense CLIP features
(V, H, W, D) of the pixels object i owns, over all views, are mean-pooled into e_i (N, D); the score
of a phrase is cosine(e_i, t) and the grounded object the argmax.

``method="occ"`` is the DEF-oriON baseline of the paper's timing table: the same ownership, with the
ray test done by sampling f_occ at ``occ_samples`` points along each ray (over the stretch of the
ray within ``max|p - c| + occ_margin`` of the object's centroid); the first occupied sample is the
hit and its depth. ``ground`` is jitted (config and options static); the functions it is made of are
jittable; ``ground_command`` adds the parser and the CLIP model around it.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.errors import DefcornAgentError
from defcorn_agent.estimator.render import Render, camera_rays, instance_map, pool_masks, render_masks
from defcorn_agent.grounding.commands import ParsedCommand, parse_command
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import occupancy, ray
from defcorn_agent.oricorn.state import ObjectState

OccFn = Callable[[ObjectState, jax.Array], jax.Array]
METHODS = ("ray", "occ")


class GroundingError(DefcornAgentError, ValueError):
    """Inputs of a grounding call that do not fit together (views, sizes, feature widths)."""


class ClipLike(Protocol):
    """What grounding needs of a CLIP model (``defcorn_agent.grounding.clip.ClipModel``)."""

    def encode_text(self, texts: list[str]) -> np.ndarray: ...                 # (T, D), unit rows

    def dense_features(self, images: np.ndarray) -> np.ndarray: ...           # (V, H, W, 3) -> (V, H, W, D)


@dataclasses.dataclass(frozen=True)
class GroundingConfig:
    """How pixels are assigned to objects (hashable: a static argument of the jitted functions).

    method: "ray" (f_ray, one evaluation per object and ray) or "occ" (f_occ sampled along the ray).
    stride: ownership on the grid of every stride-th pixel (features are block-averaged to it).
    threshold: hit probability above which a ray hits an object.
    occ_samples / occ_margin (metres) / occ_chunk (f_occ queries evaluated at once): the "occ" path.
    """

    method: str = "ray"
    stride: int = 1
    threshold: float = 0.5
    occ_samples: int = 32
    occ_margin: float = 0.05
    occ_chunk: int = 1 << 18

    def __post_init__(self):
        if self.method not in METHODS:
            raise GroundingError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.stride < 1 or self.occ_samples < 2 or self.occ_chunk < 1:
            raise GroundingError(f"stride >= 1, occ_samples >= 2 and occ_chunk >= 1 needed, got {self}")


class GroundingResult(NamedTuple):
    """Scores of T phrases against N object slots (for a single (D,) phrase: no T axis)."""

    index: jax.Array      # (T,) int32 argmax of scores over the objects
    scores: jax.Array     # (T, N) cosine(e_i, t); -inf for padded slots and objects that own no pixel
    ownership: jax.Array  # (V, H', W') int32: 0 = nobody, k = slot k - 1 (the env's mask convention)
    pixels: jax.Array     # (N,) int32 pixels each object owns, over all views


class GroundedCommand(NamedTuple):
    """A command resolved to object slots: target, goal (None for fetch) and the scores (T, N)."""

    command: ParsedCommand
    target: int
    goal: int | None
    scores: np.ndarray
    ownership: np.ndarray


def render_occupancy(occ_fn: OccFn, states: ObjectState, object_mask, intrinsics, extrinsics, height: int,
                     width: int, stride: int = 1, num_samples: int = 32, margin: float = 0.05,
                     chunk: int = 1 << 18) -> Render:
    """``render_masks`` with the ray test done by f_occ: occ_fn(state, queries (Q, 3)) -> (Q,) logits.

    Each ray is sampled at ``num_samples`` points over [t* - r, t* + r] (t* the ray parameter closest
    to c, r = max |p - c| + margin; points behind the camera are skipped). objects = sigmoid of the
    largest logit along the ray, depth = the first sample with a positive logit. Rays go through f_occ
    in chunks of about ``chunk`` queries (all objects at once), sequentially, to bound memory.
    """
    origins, dirs = camera_rays(intrinsics, extrinsics, height, width, stride)
    grid, n = dirs.shape[:3], states.c.shape[0]
    flat_dirs = dirs.reshape(-1, 3)
    flat_origins = jnp.broadcast_to(origins[:, None, None], dirs.shape).reshape(-1, 3)
    rays_per_chunk = max(1, chunk // (n * num_samples))
    total = flat_dirs.shape[0]
    padded = -(-total // rays_per_chunk) * rays_per_chunk
    chunked = lambda x: jnp.pad(x, ((0, padded - total), (0, 0))).reshape(-1, rays_per_chunk, 3)  # noqa: E731
    radius = jnp.max(jnp.linalg.norm(states.p - states.c[:, None], axis=-1), axis=-1) + margin  # (N,)
    steps = jnp.linspace(-1.0, 1.0, num_samples)

    def one_object(s: ObjectState, r, o, d):                                       # (C, 3) rays -> (C,) x 2
        t = jnp.sum((s.c - o) * d, axis=-1)[:, None] + r * steps                   # (C, K)
        logits = occ_fn(s, (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3)).reshape(t.shape)
        logits = jnp.where(t > 0.0, logits, -jnp.inf)
        inside = logits > 0.0
        first = jnp.take_along_axis(t, jnp.argmax(inside, axis=-1)[:, None], axis=-1)[:, 0]
        depth = jnp.where(jnp.any(inside, axis=-1), first, t[:, -1])
        return jnp.max(logits, axis=-1), depth

    def one_chunk(rays):
        return jax.vmap(one_object, in_axes=(0, 0, None, None))(states, radius, *rays)  # (N, C) x 2

    logit, depth = jax.lax.map(one_chunk, (chunked(flat_origins), chunked(flat_dirs)))  # (chunks, N, C)
    unchunk = lambda x: jnp.moveaxis(x, 0, 1).reshape(n, -1)[:, :total]  # noqa: E731
    valid = jnp.asarray(object_mask, bool)[:, None]
    objects = jnp.where(valid, jax.nn.sigmoid(unchunk(logit)), 0.0)
    foreground = 1.0 - jnp.prod(1.0 - objects, axis=0)
    return Render(foreground.reshape(grid), objects.reshape(-1, *grid), unchunk(depth).reshape(-1, *grid))


def pixel_ownership(render: Render, view_mask, threshold: float = 0.5) -> jax.Array:
    """(V, H', W') int32 owner of each pixel of a render (``render_masks`` or :func:`render_occupancy`):
    the nearest object whose hit probability exceeds ``threshold`` (0 nobody, k slot k - 1); views
    with view_mask (V,) False own nothing."""
    owner = instance_map(render, threshold)
    return jnp.where(jnp.asarray(view_mask, bool)[:, None, None], owner, 0)


def object_embeddings(ownership: jax.Array, features: jax.Array, num_objects: int,
                      stride: int = 1) -> tuple[jax.Array, jax.Array]:
    """Unit mean features e (N, D) of the pixels each object owns, and the pixel counts (N,) int32.

    ownership (V, H // stride, W // stride) as from :func:`pixel_ownership`; features (V, H, W, D)
    are block-averaged to that grid (``pool_masks``). An object owning no pixel gets e = 0.
    """
    pooled = jnp.moveaxis(pool_masks(jnp.moveaxis(features.astype(jnp.float32), -1, 1), stride), 1, -1)
    onehot = (ownership[None] == jnp.arange(1, num_objects + 1)[:, None, None, None]).astype(jnp.float32)
    sums = jnp.einsum("nvhw,vhwd->nd", onehot, pooled)
    norm = jnp.linalg.norm(sums, axis=-1, keepdims=True)
    pixels = jnp.sum(onehot, axis=(1, 2, 3)).astype(jnp.int32)
    return jnp.where(norm > 0.0, sums / jnp.maximum(norm, 1e-12), 0.0), pixels


def phrase_scores(text: jax.Array, embeddings: jax.Array, pixels: jax.Array, object_mask) -> jax.Array:
    """(T, N) cosine of each text embedding (T, D) with each object's e_i (N, D); -inf where the slot is
    padded or owns no pixel."""
    unit = text / jnp.maximum(jnp.linalg.norm(text, axis=-1, keepdims=True), 1e-12)
    usable = jnp.asarray(object_mask, bool) & (pixels > 0)
    return jnp.where(usable[None], unit @ embeddings.T, -jnp.inf)


@functools.partial(jax.jit, static_argnames=("config", "options"))
def ground(params, text, states: ObjectState, object_mask, features, intrinsics, extrinsics, view_mask=None, *,
           config: OricornConfig, options: GroundingConfig = GroundingConfig()) -> GroundingResult:
    """Ground phrases to object slots (jitted).

    params / config: oriCORN's; text (T, D) or (D,) phrase embeddings; states leading (N,); object_mask
    (N,) bool; features (V, H, W, D) dense CLIP features on the cameras' pixel grid; intrinsics (V, 4),
    extrinsics (V, 4, 4); view_mask (V,) bool or None (all views valid). A (D,) text gives index ()
    and scores (N,).
    """
    v, h, w = features.shape[:3]
    view_mask = jnp.ones(v, bool) if view_mask is None else view_mask
    if options.method == "ray":
        ray_fn = functools.partial(ray, params, config=config)
        render = render_masks(ray_fn, states, object_mask, intrinsics, extrinsics, h, w, options.stride)
    else:
        occ_fn = functools.partial(occupancy, params, config=config)
        render = render_occupancy(occ_fn, states, object_mask, intrinsics, extrinsics, h, w, options.stride,
                                  options.occ_samples, options.occ_margin, options.occ_chunk)
    owner = pixel_ownership(render, view_mask, options.threshold)
    embeddings, pixels = object_embeddings(owner, features, states.c.shape[0], options.stride)
    scores = phrase_scores(jnp.atleast_2d(text), embeddings, pixels, object_mask)
    scores = scores[0] if jnp.ndim(text) == 1 else scores
    return GroundingResult(jnp.argmax(scores, axis=-1).astype(jnp.int32), scores, owner, pixels)


def assign_target_and_goal(scores: np.ndarray) -> tuple[int, int | None]:
    """Target and goal slots from scores (T, N): the argmax for T = 1; for T = 2 the pair i != j that
    maximises scores[0, i] + scores[1, j]."""
    if scores.shape[0] == 1:
        return int(np.argmax(scores[0])), None
    pair = scores[0][:, None] + scores[1][None, :]
    np.fill_diagonal(pair, -np.inf)
    target, goal = np.unravel_index(int(np.argmax(pair)), pair.shape)
    return int(target), int(goal)


def ground_command(command: str | ParsedCommand, clip: ClipLike, images, intrinsics, extrinsics, params,
                   states: ObjectState, object_mask, *, config: OricornConfig,
                   options: GroundingConfig = GroundingConfig(), view_mask=None) -> GroundedCommand:
    """Parse ``command`` (CommandError if it fits no template), embed its phrases and the images
    (V, H, W, 3) uint8 with ``clip``, and ground target and goal among the N estimated states.

    The goal (place commands) is chosen jointly with the target so that the two differ. Raises
    GroundingError when the inputs do not fit together or no usable object owns a pixel.
    """
    parsed = parse_command(command) if isinstance(command, str) else command
    images = np.asarray(images)
    if np.shape(intrinsics) != (images.shape[0], 4) or np.shape(extrinsics) != (images.shape[0], 4, 4):
        raise GroundingError(f"{images.shape[0]} views need intrinsics (V, 4) and extrinsics (V, 4, 4), got "
                             f"{np.shape(intrinsics)} and {np.shape(extrinsics)}")
    features = np.asarray(clip.dense_features(images))
    text = np.asarray(clip.encode_text(list(parsed.phrases)))
    if features.shape[:3] != images.shape[:3] or text.shape[-1] != features.shape[-1]:
        raise GroundingError(f"CLIP features {features.shape} must be per pixel of images {images.shape} "
                             f"and as wide as the text embeddings {text.shape}")
    result = ground(params, text, states, object_mask, features, intrinsics, extrinsics, view_mask,
                    config=config, options=options)
    scores = np.asarray(result.scores)
    target, goal = assign_target_and_goal(scores)
    chosen = scores[0, target] + (0.0 if goal is None else scores[1, goal])
    if not np.isfinite(chosen):
        raise GroundingError(f"too few estimated objects own pixels of the views to ground {parsed.phrases}")
    return GroundedCommand(parsed, target, goal, scores, np.asarray(result.ownership))
