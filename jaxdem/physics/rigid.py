"""Rigid-body rotation over one step: Euler's equations and quaternion kinematics.

For every body at once (one batched solve, not a vmap of per-body solves):

    I dW/dt = N_body - W x (I W),        dq/dt = 1/2 q (0, W)

in the principal frame (``I`` diagonal), with ``q`` the unit quaternion
(w, x, y, z) taking body to space. The time step applies torques as kicks
(``jaxdem.physics.bodies``), so the rotation over a step is torque-free.

Solvers, all through diffrax (:class:`RotationSolver`):

- ``"splitting"`` (default): one step of :class:`FreeRotationSplitting`, a
  diffrax solver for the free rigid body: the symmetric splitting of the
  kinetic energy into rotations about the principal axes (Dullweber, Reich &
  Leimkuhler 1997, J. Chem. Phys. 107:5840, Sect. III; the "NO_SQUISH"
  sequence of Miller et al. 2002, J. Chem. Phys. 116:8649). Each sub-step is
  an exact rotation, so the space-frame angular momentum is conserved to
  round-off, the method is symplectic and time-reversible (second order, no
  energy drift), and it has no loop: forward- and reverse-mode derivatives
  both pass through it.
- ``"rk4"``: one classical Runge-Kutta step (diffrax ``AbstractERK`` with a
  bounded stage scan, so both derivative modes work); fourth order, not
  symplectic.
- ``"tsit5"``, ``"dopri5"``: adaptive fifth-order Runge-Kutta with a PID
  controller under ``diffrax.diffeqsolve``; accurate to the tolerances, but
  its while-loop and adjoint support reverse mode only (``jax.jvp`` raises).

``q`` is renormalised after every step.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError
from . import fusion as _fusion

__all__ = [
    "RotationSolver",
    "FreeRotationSplitting",
    "quat_mul",
    "quat_rotate",
    "quat_rotate_inverse",
    "rotate_bodies",
]

METHODS = ("splitting", "rk4", "tsit5", "dopri5")


class RotationSolver(eqx.Module):
    """How the rotation of bodies is integrated over a step (static).

    Attributes:
        method: ``"splitting"`` (default; fixed step, symplectic, conserves
            angular momentum exactly), ``"rk4"`` (one fixed fourth-order
            step), or ``"tsit5"`` / ``"dopri5"`` (adaptive, PID controller;
            reverse-mode derivatives only).
        rtol, atol: tolerances of the adaptive methods (``atol`` in rad/s
            for the spin and dimensionless for the quaternion); floored at
            50 machine epsilons of the state's dtype (6e-6 in float32).
        max_steps: most internal steps per time step (adaptive methods).
    """

    method: Literal["splitting", "rk4", "tsit5", "dopri5"] = eqx.field(
        default="splitting", static=True
    )
    rtol: float = eqx.field(default=1e-10, static=True)
    atol: float = eqx.field(default=1e-12, static=True)
    max_steps: int = eqx.field(default=64, static=True)

    def __check_init__(self):
        if self.method not in METHODS:
            raise InputError(
                f"unknown rotation method {self.method!r}; choose one of "
                f"{', '.join(map(repr, METHODS))}."
            )

    @property
    def adaptive(self) -> bool:
        return self.method in ("tsit5", "dopri5")


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product of quaternions ``(..., 4)`` in (w, x, y, z) order."""
    aw, ax, ay, az = (a[..., k] for k in range(4))
    bw, bx, by, bz = (b[..., k] for k in range(4))
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate body-frame vectors ``v (..., 3)`` to the space frame by unit ``q (..., 4)``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_rotate_inverse(q: Array, v: Array) -> Array:
    """Space-frame vectors to the body frame (rotation by the conjugate of ``q``)."""
    return quat_rotate(q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype), v)


def _rhs(t, y, args):
    q, w = y
    torque_space, inertia = args
    torque = quat_rotate_inverse(q, torque_space)
    dw = (torque - jnp.cross(w, inertia * w)) / inertia
    dq = 0.5 * quat_mul(q, jnp.concatenate([jnp.zeros_like(w[..., :1]), w], axis=-1))
    return dq, dw


def _half_turn(ang: Array, inertia: Array, axis: int, h):
    """``cos`` and ``sin`` of half the angle ``theta = h L_k / I_k`` of a turn about axis ``k``."""
    half = 0.5 * h * ang[..., axis] / inertia[..., axis]
    return jnp.cos(half), jnp.sin(half)


def _axis_rotation(q: Array, ang: Array, ch: Array, sh: Array, axis: int):
    """Exact flow of ``H_k = L_k^2 / (2 I_k)``: a turn about principal axis ``k``.

    The body turns by ``theta`` (``ch, sh = cos, sin of theta / 2``, from
    :func:`_half_turn`) about its axis ``k`` (``q <- q (cos theta/2, sin
    theta/2 e_k)``) and the body-frame angular momentum turns by ``-theta``
    about the same axis, so the space-frame angular momentum is unchanged.
    """
    c, s = 1.0 - 2.0 * sh * sh, 2.0 * sh * ch
    i, j = (axis + 1) % 3, (axis + 2) % 3
    comps = [None, None, None]
    comps[axis] = ang[..., axis]
    comps[i] = c * ang[..., i] + s * ang[..., j]
    comps[j] = c * ang[..., j] - s * ang[..., i]
    turn = [ch, jnp.zeros_like(ch), jnp.zeros_like(ch), jnp.zeros_like(ch)]
    turn[1 + axis] = sh
    return quat_mul(q, jnp.stack(turn, axis=-1)), jnp.stack(comps, axis=-1)


# Symmetric sequence 1-2-3-2-1 (half, half, full, half, half steps).
_SEQUENCE = ((0, 0.5), (1, 0.5), (2, 1.0), (1, 0.5), (0, 0.5))


class FreeRotationSplitting(diffrax.AbstractSolver):
    """Symplectic splitting for the torque-free rigid body, as a diffrax solver.

    ``y = (q (B, 4), W (B, 3))`` with ``args = (torque, inertia (B, 3))``;
    the torque must be zero (the DEM step applies torques as kicks). The
    kinetic energy ``sum_k L_k^2 / (2 I_k)`` is split into its three
    principal-axis terms, each flowed exactly (:func:`_axis_rotation`) in the
    symmetric sequence 1-2-3-2-1 (Dullweber, Reich & Leimkuhler 1997).
    Second order; angular momentum conserved to round-off; no loops, so
    ``jax.jvp`` and ``jax.grad`` both pass through a step.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 2

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        q, w = y0
        inertia = args[1]
        h = t1 - t0
        ang = inertia * w
        # One fusion boundary per sub-step (``physics/fusion.py``), holding its
        # results and the next sub-step's cosine and sine. Without them XLA:CPU
        # duplicates each sub-step into every consumer, so the last quaternion
        # recomputes the whole sequence per component: 1.44 ms a step for 1600
        # bodies against 0.09 ms (benchmarks/README.md, "Rotation staged").
        trig = _fusion.stage(_half_turn(ang, inertia, _SEQUENCE[0][0], _SEQUENCE[0][1] * h))
        for k, (axis, _) in enumerate(_SEQUENCE):
            q, ang = _axis_rotation(q, ang, *trig, axis)
            if k + 1 < len(_SEQUENCE):
                after, fraction = _SEQUENCE[k + 1]
                trig = _half_turn(ang, inertia, after, fraction * h)
                q, ang, trig = _fusion.stage((q, ang, trig))
        y1 = (q, ang / inertia)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


# Classical fourth-order Runge-Kutta as a diffrax Butcher tableau.
_RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class _ClassicalRK4(diffrax.AbstractERK):
    tableau = _RK4_TABLEAU
    interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


# A bounded scan over the stages (diffrax's default is a checkpointed while-loop,
# whose custom VJP refuses forward mode).
_FIXED = {"splitting": FreeRotationSplitting(), "rk4": _ClassicalRK4(scan_kind="bounded")}
_TERM = diffrax.ODETerm(_rhs)


def rotate_bodies(
    q: Array,
    w_body: Array,
    torque_space: Array | None,
    inertia: Array,
    dt,
    solver: RotationSolver,
) -> tuple[Array, Array]:
    """Advance orientations ``q (B, 4)`` and body-frame spins ``w_body (B, 3)`` by ``dt``.

    ``inertia (B, 3)`` are the principal moments [kg m^2]; ``torque_space
    (B, 3)`` [N m] is held constant in the space frame over the step, or
    ``None`` for torque-free rotation (the only case ``"splitting"`` solves).
    Returns the new ``(q, w_body)``, ``q`` renormalised.
    """
    if torque_space is None:
        torque_space = jnp.zeros_like(w_body)
    elif solver.method == "splitting":
        raise InputError(
            "RotationSolver('splitting') integrates torque-free rotation: pass "
            "torque_space=None and apply torques as kicks, or use method='rk4'."
        )
    y0, args = (q, w_body), (torque_space, inertia)
    if solver.adaptive:
        method = diffrax.Tsit5() if solver.method == "tsit5" else diffrax.Dopri5()
        # Tolerances below the dtype's resolution cannot be met: floor them.
        floor = 50.0 * float(jnp.finfo(jnp.result_type(w_body)).eps)
        controller = diffrax.PIDController(
            rtol=max(solver.rtol, floor), atol=max(solver.atol, floor)
        )
        sol = diffrax.diffeqsolve(
            _TERM, method, t0=0.0, t1=dt, dt0=dt, y0=y0, args=args,
            stepsize_controller=controller, max_steps=solver.max_steps,
            saveat=diffrax.SaveAt(t1=True),
        )  # fmt: skip
        q_new, w_new = (leaf[-1] for leaf in sol.ys)
    else:
        method = _FIXED[solver.method]
        state = method.init(_TERM, 0.0, dt, y0, args)
        (q_new, w_new), *_ = method.step(_TERM, 0.0, dt, y0, args, state, False)
    q_new = q_new / jnp.linalg.norm(q_new, axis=-1, keepdims=True)
    return q_new, w_new
