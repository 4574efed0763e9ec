"""Spin-up of a pile by a constant angular-momentum increment (Marohnic et al. 2023, Sect. 4.1).

YORP spin-up is modelled as in the paper: at each application the whole pile
receives the rigid-rotation increment that adds exactly ``dL`` along a fixed
axis ``e`` about its centre of mass. With the pile's current inertia tensor
``I`` (member spheres as solid spheres, about the centre of mass) the angular
velocity increment is ``dw = I^-1 (dL e)``; every sphere gets
``dv = dw x (x - x_com)`` and its spin ``dw``, every rigid body
``dv = dw x (X_b - x_com)`` and ``dw``. Then ``dL_total = I dw = dL e``
exactly and the linear momentum is unchanged (``sum m (x - x_com) = 0``).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import Array

from ..physics.bodies import member_arms, member_velocities
from ..physics.rigid import quat_rotate_inverse
from .state import State

__all__ = ["pile_frame", "spin_up_kick"]


def pile_frame(state: State) -> tuple[Array, Array, Array]:
    """Centre of mass ``(3,)``, its velocity ``(3,)`` and the inertia tensor
    ``(3, 3)`` about it of all spheres of ``state`` (positions as float pairs)."""
    m = state.mass
    total = jnp.sum(m)
    com_hi = jnp.sum(m[:, None] * state.pos, axis=0) / total
    d = (state.pos - com_hi) + state.pos_lo
    shift = jnp.sum(m[:, None] * d, axis=0) / total
    d = d - shift
    own = jnp.sum(state.inertia + m * jnp.sum(d * d, axis=1))
    inertia = own * jnp.eye(3, dtype=d.dtype) - jnp.einsum("i,ij,ik->jk", m, d, d)
    v_com = jnp.sum(m[:, None] * state.vel, axis=0) / total
    return com_hi + shift, v_com, inertia


def spin_up_kick(state: State, dL) -> State:
    """Add angular momentum ``dL`` ``(3,)`` [kg m^2/s] about the centre of mass, as a
    rigid-rotation increment of the whole pile."""
    com, _, inertia = pile_frame(state)
    dw = jnp.linalg.solve(inertia, jnp.asarray(dL, state.pos.dtype))
    b = state.bodies
    if b is None:
        d = (state.pos - com) + state.pos_lo
        return dataclasses.replace(state, vel=state.vel + jnp.cross(dw, d), spin=state.spin + dw)
    d_b = (b.com - com) + b.com_lo
    vel = b.vel + jnp.cross(dw, d_b)
    w_body = b.w_body + quat_rotate_inverse(b.quat, jnp.broadcast_to(dw, b.w_body.shape))
    bodies = dataclasses.replace(b, vel=vel, w_body=w_body)
    arm = member_arms(b.offsets, state.body, b.quat)
    v_i, w_i = member_velocities(state.body, vel, bodies.spin(), arm)
    return dataclasses.replace(state, vel=v_i, spin=w_i, bodies=bodies)
