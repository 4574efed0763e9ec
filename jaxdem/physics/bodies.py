"""Rigid bodies: free spheres and bonded aggregates moved as one (Marohnic et al. 2023, Sect. 2.2).

Every particle carries the id of its body. Body sums are ``segment_sum`` over
body ids (static ``num_segments``), never a search (Marohnic et al. 2023, Eqs. 4-9):

    F_A = sum_i F_i,            N_A = sum_i (r_i - r_A) x F_i + T_i

where ``F_i`` includes gravity on member i and ``T_i`` the contact torques
about its centre (lever arm to the contact point), so contact torques act at
the contact points. Body motion is broadcast back to the members:
``r_i = r_A + R(q) d_i``, ``v_i = v_A + w x (r_i - r_A)``, ``w_i = w``.

Rotation is split kick-rotate-kick: half a torque kick to the angular
momentum, torque-free rotation over the step (Euler's equations and
quaternion kinematics solved by :func:`jaxdem.physics.rigid.rotate_bodies`), half a
kick with the new torque. For a one-sphere body the free rotation leaves the
spin unchanged, so it moves exactly like a free sphere.
"""

from __future__ import annotations

import contextlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError
from . import floatpair as fp
from .rigid import quat_rotate, quat_rotate_inverse

__all__ = [
    "Bodies",
    "bodies_from_members",
    "mass_properties",
    "contact_inertia",
    "member_arms",
    "member_motion",
    "member_velocities",
    "body_sums",
]


class Bodies(eqx.Module):
    """``B`` rigid bodies (leaves with leading axis ``B``, except ``offsets``).

    Attributes:
        com: ``(B, 3)`` centres of mass [m].
        vel: ``(B, 3)`` COM velocities [m/s] (full step).
        quat: ``(B, 4)`` orientations (w, x, y, z), body -> space.
        w_body: ``(B, 3)`` angular velocities in the body (principal) frame [rad/s].
        mass: ``(B,)`` masses [kg].
        inertia: ``(B, 3)`` principal moments [kg m^2].
        force: ``(B, 3)`` net force at the last evaluation [N] (gravity included).
        torque: ``(B, 3)`` net torque about the COM at the last evaluation [N m].
        offsets: ``(N, 3)`` member centres relative to their COM, body frame [m].
        com_lo: ``(B, 3)`` low part of the centres of mass (``com + com_lo``
            is the centre, as ``State.pos_lo`` for particles; ``jaxdem.physics.floatpair``).
    """

    com: Array
    vel: Array
    quat: Array
    w_body: Array
    mass: Array
    inertia: Array
    force: Array
    torque: Array
    offsets: Array
    com_lo: Array = None

    @property
    def count(self) -> int:
        return self.com.shape[0]

    def spin(self) -> Array:
        """``(B, 3)`` space-frame angular velocities."""
        return quat_rotate(self.quat, self.w_body)


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method), one body."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.zeros(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def mass_properties(pos, mass, radius, body):
    """Mass ``(B,)``, centre of mass ``(B, 3)`` and inertia tensor ``(B, 3, 3)`` of
    bodies of solid spheres, in float64 NumPy: ``sum m [(2/5 s^2 + |d|^2) 1 - d d^T]``.
    """
    b = int(body.max()) + 1
    m_b = np.bincount(body, mass, b)
    com = np.stack([np.bincount(body, mass * pos[:, k], b) for k in range(3)], 1) / m_b[:, None]
    d = pos - com[body]
    inertia = np.zeros((b, 3, 3))
    own = 0.4 * mass * radius**2 + np.sum(d * d, axis=1) * mass
    np.add.at(
        inertia,
        body,
        own[:, None, None] * np.eye(3) - mass[:, None, None] * d[:, :, None] * d[:, None, :],
    )
    return m_b, com, inertia


def contact_inertia(pos, mass, radius, body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower bounds, per member sphere, on how heavy its body feels at a contact.

    A force ``F`` along ``e`` at a point ``rho`` from the centre of mass of a
    rigid body (mass ``M``, inertia ``I``) accelerates that point along ``e``
    by ``F / m_eff`` with ``1 / m_eff = 1 / M + (rho x e)^T I^-1 (rho x e)``.
    A normal force passes through the member's centre (``rho = d``, its
    offset), so ``m_normal`` bounds ``m_eff`` over all directions with the
    largest eigenvalue ``L`` of ``[d]x^T I^-1 [d]x``. A tangential force acts
    at the surface, ``rho = d + s n``; the triangle inequality in the
    ``I^-1`` norm bounds its term by ``(sqrt(L) + s / sqrt(I_min))^2``.
    ``moment`` is the smallest principal moment ``I_min``, which a rolling or
    twisting couple turns. A free sphere gives ``(m, m / 3.5, 2/5 m s^2)``.

    Returns:
        ``(m_normal, m_tangential, moment)``, each ``(N,)`` [kg, kg, kg m^2].
    """
    pos, mass, radius = (np.asarray(a, np.float64) for a in (pos, mass, radius))
    body = np.asarray(body)
    m_b, com, inertia = mass_properties(pos, mass, radius, body)
    inv = np.linalg.inv(inertia)[body]
    d = pos - com[body]
    cross = np.zeros((d.shape[0], 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    cross -= np.swapaxes(cross, 1, 2)
    lever = np.linalg.eigvalsh(np.swapaxes(cross, 1, 2) @ inv @ cross)[:, -1]
    moment = np.linalg.eigvalsh(inertia)[:, 0][body]
    surface = (np.sqrt(lever) + radius / np.sqrt(moment)) ** 2
    m_body = m_b[body]
    return 1.0 / (1.0 / m_body + lever), 1.0 / (1.0 / m_body + surface), moment


def bodies_from_members(pos, vel, spin, mass, radius, body, dtype) -> Bodies:
    """Bodies from their member spheres (docs/model.md), in float64 NumPy.

    ``body`` ``(N,)`` must hold ids ``0 .. B-1``. Mass, COM and the inertia
    tensor ``sum m [(2/5 s^2 + |d|^2) 1 - d d^T]`` come from the members; the
    orientation is the principal frame (moments ascending, right-handed); the
    COM velocity and spin are those of the members' momentum and angular
    momentum (exact when the members already move rigidly).
    """
    pos, vel, spin = (np.asarray(a, np.float64) for a in (pos, vel, spin))
    mass, radius = np.asarray(mass, np.float64), np.asarray(radius, np.float64)
    body = np.asarray(body)
    b = int(body.max()) + 1
    if set(np.unique(body)) != set(range(b)):
        raise InputError("body_ids must be the integers 0 .. B-1, each used at least once.")
    m_b, com, inertia = mass_properties(pos, mass, radius, body)
    v_b = np.stack([np.bincount(body, mass * vel[:, k], b) for k in range(3)], 1) / m_b[:, None]
    d = pos - com[body]
    ang = np.zeros((b, 3))
    np.add.at(
        ang,
        body,
        mass[:, None] * np.cross(d, vel - v_b[body]) + (0.4 * mass * radius**2)[:, None] * spin,
    )
    moments, vecs = np.linalg.eigh(inertia)  # ascending moments, columns = axes
    vecs[np.linalg.det(vecs) < 0, :, 2] *= -1.0
    quat = np.stack([_quat_from_matrix(r) for r in vecs])
    w_space = np.linalg.solve(inertia, ang[:, :, None])[:, :, 0]
    w_body = np.einsum("bji,bj->bi", vecs, w_space)
    offsets = np.einsum("nji,nj->ni", vecs[body], d)
    as_ = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    zero = as_(np.zeros((b, 3)))
    com_hi = com.astype(dtype)
    return Bodies(
        com=as_(com_hi),
        com_lo=as_(com - com_hi.astype(np.float64)),
        vel=as_(v_b),
        quat=as_(quat),
        w_body=as_(w_body),
        mass=as_(m_b),
        inertia=as_(moments),
        force=zero,
        torque=zero,
        offsets=as_(offsets),
    )


def member_arms(offsets: Array, body: Array, quat: Array) -> Array:
    """Lever arms ``r_i - r_A`` ``(N, 3)``: the body-frame ``offsets`` turned by
    the orientation ``quat (B, 4)`` of each member's body."""
    return quat_rotate(quat[body], offsets)


def member_motion(offsets: Array, body: Array, com, com_lo, vel, quat, spin_space):
    """Member positions, velocities, spins and lever arms ``(N, 3)`` of rigid bodies
    (``offsets (N, 3)`` in the body frame, ``body (N,)`` their ids, the rest ``(B, ...)``).

    Positions are a float pair ``(pos, pos_lo)`` from the centres of mass
    ``com + com_lo``.
    """
    arm = member_arms(offsets, body, quat)
    hi, err = fp.two_sum(com[body], arm)
    pos = fp.fast_two_sum(hi, err + com_lo[body])
    return (pos, *member_velocities(body, vel, spin_space, arm), arm)


def member_velocities(body: Array, vel, spin_space, arm):
    """Member velocities and spins ``(N, 3)`` of bodies moving with ``vel`` and
    ``spin_space`` ``(B, 3)``, from lever arms ``arm`` the orientation already gave
    (:func:`member_motion`'s velocity part, without rotating the offsets again)."""
    w = spin_space[body]
    return vel[body] + jnp.cross(w, arm), w


# Benchmark hook, not a model option: inside ``naive_member_search()`` the body
# sums find each body's members by a scan over all particles, O(N x B) per step
# like pkdgrav's original routines (Marohnic et al. 2023, Sect. 3.1), so that
# benchmarks/box_fill.py --reduction naive can time the difference. Read at trace
# time; JAX's caches are cleared on entry and exit, so no program compiled under
# one setting is reused under the other.
_NAIVE_MEMBER_SEARCH = False


@contextlib.contextmanager
def naive_member_search():
    """Trace the body sums as the O(N x B) member search (benchmarks only)."""
    global _NAIVE_MEMBER_SEARCH
    jax.clear_caches()
    _NAIVE_MEMBER_SEARCH = True
    try:
        yield
    finally:
        _NAIVE_MEMBER_SEARCH = False
        jax.clear_caches()


def body_sums(force: Array, torque: Array, arm: Array, body: Array, n_bodies: int):
    """Net force and torque about the COM of every body (Marohnic et al. 2023, Eqs. 4-9).

    Segment sums over body ids (``naive_member_search`` swaps in the scan the
    efficiency benchmark compares against).
    """
    per_particle = jnp.concatenate([force, jnp.cross(arm, force) + torque], axis=1)
    if _NAIVE_MEMBER_SEARCH:

        def one(b):
            return jnp.sum(jnp.where((body == b)[:, None], per_particle, 0.0), axis=0)

        sums = jax.lax.map(one, jnp.arange(n_bodies, dtype=body.dtype))
    else:
        sums = jax.ops.segment_sum(per_particle, body, num_segments=n_bodies)
    return sums[:, :3], sums[:, 3:]


def spin_from_momentum(bodies: Bodies, quat, ang_mom_space):
    """Body-frame spin ``I^-1 R^T L`` for a space-frame angular momentum."""
    return quat_rotate_inverse(quat, ang_mom_space) / bodies.inertia


def momentum_of(bodies: Bodies, quat, w_body):
    """Space-frame angular momentum ``R I W`` about each COM."""
    return quat_rotate(quat, bodies.inertia * w_body)
