"""Collision checking throughput: oriCORN's f_col against analytic GJK and MuJoCo, on the same pairs.

    python benchmarks/collision.py                      # shipped weights, test-split pairs
    python benchmarks/collision.py --weights runs/oricorn/weights --pairs 4096
    python benchmarks/collision.py --untrained          # throughput only (agreement is meaningless)

Pairs come from the pair generator (TEST split: novel shapes, half of them within 5 mm of touching).
f_col runs on pre-encoded states (encoding is per object, done once per scene); GJK runs on the
posed convex parts (``defcorn_env.geometry.parts_collide``, jitted, vmapped); MuJoCo runs
``mj_geomDistance`` over every part pair of a compiled model holding all posed parts. Prints
pairs/s, the ratios to f_col, and f_col's agreement with the GJK label.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.config import default_config
from defcorn_agent.oricorn.model import collision, encode_batch, init_params
from defcorn_agent.oricorn.weights import load_weights
from defcorn_env.datagen.pairs import default_pair_config, make_pair_batch
from defcorn_env.datagen.pool import build_shape_pool
from defcorn_env.geometry import COLLISION_TOL, parts_collide
from defcorn_env.geometry.reference import PartsModel


def _best_rate(fn, items: int, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile / warm up
    best = min(_seconds(fn) for _ in range(repeats))
    return items / best


def _seconds(fn) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - start


def posed_parts(pool, batch: dict) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2, P, V, 3) posed convex parts and their (B, 2, P) mask, from a pair batch."""
    idx = np.asarray(batch["shape_index"])
    parts = np.einsum("bkij,bkpvj->bkpvi", np.asarray(batch["rotation"]), pool.parts[idx])
    parts = np.asarray(batch["scale"])[..., None, None, None] * parts + np.asarray(batch["translation"])[:, :, None, None]
    return parts.astype(np.float32), pool.part_mask[idx]


def mujoco_collisions(parts: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, float]:
    """MuJoCo's verdict for each pair (some part pair within COLLISION_TOL) and the seconds it took."""
    reference = PartsModel([parts[i, k][mask[i, k]] for i in range(len(parts)) for k in range(2)])
    start = time.perf_counter()
    # distmax caps the search (MuJoCo returns distmax beyond it): a small one is MuJoCo's fast yes/no test.
    hits = np.array([reference.distance(2 * i, 2 * i + 1, distmax=1e-3) <= COLLISION_TOL for i in range(len(parts))])
    return hits, time.perf_counter() - start


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=None, help="oriCORN weights (default: the shipped ones)")
    parser.add_argument("--untrained", action="store_true", help="random weights: throughput only")
    parser.add_argument("--pairs", type=int, default=1024)
    parser.add_argument("--mujoco-pairs", type=int, default=256, help="MuJoCo is timed on this many of them")
    parser.add_argument("--split", choices=("train", "test"), default="test")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)

    if args.untrained:
        config = default_config()
        params, weights = init_params(jax.random.PRNGKey(0), config), "untrained (random init)"
    else:
        params, config, meta = load_weights(args.weights)
        weights = f"{args.weights or 'shipped'} (step {meta.get('step')})"
    pool = build_shape_pool(args.split)
    batch = make_pair_batch(jax.random.PRNGKey(7), pool.arrays(), default_pair_config(batch_size=args.pairs))
    labels = np.asarray(batch["collision"])

    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  (B, 2, ...) -> (2B, ...)
    encode = jax.jit(lambda p, x, c, r: encode_batch(p, x, c, r, config))
    chunks = range(0, 2 * args.pairs, 256)  # encoder activations grow with the object count: 256 at a time
    objects_of = lambda key: flat(batch[key])  # noqa: E731
    states = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[
        encode(params, *(objects_of(k)[i:i + 256] for k in ("points", "centroid", "rep_points"))) for i in chunks])
    pairs = jax.tree.map(lambda x: x.reshape((args.pairs, 2) + x.shape[1:]), states)
    state_a, state_b = (jax.tree.map(lambda x, k=k: x[:, k], pairs) for k in (0, 1))
    f_col = jax.jit(jax.vmap(lambda a, b: collision(params, a, b, config)))
    fcol_rate = _best_rate(lambda: f_col(state_a, state_b), args.pairs, args.repeats)
    predicted = np.asarray(f_col(state_a, state_b)) > 0

    parts, mask = posed_parts(pool, batch)
    gjk = jax.jit(jax.vmap(lambda pa, ma, pb, mb: parts_collide(pa, ma, pb, mb)))
    parts_j, mask_j = jnp.asarray(parts), jnp.asarray(mask)
    gjk_rate = _best_rate(lambda: gjk(parts_j[:, 0], mask_j[:, 0], parts_j[:, 1], mask_j[:, 1]), args.pairs, args.repeats)

    n = min(args.mujoco_pairs, args.pairs)
    mj_labels, mj_seconds = mujoco_collisions(parts[:n], mask[:n])
    mj_rate = n / mj_seconds

    device = jax.devices()[0]
    near = np.asarray(batch["near_contact"])
    results = {
        "device": f"{device.platform}:{device.device_kind}", "weights": weights, "split": args.split,
        "pairs": args.pairs, "collision_fraction": float(labels.mean()),
        "pairs_per_s": {"f_col": fcol_rate, "gjk_jax": gjk_rate, "mujoco": mj_rate},
        "f_col_speedup": {"vs_gjk_jax": fcol_rate / gjk_rate, "vs_mujoco": fcol_rate / mj_rate},
        "agreement_with_gjk": {"f_col": float(np.mean(predicted == labels)),
                               "f_col_near_contact": float(np.mean(predicted[near] == labels[near])),
                               "f_col_far": float(np.mean(predicted[~near] == labels[~near])),
                               "mujoco": float(np.mean(mj_labels == labels[:n]))},
    }
    print(json.dumps(results, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
