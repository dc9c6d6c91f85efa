"""Reset and render times of defcorn/PickPlace-v0 on this machine, printed as a Markdown table.

    python benchmarks/render.py --resets 5 --renders 20

Reset = sample + settle + compile a new scene + first observation. Render = the 3 fixed views
(RGB only, as in the observation) and, separately, RGB + depth + instance masks (as in ``info``).
The baseline in the same run is the same render with shadows and reflections on.
"""
from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np

import defcorn_env  # noqa: F401
from defcorn_env.render import SceneRenderer


def _time(fn, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), 1e3 * float(np.std(times))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resets", type=int, default=5)
    parser.add_argument("--renders", type=int, default=20)
    parser.add_argument("--views", type=int, default=3)
    args = parser.parse_args(argv)

    rows = []
    for height, width in [(128, 128), (240, 320)]:
        for kind in ("table", "shelf"):
            env = gym.make("defcorn/PickPlace-v0", scene_kind=kind, num_views=args.views, height=height, width=width).unwrapped
            seeds = iter(range(1000, 1000 + args.resets))
            reset_ms, reset_sd = _time(lambda: env.reset(seed=next(seeds)), args.resets)
            cams = env._cameras
            fast = env._renderer
            rgb_ms, rgb_sd = _time(lambda: fast.render(env.data, cams), args.renders)
            full_ms, full_sd = _time(lambda: fast.render(env.data, cams, depth=True, masks=True), args.renders)
            pretty = SceneRenderer(env._built.model, height, width, env._built.geom_instance, shadows=True, reflections=True)
            pretty_ms, pretty_sd = _time(lambda: pretty.render(env.data, cams), max(3, args.renders // 4))
            pretty.close()
            env.close()
            rows.append((f"{height}x{width}", kind, reset_ms, reset_sd, rgb_ms, rgb_sd, full_ms, full_sd, pretty_ms, pretty_sd))

    print(f"machine: {platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores; {args.views} views")
    print("| size | scene | reset (ms) | RGB render (ms) | RGB+depth+masks (ms) | RGB with shadows+reflections (ms) | speed-up vs shadows |")
    print("|---|---|---|---|---|---|---|")
    for size, kind, r, rs, a, as_, b, bs, c, cs in rows:
        print(f"| {size} | {kind} | {r:.0f} ± {rs:.0f} | {a:.1f} ± {as_:.1f} | {b:.1f} ± {bs:.1f} | {c:.1f} ± {cs:.1f} | {c / a:.1f}x |")


if __name__ == "__main__":
    main()
