"""Drawing helpers shared by the examples and the demo report (matplotlib axes in, nothing returned).

Everything projects world points with the cameras' intrinsics (4,) / extrinsics (4, 4) of
``defcorn_env.conventions``; images are (H, W, 3) uint8 and axes are set to the image's pixel grid.
"""
from __future__ import annotations

import functools

import jax
import numpy as np

from defcorn_agent.estimator.render import render_masks
from defcorn_agent.oricorn.model import ray
from defcorn_agent.oricorn.state import ObjectState
from defcorn_env.conventions import project


def slot_colours(count: int) -> np.ndarray:
    """(count, 4) RGBA colours, one per object slot."""
    import matplotlib.pyplot as plt

    return plt.cm.tab20(np.linspace(0, 1, max(count, 1)))


def image_axes(ax, image: np.ndarray, title: str | None = None, fontsize: int = 7) -> None:
    """Show ``image`` on ``ax`` with its pixel grid as limits, no ticks."""
    ax.imshow(image)
    h, w = image.shape[:2]
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=fontsize)


def save_image_figure(fig, out, height: int, width: int, dpi: int = 120):
    """Frame every axis of ``fig`` to an H x W pixel grid without axis lines, write ``fig`` to ``out`` (its
    folder made) and close it; returns ``out``."""
    import matplotlib.pyplot as plt

    for ax in fig.axes:
        ax.set_xlim(0, width)
        ax.set_ylim(height, 0)
        ax.axis("off")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def trace(ax, points, intrinsics, extrinsics, **style) -> None:
    """Plot world points (P, 3) in front of the camera as a line / markers with matplotlib ``style``."""
    uv, depth = project(np.asarray(points, np.float64).reshape(-1, 3), intrinsics, extrinsics)
    uv = uv[depth > 0]
    ax.plot(uv[:, 0], uv[:, 1], **style)


def foregrounds(params, config, states: ObjectState, keep, intrinsics, extrinsics, height: int, width: int,
                stride: int = 1) -> np.ndarray:
    """Soft silhouettes (B, V, H', W') that f_ray renders from B sets of N states (leading (B, N)), keep (B, N)."""
    ray_fn = functools.partial(ray, params, config=config)
    render = jax.jit(jax.vmap(lambda s, k: render_masks(ray_fn, s, k, intrinsics, extrinsics, height, width,
                                                        stride).foreground))
    return np.asarray(render(states, np.asarray(keep, bool)))


def draw_states(ax, states: ObjectState, keep, intrinsics, extrinsics, colours=None, labels: bool = False) -> None:
    """Each kept slot of ``states`` (leading (N,)): its representative points p (dots) and centroid c (cross),
    projected into one camera; ``labels`` writes the slot number beside c."""
    keep = np.asarray(keep, bool)
    colours = slot_colours(len(keep)) if colours is None else colours
    for k in np.flatnonzero(keep):
        uv, depth = project(np.asarray(states.p[k]), intrinsics, extrinsics)
        c_uv, c_depth = project(np.asarray(states.c[k])[None], intrinsics, extrinsics)
        front = depth > 0
        ax.scatter(*uv[front].T, s=3, color=colours[k])
        if c_depth[0] > 0:
            ax.scatter(*c_uv.T, s=24, marker="x", color=colours[k])
            if labels:
                ax.annotate(str(k), c_uv[0], xytext=(3, 3), textcoords="offset points", fontsize=6, color="white",
                            bbox=dict(boxstyle="round,pad=0.1", fc=colours[k], lw=0, alpha=0.85))


def score_bars(ax, scores, labels: list[str], chosen: int | None, title: str) -> None:
    """Horizontal bars of ``scores`` (S,) (non-finite ones drawn at the lowest finite), ``chosen`` in cyan."""
    scores = np.asarray(scores, np.float64)
    finite = scores[np.isfinite(scores)]
    low = float(finite.min()) if finite.size else 0.0
    ax.barh(range(len(scores)), np.where(np.isfinite(scores), scores, low),
            color=["cyan" if i == chosen else "grey" for i in range(len(scores))])
    ax.set_yticks(range(len(scores)), labels, fontsize=6)
    ax.invert_yaxis()
    ax.set_title(title, fontsize=7)
    ax.tick_params(axis="x", labelsize=6)


def overlay_ownership(ax, image: np.ndarray, ownership: np.ndarray, colours=None, alpha: float = 0.5) -> None:
    """``image`` with each pixel an object slot owns (ownership (H', W') int, 0 none, k slot k - 1, on a grid
    that divides the image) tinted in that slot's colour."""
    h, w = image.shape[:2]
    stride = h // ownership.shape[0]
    owner = np.repeat(np.repeat(ownership, stride, 0), stride, 1)[:h, :w]
    colours = slot_colours(int(owner.max())) if colours is None else colours
    tint = np.zeros((h, w, 4))
    tint[owner > 0] = colours[owner[owner > 0] - 1]
    tint[..., 3] = np.where(owner > 0, alpha, 0.0)
    image_axes(ax, image)
    ax.imshow(tint)


def draw_grasp(ax, pose: np.ndarray, contacts, normals, intrinsics, extrinsics, num_points: int = 20) -> None:
    """The fingertip segment of a hand pose (4, 4) (cyan), and the two contacts with their normals (magenta)."""
    from defcorn_agent.planning.grasp import segment_points

    pose = np.asarray(pose, np.float32)
    segment = np.asarray(segment_points(pose[None, :3, :3], pose[None, :3, 3], num_points))[0]
    trace(ax, segment, intrinsics, extrinsics, color="cyan", lw=1.5)
    for point, normal in zip(np.asarray(contacts), np.asarray(normals)):
        trace(ax, np.stack([point, point + 0.04 * normal]), intrinsics, extrinsics, color="magenta", lw=1.5)
        trace(ax, point[None], intrinsics, extrinsics, marker="o", ms=4, color="magenta", lw=0)


def draw_path(ax, trace_points, node: int, intrinsics, extrinsics) -> None:
    """An end-effector trace (P, 3) (yellow) with its start (green), goal (red) and ``node`` (white)."""
    trace(ax, trace_points, intrinsics, extrinsics, color="yellow", lw=1.2)
    for point, colour in ((trace_points[0], "lime"), (trace_points[-1], "red"), (trace_points[node], "white")):
        trace(ax, point[None], intrinsics, extrinsics, marker="o", ms=5, color=colour, lw=0)
