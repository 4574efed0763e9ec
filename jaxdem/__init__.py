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
    "Material": "physics.material",
    "damping_coefficient": "physics.material",
    "contact_duration": "physics.material",
    "ContactModel": "physics.contact",
    "ContactHistory": "physics.contact",
    "Walls": "physics.walls",
    "plane": "physics.walls",
    "box": "physics.walls",
    "no_walls": "physics.walls",
    # structure, state, step
    "NeighborConfig": "neighbors.lists",
    "NeighborList": "neighbors.lists",
    "NeighborSearch": "neighbors.lists",
    "spatial_order": "neighbors.order",
    "System": "engine.system",
    "Params": "engine.system",
    "State": "engine.state",
    "step": "engine.integrate",
    "Simulation": "engine.simulation",
    "make_state": "engine.simulation",
    "impulse_step": "engine.integrate",
    "run": "engine.runner",
    "advance": "engine.runner",
    "trajectory": "engine.runner",
    "jit": "engine.compiler",
    # ensembles, gradients, calibration
    "Ensemble": "engine.ensemble",
    "set_param": "engine.ensemble",
    "get_param": "engine.ensemble",
    "sweep": "engine.ensemble",
    "Sweep": "engine.ensemble",
    "calibrate": "fit.calibrate",
    "Calibration": "fit.calibrate",
    "Interval": "fit.calibrate",
    "Positive": "fit.calibrate",
    "Unbounded": "fit.calibrate",
    "finite_difference_model": "fit.calibrate",
    "Case": "fit.cases",
    "rebound_case": "fit.cases",
    "runout_case": "fit.cases",
    "repose_case": "fit.cases",
    # rubble piles
    "BulkShape": "scenarios.bulk",
    "bulk_shape": "scenarios.bulk",
    "Encounter": "engine.system",
    "load_pile": "scenarios.piles",
    "pile_at_rest": "scenarios.piles",
    "with_spin_up": "scenarios.piles",
    "with_encounter": "scenarios.piles",
    "flyby": "scenarios.piles",
    "is_settled": "scenarios.piles",
    "make_progenitor": "scenarios.collapse",
    "progenitors": "scenarios._experiments",
    "experiment_ensemble": "scenarios._experiments",
    # the Brazil nut
    "rise_time": "scenarios.brazil_nut",
    "cycle_averages": "scenarios.brazil_nut",
    "read_track": "scenarios._driver",
    # gravity
    "Gravity": "gravity.field",
    "PointMasses": "gravity.field",
    "gravity_accelerations": "gravity.field",
    "gravity_potential_energy": "gravity.field",
    "G_SI": "gravity.field",
    # parameters
    "suggest_parameters": "fit.parameters",
    "check_parameters": "fit.parameters",
    "ParameterSuggestion": "fit.parameters",
    "ParameterCheck": "fit.parameters",
    # output
    "Output": "io.output",
    "resume": "io.output",
    "save_simulation": "io.checkpoint",
    "load_simulation": "io.checkpoint",
    "list_snapshots": "io.files",
    "run_scenario": "scenarios._driver",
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
    from .engine.compiler import jit
    from .engine.ensemble import Ensemble, Sweep, get_param, set_param, sweep
    from .engine.integrate import impulse_step, step
    from .engine.runner import advance, run, trajectory
    from .engine.simulation import Simulation, make_state
    from .engine.state import State
    from .engine.system import Encounter, Params, System
    from .fit.calibrate import (
        Calibration,
        Interval,
        Positive,
        Unbounded,
        calibrate,
        finite_difference_model,
    )
    from .fit.cases import Case, rebound_case, repose_case, runout_case
    from .fit.parameters import (
        ParameterCheck,
        ParameterSuggestion,
        check_parameters,
        suggest_parameters,
    )
    from .gravity.field import (
        G_SI,
        Gravity,
        PointMasses,
        gravity_accelerations,
        gravity_potential_energy,
    )
    from .io.checkpoint import load_simulation, save_simulation
    from .io.files import list_snapshots
    from .io.output import Output, resume
    from .neighbors.lists import NeighborConfig, NeighborList, NeighborSearch
    from .neighbors.order import spatial_order
    from .physics.contact import ContactHistory, ContactModel
    from .physics.material import Material, contact_duration, damping_coefficient
    from .physics.walls import Walls, box, no_walls, plane
    from .scenarios._driver import read_track, run_scenario
    from .scenarios._experiments import experiment_ensemble, progenitors
    from .scenarios.brazil_nut import cycle_averages, rise_time
    from .scenarios.bulk import BulkShape, bulk_shape
    from .scenarios.collapse import make_progenitor
    from .scenarios.piles import (
        flyby,
        is_settled,
        load_pile,
        pile_at_rest,
        with_encounter,
        with_spin_up,
    )
