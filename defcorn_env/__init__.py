"""defcorn_env: MuJoCo scenes, cameras and gymnasium tasks for DEF-oriCORN."""
import os

# Offscreen rendering needs a GL backend chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register  # noqa: E402

register(id="defcorn/PickPlace-v0", entry_point="defcorn_env.tasks.pick_place:PickPlaceEnv")
register(id="defcorn/MotionPlan-v0", entry_point="defcorn_env.tasks.motion:MotionPlanEnv")
register(id="defcorn/Grasp-v0", entry_point="defcorn_env.tasks.grasp:GraspEnv")

__version__ = "0.1.0"
