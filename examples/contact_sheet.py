"""Sample pick-and-place scenes and write a contact sheet of all views with masks and commands.

    python examples/contact_sheet.py --scenes 4 --views 3 --seed 0 --out report/contact_sheet.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
from tqdm import tqdm

import defcorn_env  # noqa: F401  (registers the envs)
from defcorn_env.visualize import contact_sheet


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=3, help="fixed cameras per scene (2-5)")
    parser.add_argument("--hand-camera", action="store_true", help="add the hand camera as the last view")
    parser.add_argument("--kind", choices=["table", "shelf"], default=None, help="default: alternate")
    parser.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    parser.add_argument("--split", choices=["train", "test"], default="train")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("report/contact_sheet.png"))
    args = parser.parse_args(argv)

    rows, scenes = [], []
    for i in tqdm(range(args.scenes), desc="scenes"):
        kind = args.kind or ("table", "shelf")[i % 2]
        env = gym.make("defcorn/PickPlace-v0", scene_kind=kind, num_views=args.views, hand_camera=args.hand_camera,
                       height=args.size[0], width=args.size[1], split=args.split)
        obs, info = env.reset(seed=args.seed + i)
        rows.append({
            "images": obs["images"],
            "masks": info["masks"],
            "title": f"[{kind}, seed {args.seed + i}] {obs['command']}",
            "labels": [p.removeprefix("the ") for p in info["phrases"]],
        })
        scenes.append(info["scene"])
        env.close()
    path = contact_sheet(rows, args.out)
    path.with_suffix(".json").write_text(json.dumps(scenes, indent=1))
    print(f"wrote {path} ({args.scenes} scenes x {args.views} views) and the scene specs beside it")
    return path


if __name__ == "__main__":
    main()
