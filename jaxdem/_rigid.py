"""Rigid-body rotation over one step: Euler's equations and quaternion kinematics.

For every body at once (one batched ODE solve, not a vmap of per-body solves):

    I dW/dt = N_body - W x (I W),        dq/dt = 1/2 q (0, W)

in the principal frame (``I`` diagonal), with ``q`` the unit quaternion
(w, x, y, z) taking body to space. The space-frame torque is held constant
over the step (physics.md Sect. 5); its body-frame components follow the
body as it turns. Solved with diffrax: an adaptive fifth-order Runge-Kutta
(Tsit5 or Dopri5) with a PID step-size controller, or one classical RK4 step
for a cheaper fixed-step option. ``q`` is renormalised after every step.
"""

from __future__ import annotations

from typing import Literal

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["RotationSolver", "quat_mul", "quat_rotate", "quat_rotate_inverse", "rotate_bodies"]


class RotationSolver(eqx.Module):
    """How the rotation of bodies is integrated over a step (static).

    Attributes:
        method: ``"tsit5"`` (default) or ``"dopri5"`` (adaptive, PID
            controller), or ``"rk4"`` (one fixed step per time step).
        rtol, atol: tolerances of the adaptive methods (``atol`` in rad/s
            for the spin and dimensionless for the quaternion); floored at
            50 machine epsilons of the state's dtype (6e-6 in float32).
        max_steps: most internal steps per time step.
    """

    method: Literal["tsit5", "dopri5", "rk4"] = eqx.field(default="tsit5", static=True)
    rtol: float = eqx.field(default=1e-10, static=True)
    atol: float = eqx.field(default=1e-12, static=True)
    max_steps: int = eqx.field(default=64, static=True)

    def __check_init__(self):
        if self.method not in ("tsit5", "dopri5", "rk4"):
            raise ValueError(
                f"unknown rotation method {self.method!r}; choose 'tsit5', 'dopri5' or 'rk4'."
            )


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


def rotate_bodies(
    q: Array, w_body: Array, torque_space: Array, inertia: Array, dt, solver: RotationSolver
) -> tuple[Array, Array]:
    """Advance orientations ``q (B, 4)`` and body-frame spins ``w_body (B, 3)`` by ``dt``.

    ``inertia (B, 3)`` are the principal moments [kg m^2]; ``torque_space
    (B, 3)`` [N m] is held constant in the space frame over the step.
    Returns the new ``(q, w_body)``, ``q`` renormalised.
    """
    term = diffrax.ODETerm(_rhs)
    args = (torque_space, inertia)
    if solver.method == "rk4":
        method, controller, max_steps = _RK4, diffrax.ConstantStepSize(), 1
    else:
        method = diffrax.Tsit5() if solver.method == "tsit5" else diffrax.Dopri5()
        # Tolerances below the dtype's resolution cannot be met: floor them.
        floor = 50.0 * float(jnp.finfo(jnp.result_type(w_body)).eps)
        controller = diffrax.PIDController(
            rtol=max(solver.rtol, floor), atol=max(solver.atol, floor)
        )
        max_steps = solver.max_steps
    sol = diffrax.diffeqsolve(
        term,
        method,
        t0=0.0,
        t1=dt,
        dt0=dt,
        y0=(q, w_body),
        args=args,
        stepsize_controller=controller,
        max_steps=max_steps,
        saveat=diffrax.SaveAt(t1=True),
    )
    q_new, w_new = (leaf[-1] for leaf in sol.ys)
    q_new = q_new / jnp.linalg.norm(q_new, axis=-1, keepdims=True)
    return q_new, w_new


# Classical fourth-order Runge-Kutta as a diffrax Butcher tableau (the fixed-step option).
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


_RK4 = _ClassicalRK4()
