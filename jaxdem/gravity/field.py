"""Newtonian self-gravity: softened accelerations of N particles on each other.

One interface, ``gravity_accelerations(positions, masses, softening, G=...,
method=...)``, with interchangeable backends chosen by name:

- ``"direct"``: exact softened (Plummer) direct summation,

      a_i = G sum_{j != i} m_j (r_j - r_i) / (|r_j - r_i|^2 + eps^2)^(3/2),

  blocked over targets so memory stays O(N x block). Its reverse-mode rule is
  written by hand (:func:`_direct_bwd`) and is blocked the same way, so
  ``jax.grad`` through it also runs in O(N x block) memory instead of storing
  the N x N intermediates. Coordinates are kept as three separate arrays
  (structure of arrays): on XLA's CPU backend that vectorises about 3x better
  than an ``(N, 3)`` layout.

Every backend works under ``jit``, ``vmap`` and ``grad`` (docs/model.md).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._constants import G_SI
from .._errors import InputError

__all__ = [
    "gravity_accelerations",
    "gravity_potential_energy",
    "point_mass_field",
    "point_mass_accelerations",
    "Gravity",
    "PointMasses",
    "G_SI",
    "METHODS",
]

METHODS = ("direct", "fast")
STEP_METHODS = ("direct", "fast")  # what the time step evaluates (see Gravity)
DEFAULT_BLOCK = 256
KICKS_PER_TDYN = 200


def gravity_accelerations(
    positions,
    masses,
    softening=0.0,
    *,
    G=G_SI,
    method: str = "direct",
    block: int = DEFAULT_BLOCK,
    **fast_options,
) -> Array:
    """Gravitational accelerations ``(N, 3)`` of ``N`` particles on each other.

    Args:
        positions: ``(N, 3)`` [m].
        masses: ``(N,)`` [kg] (a zero mass feels gravity but exerts none).
        softening: Plummer softening length ``eps`` [m] (scalar; 0 is exact
            Newtonian gravity, particles must then not coincide).
        G: gravitational constant (SI by default; pass 1.0 for N-body units).
        method: ``"direct"`` (see the module docstring) or ``"fast"``: the
            Barnes-Hut tree of :mod:`jaxdem.gravity.tree` (about 5e-4 RMS
            error at its default ``theta=0.5, order=3``; docs/gravity.md).
        block: targets per block of the direct sum (memory ``O(N x block)``).
        fast_options: for ``"fast"``: ``theta``, ``order``, ``leaf_size`` or a
            prebuilt ``plan`` (:func:`jaxdem.gravity.tree.build_plan`; needed
            under ``jit``/``vmap``, where the host-side tree cannot be built).

    Returns:
        ``(N, 3)`` accelerations [m/s^2], in the dtype of ``positions``.
    """
    if method not in METHODS:
        raise InputError(f"unknown gravity method {method!r}; choose one of {', '.join(METHODS)}.")
    pos = jnp.asarray(positions)
    if pos.ndim != 2 or pos.shape[-1] != 3:
        raise InputError(f"positions must have shape (N, 3), got {pos.shape}.")
    m = jnp.asarray(masses, pos.dtype)
    if m.shape != pos.shape[:1]:
        raise InputError(f"masses must have shape ({pos.shape[0]},), got {m.shape}.")
    if method == "fast":
        from .tree import fast_accelerations

        return fast_accelerations(pos, m, softening, G=G, **fast_options)
    if fast_options:
        raise InputError(f"options {sorted(fast_options)} are for method='fast' only.")
    if int(block) < 1:
        raise InputError(f"block must be >= 1, got {block}.")
    eps = jnp.asarray(softening, pos.dtype)
    ax, ay, az = _direct(int(block), pos[:, 0], pos[:, 1], pos[:, 2], m, eps * eps)
    return jnp.asarray(G, pos.dtype) * jnp.stack([ax, ay, az], axis=-1)


# ---------------------------------------------------------------- direct sum


def _blocks(a: Array, block: int, fill=None) -> Array:
    """``(N,)`` -> ``(n_blocks, block)``, padded with ``fill`` (default: the first entry,
    a finite position whose results are sliced off)."""
    n = a.shape[0]
    n_blocks = -(-n // block)
    pad = jnp.broadcast_to(
        a[:1] if fill is None else jnp.asarray(fill, a.dtype), (n_blocks * block - n,)
    )
    return jnp.concatenate([a, pad]).reshape(n_blocks, block)


def _pair_terms(xt, yt, zt, x, y, z, eps2):
    """Separations ``d = r_j - r_i`` (block x N) and ``1/s`` with ``s^2 = |d|^2 + eps^2``."""
    dx = x[None, :] - xt[:, None]
    dy = y[None, :] - yt[:, None]
    dz = z[None, :] - zt[:, None]
    s2 = dx * dx + dy * dy + dz * dz + eps2
    safe = s2 > 0  # only a particle with itself at eps = 0; it exerts nothing
    inv = jnp.where(safe, jax.lax.rsqrt(jnp.where(safe, s2, 1.0)), 0.0)
    return dx, dy, dz, inv


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _direct(block, x, y, z, m, eps2):
    n = x.shape[0]

    def one(targets):
        dx, dy, dz, inv = _pair_terms(*targets, x, y, z, eps2)
        w = m[None, :] * inv * inv * inv
        return jnp.sum(w * dx, 1), jnp.sum(w * dy, 1), jnp.sum(w * dz, 1)

    ax, ay, az = jax.lax.map(one, (_blocks(x, block), _blocks(y, block), _blocks(z, block)))
    return ax.reshape(-1)[:n], ay.reshape(-1)[:n], az.reshape(-1)[:n]


def _direct_fwd(block, x, y, z, m, eps2):
    return _direct(block, x, y, z, m, eps2), (x, y, z, m, eps2)


def _direct_bwd(block, res, g):
    """Blocked vector-Jacobian product of the direct sum.

    With ``K_ij = m_j d_ij / s_ij^3`` and cotangent ``g_i``:
    ``T_ij = m_j (g_i / s^3 - 3 d_ij (d_ij . g_i) / s^5)`` gives
    ``dL/dr_i = -sum_j T_ij`` (rows, per block) and ``dL/dr_j = sum_i T_ij``
    (columns, accumulated over blocks); ``dL/dm_j = sum_i (d_ij . g_i) / s^3``;
    ``dL/d(eps^2) = -3/2 sum_ij m_j (d_ij . g_i) / s^5``.
    """
    x, y, z, m, eps2 = res
    n = x.shape[0]
    gx, gy, gz = g

    def one(carry, blk):
        cx, cy, cz, cm, ce = carry
        xt, yt, zt, bx, by, bz = blk
        dx, dy, dz, inv = _pair_terms(xt, yt, zt, x, y, z, eps2)
        inv3 = inv * inv * inv
        inv5 = inv3 * inv * inv
        bx, by, bz = bx[:, None], by[:, None], bz[:, None]
        dot = dx * bx + dy * by + dz * bz
        mi3, mi5 = m[None, :] * inv3, 3.0 * m[None, :] * dot * inv5
        tx, ty, tz = mi3 * bx - mi5 * dx, mi3 * by - mi5 * dy, mi3 * bz - mi5 * dz
        carry = (
            cx + jnp.sum(tx, 0),
            cy + jnp.sum(ty, 0),
            cz + jnp.sum(tz, 0),
            cm + jnp.sum(dot * inv3, 0),
            ce - 0.5 * jnp.sum(mi5),
        )
        return carry, (-jnp.sum(tx, 1), -jnp.sum(ty, 1), -jnp.sum(tz, 1))

    # Padded targets carry a zero cotangent, so they add nothing to the columns.
    blocks = tuple(_blocks(a, block) for a in (x, y, z)) + tuple(
        _blocks(b, block, 0.0) for b in (gx, gy, gz)
    )
    zero = jnp.zeros_like(x)
    (cx, cy, cz, cm, ce), (rx, ry, rz) = jax.lax.scan(
        one, (zero, zero, zero, zero, jnp.zeros_like(eps2)), blocks
    )
    return (
        cx + rx.reshape(-1)[:n],
        cy + ry.reshape(-1)[:n],
        cz + rz.reshape(-1)[:n],
        cm,
        ce,
    )


_direct.defvjp(_direct_fwd, _direct_bwd)


# ---------------------------------------------------------------- configuration


class Gravity(eqx.Module):
    """How the gravitational field of a simulation is evaluated (static).

    Attributes:
        self_gravity: particles attract each other (else only the point masses
            of ``State.points`` act, if any).
        method: backend of :func:`gravity_accelerations` used in the step:
            ``"direct"`` or ``"fast"`` (the tree; its plan, ``State.gravity_plan``,
            is rebuilt on the host between compiled chunks once a particle has
            moved more than ``margin`` since the last build).
        theta, order: accuracy knobs of ``"fast"`` (docs/gravity.md).
        margin: ``"fast"`` only: how far particles may move before the plan is
            rebuilt [m] (default: the largest particle radius).
        block: targets per block of the direct sum.
        every: the field is evaluated every ``every`` steps. ``1``: it is part
            of the force of every step (plain leapfrog). ``k > 1``: impulse
            multiple time stepping (r-RESPA): half a kick of ``k dt / 2`` with
            the field, ``k`` contact steps, the field at the new positions,
            half a kick (:func:`jaxdem.engine.integrate.impulse_step`).
    """

    self_gravity: bool = eqx.field(default=True, static=True)
    method: str = eqx.field(default="direct", static=True)
    block: int = eqx.field(default=DEFAULT_BLOCK, static=True)
    every: int = eqx.field(default=1, static=True)
    theta: float = eqx.field(default=0.5, static=True)
    order: int = eqx.field(default=3, static=True)
    margin: float | None = eqx.field(default=None, static=True)

    @classmethod
    def auto(
        cls, dt: float, density: float, *, G: float = G_SI, kicks: int = KICKS_PER_TDYN, **kw
    ) -> Gravity:
        """``Gravity`` with ``every`` from the rule: ``kicks`` field kicks per dynamical time.

        The field changes on ``t_dyn = 1 / sqrt(G rho)`` for material density
        ``rho`` (the densest a pile can get; a grazing orbit around a body of
        that density takes ``3.07 t_dyn``), so ``every = max(1, floor(t_dyn /
        (kicks dt)))``. The default of 200 kicks per ``t_dyn`` keeps orbits
        and settled piles unchanged within the tolerances of
        ``tests/test_gravity.py``.
        """
        t_dyn = 1.0 / math.sqrt(G * density)
        return cls(every=max(1, int(t_dyn / (kicks * dt))), **kw)

    def __check_init__(self):
        if self.method not in STEP_METHODS:
            raise InputError(
                f"gravity method {self.method!r} is not available in the time step; choose "
                f"{', '.join(STEP_METHODS)}."
            )
        if not 0 < self.theta < 1:
            raise InputError(f"Gravity(theta=...) must be in (0, 1), got {self.theta}.")
        if int(self.every) < 1:
            raise InputError(f"Gravity(every=...) must be an integer >= 1, got {self.every}.")
        if int(self.block) < 1:
            raise InputError(f"Gravity(block=...) must be >= 1, got {self.block}.")


class PointMasses(eqx.Module):
    """External point masses (a planet, a moon) that attract the particles.

    They move under the particles' attraction and each other's (integrated
    with the particles), unless ``fixed``. Leaves have leading axis ``P``.

    Attributes:
        pos: ``(P, 3)`` positions [m].
        vel: ``(P, 3)`` velocities [m/s].
        mass: ``(P,)`` masses [kg].
        acc: ``(P, 3)`` accelerations at the last evaluation [m/s^2].
    """

    pos: Array
    vel: Array
    mass: Array
    acc: Array

    @classmethod
    def create(cls, positions, masses, velocities=None, dtype=None) -> PointMasses:
        pos = np.atleast_2d(np.asarray(positions, np.float64))
        if pos.ndim != 2 or pos.shape[-1] != 3 or not np.all(np.isfinite(pos)):
            raise InputError(
                f"point-mass positions must be a finite (P, 3) array, got shape {pos.shape}."
            )
        mass = np.broadcast_to(np.asarray(masses, np.float64), pos.shape[:1])
        if not (np.all(np.isfinite(mass)) and np.all(mass > 0)):
            raise InputError(f"point masses must be finite and > 0 [kg], got {masses!r}.")
        vel = np.zeros_like(pos) if velocities is None else np.asarray(velocities, np.float64)
        if vel.shape != pos.shape or not np.all(np.isfinite(vel)):
            raise InputError(
                f"point-mass velocities must be finite with shape {pos.shape}, got {vel.shape}."
            )
        dtype = dtype or jnp.result_type(float)
        pos, vel, mass = (jnp.asarray(a, dtype) for a in (pos, vel, mass))
        return cls(pos=pos, vel=vel, mass=mass, acc=jnp.zeros_like(pos))

    @property
    def count(self) -> int:
        return self.pos.shape[0]


def _pull(targets, sources, source_mass, eps2):
    """``(T, 3)`` sum over sources of ``m_s (r_s - r_t) / (|r_s - r_t|^2 + eps^2)^1.5``."""
    d = sources[None, :, :] - targets[:, None, :]
    s2 = jnp.sum(d * d, axis=-1) + eps2
    safe = s2 > 0
    inv = jnp.where(safe, jax.lax.rsqrt(jnp.where(safe, s2, 1.0)), 0.0)
    return jnp.sum((source_mass[None, :] * inv**3)[..., None] * d, axis=1)


def point_mass_field(pos, points: PointMasses, G, softening) -> Array:
    """Acceleration ``(N, 3)`` of particles at ``pos`` due to the point masses."""
    eps2 = jnp.asarray(softening, pos.dtype) ** 2
    return jnp.asarray(G, pos.dtype) * _pull(pos, points.pos, points.mass, eps2)


def point_mass_accelerations(points: PointMasses, pos, mass, G, softening) -> Array:
    """Acceleration ``(P, 3)`` of the point masses due to the particles and each other."""
    eps2 = jnp.asarray(softening, pos.dtype) ** 2
    g = jnp.asarray(G, pos.dtype)
    return g * (
        _pull(points.pos, pos, mass, eps2) + _pull(points.pos, points.pos, points.mass, 0.0)
    )


def gravity_potential_energy(
    positions, masses, softening=0.0, *, G=G_SI, points: PointMasses | None = None,
    block: int = DEFAULT_BLOCK,
) -> Array:  # fmt: skip
    """Total gravitational potential energy [J] (softened, each pair once).

    ``-G sum_{i<j} m_i m_j / sqrt(|r_ij|^2 + eps^2)``, plus the particles'
    energy in the field of ``points`` and the points' mutual energy.
    """
    pos = jnp.asarray(positions)
    m = jnp.asarray(masses, pos.dtype)
    eps2 = jnp.asarray(softening, pos.dtype) ** 2

    def one(targets):
        xt, yt, zt, mt = targets
        inv = _pair_terms(xt, yt, zt, pos[:, 0], pos[:, 1], pos[:, 2], eps2)[3]
        return jnp.sum(mt[:, None] * m[None, :] * inv)

    blocks = tuple(_blocks(a, block) for a in (pos[:, 0], pos[:, 1], pos[:, 2]))
    per = jax.lax.map(one, (*blocks, _blocks(m, block, 0.0)))
    # Self terms vanish only when eps = 0; remove them when softened.
    inv_eps = jax.lax.rsqrt(jnp.maximum(eps2, jnp.finfo(pos.dtype).tiny))
    self_terms = jnp.where(eps2 > 0, jnp.sum(m * m) * inv_eps, 0.0)
    energy = -0.5 * (jnp.sum(per) - self_terms)
    if points is not None:
        d = points.pos[None, :, :] - pos[:, None, :]
        inv = jax.lax.rsqrt(jnp.sum(d * d, axis=-1) + eps2)
        energy = energy - jnp.sum(m[:, None] * points.mass[None, :] * inv)
        dp = points.pos[None, :, :] - points.pos[:, None, :]
        s2 = jnp.sum(dp * dp, axis=-1)
        off = ~jnp.eye(points.count, dtype=bool)
        inv_p = jnp.where(off, jax.lax.rsqrt(jnp.where(off, s2, 1.0)), 0.0)
        energy = energy - 0.5 * jnp.sum(points.mass[:, None] * points.mass[None, :] * inv_p)
    return jnp.asarray(G, pos.dtype) * energy


def build_gravity_plan(positions, masses, radius, gravity: Gravity):
    """The fast tree's plan for the current positions (host side; ``gravity.method == "fast"``)."""
    from .tree import build_plan

    margin = float(np.max(np.asarray(radius))) if gravity.margin is None else gravity.margin
    return build_plan(
        np.asarray(positions), np.asarray(masses), theta=gravity.theta, order=gravity.order,
        margin=margin,
    )  # fmt: skip
