"""The step composes with JAX transformations: vmap over parameters, grad through contacts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.0025


def _pair(dtype):
    mat = jd.Material(k_n=2.827e5, e_n=0.5, mu_s=0.3)
    pos = [[0.0, 0.0, 0.0], [2 * R + 1e-4, 5e-4, 0.0]]  # oblique: friction acts too
    vel = [[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]]
    return jd.Simulation.create(
        pos, R, density=2700.0, velocities=vel, material=mat, dt=1e-6, dtype=dtype
    )


def _final(sim, e_n, mu_s):
    mat = dataclasses.replace(sim.params.material, e_n=e_n, mu_s=mu_s)
    return jd.advance(
        dataclasses.replace(sim, params=dataclasses.replace(sim.params, material=mat)), 300
    ).state


def _separation_speed(sim, e_n, mu_s):
    out = _final(sim, e_n, mu_s)
    return out.vel[1, 0] - out.vel[0, 0]


def _normal_restitution(sim, e_n, mu_s):
    """Normal separation speed over normal approach speed (the line of centres turns
    little during the contact)."""
    out = _final(sim, e_n, mu_s)
    d0 = sim.state.pos[1] - sim.state.pos[0]
    d1 = out.pos[1] - out.pos[0]
    approach = -jnp.dot(sim.state.vel[1] - sim.state.vel[0], d0 / jnp.linalg.norm(d0))
    return jnp.dot(out.vel[1] - out.vel[0], d1 / jnp.linalg.norm(d1)) / approach


def test_vmap_over_restitution_returns_each_e_n(x64):
    """Oblique and frictional: the normal restitution is e_n (observed within 0.1%:
    0.2997, 0.4997, 0.9002; the plain onset='step' law gives 0.3063, 0.5099, 0.9020)."""
    sim = _pair(jnp.float64)
    e = jnp.array([0.3, 0.5, 0.9])
    speeds = jax.vmap(lambda e_n: _normal_restitution(sim, e_n, 0.3))(e)
    np.testing.assert_allclose(np.asarray(speeds), np.asarray(e), rtol=3e-3)
    one_by_one = [float(_normal_restitution(sim, float(x), 0.3)) for x in e]
    np.testing.assert_allclose(np.asarray(speeds), one_by_one, rtol=1e-12)


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_grad_through_a_frictional_collision_matches_finite_differences(x64):
    sim = _pair(jnp.float64)
    f = lambda e_n, mu: _separation_speed(sim, e_n, mu)  # noqa: E731
    g_e, g_mu = jax.grad(f, argnums=(0, 1))(0.5, 0.3)
    h = 1e-5
    fd_e = (f(0.5 + h, 0.3) - f(0.5 - h, 0.3)) / (2 * h)
    fd_mu = (f(0.5, 0.3 + h) - f(0.5, 0.3 - h)) / (2 * h)
    np.testing.assert_allclose(float(g_e), float(fd_e), rtol=1e-4)
    np.testing.assert_allclose(float(g_mu), float(fd_mu), rtol=1e-4, atol=1e-8)
    assert np.isfinite(float(g_e)) and np.isfinite(float(g_mu))
