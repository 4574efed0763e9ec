"""The simulation state: an immutable pytree of everything that changes.

Per-particle arrays have the particle axis first and are given in the order
the user created the particles (the step never reorders them).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..neighbors.lists import NeighborList
from ..physics.contact import ContactHistory

__all__ = ["State", "Contacts", "Diagnostics"]


class Contacts(eqx.Module):
    """Contact history of particle pairs and of particle-wall contacts.

    pairs: history per entry of the pair list ``nbrs.lo``/``nbrs.hi``,
        leaves of shape ``(P,)`` (vectors as :class:`jaxdem.physics.vec.V3`).
    walls: history per entry of the particle-wall list ``nbrs.wall_p``/
        ``nbrs.wall_w``, leaves of shape ``(Q,)``.
    """

    pairs: ContactHistory
    walls: ContactHistory


class Diagnostics(eqx.Module):
    """Cheap by-products of the step, read by the driver between chunks.

    n_pair_contacts: touching particle pairs at the last step (each once).
    n_wall_contacts: touching particle-wall contacts at the last step.
    max_overlap: largest overlap / smaller radius since the driver reset it.
    """

    n_pair_contacts: Array
    n_wall_contacts: Array
    max_overlap: Array


class State(eqx.Module):
    """Dynamic state of a DEM system (SI units).

    Attributes:
        pos: ``(N, 3)`` particle centres [m], rounded to the dtype.
        pos_lo: ``(N, 3)`` the rest of each centre, ``pos_lo = x - pos``
            (below half a unit in the last place of ``pos``). The step carries
            positions as this float pair and forms pair displacements as
            ``(pos_j - pos_i) + (lo_j - lo_i)``, so relative positions are
            resolved to the dtype's epsilon times the *separation*, not times
            the coordinates: float32 resolves overlaps of 1e-9 m at 0.1 m from
            the origin. Replace both together (:meth:`with_positions`).
        vel: ``(N, 3)`` velocities [m/s] (at the full step).
        spin: ``(N, 3)`` angular velocities [rad/s].
        acc: ``(N, 3)`` accelerations from the last force evaluation [m/s^2].
        ang_acc: ``(N, 3)`` angular accelerations from the last evaluation.
        radius: ``(N,)`` sphere radii [m], rounded to the dtype; ``radius_lo``
            the rest (``jaxdem.physics.floatpair``; overlaps are formed from both).
        mass: ``(N,)`` sphere masses [kg].
        inertia: ``(N,)`` moments of inertia ``2/5 m s^2`` [kg m^2].
        body: ``(N,)`` int32 body id (a free sphere is a body of one).
        contact_mass: ``(N,)`` mass used in the pair's reduced mass for the
            dashpot [kg] (the sphere's own mass for free spheres).
        time: simulated time [s], rounded to the dtype; ``time_lo`` the rest
            (a float pair like the positions: float32 ``t += dt`` alone would
            be 0.8% short after 10^6 steps of 2.5 us).
        step_count: int32 steps taken.
        nbrs: neighbour list (slots, skin reference, overflow flag, counters).
        contacts: contact history (:class:`Contacts`).
        diagnostics: counters from the last force evaluation (contacts,
            largest overlap since the driver last reset it).
        field_acc: ``(N, 3)`` acceleration due to self-gravity and point
            masses at its last evaluation [m/s^2] (zeros without them).
        bodies: :class:`jaxdem.physics.bodies.Bodies` when particles are bonded into
            rigid aggregates (the particle fields then follow the bodies), or
            ``None`` for free spheres.
        points: :class:`jaxdem.PointMasses` (external attractors), or ``None``.
        gravity_plan: the fast gravity tree's plan (``Gravity(method="fast")``),
            rebuilt by the driver between chunks; not saved in snapshots.
    """

    pos: Array
    vel: Array
    spin: Array
    acc: Array
    ang_acc: Array
    radius: Array
    mass: Array
    inertia: Array
    body: Array
    contact_mass: Array
    time: Array
    step_count: Array
    nbrs: NeighborList
    contacts: Contacts
    diagnostics: Diagnostics
    field_acc: Array = None
    pos_lo: Array = None
    time_lo: Array = None
    radius_lo: Array = None
    bodies: object = None
    points: object = None
    gravity_plan: object = None

    def with_positions(self, positions) -> State:
        """The state with particle centres set to ``positions`` ``(N, 3)`` (low part reset).

        For free spheres; aggregates' members follow their bodies.
        """
        pos = jnp.asarray(positions, self.pos.dtype)
        return dataclasses.replace(self, pos=pos, pos_lo=jnp.zeros_like(pos))

    @property
    def n(self) -> int:
        return self.pos.shape[-2]

    def kinetic_energy(self) -> Array:
        """Translational + rotational kinetic energy [J]."""
        trans = 0.5 * jnp.sum(self.mass * jnp.sum(self.vel**2, axis=-1), axis=-1)
        rot = 0.5 * jnp.sum(self.inertia * jnp.sum(self.spin**2, axis=-1), axis=-1)
        return trans + rot

    def momentum(self) -> Array:
        """Total linear momentum ``(3,)`` [kg m/s]."""
        return jnp.sum(self.mass[..., None] * self.vel, axis=-2)

    def angular_momentum(self, origin=(0.0, 0.0, 0.0)) -> Array:
        """Total angular momentum about ``origin`` (orbital + spin) [kg m^2/s]."""
        r = self.pos - jnp.asarray(origin, self.pos.dtype)
        orbital = jnp.cross(r, self.mass[..., None] * self.vel)
        return jnp.sum(orbital + self.inertia[..., None] * self.spin, axis=-2)

    def __repr__(self) -> str:  # readable summary (REBOUND-style)
        try:
            n = self.n
            t = float(np.asarray(self.time))
            return (
                f"State(N={n}, t={t:.6g} s, steps={int(self.step_count)}, "
                f"KE={float(self.kinetic_energy()):.4g} J, "
                f"contacts={int(self.diagnostics.n_pair_contacts)}+"
                f"{int(self.diagnostics.n_wall_contacts)} wall, "
                f"neighbour pairs={int(self.nbrs.n_pairs)}/{self.nbrs.lo.shape[0]}, "
                f"builds={int(self.nbrs.n_builds)})"
            )
        except (TypeError, ValueError):  # traced or batched
            return f"State(pos={getattr(self.pos, 'shape', None)})"
