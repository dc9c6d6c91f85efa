"""Typed exceptions raised by defcorn_env on bad input."""


class DefcornEnvError(Exception):
    """Base class of every error defcorn_env raises on purpose."""


class InvalidMeshError(DefcornEnvError, ValueError):
    """A mesh is empty, not watertight, or cannot be read."""


class InvalidSceneError(DefcornEnvError, ValueError):
    """A scene spec is malformed or cannot be realised."""


class InvalidCameraError(DefcornEnvError, ValueError):
    """Camera parameters are non-finite or degenerate."""


class InvalidActionError(DefcornEnvError, ValueError):
    """An env action has the wrong shape or leaves the joint limits."""


class InfeasibleCommandError(DefcornEnvError, ValueError):
    """No command of the requested form can be built for a scene."""
