"""jaxdem: a differentiable, vectorized discrete element method in JAX.

Soft-sphere DEM (spring-dashpot normal force, tangential spring with static
friction, rolling and twisting resistance), walls and uniform gravity; the
whole step is one pure, jit-compiled function.

Names are re-exported lazily (PEP 562), so ``import jaxdem`` and the
``jaxdem`` command answer fast; JAX is imported on first use of a name.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    # model
    "Material": "_material",
    "damping_coefficient": "_material",
    "contact_duration": "_material",
    "ContactModel": "_contact",
    "ContactHistory": "_contact",
    "Walls": "_walls",
    "plane": "_walls",
    "box": "_walls",
    "no_walls": "_walls",
    # structure, state, step
    "NeighborConfig": "_neighbors",
    "NeighborList": "_neighbors",
    "System": "_system",
    "Params": "_system",
    "State": "_state",
    "step": "_integrate",
    "Simulation": "_simulation",
    "make_state": "_simulation",
    "impulse_step": "_integrate",
    "run": "_runner",
    "advance": "_runner",
    "trajectory": "_runner",
    # ensembles, gradients, calibration
    "Ensemble": "_ensemble",
    "set_param": "_ensemble",
    "get_param": "_ensemble",
    "sweep": "_ensemble",
    "Sweep": "_ensemble",
    "calibrate": "_calibrate",
    "Calibration": "_calibrate",
    "Interval": "_calibrate",
    "Positive": "_calibrate",
    "Unbounded": "_calibrate",
    "finite_difference_model": "_calibrate",
    "Case": "_cases",
    "rebound_case": "_cases",
    "runout_case": "_cases",
    "repose_case": "_cases",
    # rubble piles
    "BulkShape": "_bulk",
    "bulk_shape": "_bulk",
    "Encounter": "_system",
    "load_pile": "_piles",
    "pile_at_rest": "_piles",
    "with_spin_up": "_piles",
    "with_encounter": "_piles",
    "flyby": "_piles",
    "is_settled": "_piles",
    "make_progenitor": "_scenarios.collapse",
    "progenitors": "_scenarios._experiments",
    "experiment_ensemble": "_scenarios._experiments",
    # the Brazil nut
    "rise_time": "_scenarios.brazil_nut",
    "cycle_averages": "_scenarios.brazil_nut",
    "read_track": "_scenarios._driver",
    # gravity
    "Gravity": "_gravity",
    "PointMasses": "_gravity",
    "gravity_accelerations": "_gravity",
    "gravity_potential_energy": "_gravity",
    "G_SI": "_gravity",
    # parameters
    "suggest_parameters": "_demparams",
    "check_parameters": "_demparams",
    "ParameterSuggestion": "_demparams",
    "ParameterCheck": "_demparams",
    # output
    "Output": "_output",
    "resume": "_output",
    "save_simulation": "_checkpoint",
    "load_simulation": "_checkpoint",
    "list_snapshots": "_io",
    "run_scenario": "_scenarios._driver",
    # errors
    "JaxdemWarning": "_errors",
    "OverlapWarning": "_errors",
    "OverlapError": "_errors",
    "SimulationError": "_errors",
    "PrecisionWarning": "_errors",
    "InputError": "_errors",
    "NonFiniteError": "_errors",
    "OutputError": "_errors",
}

# public submodules, imported on first use like the names above
_SUBMODULES = ("shapes",)

__all__ = sorted([*_EXPORTS, *_SUBMODULES])


def __getattr__(name: str):
    if name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
        globals()[name] = value
        return value
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'jaxdem' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)


if TYPE_CHECKING:  # for type checkers and IDEs
    from . import shapes
    from ._bulk import BulkShape, bulk_shape
    from ._calibrate import (
        Calibration,
        Interval,
        Positive,
        Unbounded,
        calibrate,
        finite_difference_model,
    )
    from ._cases import Case, rebound_case, repose_case, runout_case
    from ._checkpoint import load_simulation, save_simulation
    from ._contact import ContactHistory, ContactModel
    from ._demparams import (
        ParameterCheck,
        ParameterSuggestion,
        check_parameters,
        suggest_parameters,
    )
    from ._ensemble import Ensemble, Sweep, get_param, set_param, sweep
    from ._errors import (
        InputError,
        JaxdemWarning,
        NonFiniteError,
        OutputError,
        OverlapError,
        OverlapWarning,
        PrecisionWarning,
        SimulationError,
    )
    from ._gravity import (
        G_SI,
        Gravity,
        PointMasses,
        gravity_accelerations,
        gravity_potential_energy,
    )
    from ._integrate import impulse_step, step
    from ._io import list_snapshots
    from ._material import Material, contact_duration, damping_coefficient
    from ._neighbors import NeighborConfig, NeighborList
    from ._output import Output, resume
    from ._piles import flyby, is_settled, load_pile, pile_at_rest, with_encounter, with_spin_up
    from ._runner import advance, run, trajectory
    from ._scenarios._driver import read_track, run_scenario
    from ._scenarios._experiments import experiment_ensemble, progenitors
    from ._scenarios.brazil_nut import cycle_averages, rise_time
    from ._scenarios.collapse import make_progenitor
    from ._simulation import Simulation, make_state
    from ._state import State
    from ._system import Encounter, Params, System
    from ._walls import Walls, box, no_walls, plane
