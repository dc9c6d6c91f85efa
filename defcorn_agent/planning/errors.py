"""Typed exceptions raised by the planners on bad input or when no plan exists."""
from defcorn_agent.errors import DefcornAgentError


class PlanningError(DefcornAgentError):
    """Base class of every error defcorn_agent.planning raises on purpose."""


class PlanningInputError(PlanningError, ValueError):
    """An argument has the wrong shape, is non-finite, or leaves the joint limits."""


class IKError(PlanningError):
    """Inverse kinematics did not reach a target pose within tolerance (unreachable or blocked)."""


class NoPathError(PlanningError):
    """The motion planner found no collision-free path within its budget."""


class NoGraspError(PlanningError):
    """No sampled grasp is collision-free, antipodal and reachable; ``reason`` says which step left none:
    "antipodal" (no candidate has two contacts), "collision" (none of the checked ones is free) or
    "reach" (IK or the arm's approach failed on every free one tried)."""

    REASONS = ("antipodal", "collision", "reach")

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        self.reason = reason


class NoPlacementError(PlanningError):
    """No sampled placement satisfies the relation and is collision-free."""
