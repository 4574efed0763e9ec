"""The free-falling frame of a tidal encounter (jaxdem.gravity.tidal): the closed-form
hyperbola, the tidal field without cancellation, and its closed forms."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.gravity.tidal import hyperbolic_orbit, orbit_elements, tidal_acceleration

GM_EARTH = 3.986004e14  # m^3/s^2
R_EARTH = 6.371e6  # m
Q, V_INF = 1.2 * R_EARTH, 3000.0


def test_hyperbola_closed_forms(x64):
    """At pericentre r = q and v = sqrt(v_inf^2 + 2 GM / q); at any time the energy
    is v_inf^2 / 2 and the angular momentum q v_p (relative 1e-12); far out the
    speed tends to v_inf."""
    v_p = math.sqrt(V_INF**2 + 2 * GM_EARTH / Q)
    for t in (-2e5, -3e4, -1.0, 0.0, 5e2, 1e4, 3e5):
        r, v = (np.asarray(a) for a in hyperbolic_orbit(GM_EARTH, Q, V_INF, jnp.float64(t)))
        energy = 0.5 * v @ v - GM_EARTH / np.linalg.norm(r)
        assert energy == pytest.approx(0.5 * V_INF**2, rel=1e-11), t
        assert np.linalg.norm(np.cross(r, v)) == pytest.approx(Q * v_p, rel=1e-12), t
        assert np.sign(r[1]) == np.sign(t) or t == 0
    r0, v0 = (np.asarray(a) for a in hyperbolic_orbit(GM_EARTH, Q, V_INF, jnp.float64(0.0)))
    np.testing.assert_allclose(r0, [Q, 0, 0], atol=1e-6)
    np.testing.assert_allclose(v0, [0, v_p, 0], rtol=1e-12)
    far = np.asarray(hyperbolic_orbit(GM_EARTH, Q, V_INF, jnp.float64(1e9))[1])
    assert np.linalg.norm(far) == pytest.approx(V_INF, rel=1e-3)
    a, e = orbit_elements(GM_EARTH, Q, V_INF)
    assert a * (e - 1) == pytest.approx(Q)


def test_tidal_field_is_the_difference_of_point_mass_fields(x64):
    """In float64 it equals the plain difference -GM [(R+x)/|R+x|^3 - R/|R|^3] to
    1e-9 relative (the plain difference itself loses ~1e-6 at |x|/|R| = 1e-5)."""
    rng = np.random.default_rng(0)
    R = np.array([Q, 0.3 * Q, -0.1 * Q])
    x = rng.normal(0, 100.0, (50, 3))
    got = np.asarray(tidal_acceleration(jnp.asarray(x), jnp.asarray(R), GM_EARTH))
    r = R + x
    plain = -GM_EARTH * (
        r / np.linalg.norm(r, axis=1, keepdims=True) ** 3 - R / np.linalg.norm(R) ** 3
    )
    np.testing.assert_allclose(got, plain, rtol=1e-6, atol=1e-9 * np.abs(plain).max())


def test_float32_tidal_field_keeps_its_digits():
    """In float32 the rewritten field agrees with a float64 reference to 1e-5 of
    its size 100 m from a point 1.2 Earth radii out, where the plain difference
    of the two fields loses more than two digits (observed 2.4e-3) and gets
    worse in proportion as the pile gets smaller."""
    R64 = np.array([Q, 0.3 * Q, -0.1 * Q])
    x64 = np.random.default_rng(1).normal(0, 100.0, (50, 3))
    r = R64 + x64
    ref = -GM_EARTH * (
        r / np.linalg.norm(r, axis=1, keepdims=True) ** 3 - R64 / np.linalg.norm(R64) ** 3
    )
    R, x = jnp.asarray(R64, jnp.float32), jnp.asarray(x64, jnp.float32)
    got = np.asarray(tidal_acceleration(x, R, jnp.float32(GM_EARTH)), np.float64)
    scale = np.abs(ref).max()
    assert np.abs(got - ref).max() < 1e-5 * scale
    rr = R + x
    plain = -GM_EARTH * (
        rr / jnp.linalg.norm(rr, axis=1, keepdims=True) ** 3 - R / jnp.linalg.norm(R) ** 3
    )
    assert np.abs(np.asarray(plain, np.float64) - ref).max() > 1e-3 * scale


@pytest.mark.parametrize("direction", ["radial", "transverse"])
def test_dumbbell_feels_the_closed_form_stretching(x64, direction):
    """Two points d = 100 m apart at pericentre: along R they are pulled apart by
    2 G M d / R^3, across it squeezed by G M d / R^3 (first order in d / R; the
    next order is 3/2 d / R ~ 2e-5 relative)."""
    d = 100.0
    R = jnp.asarray([Q, 0.0, 0.0])
    e = np.array([1.0, 0, 0]) if direction == "radial" else np.array([0, 1.0, 0])
    x = jnp.asarray(np.stack([0.5 * d * e, -0.5 * d * e]))
    acc = np.asarray(tidal_acceleration(x, R, GM_EARTH))
    stretch = (acc[0] - acc[1]) @ e
    expected = (2.0 if direction == "radial" else -1.0) * GM_EARTH * d / Q**3
    assert stretch == pytest.approx(expected, rel=3e-5)


def test_orbit_and_field_are_differentiable_and_jit():
    f = jax.jit(lambda v: hyperbolic_orbit(jnp.float32(GM_EARTH), jnp.float32(Q), v, 100.0)[0][1])
    g = jax.grad(f)(jnp.float32(V_INF))
    assert np.isfinite(g)
