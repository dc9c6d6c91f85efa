"""Test-wide setup, in the environment so that the tests' child processes inherit it:
- offscreen rendering needs its GL backend chosen before mujoco is imported;
- the tests are bound by XLA compile time more than run time: XLA's CPU backend compiles at LLVM's
  optimisation level 1 (two thirds of the default's compile time; level 0 doubles the heavy tests' run time);
- the compiled programs go to a persistent cache in this checkout's .pytest_cache, which the pytest
  workers and child processes share (they compile many of the same programs; a fresh clone starts empty).
"""
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=1".strip()
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_agent_config():
    """An AgentConfig small enough for CPU tests (few grasp samples and RRT iterations, 2 diffusion sets)."""
    from defcorn_agent.agent import AgentConfig
    from defcorn_agent.grounding.ground import GroundingConfig
    from defcorn_agent.perception import PerceptionConfig
    from defcorn_agent.planning.grasp import GraspConfig
    from defcorn_agent.planning.motion import MotionConfig

    return AgentConfig(grasp=GraspConfig(num_samples=1024, chunk=1024, keep=32, check_chunk=32, lift=0.15),
                       motion=MotionConfig(max_iters=100, max_seconds=5.0, shortcut_rounds=1), check_chunks=(32,),
                       grounding=GroundingConfig(stride=2),
                       perception=PerceptionConfig(num_samples=2, hypotheses=2, refine_steps=0))


@pytest.fixture(scope="module")
def agent_env():
    """The small PickPlace-v0 table env the agent tests run on: 2 views of 48 x 84 (the unwrapped env)."""
    import gymnasium as gym

    import defcorn_env  # noqa: F401  (registers the tasks)

    env = gym.make("defcorn/PickPlace-v0", num_views=2, height=48, width=84, scene_kind="table").unwrapped
    yield env
    env.close()


@pytest.fixture(scope="session")
def user_mesh_folder(tmp_path_factory):
    """A folder of three small user meshes, as a user would have them: a box "milk.obj", a cylinder
    "can.stl" (a known category) and a cone "funnel.stl" (sizes in metres)."""
    import trimesh

    folder = tmp_path_factory.mktemp("user_meshes")
    trimesh.creation.box([0.06, 0.06, 0.12]).export(folder / "milk.obj")
    trimesh.creation.cylinder(0.03, 0.10, sections=24).export(folder / "can.stl")
    trimesh.creation.cone(0.04, 0.08, sections=24).export(folder / "funnel.stl")
    return folder
