"""defcorn_agent: the DEF-oriCORN agent (oriCORN, DEF estimator, grounding, planning) and its demo.

``defcorn_agent.agent.DefCornAgent`` turns a ``defcorn/PickPlace-v0`` observation into the env's actions;
``defcorn-demo`` (``defcorn_agent.demo``) runs one episode with a report. The package imports the env's
public conventions (``defcorn_env.conventions``, task constants) and nothing private.
"""
from defcorn_agent.errors import DefcornAgentError

__all__ = ["DefcornAgentError"]
