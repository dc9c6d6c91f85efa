"""coacd convex decomposition with an on-disk cache keyed by mesh content + parameters.

Lookup order: the shipped read-only cache ``ASSETS_DIR / "coacd_cache"``, then the user cache
(``paths.cache_dir("coacd")`` or an explicit folder), else coacd runs and the user cache is filled.
Entries are ``<sha256>.npz`` with float32 ``vertices`` (sum Ni, 3) and int32 ``counts`` (K,).
"""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import trimesh

from ..paths import ASSETS_DIR, cache_dir as user_cache_dir

SHIPPED_CACHE_DIR = ASSETS_DIR / "coacd_cache"
# preprocess "off": inputs are already watertight manifolds (checked before decomposing);
# decimate: coacd enforces max_ch_vertex only with it.
COACD_PARAMS: dict[str, object] = {
    "threshold": 0.1, "max_convex_hull": 8, "max_ch_vertex": 32, "preprocess_mode": "off",
    "resolution": 500, "mcts_nodes": 10, "mcts_iterations": 30, "mcts_max_depth": 2, "decimate": True,
    "seed": 0,
}
_KEY_VERSION = "defcorn-coacd-v1"


class DecompositionFallbackWarning(RuntimeWarning):
    """coacd failed or returned no parts; the convex hull was used instead."""


def mesh_key(mesh: trimesh.Trimesh, params: dict[str, object] = COACD_PARAMS) -> str:
    """sha256 of the mesh (vertices rounded to 1e-7 m, faces) and the coacd parameters."""
    h = hashlib.sha256(_KEY_VERSION.encode())
    h.update(np.round(np.asarray(mesh.vertices, dtype=np.float64), 7).astype("<f8").tobytes())
    h.update(np.asarray(mesh.faces, dtype="<i8").tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def convex_parts(mesh: trimesh.Trimesh, cache_dir: Path | None = None) -> list[np.ndarray]:
    """Convex parts of a watertight mesh as a list of (Ni, 3) float32 vertex arrays (same frame)."""
    key = mesh_key(mesh)
    writable = Path(cache_dir) if cache_dir is not None else user_cache_dir("coacd")
    for folder in (SHIPPED_CACHE_DIR, writable):
        path = folder / f"{key}.npz"
        if path.is_file():
            return _read(path)
    parts = run_coacd(mesh)
    write_parts(writable / f"{key}.npz", parts)
    return parts


def run_coacd(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Run coacd with ``COACD_PARAMS``; fall back to the convex hull (with a warning) on failure."""
    import coacd

    coacd.set_log_level("error")
    reason = "coacd returned no parts"
    try:
        result = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), **COACD_PARAMS)
        parts = [np.asarray(v, dtype=np.float32) for v, _ in result if len(v) >= 4]
    except Exception as e:  # coacd raises bare RuntimeErrors from C++
        reason, parts = f"coacd failed ({e})", []
    if not parts:
        warnings.warn(f"{reason}; using the convex hull", DecompositionFallbackWarning, stacklevel=2)
        parts = [np.asarray(mesh.convex_hull.vertices, dtype=np.float32)]
    return parts


def write_parts(path: Path, parts: list[np.ndarray]) -> None:
    """Atomically write parts to ``path`` (.npz, no pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{np.random.default_rng().integers(1 << 30)}.tmp.npz")
    np.savez_compressed(tmp, vertices=np.concatenate(parts).astype(np.float32),
                        counts=np.array([len(p) for p in parts], dtype=np.int32))
    tmp.replace(path)


def _read(path: Path) -> list[np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return np.split(data["vertices"], np.cumsum(data["counts"])[:-1])
