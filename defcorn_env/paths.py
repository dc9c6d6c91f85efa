"""Filesystem locations: shipped assets and the per-user cache."""
from __future__ import annotations

import os
from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"


def cache_dir(*parts: str) -> Path:
    """A writable cache folder under ``$DEFCORN_CACHE_DIR`` (default ``~/.cache/defcorn``)."""
    root = Path(os.environ.get("DEFCORN_CACHE_DIR", Path.home() / ".cache" / "defcorn"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path
