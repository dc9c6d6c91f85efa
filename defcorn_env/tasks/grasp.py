"""``defcorn/Grasp-v0``: grasp the target among 5 tabletop objects and lift it 50 cm (the paper's protocol).

The pick-and-place env with a fixed setting: table scenes of 5 objects (novel shapes), a fetch
command naming the target, and success = the target held by both fingers with its bottom 50 cm
above where it started. As in the paper, the observation also gives the target's position (its
true centroid at the start), by which the planner picks its estimated state (the nearest c), and
like every pick-and-place observation the static boxes of the furniture (the table: known, not estimated).
Actions are the pick-and-place ones: a joint path and a gripper command (e.g. reach + close, lift).

``objects=load_mesh_folder(folder)`` puts your own objects on the table instead of the library's:
5 of them per scene (all of them where there are fewer; ``num_objects`` sets another count).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from gymnasium import spaces

from defcorn_env.tasks.options import check_object_list, configure
from defcorn_env.tasks.pick_place import PickPlaceConfig, PickPlaceEnv, object_placements

OBS_TARGET_POSITION = "target_position"


def default_config() -> PickPlaceConfig:
    return PickPlaceConfig(scene_kind="table", num_objects=5, split="test", template="fetch", lift_height=0.5,
                           max_actions=3)


class GraspEnv(PickPlaceEnv):
    """Tabletop grasping: lift the named target 50 cm and hold it."""

    def __init__(self, config: PickPlaceConfig | None = None, render_mode: str | None = None, **overrides):
        base = config or default_config()
        if config is None and "num_objects" not in overrides and overrides.get("objects") is not None:
            # the paper's 5 objects, or all of the user's where they are fewer
            given = check_object_list(overrides["objects"], None)
            base = replace(base, num_objects=min(base.num_objects, len(given)))
        super().__init__(configure(base, overrides), render_mode=render_mode)
        self.observation_space = spaces.Dict({
            **self.observation_space.spaces,
            OBS_TARGET_POSITION: spaces.Box(-np.inf, np.inf, (3,), np.float32),
        })

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = super().reset(seed=seed, options=options)
        self._target_start = object_placements(self._built, self.data)[self.command.target_index].centroid
        return self._with_target(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return self._with_target(obs), reward, terminated, truncated, info

    def _with_target(self, obs: dict) -> dict:
        return {**obs, OBS_TARGET_POSITION: self._target_start.astype(np.float32)}
