"""Fill the shipped coacd cache (assets/coacd_cache) for the whole procedural shape library.

Usage: python examples/precompute_decompositions.py [--workers 2] [--out DIR]
Entries already present are skipped, so the script resumes after an interruption.
"""
from __future__ import annotations

import argparse
import time
from multiprocessing import Pool
from pathlib import Path

from tqdm import tqdm

from defcorn_env.objects import CATEGORIES, SHIPPED_CACHE_DIR, canonical_mesh, library_shape_ids, mesh_key
from defcorn_env.objects.decompose import run_coacd, write_parts


def _job(args: tuple[str, str, int, str]) -> tuple[str, float]:
    category, split, shape_id, out = args
    mesh = canonical_mesh(category, shape_id, split)
    path = Path(out) / f"{mesh_key(mesh)}.npz"
    if path.is_file():
        return category, 0.0
    t0 = time.perf_counter()
    write_parts(path, run_coacd(mesh))
    return category, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=SHIPPED_CACHE_DIR)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(c, s, i, str(args.out)) for c in CATEGORIES for s in ("train", "test") for i in library_shape_ids(c, s)]
    times: dict[str, list[float]] = {c: [] for c in CATEGORIES}
    with Pool(args.workers) as pool:
        for category, dt in tqdm(pool.imap_unordered(_job, jobs), total=len(jobs), desc="coacd"):
            if dt > 0:
                times[category].append(dt)
    for c, ts in times.items():
        if ts:
            print(f"{c:7s} n={len(ts):3d} mean {sum(ts) / len(ts):.2f}s max {max(ts):.2f}s")
    size = sum(p.stat().st_size for p in args.out.glob("*.npz"))
    print(f"{len(list(args.out.glob('*.npz')))} entries, {size / 1e6:.2f} MB in {args.out}")


if __name__ == "__main__":
    main()
