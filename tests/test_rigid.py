"""Rigid-body rotation (Euler's equations + quaternions, diffrax): conservation laws.

Float64 (conservation checks); the batched solve advances several bodies at once.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem._rigid import RotationSolver, quat_mul, quat_rotate, rotate_bodies

INERTIA = (1.0, 2.0, 3.0)  # asymmetric, principal moments [kg m^2]


@functools.partial(jax.jit, static_argnames=("n", "solver"))
def _spin(q, w, inertia, torque, dt, n, solver):
    def body(carry, _):
        q, w = rotate_bodies(*carry, torque, inertia, dt, solver)
        return (q, w), (q, w)

    return jax.lax.scan(body, (q, w), None, length=n)[1]


def _invariants(q, w, inertia):
    L = quat_rotate(q, inertia * w)  # space-frame angular momentum
    ke = 0.5 * jnp.sum(inertia * w**2, axis=-1)
    return np.asarray(L), np.asarray(ke)


@pytest.mark.parametrize("method", ["tsit5", "dopri5"])
def test_torque_free_body_conserves_L_and_energy(x64, method):
    w0 = jnp.array([[0.3, 1.0, 0.2], [1.0, 0.05, 0.05], [0.02, 0.03, 1.0]])  # three bodies
    b = w0.shape[0]
    inertia = jnp.broadcast_to(jnp.asarray(INERTIA), (b, 3))
    q0 = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (b, 1))
    qs, ws = _spin(q0, w0, inertia, jnp.zeros((b, 3)), 0.01, 10_000, RotationSolver(method=method))
    L0, ke0 = _invariants(q0, w0, inertia)
    L, ke = _invariants(qs, ws, inertia)
    err_L = np.max(np.linalg.norm(L - L0, axis=-1) / np.linalg.norm(L0, axis=-1))
    err_ke = np.max(np.abs(ke - ke0) / ke0)
    assert err_L < 1e-8 and err_ke < 1e-8, (err_L, err_ke)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(qs), axis=-1), 1.0, atol=1e-12)


def test_intermediate_axis_tumbles_and_the_others_are_stable(x64):
    inertia = jnp.broadcast_to(jnp.asarray(INERTIA), (3, 3))
    w0 = jnp.array([[0.01, 1.0, 0.01], [1.0, 0.01, 0.01], [0.01, 0.01, 1.0]])
    q0 = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (3, 1))
    _, ws = _spin(q0, w0, inertia, jnp.zeros((3, 3)), 0.01, 10_000, RotationSolver())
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


def test_fixed_step_option_is_accurate_for_small_steps(x64):
    inertia = jnp.asarray([INERTIA])
    w0 = jnp.array([[0.3, 1.0, 0.2]])
    q0 = jnp.array([[1.0, 0.0, 0.0, 0.0]])
    qs, ws = _spin(q0, w0, inertia, jnp.zeros((1, 3)), 0.01, 1000, RotationSolver(method="rk4"))
    L0, ke0 = _invariants(q0, w0, inertia)
    L, ke = _invariants(qs[-1], ws[-1], inertia)
    assert np.linalg.norm(L - L0) / np.linalg.norm(L0) < 1e-7
    assert abs(ke - ke0).max() / ke0.max() < 1e-7


def test_quaternion_helpers():
    q = jnp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # 90 deg about z
    np.testing.assert_allclose(quat_rotate(q, jnp.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(quat_mul(q, q), [0, 0, 0, 1], atol=1e-6)  # 180 deg about z
    with pytest.raises(ValueError, match="rotation method"):
        RotationSolver(method="euler")
