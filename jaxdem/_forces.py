"""Contact forces and torques on every particle, from its neighbour slots and the walls.

Each pair is evaluated once per side, *in a canonical orientation* (from the
lower index to the higher), so both sides compute bit-identical numbers: the
force on ``j`` is exactly minus the force on ``i``, the history stored in the
two slots stays identical, and no scatter-add is needed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from . import _vec as V
from ._contact import ContactGeometry, ContactHistory, ContactModel, contact_law
from ._material import Material
from ._neighbors import NeighborConfig, displacement
from ._walls import Walls

__all__ = ["pair_forces", "wall_forces"]


def pair_forces(
    model: ContactModel,
    cfg: NeighborConfig,
    mat: Material,
    dt,
    pos_t: Array,
    vel_t: Array,
    spin_t: Array,
    radius: Array,
    cmass: Array,
    idx: Array,
    hist: ContactHistory,
):
    """Per-particle contact force and torque from the slots ``idx`` ``(K, N)``.

    Vectors are component-first: ``pos_t`` etc. have shape ``(3, N)``.
    Returns ``force (3, N)``, ``torque (3, N)``, the new slot history,
    the number of touching slots and the largest overlap / smaller radius.
    """
    n = radius.shape[0]
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    own = jnp.arange(n, dtype=idx.dtype)[None, :]
    p_is_lo = own < idx  # canonical orientation: lo -> hi

    def lo_hi(field_t, field_j):
        mine = jnp.broadcast_to(field_t[..., None, :], field_j.shape)
        return jnp.where(p_is_lo, mine, field_j), jnp.where(p_is_lo, field_j, mine)

    r_lo, r_hi = lo_hi(pos_t, pos_t[:, j])
    v_lo, v_hi = lo_hi(vel_t, vel_t[:, j])
    w_lo, w_hi = lo_hi(spin_t, spin_t[:, j])
    s_lo, s_hi = lo_hi(radius, radius[j])
    m_lo, m_hi = lo_hi(cmass, cmass[j])

    rho = displacement(r_hi, r_lo, cfg)
    d = V.safe_norm(rho)
    n_hat = rho * V.safe_div(1.0, d)
    overlap = jnp.where(valid, s_lo + s_hi - d, 0.0)
    l_lo = V.safe_div(s_lo**2 - s_hi**2 + d**2, 2.0 * d)
    l_hi = d - l_lo
    u = v_hi - v_lo + l_hi * V.cross(n_hat, w_hi) + l_lo * V.cross(n_hat, w_lo)
    geom = ContactGeometry(
        n_hat=n_hat,
        overlap=overlap,
        u=u,
        w_rel=w_hi - w_lo,
        w_mean=0.5 * (w_lo + w_hi),
        arm_coef=V.safe_div(l_lo - l_hi, 2.0 * l_lo * l_hi),
        r_eff=s_lo * s_hi / (s_lo + s_hi),
        mass=m_lo * m_hi / (m_lo + m_hi),
    )
    force, f_t, moment, hist = contact_law(model, mat, dt, geom, hist)

    sign = jnp.where(p_is_lo, 1.0, -1.0).astype(force.dtype)
    arm = jnp.where(p_is_lo, l_lo, l_hi)
    torque = arm * V.cross(n_hat, f_t) + sign * moment
    touching = overlap > 0
    ratio = jnp.max(jnp.where(touching, overlap / jnp.minimum(s_lo, s_hi), 0.0), initial=0.0)
    return (
        jnp.sum(sign * force, axis=1),
        jnp.sum(torque, axis=1),
        hist,
        jnp.sum(touching) // 2,
        ratio,
    )


def wall_forces(
    model: ContactModel,
    walls: Walls,
    time,
    dt,
    pos_t: Array,
    vel_t: Array,
    spin_t: Array,
    radius: Array,
    cmass: Array,
    hist: ContactHistory,
):
    """Force and torque ``(3, N)`` on every particle from the ``W`` walls.

    The wall is a neighbour of infinite mass and radius; the contact point is
    on the wall surface, so the lever arm is the centre's distance to it.
    """
    if walls.count == 0:
        zeros = jnp.zeros_like(pos_t)
        return zeros, zeros, hist, jnp.asarray(0), jnp.asarray(0.0, pos_t.dtype)
    wall_pos = walls.position(time).T[:, :, None]  # (3, W, 1)
    wall_vel = walls.velocity(time).T[:, :, None]
    normal = walls.normal.T[:, :, None]
    dist = V.dot(pos_t[:, None, :] - wall_pos, normal)  # (W, N), centre to plane
    overlap = jnp.where(dist > -radius, radius - dist, 0.0)
    n_hat = jnp.broadcast_to(-normal, (3,) + dist.shape)  # from particle to wall
    l_p = dist
    w_p = spin_t[:, None, :]
    u = wall_vel - vel_t[:, None, :] + l_p * V.cross(n_hat, w_p)
    geom = ContactGeometry(
        n_hat=n_hat,
        overlap=overlap,
        u=u,
        w_rel=jnp.broadcast_to(-w_p, n_hat.shape),
        w_mean=jnp.broadcast_to(0.5 * w_p, n_hat.shape),
        arm_coef=V.safe_div(-1.0, 2.0 * l_p),
        r_eff=jnp.broadcast_to(radius, dist.shape),
        mass=jnp.broadcast_to(cmass, dist.shape),
    )
    mat = jax.tree.map(lambda x: x[:, None], walls.material)
    force, f_t, moment, hist = contact_law(model, mat, dt, geom, hist)
    torque = l_p * V.cross(n_hat, f_t) + moment
    touching = overlap > 0
    ratio = jnp.max(jnp.where(touching, overlap / radius, 0.0), initial=0.0)
    return jnp.sum(force, axis=1), jnp.sum(torque, axis=1), hist, jnp.sum(touching), ratio
