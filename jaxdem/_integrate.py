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
from ._bodies import body_sums, member_motion, momentum_of, spin_from_momentum
from ._contact import ContactHistory
from ._forces import pair_forces, wall_forces
from ._rigid import quat_rotate, rotate_bodies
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
    force, torque, contacts, diag = contact_forces(state, params, system, vel, spin, time)
    acc = force / state.mass[:, None] + params.gravity
    return acc, torque / state.inertia[:, None], contacts, diag


def contact_forces(state: State, params: Params, system: System, vel, spin, time):
    """Contact + wall force and torque ``(N, 3)`` on every particle (torque about its centre)."""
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
    force = (f_p + f_w).stack(axis=1)
    torque = (t_p + t_w).stack(axis=1)
    diag = Diagnostics(
        n_pair_contacts=n_p.astype(jnp.int32),
        n_wall_contacts=n_w.astype(jnp.int32),
        max_overlap=jnp.maximum(state.diagnostics.max_overlap, jnp.maximum(ov_p, ov_w)),
    )
    return force, torque, Contacts(pairs=h_p, walls=h_w), diag


def _neighbors_stage(state: State, pos, time, params: Params, system: System):
    with jax.named_scope("neighbors"):
        wall_pos = params.walls.position(time)
        rebuild = nb.needs_rebuild(pos, wall_pos, state.nbrs, system.neighbors)
        nbrs, contacts = jax.lax.cond(
            rebuild,
            lambda: _rebuild(state, pos, wall_pos, params, system),
            lambda: (state.nbrs, state.contacts),
        )
    return dataclasses.replace(state, pos=pos, nbrs=nbrs, contacts=contacts)


def body_forces(state: State, params: Params, system: System, vel, spin, time, arm):
    """Net force (gravity included) and torque about the COM of every body."""
    force, torque, contacts, diag = contact_forces(state, params, system, vel, spin, time)
    force = force + state.mass[:, None] * params.gravity
    with jax.named_scope("body_sums"):
        f, t = body_sums(force, torque, arm, state.body, state.bodies.count, system.naive_reduction)
    return f, t, contacts, diag


def _step_bodies(state: State, params: Params, system: System) -> State:
    """Kick-drift-kick of rigid bodies; rotation split kick-rotate-kick (see ``_bodies``)."""
    b = state.bodies
    dt = params.dt
    half = 0.5 * dt
    inv_m = 1.0 / b.mass[:, None]
    with jax.named_scope("kick_drift"):
        vel_half = b.vel + half * b.force * inv_m
        com = b.com + dt * vel_half
        ang_half = momentum_of(b, b.quat, b.w_body) + half * b.torque
    with jax.named_scope("rotate"):
        quat, w_rot = rotate_bodies(
            b.quat,
            spin_from_momentum(b, b.quat, ang_half),
            jnp.zeros_like(b.torque),
            b.inertia,
            dt,
            system.rotation,
        )
    time = state.time + dt
    spin_pred = quat_rotate(quat, w_rot + spin_from_momentum(b, quat, half * b.torque))
    pos, v_pred, w_pred, arm = member_motion(
        b, state.body, com, vel_half + half * b.force * inv_m, quat, spin_pred
    )
    moved = _neighbors_stage(state, pos, time, params, system)
    force, torque, contacts, diag = body_forces(moved, params, system, v_pred, w_pred, time, arm)
    with jax.named_scope("kick"):
        vel = vel_half + half * force * inv_m
        w_body = spin_from_momentum(b, quat, momentum_of(b, quat, w_rot) + half * torque)
    bodies = dataclasses.replace(
        b, com=com, vel=vel, quat=quat, w_body=w_body, force=force, torque=torque
    )
    _, v_i, w_i, _ = member_motion(b, state.body, com, vel, quat, quat_rotate(quat, w_body))
    return dataclasses.replace(
        moved,
        vel=v_i,
        spin=w_i,
        acc=(force * inv_m)[state.body],
        ang_acc=jnp.zeros_like(w_i),
        time=time,
        step_count=state.step_count + 1,
        contacts=contacts,
        diagnostics=diag,
        bodies=bodies,
    )


def step(state: State, params: Params, system: System) -> State:
    """Advance the system by one time step ``params.dt``.

    Kick-drift-kick: ``v_{1/2} = v + dt/2 a``; ``x += dt v_{1/2}``; forces at the
    new positions with predicted velocities ``v_{1/2} + dt/2 a`` (Schwartz et
    al. 2012) and spins; ``v = v_{1/2} + dt/2 a_new``. The neighbour list is
    rebuilt (and the contact history remapped) only when the skin criterion
    requires it.
    """
    if state.bodies is not None:
        return _step_bodies(state, params, system)
    dt = params.dt
    half = 0.5 * dt
    with jax.named_scope("kick_drift"):
        vel_half = state.vel + half * state.acc
        spin_half = state.spin + half * state.ang_acc
        pos = wrap_periodic(state.pos + dt * vel_half, system)
        time = state.time + dt
    moved = _neighbors_stage(state, pos, time, params, system)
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
