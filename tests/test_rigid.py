"""Rigid-body rotation (Euler's equations + quaternions, diffrax): conservation laws,
convergence orders of the fixed-step solvers, derivatives in both modes.

Float64 (conservation checks); the batched solve advances several bodies at once.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.engine import body_kernel
from jaxdem.physics.rigid import RotationSolver, quat_mul, quat_rotate, rotate_bodies

INERTIA = (1.0, 2.0, 3.0)  # asymmetric, principal moments [kg m^2]
W0 = ((0.3, 1.0, 0.2), (1.0, 0.05, 0.05), (0.02, 0.03, 1.0))  # three bodies [rad/s]


@functools.partial(jax.jit, static_argnames=("n", "solver", "kernel"))
def _spin(q, w, inertia, torque, dt, n, solver, kernel=False):
    rotate = body_kernel.rotate_bodies if kernel else rotate_bodies

    def body(carry, _):
        q, w = rotate(*carry, torque, inertia, dt, solver)
        return (q, w), (q, w)

    return jax.lax.scan(body, (q, w), None, length=n)[1]


def _bodies(w0=W0):
    w0 = jnp.asarray(w0)
    b = w0.shape[0]
    inertia = jnp.broadcast_to(jnp.asarray(INERTIA), (b, 3))
    return jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (b, 1)), w0, inertia


def _invariants(q, w, inertia):
    L = quat_rotate(q, inertia * w)  # space-frame angular momentum
    ke = 0.5 * jnp.sum(inertia * w**2, axis=-1)
    return np.asarray(L), np.asarray(ke)


def _errors(method, dt, n, kernel=False):
    q0, w0, inertia = _bodies()
    torque = None if method == "splitting" else jnp.zeros_like(w0)
    qs, ws = _spin(q0, w0, inertia, torque, dt, n, RotationSolver(method=method), kernel)
    L0, ke0 = _invariants(q0, w0, inertia)
    L, ke = _invariants(qs, ws, inertia)
    err_L = np.max(np.linalg.norm(L - L0, axis=-1) / np.linalg.norm(L0, axis=-1))
    err_ke = np.max(np.abs(ke - ke0) / ke0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(qs), axis=-1), 1.0, atol=1e-12)
    return err_L, err_ke


@pytest.mark.parametrize("method", ["tsit5", "dopri5"])
def test_adaptive_solvers_conserve_L_and_energy(x64, method):
    err_L, err_ke = _errors(method, 0.01, 10_000)
    assert err_L < 1e-8 and err_ke < 1e-8, (err_L, err_ke)


@pytest.mark.parametrize("kernel", [False, True], ids=["diffrax", "kernel"])
def test_splitting_conserves_L_to_round_off_and_bounds_the_energy_error(x64, kernel):
    """L is an invariant of every sub-rotation: observed 2.4e-14 after 10^4 steps
    of h w = 0.01 (7.3e-14 after 4 x 10^4: round-off only). The energy error of
    a symplectic method oscillates without drift: observed 7.2e-7 over 10^4 steps
    and the same 7.2e-7 over 4 x 10^4 (RK4 at the same step: 5e-12 and 7e-12,
    growing; its L error 1e-10 and 3.4e-10). The same for the CPU kernel of the
    solver (``engine/body_kernel.py``; the diffrax solver where it was not built)."""
    err_L, err_ke = _errors("splitting", 0.01, 10_000, kernel)
    assert err_L < 1e-12, err_L
    assert err_ke < 2e-6, err_ke
    err_L_long, err_ke_long = _errors("splitting", 0.01, 40_000, kernel)
    assert err_L_long < 1e-12, err_L_long
    assert err_ke_long < 1.01 * err_ke, (err_ke, err_ke_long)


def test_fixed_step_rk4_is_accurate_for_small_steps(x64):
    err_L, err_ke = _errors("rk4", 0.01, 1000)  # observed 1.0e-10 and 4.9e-12
    assert err_L < 1e-9 and err_ke < 1e-10, (err_L, err_ke)


@pytest.mark.parametrize("method,order", [("splitting", 2), ("rk4", 4)])
def test_fixed_step_solvers_converge_at_their_order(x64, method, order):
    """Error at t = 2 s against a tight adaptive solution, for h = 0.1, 0.05, 0.025:
    the fitted slope of log(error) on log(h) is the method's order (observed 2.000
    and 3.99)."""
    q0, w0, inertia = _bodies()
    ref = RotationSolver(method="dopri5", rtol=1e-13, atol=1e-13, max_steps=4096)
    q_ref, w_ref = _spin(q0, w0, inertia, jnp.zeros_like(w0), 2.0, 1, ref)
    torque = None if method == "splitting" else jnp.zeros_like(w0)
    hs = np.array([0.1, 0.05, 0.025])
    errs = []
    for h in hs:
        qs, ws = _spin(q0, w0, inertia, torque, h, int(round(2.0 / h)), RotationSolver(method))
        errs.append(float(jnp.max(jnp.abs(ws[-1] - w_ref[-1]))))
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.15, (slope, errs)


def test_intermediate_axis_tumbles_and_the_others_are_stable(x64):
    q0, _, inertia = _bodies()
    w0 = jnp.array([[0.01, 1.0, 0.01], [1.0, 0.01, 0.01], [0.01, 0.01, 1.0]])
    _, ws = _spin(q0, w0, inertia, None, 0.01, 10_000, RotationSolver())
    ws = np.asarray(ws)
    assert ws[:, 0, 1].min() < -0.9  # spin about the intermediate axis flips
    assert ws[:, 1, 0].min() > 0.99 and ws[:, 2, 2].min() > 0.99  # minor / major: stable


def test_constant_torque_on_a_sphere_spins_it_up_linearly(x64):
    inertia = jnp.full((1, 3), 0.4)
    torque = jnp.array([[0.0, 0.0, 0.2]])
    q0 = jnp.array([[1.0, 0.0, 0.0, 0.0]])
    for method in ("tsit5", "rk4"):
        _, ws = _spin(
            q0, jnp.zeros((1, 3)), inertia, torque, 0.01, 100, RotationSolver(method=method)
        )
        np.testing.assert_allclose(np.asarray(ws)[-1, 0], [0.0, 0.0, 0.2 / 0.4 * 1.0], atol=1e-12)
    with pytest.raises(ValueError, match="torque-free"):
        rotate_bodies(q0, jnp.zeros((1, 3)), torque, inertia, 0.01, RotationSolver())


@pytest.mark.parametrize("method", ["splitting", "rk4"])
def test_fixed_step_solvers_have_forward_and_reverse_derivatives(x64, method):
    """jvp, jacrev and central differences of 10 steps agree (1e-8)."""
    q0, w0, inertia = _bodies()
    torque = None if method == "splitting" else jnp.zeros_like(w0)
    solver = RotationSolver(method=method)

    def final(w):
        qs, ws = _spin(q0, w, inertia, torque, 0.05, 10, solver)
        return jnp.concatenate([qs[-1].ravel(), ws[-1].ravel()])

    tangent = jnp.asarray(np.random.default_rng(0).normal(size=w0.shape))
    _, forward = jax.jvp(final, (w0,), (tangent,))
    reverse = jnp.tensordot(jax.jacrev(final)(w0), tangent, axes=2)
    eps = 1e-6
    central = (final(w0 + eps * tangent) - final(w0 - eps * tangent)) / (2 * eps)
    np.testing.assert_allclose(forward, reverse, atol=1e-12)
    np.testing.assert_allclose(forward, central, atol=1e-8)


def test_quaternion_helpers():
    q = jnp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # 90 deg about z
    np.testing.assert_allclose(quat_rotate(q, jnp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(quat_mul(q, q), [0, 0, 0, 1], atol=1e-6)  # 180 deg about z
    with pytest.raises(ValueError, match="rotation method"):
        RotationSolver(method="euler")
