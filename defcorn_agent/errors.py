"""The base of every error defcorn_agent raises on purpose; each subpackage's typed errors derive from it."""


class DefcornAgentError(Exception):
    """Base class of every error defcorn_agent raises on purpose (bad input, missing weights, failed plans)."""


__all__ = ["DefcornAgentError"]
