"""Warnings and errors raised by jaxdem (all name the problem and the fix)."""

__all__ = ["JaxdemWarning", "OverlapWarning", "OverlapError", "SimulationError"]


class JaxdemWarning(UserWarning):
    """Base class of jaxdem's warnings."""


class OverlapWarning(JaxdemWarning):
    """Overlaps exceed 3% of the smaller radius: the springs are too soft for the speeds."""


class SimulationError(RuntimeError):
    """A run cannot continue (non-finite state, unusable parameters)."""


class OverlapError(SimulationError):
    """Overlaps exceed 50% of the smaller radius: the result is meaningless."""
