"""The time step: kick-drift-kick leapfrog with predicted velocities and spins.

``step(state, params, system) -> state`` is pure and jit-compatible. Its named
stages (``jax.named_scope``) read like the physics in a profile: kick, drift,
neighbours, contacts, walls, kick (Marohnic et al. 2023, Sect. 2.1, 2.2; docs/model.md).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._errors import InputError
from ..gravity.field import point_mass_accelerations
from ..neighbors import lists as nb
from ..physics import floatpair as fp
from ..physics import fusion as _fusion
from ..physics.bodies import member_arms, member_velocities, momentum_of, spin_from_momentum
from ..physics.contact import ContactHistory
from ..physics.rigid import quat_rotate
from . import pair_kernel as _kernel
from .body_kernel import body_sums, member_motion, rotate_bodies
from .forces import (
    accelerations,
    body_forces,
    gravity_field,
    inline_field,
)
from .spinup import spin_up_kick
from .state import Contacts, State
from .system import Params, System, resolved

__all__ = ["step", "impulse_step", "wrap_periodic"]


def wrap_periodic(pos, pos_lo, system: System):
    """Positions (a float pair) wrapped into the periodic box ``[0, L)^3``, if any."""
    box = system.neighbors.periodic_box
    if box is None:
        return pos, pos_lo
    side = jnp.asarray(box, pos.dtype)
    shift = -side * jnp.floor(pos / side)  # a whole number of box lengths, exact
    hi, err = fp.two_sum(pos, shift)
    return fp.fast_two_sum(hi, pos_lo + err)


# neighbors.lists.build as the engine builds: the cell search by the compiled
# kernel where it applies (engine.pair_kernel.cell_pairs; the same lists)
build_neighbors = functools.partial(nb.build, search=_kernel.cell_pairs)


def _rebuild(state: State, pos, wall_pos, params: Params, system: System, reach):
    cfg = system.neighbors
    fresh = build_neighbors(
        pos, state.radius, state.body, cfg, wall_pos, params.walls.normal, state.nbrs.n_builds,
        reach,
    )  # fmt: skip
    pairs, walls = nb.remap_history(
        state.nbrs, fresh, state.contacts.pairs, state.contacts.walls, params.walls.count
    )
    fresh = eqx.tree_at(lambda s: s.overflow, fresh, state.nbrs.overflow | fresh.overflow)
    # The new pair list as a value computed after the remap has read the old one:
    # XLA can then write it over the old list's buffer, instead of copying the old
    # list through the step that keeps it (twice per step; benchmarks/README.md,
    # "Scale"). ``lo`` is never negative, so this is ``fresh.lo``, ``fresh.hi``.
    after = pairs.slip.x[:1] != pairs.slip.x[:1]  # a NaN test XLA cannot fold away
    late = lambda a: jnp.where(after & (a < 0), 0, a)  # noqa: E731
    fresh = eqx.tree_at(lambda s: (s.lo, s.hi), fresh, (late(fresh.lo), late(fresh.hi)))
    return fresh, Contacts(pairs=pairs, walls=walls)


def _points_acc(state: State, params: Params):
    return point_mass_accelerations(state.points, state.pos, state.mass, params.G, params.softening)


def _neighbors_stage(state: State, moved, time, params: Params, system: System):
    """The state at the drifted positions ``moved = (pos, pos_lo)``, lists rebuilt if due."""
    pos, pos_lo = moved
    with jax.named_scope("neighbors"):
        wall_pos = params.walls.position(time)
        motion = _kernel.largest_motion if _kernel.enabled() else nb.largest_motion
        moved_sq, speed_sq = motion(pos, state.nbrs.ref_pos, state.vel, system.neighbors)
        speed = jnp.sqrt(speed_sq)
        if params.walls.count:
            wall_v = params.walls.velocity(time)
            speed = speed + jnp.sqrt(jnp.max(jnp.sum(wall_v**2, axis=1)))
        reach = speed * params.dt if system.model.onset == "resolved" else 0.0
        rebuild = nb.needs_rebuild(moved_sq, wall_pos, state.nbrs, system.neighbors, reach)
        keep = (state.nbrs, state.contacts)
        axis = system.ensemble_axis
        if axis is None:
            nbrs, contacts = jax.lax.cond(
                rebuild, lambda: _rebuild(state, pos, wall_pos, params, system, reach), lambda: keep
            )
        else:
            # Under vmap a batched predicate would turn the cond into a select that
            # rebuilds every member every step. Decide for the whole ensemble: rebuild
            # (all members, keeping the result only where needed) when any needs it.
            anyone = jax.lax.psum(rebuild.astype(jnp.int32), axis) > 0

            def where_needed():
                fresh = _rebuild(state, pos, wall_pos, params, system, reach)
                return jax.tree.map(lambda a, b: jnp.where(rebuild, a, b), fresh, keep)

            nbrs, contacts = jax.lax.cond(anyone, where_needed, lambda: keep)
    return dataclasses.replace(
        state, pos=pos, pos_lo=pos_lo, nbrs=nbrs, contacts=contacts,
        step_count=state.step_count + 1,
    )  # fmt: skip


def _step_bodies(state: State, params: Params, system: System, field_step) -> State:
    """Kick-drift-kick of rigid bodies; rotation split kick-rotate-kick (``physics.bodies``)."""
    b = state.bodies
    dt = params.dt
    half = 0.5 * dt
    inv_m = 1.0 / b.mass[:, None]
    with jax.named_scope("kick_drift"):
        vel_half = b.vel + half * b.force * inv_m
        com, com_lo = fp.add(b.com, b.com_lo, dt * vel_half)
        ang_half = momentum_of(b, b.quat, b.w_body) + half * b.torque
    with jax.named_scope("rotate"):
        quat, w_rot = rotate_bodies(
            b.quat,
            spin_from_momentum(b, b.quat, ang_half),
            None,
            b.inertia,
            dt,
            system.rotation,
        )
        # Materialise the rotation once: XLA's CPU backend would otherwise fuse the
        # solver step into each of the members' many consumers and repeat it there
        # (measured on the settled cubes: 3.6 ms a step against 2.7 ms).
        quat, w_rot, com, com_lo = _fusion.stage((quat, w_rot, com, com_lo))
    time, time_lo = fp.add(state.time, state.time_lo, dt)
    spin_pred = quat_rotate(quat, w_rot + spin_from_momentum(b, quat, half * b.torque))
    pos, v_pred, w_pred, arm = member_motion(
        b.offsets, state.body, com, com_lo, vel_half + half * b.force * inv_m, quat, spin_pred
    )
    moved = _neighbors_stage(state, pos, time, params, system)
    moved, field = field_step(moved)
    force, torque, contacts, diag = body_forces(
        moved, params, system, v_pred, w_pred, time, arm, field
    )
    with jax.named_scope("kick"):
        vel = vel_half + half * force * inv_m
        w_body = spin_from_momentum(b, quat, momentum_of(b, quat, w_rot) + half * torque)
    bodies = dataclasses.replace(
        b, com=com, com_lo=com_lo, vel=vel, quat=quat, w_body=w_body, force=force, torque=torque
    )
    # the orientation, so the lever arms, are those the forces were evaluated with
    v_i, w_i = member_velocities(state.body, vel, bodies.spin(), arm)
    return dataclasses.replace(
        moved,
        vel=v_i,
        spin=w_i,
        acc=(force * inv_m)[state.body],
        ang_acc=jnp.zeros_like(w_i),
        time=time,
        time_lo=time_lo,
        contacts=contacts,
        diagnostics=diag,
        bodies=bodies,
    )


def _step(state: State, params: Params, system: System, inline: bool) -> State:
    """One step; the gravitational field and point masses are part of it if ``inline``."""
    dt = params.dt
    half = 0.5 * dt
    points = state.points
    if inline and points is not None:
        with jax.named_scope("points"):
            vel_p = points.vel + half * points.acc
            points = dataclasses.replace(points, pos=points.pos + dt * vel_p, vel=vel_p)

    def field_step(moved):
        """The moved state with the points advanced, and the field at its positions."""
        if not inline:
            return moved, None
        moved = dataclasses.replace(moved, points=points)
        field = gravity_field(moved, params, system)
        return dataclasses.replace(moved, field_acc=field), field

    if state.bodies is not None:
        new = _step_bodies(state, params, system, field_step)
    else:
        with jax.named_scope("kick_drift"):
            vel_half = state.vel + half * state.acc
            spin_half = state.spin + half * state.ang_acc
            pos = wrap_periodic(*fp.add(state.pos, state.pos_lo, dt * vel_half), system)
            time, time_lo = fp.add(state.time, state.time_lo, dt)
        moved = _neighbors_stage(state, pos, time, params, system)
        moved, field = field_step(moved)
        vel_pred = vel_half + half * state.acc
        spin_pred = spin_half + half * state.ang_acc
        acc, ang_acc, contacts, diag = accelerations(
            moved, params, system, vel_pred, spin_pred, time, field
        )
        with jax.named_scope("kick"):
            vel = vel_half + half * acc
            spin = spin_half + half * ang_acc
        new = dataclasses.replace(
            moved,
            vel=vel,
            spin=spin,
            acc=acc,
            ang_acc=ang_acc,
            time=time,
            time_lo=time_lo,
            contacts=contacts,
            diagnostics=diag,
        )
    if inline and points is not None:
        with jax.named_scope("points"):
            acc_p = _points_acc(new, params)
            pts = dataclasses.replace(points, vel=points.vel + half * acc_p, acc=acc_p)
        new = dataclasses.replace(new, points=pts)
    if system.spin_up:
        with jax.named_scope("spin_up"):
            new = spin_up_kick(new, params.spin_up * dt)
    return new


def step(state: State, params: Params, system: System) -> State:
    """Advance the system by one time step ``params.dt``.

    Kick-drift-kick: ``v_{1/2} = v + dt/2 a``; ``x += dt v_{1/2}``; forces at the
    new positions with predicted velocities ``v_{1/2} + dt/2 a`` (Schwartz et
    al. 2012) and spins; ``v = v_{1/2} + dt/2 a_new``. The neighbour list is
    rebuilt (and the contact history remapped) only when the skin criterion
    requires it. Self-gravity and point masses (``system.gravity``) are part
    of the force; with ``Gravity(every=k > 1)`` advance with
    :func:`impulse_step` (``k`` steps at once) instead.
    """
    system = resolved(system, params)
    state = carried(state, system)
    if system.gravity is not None and system.gravity.every > 1:
        raise InputError(
            f"Gravity(every={system.gravity.every}) kicks with the field every "
            f"{system.gravity.every} steps: advance with jaxdem.impulse_step (that many steps "
            "at once), jaxdem.advance or Simulation.run, not one step at a time."
        )
    return _step(state, params, system, inline_field(system))


def field_kick(state: State, field: Array, h) -> State:
    """Kick velocities (and the bodies' angular momenta) by ``h`` times the field.

    Particles get ``v += h a``; bodies get ``h`` times the segment sums of
    ``m_i a_i`` and of the torques ``(r_i - r_A) x m_i a_i``; point masses get
    ``h`` times their stored acceleration.
    """
    b = state.bodies
    if b is None:
        state = dataclasses.replace(state, vel=state.vel + h * field)
    else:
        arm = member_arms(b.offsets, state.body, b.quat)
        f, t = body_sums(
            state.mass[:, None] * field, jnp.zeros_like(field), arm, state.body, b.count
        )
        vel = b.vel + h * f / b.mass[:, None]
        w_body = spin_from_momentum(b, b.quat, momentum_of(b, b.quat, b.w_body) + h * t)
        bodies = dataclasses.replace(b, vel=vel, w_body=w_body)
        v_i, w_i = member_velocities(state.body, vel, bodies.spin(), arm)
        state = dataclasses.replace(state, vel=v_i, spin=w_i, bodies=bodies)
    if state.points is not None:
        pts = state.points
        state = dataclasses.replace(
            state, points=dataclasses.replace(pts, vel=pts.vel + h * pts.acc)
        )
    return state


def impulse_step(state: State, params: Params, system: System) -> State:
    """``k = system.gravity.every`` steps of impulse multiple time stepping (r-RESPA).

    Half a kick ``k dt / 2`` with the stored field, ``k`` contact steps (the
    contacts, walls and uniform gravity on the step ``dt``), the field at the
    new positions, half a kick. Point masses feel only gravity: they drift
    ``k dt`` at once. With ``every == 1`` this is plain :func:`step`.
    """
    system = resolved(system, params)
    state = carried(state, system)
    g = system.gravity
    if g is None or g.every == 1:
        return _step(state, params, system, inline=g is not None)
    return _impulse(state, params, system, g.every)


def _impulse(state: State, params: Params, system: System, k: int) -> State:
    h = 0.5 * k * params.dt
    state = field_kick(state, state.field_acc, h)

    def body(s, _):
        return _step(s, params, system, inline=False), None

    state = jax.lax.scan(body, state, None, length=k)[0]
    if state.points is not None:
        pts = state.points
        state = dataclasses.replace(
            state, points=dataclasses.replace(pts, pos=pts.pos + k * params.dt * pts.vel)
        )
    field = gravity_field(state, params, system)
    state = dataclasses.replace(state, field_acc=field)
    if state.points is not None:
        state = dataclasses.replace(
            state, points=dataclasses.replace(state.points, acc=_points_acc(state, params))
        )
    return field_kick(state, field, h)


def initial_history(cfg, dtype, *, rolling: bool = True, twisting: bool = True) -> Contacts:
    """Zero history for the pair and wall lists of ``cfg`` (a NeighborConfig).

    The rolling and twisting springs only where asked for (see :func:`carried`).
    """
    springs = dict(rolling=rolling, twisting=twisting)
    return Contacts(
        pairs=ContactHistory.zeros((cfg.pair_capacity,), dtype, **springs),
        walls=ContactHistory.zeros((cfg.wall_capacity,), dtype, **springs),
    )


def carried(state: State, system: System) -> State:
    """``state`` holding every array the step of ``system`` (resolved) carries.

    A state holds only what its system uses: the rolling and twisting springs
    of a contact history where the model does not switch the term off
    (``ContactModel(rolling=False, twisting=False)`` keeps three history arrays
    per list entry instead of seven), and the field acceleration ``field_acc``
    where there is self-gravity or point masses. Less memory, and less for the
    step to read and write (``benchmarks/README.md``, "History for the terms in
    use"). A state made under one system and stepped under another that uses
    more (the system replaced) gets the missing arrays here, at zero: a new
    spring starts as a new contact's does, and a field is evaluated before it
    is used. Nothing is dropped, so a step returns the structure it was given;
    costs nothing when the state holds them all. Called at the entry of every
    program that steps (:func:`step`, :func:`impulse_step`, the driver's scans).
    """
    springs = (bool(system.model.rolling), bool(system.model.twisting))
    c = state.contacts
    fitted = Contacts(pairs=c.pairs.holding(*springs), walls=c.walls.holding(*springs))
    if jax.tree.structure(fitted) != jax.tree.structure(c):
        state = dataclasses.replace(state, contacts=fitted)
    if system.gravity is not None and state.field_acc is None:
        state = dataclasses.replace(state, field_acc=jnp.zeros_like(state.vel))
    return state
