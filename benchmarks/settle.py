"""Settling scenes: plain MuJoCo (what datagen uses) against MJX, on this machine.

    python benchmarks/settle.py [--worlds 1024] [--scenes 8] [--out settle.json]

1. MuJoCo: ``scenes.settle`` (build + at least 1 s of simulated time, robot out) on ``--scenes``
   sampled scenes, one core; also ``mujoco.rollout`` of perturbed copies of one settling model
   over all cores (a CPU batch of identical models, as MJX needs).
2. MJX, when ``mujoco.mjx`` imports: one scene's settling model (floor, support boxes, the objects'
   convex parts; no robot, no visual meshes) put on the device, ``mjx.step`` vmapped over
   ``--worlds`` perturbed initial poses. MJX batches only identical models: every distinct scene
   (other meshes) is a new compile, so compile seconds per scene are set against MuJoCo's seconds
   per scene. On a CPU, XLA_FLAGS gets --xla_cpu_use_fusion_emitters=false (else ~1000x slower).
   Seen 2026-12-12: H100 + jax 0.11.2, 1 object: compile 12 s, 147k world-steps/s at 1024 worlds;
   3 or 7 objects (coacd parts, hundreds of mesh pairs): compile still running after 200 s. 2-core
   CPU + jax 0.9.2: 1 object 16.5 s; 2 objects > 200 s.
3. A table on stdout and, with ``--out``, the numbers as JSON.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

import defcorn_env  # noqa: F401  (MUJOCO_GL before mujoco)
import mujoco

from defcorn_env.conventions import yaw_quat
from defcorn_env.objects import build_object
from defcorn_env.scenes import SCENE_KINDS, SceneSpec, sample_scene, settle
from defcorn_env.scenes.builder import OBJECT_DENSITY, OBJECT_FRICTION, TIMESTEP

SETTLE_SECONDS = 1.0


def settling_model(scene: SceneSpec) -> mujoco.MjModel:
    """(floor + support boxes + objects as free bodies of convex-mesh parts) as MuJoCo compiles it."""
    spec = mujoco.MjSpec()
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(4, 4, 0.1))
    for box in scene.boxes:
        world.add_geom(name=box.name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=box.pos, size=box.half, friction=(1.0, 0.01, 0.001))
    for k, placed in enumerate(scene.objects):
        body = world.add_body(name=f"obj{k}", pos=placed.pos, quat=placed.quat)
        body.add_freejoint()
        for j, part in enumerate(build_object(placed.object).parts):
            spec.add_mesh(name=f"obj{k}_part{j}", uservert=np.asarray(part, np.float32).ravel())
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"obj{k}_part{j}", density=OBJECT_DENSITY,
                          friction=OBJECT_FRICTION, condim=4)
    return spec.compile()


def perturbed_qpos(model: mujoco.MjModel, n: int, seed: int) -> np.ndarray:
    """(n, nq) initial poses: every object lifted 0-10 mm, moved <= 5 mm and turned <= 0.2 rad about z."""
    rng = np.random.default_rng(seed)
    qpos = np.tile(model.qpos0, (n, 1))
    for adr in model.jnt_qposadr[model.jnt_type == mujoco.mjtJoint.mjJNT_FREE]:
        qpos[:, adr:adr + 2] += rng.uniform(-0.005, 0.005, (n, 2))
        qpos[:, adr + 2] += rng.uniform(0.0, 0.01, n)
        for i in range(n):
            mujoco.mju_mulQuat(qpos[i, adr + 3:adr + 7], yaw_quat(rng.uniform(-0.2, 0.2)), model.qpos0[adr + 3:adr + 7].copy())
    return qpos


def bench_mujoco(scenes: list[SceneSpec], rollout_worlds: int, seed: int) -> dict:
    """Per-scene ``settle`` seconds (one core) and a threaded ``mujoco.rollout`` batch of the first scene."""
    settle_s, steps, compile_s, step_rate = [], [], [], []
    for scene in scenes:
        start = time.perf_counter()
        report = settle(scene)
        settle_s.append(time.perf_counter() - start)
        steps.append(report.steps)
        start = time.perf_counter()
        model = settling_model(scene)
        compile_s.append(time.perf_counter() - start)
        data = mujoco.MjData(model)
        n = int(round(SETTLE_SECONDS / model.opt.timestep))
        start = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(model, data)
        step_rate.append(n / (time.perf_counter() - start))
    out = {
        "scenes": len(scenes),
        "objects": [len(s.objects) for s in scenes],
        "settle_s_mean": float(np.mean(settle_s)), "settle_s_max": float(np.max(settle_s)),
        "settle_steps_mean": float(np.mean(steps)),
        "scenes_per_s_per_core": float(1.0 / np.mean(settle_s)),
        "settling_model_compile_s_mean": float(np.mean(compile_s)),
        "steps_per_s_mean": float(np.mean(step_rate)),
    }
    try:
        from mujoco import rollout
    except ImportError:
        return out
    threads = os.cpu_count() or 1
    model = settling_model(scenes[0])
    n = int(round(SETTLE_SECONDS / model.opt.timestep))
    data = [mujoco.MjData(model) for _ in range(threads)]
    state = np.zeros((rollout_worlds, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    for i, q in enumerate(perturbed_qpos(model, rollout_worlds, seed)):
        data[0].qpos[:], data[0].qvel[:], data[0].time = q, 0.0, 0.0
        mujoco.mj_getState(model, data[0], state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    start = time.perf_counter()
    rollout.rollout(model, data, state, nstep=n)
    seconds = time.perf_counter() - start
    out["rollout"] = {"threads": threads, "worlds": rollout_worlds, "objects": len(scenes[0].objects),
                      "world_steps_per_s": rollout_worlds * n / seconds,
                      "settled_scenes_per_s": rollout_worlds / seconds}
    return out


def _on_cpu_only() -> bool:
    names = {(d.metadata["Name"] or "").lower() for d in importlib.metadata.distributions()}
    return not any(n.startswith(("jax-cuda", "jax_cuda", "jax-rocm", "jax_rocm", "libtpu")) for n in names)


def bench_mjx(scene: SceneSpec, worlds: int, chunk: int, seed: int) -> dict:
    """Compile and step one scene's settling model for ``worlds`` perturbed worlds with MJX."""
    if importlib.util.find_spec("mujoco.mjx") is None:
        return {"available": False, "reason": "mujoco.mjx does not import (pip install mujoco-mjx)"}
    if _on_cpu_only() and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    model = settling_model(scene)
    n = int(round(SETTLE_SECONDS / model.opt.timestep))
    chunk = min(chunk, n)
    data = mujoco.MjData(model)
    start = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, data)
    mujoco_rate = n / (time.perf_counter() - start)  # the same scene, one core, for comparison
    start = time.perf_counter()
    mx = mjx.put_model(model)
    put_s = time.perf_counter() - start
    qpos = jnp.asarray(perturbed_qpos(model, worlds, seed), dtype=jnp.float32)
    d0 = mjx.make_data(mx)
    batch = jax.jit(jax.vmap(lambda q: d0.replace(qpos=q)))(qpos)
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(m, d):
        return jax.lax.fori_loop(0, chunk, lambda _, x: step(m, x), d)

    print(f"MJX: compiling {len(scene.objects)} objects x {worlds} worlds on {jax.default_backend()} ...", flush=True)
    start = time.perf_counter()
    compiled = jax.jit(run).lower(mx, batch).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(mx, batch))  # warm-up: transfers, first execution
    calls = int(np.ceil(n / chunk))
    start = time.perf_counter()
    d = batch
    for _ in range(calls):
        d = compiled(mx, d)
    jax.block_until_ready(d)
    seconds = time.perf_counter() - start
    world_steps = worlds * calls * chunk / seconds
    drop = np.asarray(d.qpos)[:, model.jnt_qposadr[0] + 2] - np.asarray(qpos)[:, model.jnt_qposadr[0] + 2]
    return {
        "available": True, "backend": jax.default_backend(), "device": str(jax.devices()[0]),
        "jax": jax.__version__, "mjx": importlib.metadata.version("mujoco-mjx") if _has_dist("mujoco-mjx") else "?",
        "objects": len(scene.objects), "geoms": int(model.ngeom), "worlds": worlds, "chunk_steps": chunk,
        "put_model_s": put_s, "compile_s": compile_s, "settle_batch_s": seconds,
        "world_steps_per_s": world_steps, "settled_scenes_per_s": world_steps / n,
        "mujoco_steps_per_s_same_scene": mujoco_rate,
        "object0_z_change_mean_m": float(drop.mean()), "finite": bool(np.isfinite(np.asarray(d.qpos)).all()),
    }


def _has_dist(name: str) -> bool:
    try:
        importlib.metadata.version(name)
        return True
    except importlib.metadata.PackageNotFoundError:
        return False


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=int, default=1024, help="MJX worlds in one vmap")
    parser.add_argument("--scenes", type=int, default=8, help="scenes settled with plain MuJoCo")
    parser.add_argument("--objects", type=int, default=None, help="objects per scene (default: drawn 1-7)")
    parser.add_argument("--mjx-objects", type=int, default=1,
                        help="objects in the MJX scene; compile grows steeply with the mesh pairs (H100: 1 object "
                             "12 s, 3 objects > 200 s)")
    parser.add_argument("--rollout-worlds", type=int, default=64, help="perturbed copies in the mujoco.rollout batch")
    parser.add_argument("--chunk", type=int, default=100, help="MJX steps per jitted call")
    parser.add_argument("--no-mjx", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = parser.parse_args(argv)

    scenes = [sample_scene(args.seed + i, SCENE_KINDS[i % 2], args.objects, 2)[0] for i in range(args.scenes)]
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "mujoco_version": mujoco.__version__, "settle_seconds": SETTLE_SECONDS,
              "steps_per_settle": int(round(SETTLE_SECONDS / TIMESTEP)),
              "mujoco": bench_mujoco(scenes, args.rollout_worlds, args.seed)}
    if not args.no_mjx:
        mjx_scene, _ = sample_scene(args.seed, "table", args.mjx_objects, 2)
        result["mjx"] = bench_mjx(mjx_scene, args.worlds, args.chunk, args.seed)
        if result["mjx"]["available"]:
            result["mjx"]["compile_s_over_mujoco_settle_s"] = result["mjx"]["compile_s"] / result["mujoco"]["settle_s_mean"]

    mj, mx = result["mujoco"], result.get("mjx", {})
    print(f"machine: {result['machine']}; mujoco {result['mujoco_version']}; 1 settle = {result['steps_per_settle']} steps")
    print("| path | batch | compile / build (s) | settled scenes/s | world-steps/s |")
    print("|---|---|---|---|---|")
    print(f"| MuJoCo settle(), 1 core | {mj['scenes']} scenes (objects {mj['objects']}) | "
          f"{mj['settling_model_compile_s_mean']:.3f} per scene | {mj['scenes_per_s_per_core']:.1f} | {mj['steps_per_s_mean']:.0f} |")
    if "rollout" in mj:
        r = mj["rollout"]
        print(f"| mujoco.rollout, {r['threads']} threads | {r['worlds']} copies of one scene ({r['objects']} objects) | "
              f"- | {r['settled_scenes_per_s']:.1f} | {r['world_steps_per_s']:.0f} |")
    if mx.get("available"):
        print(f"| MJX ({mx['backend']}) | {mx['worlds']} worlds of one scene ({mx['objects']} objects) | "
              f"{mx['compile_s']:.1f} + put_model {mx['put_model_s']:.1f} | {mx['settled_scenes_per_s']:.1f} | {mx['world_steps_per_s']:.0f} |")
        print(f"| MuJoCo mj_step, 1 core | the MJX scene | - | {mx['mujoco_steps_per_s_same_scene'] / result['steps_per_settle']:.1f} | "
              f"{mx['mujoco_steps_per_s_same_scene']:.0f} |")
        print(f"Every distinct scene needs its own MJX compile: {mx['compile_s']:.1f} s = "
              f"{mx['compile_s_over_mujoco_settle_s']:.0f} MuJoCo settles ({mj['settle_s_mean'] * 1e3:.0f} ms each).")
    elif mx:
        print(f"MJX: skipped ({mx['reason']})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
