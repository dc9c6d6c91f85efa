"""defcorn_env: MuJoCo scenes, cameras and gymnasium tasks for DEF-oriCORN."""
from gymnasium.envs.registration import register

register(id="defcorn/PickPlace-v0", entry_point="defcorn_env.tasks.pick_place:PickPlaceEnv")

__version__ = "0.1.0"
