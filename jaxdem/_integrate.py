"""The time step: kick-drift-kick leapfrog with predicted velocities and spins.

``step(state, params, system) -> state`` is pure and jit-compatible. Its named
stages (``jax.named_scope``) read like the physics in a profile: kick, drift,
neighbours, contacts, walls, kick (seed Sects. 2.1, 2.2; physics.md Sect. 5).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _neighbors as nb
from ._contact import ContactHistory
from ._forces import pair_forces, wall_forces
from ._state import Contacts, Diagnostics, State
from ._system import Params, System
from ._vec import V3

__all__ = ["step", "accelerations", "wrap_periodic"]


def wrap_periodic(pos, system: System):
    box = system.neighbors.periodic_box
    if box is None:
        return pos
    return jnp.mod(pos, jnp.asarray(box, pos.dtype))


def _rebuild(state: State, pos, wall_pos, params: Params, system: System):
    cfg = system.neighbors
    fresh = nb.build(
        pos, state.radius, state.body, cfg, wall_pos, params.walls.normal, state.nbrs.n_builds
    )
    pairs, walls = nb.remap_history(
        state.nbrs, fresh, state.contacts.pairs, state.contacts.walls, params.walls.count
    )
    fresh = eqx.tree_at(lambda s: s.overflow, fresh, state.nbrs.overflow | fresh.overflow)
    return fresh, Contacts(pairs=pairs, walls=walls)


def accelerations(state: State, params: Params, system: System, vel, spin, time):
    """Contact + wall + gravity accelerations at ``state.pos`` with the given velocities.

    Returns ``(acc (N, 3), ang_acc (N, 3), contacts, diagnostics)``; the new
    contact history is the one carried over one step of ``params.dt``.
    """
    pos_t, vel_t, spin_t = (V3.from_array(a, axis=1) for a in (state.pos, vel, spin))
    dt = params.dt
    with jax.named_scope("contacts"):
        f_p, t_p, h_p, n_p, ov_p = pair_forces(
            system.model,
            system.neighbors,
            params.material,
            dt,
            pos_t,
            vel_t,
            spin_t,
            state.radius,
            state.contact_mass,
            state.nbrs.lo,
            state.nbrs.hi,
            state.contacts.pairs,
        )
    with jax.named_scope("walls"):
        f_w, t_w, h_w, n_w, ov_w = wall_forces(
            system.model,
            params.walls,
            time,
            dt,
            pos_t,
            vel_t,
            spin_t,
            state.radius,
            state.contact_mass,
            state.nbrs.wall_p,
            state.nbrs.wall_w,
            state.contacts.walls,
        )
    acc = (f_p + f_w).stack(axis=1) / state.mass[:, None] + params.gravity
    ang_acc = (t_p + t_w).stack(axis=1) / state.inertia[:, None]
    diag = Diagnostics(
        n_pair_contacts=n_p.astype(jnp.int32),
        n_wall_contacts=n_w.astype(jnp.int32),
        max_overlap=jnp.maximum(state.diagnostics.max_overlap, jnp.maximum(ov_p, ov_w)),
    )
    return acc, ang_acc, Contacts(pairs=h_p, walls=h_w), diag


def step(state: State, params: Params, system: System) -> State:
    """Advance the system by one time step ``params.dt``.

    Kick-drift-kick: ``v_{1/2} = v + dt/2 a``; ``x += dt v_{1/2}``; forces at the
    new positions with predicted velocities ``v_{1/2} + dt/2 a`` (Schwartz et
    al. 2012) and spins; ``v = v_{1/2} + dt/2 a_new``. The neighbour list is
    rebuilt (and the contact history remapped) only when the skin criterion
    requires it.
    """
    dt = params.dt
    half = 0.5 * dt
    with jax.named_scope("kick_drift"):
        vel_half = state.vel + half * state.acc
        spin_half = state.spin + half * state.ang_acc
        pos = wrap_periodic(state.pos + dt * vel_half, system)
        time = state.time + dt
    with jax.named_scope("neighbors"):
        wall_pos = params.walls.position(time)
        rebuild = nb.needs_rebuild(pos, wall_pos, state.nbrs, system.neighbors)
        nbrs, contacts = jax.lax.cond(
            rebuild,
            lambda: _rebuild(state, pos, wall_pos, params, system),
            lambda: (state.nbrs, state.contacts),
        )
    moved = dataclasses.replace(state, pos=pos, nbrs=nbrs, contacts=contacts)
    acc, ang_acc, contacts, diag = accelerations(
        moved, params, system, vel_half + half * state.acc, spin_half + half * state.ang_acc, time
    )
    with jax.named_scope("kick"):
        vel = vel_half + half * acc
        spin = spin_half + half * ang_acc
    return dataclasses.replace(
        moved,
        vel=vel,
        spin=spin,
        acc=acc,
        ang_acc=ang_acc,
        time=time,
        step_count=state.step_count + 1,
        contacts=contacts,
        diagnostics=diag,
    )


def initial_history(cfg, dtype) -> Contacts:
    """Zero history for the pair and wall lists of ``cfg`` (a NeighborConfig)."""
    return Contacts(
        pairs=ContactHistory.zeros((cfg.pair_capacity,), dtype),
        walls=ContactHistory.zeros((cfg.wall_capacity,), dtype),
    )
