"""Static structure (:class:`System`) and traced parameters (:class:`Params`).

``System`` holds only Python values (counts, capacities, model choices): it
is resolved at trace time and changing it recompiles. ``Params`` holds only
arrays: every number in it can be differentiated, vmapped and calibrated.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError
from ..gravity.field import G_SI, Gravity
from ..neighbors.lists import NeighborConfig
from ..physics.contact import ContactModel
from ..physics.material import Material
from ..physics.rigid import RotationSolver
from ..physics.walls import Walls, no_walls

__all__ = ["System", "Params", "Encounter", "resolved"]


def _as_float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class System(eqx.Module):
    """Static structure of a simulation.

    Attributes:
        neighbors: :class:`NeighborConfig` (capacity, skin, backend, box).
        model: :class:`ContactModel` (friction rule, rolling, twisting).
        rotation: :class:`jaxdem.physics.rigid.RotationSolver` for rigid aggregates.
        gravity: :class:`jaxdem.Gravity` (self-gravity, point masses, how
            often the field is evaluated), or ``None``: uniform gravity only.
        spin_up: apply ``Params.spin_up`` every step (:mod:`jaxdem.engine.spinup`).
        tidal: integrate in the free-falling frame of ``Params.encounter``
            (:mod:`jaxdem.gravity.tidal`): every particle feels the planet's tidal field.
        ensemble_axis: name of the ``vmap`` axis of an ensemble
            (:class:`jaxdem.Ensemble` sets it), or ``None``. With it, the
            neighbour-list rebuild is decided for all members at once (one
            ``lax.cond`` on "any member needs it") instead of becoming a
            per-member select that rebuilds every member every step.
    """

    neighbors: NeighborConfig
    model: ContactModel = ContactModel()
    rotation: RotationSolver = RotationSolver()
    gravity: Gravity | None = None
    spin_up: bool = eqx.field(default=False, static=True)
    tidal: bool = eqx.field(default=False, static=True)
    ensemble_axis: str | None = eqx.field(default=None, static=True)


class Encounter(eqx.Module):
    """A planet's flyby on a hyperbolic orbit, seen from the pile (:mod:`jaxdem.gravity.tidal`).

    Attributes:
        GM: the planet's gravitational parameter [m^3/s^2].
        q: pericentre distance of the pile's centre of mass [m].
        v_inf: speed at infinity [m/s].
        t_peri: simulated time of the pericentre passage [s] (the frame's
            clock is ``step_count * dt``).
    """

    GM: Array = eqx.field(default=0.0, converter=_as_float)
    q: Array = eqx.field(default=1.0, converter=_as_float)
    v_inf: Array = eqx.field(default=1.0, converter=_as_float)
    t_peri: Array = eqx.field(default=0.0, converter=_as_float)


class Params(eqx.Module):
    """Traced physical parameters of a simulation.

    Attributes:
        material: particle-particle :class:`Material` (scalar leaves).
        walls: :class:`Walls` with their own materials.
        gravity: ``(3,)`` uniform gravitational acceleration [m/s^2].
        dt: time step [s].
        G: gravitational constant of self-gravity and point masses
            [m^3 kg^-1 s^-2] (SI by default).
        softening: Plummer softening length of the gravitational field [m].
        spin_up: ``(3,)`` angular momentum added per unit time about the
            pile's centre of mass, as rigid rotation [kg m^2/s^2] (used with
            ``System.spin_up``; :mod:`jaxdem.engine.spinup`).
        encounter: the planet's flyby (used with ``System.tidal``).
    """

    material: Material
    walls: Walls = eqx.field(default_factory=no_walls)
    gravity: Array = eqx.field(default=(0.0, 0.0, 0.0), converter=_as_float)
    dt: Array = eqx.field(default=1e-5, converter=_as_float)
    G: Array = eqx.field(default=G_SI, converter=_as_float)
    softening: Array = eqx.field(default=0.0, converter=_as_float)
    spin_up: Array = eqx.field(default=(0.0, 0.0, 0.0), converter=_as_float)
    encounter: Encounter = eqx.field(default_factory=Encounter)


def _values(leaves):
    """Concrete values of ``leaves`` as NumPy arrays, or ``None`` if any is traced."""
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    return [np.asarray(x) for x in leaves]


def resolved(system: System, params: Params) -> System:
    """``system`` with the rolling and twisting switches decided (``True``/``False``).

    ``None`` (the default) follows the parameters: on when ``mu_r`` (``mu_t``)
    of the particles or of any wall is nonzero. When the parameters are traced
    (under ``jax.grad``, ``jax.vmap`` or a user's ``jax.jit``) their values are
    unknown and the term is on, so derivatives with respect to ``mu_r`` are
    those of the full law. An explicit ``False`` with a nonzero concrete value
    raises :class:`jaxdem.InputError`. Called at every entry point (``run``,
    ``advance``, ``step``...), before anything is compiled.
    """
    model = system.model
    changes = {}
    for switch, name in SWITCHES:
        values = _values([getattr(params.material, name), getattr(params.walls.material, name)])
        used = None if values is None else bool(any(np.any(v != 0) for v in values))
        flag = switch_value(model, switch, used)
        if flag != getattr(model, switch):
            changes[switch] = flag
    if not changes:
        return system
    return dataclasses.replace(system, model=dataclasses.replace(model, **changes))


SWITCHES = (("rolling", "mu_r"), ("twisting", "mu_t"))


def switch_value(model: ContactModel, switch: str, used: bool | None) -> bool:
    """The ``rolling``/``twisting`` switch for parameters that use it (``None``: traced).

    Raises :class:`jaxdem.InputError` when the term is switched off but used.
    """
    flag = getattr(model, switch)
    name = dict(SWITCHES)[switch]
    if flag is None:
        return True if used is None else used
    if flag is False and used:
        raise InputError(
            f"{name} is nonzero but the {switch} term is switched off "
            f"(ContactModel({switch}=False)), so it would have no effect. Create the "
            f"simulation with {switch}=True (or leave it unset to follow {name})."
        )
    return flag
