"""Pictures of what the cameras saw: mask overlays and contact sheets."""
from __future__ import annotations

from pathlib import Path

import numpy as np

_PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
], dtype=np.float32)


def instance_colour(k: int) -> np.ndarray:
    """(3,) uint8-range colour of instance ``k`` >= 1."""
    return _PALETTE[(k - 1) % len(_PALETTE)]


def overlay_masks(image: np.ndarray, mask: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """Blend instance colours into ``image`` (H, W, 3) uint8 where ``mask`` (H, W) > 0."""
    out = image.astype(np.float32).copy()
    for k in np.unique(mask[mask > 0]):
        sel = mask == k
        out[sel] = (1 - alpha) * out[sel] + alpha * instance_colour(int(k))
    return out.clip(0, 255).astype(np.uint8)


def contact_sheet(rows: list[dict], path: str | Path, dpi: int = 110) -> Path:
    """Write a PNG: one row per scene, one column per view, masks overlaid, the command as title.

    Each row is a dict with ``images`` (V, H, W, 3), ``masks`` (V, H, W), ``title`` (str) and
    optionally ``labels`` (list of str, one per instance id 1..K).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    num_cols = max(len(r["images"]) for r in rows)
    fig, axes = plt.subplots(len(rows), num_cols, figsize=(3.0 * num_cols, 3.6 * len(rows)), squeeze=False)
    fig.subplots_adjust(left=0.02, right=0.98, top=1 - 0.45 / len(rows), bottom=0.02, wspace=0.05, hspace=0.55)
    for r, row in enumerate(rows):
        labels = row.get("labels", [])
        for v in range(num_cols):
            ax = axes[r, v]
            ax.axis("off")
            if v >= len(row["images"]):
                continue
            mask = row["masks"][v]
            ax.imshow(overlay_masks(row["images"][v], mask))
            for k in np.unique(mask[mask > 0]):
                ys, xs = np.nonzero(mask == k)
                ax.text(xs.mean(), ys.mean(), str(k), fontsize=7, ha="center", va="center",
                        bbox=dict(boxstyle="round,pad=0.12", fc="white", alpha=0.75, lw=0))
            ax.set_title(f"view {v}", fontsize=8)
        axes[r, 0].annotate(row["title"], (0.0, 1.32), xycoords="axes fraction", fontsize=10, fontweight="bold")
        legend = "   ".join(f"{k}: {name}" for k, name in enumerate(labels, start=1))
        axes[r, 0].annotate(legend, (0.0, 1.16), xycoords="axes fraction", fontsize=7.5)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
