"""Warnings and errors raised by jaxdem (all name the problem and the fix).

docs/errors.md lists what raises each of them and what to do about it.
"""

__all__ = [
    "JaxdemWarning",
    "OverlapWarning",
    "PrecisionWarning",
    "InputError",
    "SimulationError",
    "OverlapError",
    "NonFiniteError",
    "OutputError",
]


class JaxdemWarning(UserWarning):
    """Base class of jaxdem's warnings."""


class OverlapWarning(JaxdemWarning):
    """Overlaps exceed 3% of the smaller radius: the springs are too soft for the speeds."""


class PrecisionWarning(JaxdemWarning):
    """The float precision cannot resolve the overlaps of the lightest contacts."""


class InputError(ValueError):
    """Bad input, refused before anything runs: names the argument, the value and the fix."""


class SimulationError(RuntimeError):
    """A run cannot continue (non-finite state, lost contacts, unusable parameters)."""


class OverlapError(SimulationError):
    """Overlaps exceed 50% of the smaller radius: the result is meaningless."""


class NonFiniteError(SimulationError):
    """The state became NaN or infinite; the message names the step, particles and quantity."""


class OutputError(SimulationError):
    """Writing the output failed (full disk, unwritable folder); earlier files are intact."""
