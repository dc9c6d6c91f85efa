"""Test-wide setup: offscreen rendering needs its GL backend chosen before mujoco is imported."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")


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
