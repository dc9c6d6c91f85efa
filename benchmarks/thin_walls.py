"""f_occ's recall inside thin parts, per category, on TEST-split shapes the model never saw.

    python benchmarks/thin_walls.py                                  # shipped weights, every TEST shape
    python benchmarks/thin_walls.py --weights runs/oricorn/weights --shapes 4 --out thin.json --table thin.md

Shapes: the library rows of the TEST-split pool (``build_shape_pool("test")``, as ``defcorn-eval
oricorn`` draws its held-out pairs), ``--shapes`` per category, each at a random rotation, encoded as
in pre-training (area-weighted surface samples, the volumetric centroid, the representative points).
Two query sets per shape, both labelled by the winding number (``points_inside_mesh``: the labels the
decoder was trained on):

- standard: the pre-training occupancy queries without the inward share (surface samples plus
  Gaussian noise of ``PairConfig.occ_sigmas`` in equal shares, ``occ_uniform_fraction`` uniform in the
  bounding box): f_occ's accuracy, and its recall on the inside ones;
- shell: surface samples moved along the inward face normal by U(0.2 mm, 4 mm). The ones inside the
  mesh whose distance to its surface (trimesh's closest point) is below 4 mm are the thin-part
  points: f_occ's recall on them, by distance (0-1, 1-2, 2-4 mm) and on the ones in walls thinner
  than 1 cm (thickness along the inward normal: a ray from the surface sample to the next surface;
  samples on a rim, or beside a floor, measure along the wall and count as thick). Cups, mugs and
  bowls are thin-walled (2.5-6 mm walls); bottles, cans and cameras are solid, so their shell points
  measure how sharp f_occ's boundary is.
"""
from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import numpy as np
import trimesh

SHELL_DEPTH = (0.0002, 0.004)  # metres: the inward offsets of the shell candidates
THIN_DISTANCE = 0.004          # metres: inside points closer than this to the surface are thin-part points
STRATA = ((0.0, 0.001), (0.001, 0.002), (0.002, 0.004))  # metres: distance strata of the thin-part points
THIN_WALL = 0.01               # metres: local thickness below which a thin-part point is in a thin wall
COLUMNS = (  # (key, Markdown header)
    ("shapes", "shapes"), ("occ_acc", "occ accuracy"), ("occ_recall", "recall, inside queries"),
    ("thin_recall", "recall, < 4 mm inside"), ("recall_0_1mm", "0-1 mm"), ("recall_1_2mm", "1-2 mm"),
    ("recall_2_4mm", "2-4 mm"), ("thin_wall_recall", "in walls < 1 cm"), ("thin_points", "thin points"),
)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def surface_samples(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-weighted surface samples (n, 3) of ``mesh`` and the outward normals of their faces (n, 3)."""
    areas = mesh.area_faces
    face = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random((n, 1))), rng.random((n, 1))
    t = mesh.triangles[face]
    points = (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
    return points, mesh.face_normals[face]


def _padded(mesh: trimesh.Trimesh, pad: tuple[int, int] | None):
    """The mesh's vertices and faces, padded as ``ShapePool`` pads them (repeated vertex 0, degenerate faces)
    to ``pad`` = (vertices, faces), so that the jitted labellers compile once for many meshes."""
    v, f = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    if pad is None:
        return v, f
    pv, pf = np.repeat(v[:1], max(pad[0], len(v)), 0), np.zeros((max(pad[1], len(f)), 3), np.int32)
    pv[:len(v)], pf[:len(f)] = v, f
    return pv, pf


@functools.cache
def _labellers():
    """Jitted occupancy (winding number) and first-hit distance of a mesh: compiled once per array shape."""
    import jax

    from defcorn_env.geometry import points_inside_mesh, ray_mesh

    return jax.jit(points_inside_mesh), jax.jit(lambda v, f, o, d: ray_mesh(v, f, o, d)[:2])


def sample_shape_queries(mesh: trimesh.Trimesh, rng: np.random.Generator, num_standard: int = 1024,
                         num_shell: int = 1024, pad: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """The two query sets of one (posed, watertight) mesh with their labels, as numpy arrays.

    Returns standard (Q, 3), standard_inside (Q,) bool; shell (S, 3) candidates, shell_inside (S,) bool,
    shell_distance (S,) to the surface (m), shell_thickness (S,) along the inward normal (m, inf where
    the ray leaves the mesh nowhere), thin (S,) bool: inside and closer than THIN_DISTANCE.
    """
    import jax.numpy as jnp

    from defcorn_env.datagen.pairs import PairConfig

    inside_fn, ray_fn = _labellers()
    defaults = PairConfig()
    n_uniform = round(defaults.occ_uniform_fraction * num_standard)
    near, _ = surface_samples(mesh, num_standard - n_uniform, rng)
    sigma = np.asarray(defaults.occ_sigmas)[np.arange(len(near)) % len(defaults.occ_sigmas)]
    near = near + sigma[:, None] * rng.normal(size=near.shape)
    lo, hi = mesh.bounds
    standard = np.concatenate([near, lo + (hi - lo) * rng.random((n_uniform, 3))]).astype(np.float32)

    surf, normals = surface_samples(mesh, num_shell, rng)
    depth = rng.uniform(*SHELL_DEPTH, size=num_shell)
    shell = (surf - depth[:, None] * normals).astype(np.float32)

    v, f = _padded(mesh, pad)
    inside = np.asarray(inside_fn(jnp.asarray(v), jnp.asarray(f), jnp.asarray(np.concatenate([standard, shell]))))
    eps = 1e-4  # the ray starts just behind its own face
    hit, t = ray_fn(jnp.asarray(v), jnp.asarray(f), jnp.asarray((surf - eps * normals).astype(np.float32)),
                    jnp.asarray(-normals.astype(np.float32)))
    thickness = np.where(np.asarray(hit), np.asarray(t) + eps, np.inf)
    _, distance, _ = trimesh.proximity.closest_point(mesh, shell)
    shell_inside = inside[num_standard:]
    return {"standard": standard, "standard_inside": inside[:num_standard], "shell": shell,
            "shell_inside": shell_inside, "shell_distance": distance.astype(np.float32),
            "shell_thickness": thickness.astype(np.float32), "thin": shell_inside & (distance < THIN_DISTANCE)}


def _ratio(hits: float, total: float) -> float | None:
    return float(hits / total) if total else None


def score(categories: list[str], samples: list[dict], predictions: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Per-category and overall metrics (points pooled over the shapes of a category).

    Args: categories[i], samples[i] (``sample_shape_queries``) and predictions[i] = (standard (Q,) bool,
    shell (S,) bool): the predicted occupancy of shape i's queries.
    Returns {"per_category": {category: metrics}, "all": metrics}; metrics: shapes, occ_acc (standard
    queries), occ_recall (their inside ones), thin_points, thin_recall (thin-part points), recall_0_1mm,
    recall_1_2mm, recall_2_4mm (by distance to the surface), thin_wall_points, thin_wall_recall (thin-part
    points in walls thinner than THIN_WALL); a recall of no points is None.
    """
    def metrics(rows: list[int]) -> dict:
        sums: dict[str, float] = {}

        def add(key: str, value) -> None:
            sums[key] = sums.get(key, 0.0) + float(np.sum(value))

        for i in rows:
            s, (pred_std, pred_shell) = samples[i], predictions[i]
            pred_std, pred_shell = np.asarray(pred_std, bool), np.asarray(pred_shell, bool)
            if pred_std.shape != s["standard_inside"].shape or pred_shell.shape != s["shell_inside"].shape:
                raise ValueError(f"shape {i}: predictions {pred_std.shape}, {pred_shell.shape} do not fit the queries")
            add("correct", pred_std == s["standard_inside"])
            add("queries", np.ones_like(pred_std))
            add("inside_hits", pred_std & s["standard_inside"])
            add("inside", s["standard_inside"])
            thin, dist = s["thin"], s["shell_distance"]
            add("thin_hits", pred_shell & thin)
            add("thin", thin)
            for lo, hi in STRATA:
                band = thin & (dist >= lo) & (dist < hi)
                add(f"hits_{lo}", pred_shell & band)
                add(f"band_{lo}", band)
            wall = thin & (s["shell_thickness"] < THIN_WALL)
            add("wall_hits", pred_shell & wall)
            add("wall", wall)
        out = {"shapes": len(rows), "occ_acc": _ratio(sums["correct"], sums["queries"]),
               "occ_recall": _ratio(sums["inside_hits"], sums["inside"]), "thin_points": int(sums["thin"]),
               "thin_recall": _ratio(sums["thin_hits"], sums["thin"])}
        for lo, hi in STRATA:
            out[f"recall_{round(lo * 1000)}_{round(hi * 1000)}mm"] = _ratio(sums[f"hits_{lo}"], sums[f"band_{lo}"])
        out["thin_wall_points"] = int(sums["wall"])
        out["thin_wall_recall"] = _ratio(sums["wall_hits"], sums["wall"])
        return out

    if not (len(categories) == len(samples) == len(predictions)) or not samples:
        raise ValueError("score needs one category, sample set and prediction pair per shape (and some shapes)")
    per_category = {c: metrics([i for i, ci in enumerate(categories) if ci == c]) for c in dict.fromkeys(categories)}
    return {"per_category": per_category, "all": metrics(list(range(len(samples))))}


def benchmark(params, config, shapes_per_category: int | None = None, seed: int = 0, num_points: int = 512,
              num_standard: int = 1024, num_shell: int = 1024, split: str = "test") -> dict:
    """Sample, predict and score every library shape of ``split``'s pool (``shapes_per_category`` each)."""
    import jax
    import jax.numpy as jnp

    from defcorn_agent.oricorn.model import encode, occupancy
    from defcorn_env.datagen.pool import build_shape_pool
    from defcorn_env.objects import CATEGORIES

    pool = build_shape_pool(split, max_library_shapes_per_category=shapes_per_category)
    pad = (pool.vertices.shape[1], pool.faces.shape[1])
    predict = jax.jit(lambda p, x, c, r, q: occupancy(p, encode(p, x, c, r, config), q, config) > 0)
    rng = np.random.default_rng(seed)
    categories, samples, predictions = [], [], []
    for i in np.flatnonzero(pool.source == 0):
        rotation = _rotation(rng)
        mesh = pool.mesh(i)
        mesh.vertices = mesh.vertices @ rotation.T
        queries = sample_shape_queries(mesh, rng, num_standard, num_shell, pad)
        points, _ = surface_samples(mesh, num_points, rng)
        encoder_inputs = (points, rotation @ pool.centroid[i], pool.rep_points[i] @ rotation.T)
        inside = np.asarray(predict(params, *(jnp.asarray(x, jnp.float32) for x in encoder_inputs),
                                    jnp.asarray(np.concatenate([queries["standard"], queries["shell"]]))))
        categories.append(CATEGORIES[pool.category[i]])
        samples.append(queries)
        predictions.append((inside[:num_standard], inside[num_standard:]))
    return score(categories, samples, predictions)


def markdown_table(result: dict) -> str:
    """The per-category metrics (and all) as a Markdown table."""
    def cell(value) -> str:
        if value is None:
            return "–"
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    rows = [*result["per_category"].items(), ("all", result["all"])]
    lines = ["| category | " + " | ".join(h for _, h in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(cell(m[k]) for k, _ in COLUMNS) + " |" for name, m in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, default=Path("assets/oricorn"), help="oriCORN weights folder")
    parser.add_argument("--shapes", type=int, default=None, help="shapes per category (default: the whole split)")
    parser.add_argument("--split", choices=("train", "test"), default="test")
    parser.add_argument("--queries", type=int, default=1024, help="standard and shell queries per shape (each)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    parser.add_argument("--table", type=Path, default=None, help="also write the table as Markdown here")
    args = parser.parse_args(argv)

    import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
    import jax

    from defcorn_agent.oricorn.weights import load_weights

    start = time.perf_counter()
    params, config, meta = load_weights(args.weights)
    result = benchmark(params, config, args.shapes, args.seed, num_standard=args.queries, num_shell=args.queries,
                       split=args.split)
    device = jax.devices()[0]
    result = {"weights": str(args.weights), "weights_step": meta.get("step"), "weights_sha256": meta.get("sha256"),
              "encoder_sha256": meta["encoder_sha256"], "split": args.split, "shapes_per_category": args.shapes,
              "queries_per_shape": args.queries, "seed": args.seed, "thin_distance_m": THIN_DISTANCE,
              "thin_wall_m": THIN_WALL, "device": f"{device.platform}:{device.device_kind}",
              "seconds": time.perf_counter() - start, **result}
    table = markdown_table(result)
    print(json.dumps(result, indent=2))
    print(table)
    for path, text in ((args.out, json.dumps(result, indent=2)), (args.table, table)):
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    return result


if __name__ == "__main__":
    main()
