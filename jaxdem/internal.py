"""Internal hooks: the pieces of the step and of the driver that the
repository's benchmarks time on their own.

Not public API: these names may change between releases without a
deprecation. ``import jaxdem`` does not import this module, and nothing in
the package imports it; the benchmarks (``benchmarks/*.py``) import from it
instead of from private modules (``tests/test_architecture.py`` checks).

- :func:`compiled_chunk`: what :meth:`jaxdem.Simulation.run` executes per chunk;
  ``release_freed``: what it calls before each (:mod:`jaxdem.engine.heap`).
- :func:`scan_steps`: the steps with the parameters traced, as
  :func:`jaxdem.advance` runs them (pure; ``vmap`` and ``grad`` through it).
- Force assembly (:mod:`jaxdem.engine.forces`): ``accelerations``,
  ``contact_forces``, ``gravity_field``; self-gravity alone:
  ``gravity_accelerations`` (:mod:`jaxdem.gravity.field`); the tree code as
  ``gravity_tree`` (:mod:`jaxdem.gravity.tree`: ``build_plan``, ``evaluate``
  and its ``DEFAULT_*`` settings).
- Rigid aggregates (:mod:`jaxdem.physics.bodies`, :mod:`jaxdem.physics.rigid`):
  ``body_sums``, ``member_motion``, ``rotate_bodies`` (as the step evaluates
  them: by the compiled kernels of :mod:`jaxdem.engine.body_kernel` where they
  apply), ``naive_member_search`` (the search baseline the segment sums are
  measured against), ``RotationSolver``, ``quat_rotate``.
- Neighbour lists (:mod:`jaxdem.neighbors.lists`): ``build_neighbors`` (as
  the step builds them: the cell search by the compiled kernel of
  :mod:`jaxdem.engine.pair_kernel` where it applies), ``remap_history``.
- Scenarios (:mod:`jaxdem.scenarios`): ``get_scenario``, ``BoxFill``,
  ``Collapse``, ``mean_and_stderr`` of the experiment tables, and the
  Brazil-nut bed's contact settings ``BRAZIL_NUT_GRAVEL``
  (:data:`jaxdem.scenarios.brazil_nut.GRAVEL`).
"""

from __future__ import annotations

from .engine.body_kernel import body_sums, member_motion, rotate_bodies
from .engine.forces import accelerations, contact_forces, gravity_field
from .engine.heap import release_freed
from .engine.integrate import build_neighbors
from .engine.runner import _scan, _specialized
from .gravity import tree as gravity_tree
from .gravity.field import gravity_accelerations
from .neighbors.lists import remap_history
from .physics.bodies import naive_member_search
from .physics.rigid import RotationSolver, quat_rotate
from .scenarios._base import get_scenario
from .scenarios._experiments import mean_and_stderr
from .scenarios.box_fill import BoxFill
from .scenarios.brazil_nut import GRAVEL as BRAZIL_NUT_GRAVEL
from .scenarios.collapse import Collapse

__all__ = [
    "compiled_chunk",
    "release_freed",
    "scan_steps",
    "accelerations",
    "contact_forces",
    "gravity_field",
    "gravity_accelerations",
    "gravity_tree",
    "body_sums",
    "member_motion",
    "naive_member_search",
    "rotate_bodies",
    "RotationSolver",
    "quat_rotate",
    "build_neighbors",
    "remap_history",
    "get_scenario",
    "BoxFill",
    "BRAZIL_NUT_GRAVEL",
    "Collapse",
    "mean_and_stderr",
]


def compiled_chunk(sim, n_steps: int):
    """The compiled chunk :meth:`jaxdem.Simulation.run` executes:
    ``fn(state) -> state`` after ``n_steps`` steps, with ``sim``'s parameters
    folded in as constants (cached by their values)."""
    return _specialized(sim, n_steps)


def scan_steps(state, params, system, n_steps: int):
    """``n_steps`` steps in one ``lax.scan`` with the parameters traced (pure)."""
    return _scan(state, params, system, n_steps)
