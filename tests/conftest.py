"""Test-wide setup: offscreen rendering needs its GL backend chosen before mujoco is imported, and the
test processes (the xdist workers and the children of test_parallel inherit this process's environment)
share one JAX compilation cache for the session, so a program compiled in one is loaded by the others."""
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="defcorn-test-jax-cache-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
else:
    _CACHE = None  # a worker, or a cache the caller chose


def pytest_unconfigure(config):
    if _CACHE is not None:  # only the process that made the folder removes it
        shutil.rmtree(_CACHE, ignore_errors=True)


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
