"""Tests for jaxdem.fit.parameters (parameter suggestion and checks, docs/parameters.md)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

import jaxdem
from jaxdem.fit.parameters import (
    ParameterCheck,
    ParameterSuggestion,
    check_parameters,
    suggest_parameters,
)
from jaxdem.physics.material import contact_duration, damping_coefficient

# Box-fill benchmark (benchmarks/peers/boxfill/README.md): r = 2.5 mm, rho = 2700 kg/m^3.
R = 0.0025
RHO = 2700.0
M = 4.0 / 3.0 * math.pi * R**3 * RHO


def _boxfill(**kw):
    return suggest_parameters(R, density=RHO, v_max=1.0, **kw)


def _oscillate(k, c, mu, v0=1.0, steps=4000):
    """Integrate mu x'' = -k x - c x' from x = 0, x' = v0 (RK4) until x returns to 0.

    Returns the contact duration and the velocity at separation, both linearly
    interpolated at the zero crossing.
    """

    def rhs(y):
        return np.array([y[1], -(k / mu) * y[0] - (c / mu) * y[1]])

    h = math.pi / math.sqrt(k / mu) / steps  # undamped half period / steps
    y, t = np.array([0.0, v0]), 0.0
    for _ in range(10 * steps):
        k1 = rhs(y)
        k2 = rhs(y + 0.5 * h * k1)
        k3 = rhs(y + 0.5 * h * k2)
        k4 = rhs(y + h * k3)
        y_new = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if y_new[0] <= 0.0 and t > 0.0:
            frac = y[0] / (y[0] - y_new[0])
            return t + frac * h, y[1] + frac * (y_new[1] - y[1])
        y, t = y_new, t + h
    raise AssertionError("the oscillator never separated")


def test_boxfill_numbers():
    p = _boxfill()
    assert p.regime == "kinetic"
    assert p.mass == pytest.approx(1.767e-4, rel=1e-3)
    assert p.k_n == pytest.approx(2.827e5, rel=1e-3)
    assert p.k_t == pytest.approx(8.078e4, rel=1e-3)
    assert p.k_t == pytest.approx(2.0 / 7.0 * p.k_n, rel=1e-12)
    assert p.tau == pytest.approx(5.69e-5, rel=1e-2)  # peers' sphere-sphere t_c
    assert p.tau_wall == pytest.approx(8.0e-5, rel=1e-2)  # peers' wall t_c
    assert p.dt == pytest.approx(p.tau / 50, rel=1e-12)
    assert p.steps_per_contact == 50
    assert p.max_overlap_fraction == pytest.approx(0.01)
    assert p.radius == R


def test_mass_and_density_give_the_same_answer():
    a = suggest_parameters(R, mass=M, v_max=1.0)
    b = _boxfill()
    for field in ("k_n", "k_t", "c_n", "c_n_wall", "tau", "tau_wall", "dt"):
        assert getattr(a, field) == pytest.approx(getattr(b, field), rel=1e-12)


def test_boxfill_damping_matches_liggghts_gamma():
    # LIGGGHTS: F = -m_eff gamma v with gamma_pp = 24376 1/s, gamma_pw = 17236 1/s (README).
    p = _boxfill()
    assert p.c_n / (M / 2) == pytest.approx(24376, rel=1e-3)
    assert p.c_n_wall / M == pytest.approx(17236, rel=1e-3)


def test_consistent_with_material_helpers():
    p = _boxfill()
    for mu, c, tau in ((M / 2, p.c_n, p.tau), (M, p.c_n_wall, p.tau_wall)):
        assert c == pytest.approx(float(damping_coefficient(p.k_n, 0.5, mu)), rel=1e-5)
        assert tau == pytest.approx(float(contact_duration(p.k_n, 0.5, mu)), rel=1e-5)


def test_arrays_use_smallest_radius_and_heaviest_mass():
    radii = np.array([0.004, R, 0.003])
    p = suggest_parameters(radii, mass=np.array([1e-5, M, 2e-5]), v_max=1.0)
    q = suggest_parameters(R, mass=M, v_max=1.0)
    assert p.k_n == q.k_n and p.tau == q.tau
    # density only: heaviest sphere is the largest one, radius still the smallest
    p = suggest_parameters(radii, density=RHO, v_max=1.0)
    assert p.mass == pytest.approx(4.0 / 3.0 * math.pi * 0.004**3 * RHO, rel=1e-12)
    assert p.radius == R


def test_pressure_regime_by_hand():
    s, m, pressure, phi, ov = 0.01, 1e-2, 1e5, 0.64, 0.02
    p = suggest_parameters(s, mass=m, pressure=pressure, packing=phi, overlap=ov)
    assert p.regime == "pressure"
    force = pressure * math.pi * s**2 / phi  # load on one grain
    assert p.k_n == pytest.approx(force / (ov * s), rel=1e-12)


def test_gravity_regime_by_hand_and_65_rho_g_h_s():
    s, rho, g, h = 0.01, 3000.0, 9.81, 2.0
    p = suggest_parameters(s, density=rho, gravity=g, height=h, packing=0.6)
    assert p.regime == "gravity"
    assert p.k_n == pytest.approx(0.6 * rho * g * h * s**2 / (0.01 * s), rel=1e-12)
    # Schwartz, Richardson & Michel 2012: ~65 rho g H s for phi = 0.65, x_max = 0.01 s
    p65 = suggest_parameters(s, density=rho, gravity=g, height=h, packing=0.65)
    assert p65.k_n == pytest.approx(65 * rho * g * h * s, rel=1e-12)
    # without a density the gravity regime uses mass / (4/3 pi s^3)
    m = 4.0 / 3.0 * math.pi * s**3 * rho
    q = suggest_parameters(s, mass=m, gravity=g, height=h, packing=0.6)
    assert q.k_n == pytest.approx(p.k_n, rel=1e-12)


def test_stiffest_regime_governs():
    s, rho, g, h = 0.01, 3000.0, 9.81, 2.0
    m = 4.0 / 3.0 * math.pi * s**3 * rho
    k_grav = 0.6 * rho * g * h * s**2 / (0.01 * s)
    v_slow = 0.5 * math.sqrt(k_grav / m) * 0.01 * s  # kinetic k_n = k_grav / 4
    slow = suggest_parameters(s, density=rho, v_max=v_slow, gravity=g, height=h)
    assert slow.regime == "gravity" and slow.k_n == pytest.approx(k_grav, rel=1e-12)
    fast = suggest_parameters(s, density=rho, v_max=4 * v_slow, gravity=g, height=h)
    assert fast.regime == "kinetic" and fast.k_n == pytest.approx(4 * k_grav, rel=1e-12)
    assert [name for name, _ in fast.candidates] == ["kinetic", "gravity"]
    both = suggest_parameters(s, density=rho, v_max=v_slow, pressure=1e9)
    assert both.regime == "pressure"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radius=0.0, density=RHO, v_max=1.0), "radius"),
        (dict(radius=-1.0, density=RHO, v_max=1.0), "radius"),
        (dict(radius=[R, 0.0], density=RHO, v_max=1.0), "radius"),
        (dict(radius=float("nan"), density=RHO, v_max=1.0), "radius"),
        (dict(radius=R, density=RHO), "No regime"),
        (dict(radius=R, v_max=1.0), "mass"),
        (dict(radius=R, density=RHO, v_max=1.0, overlap=0.0), "overlap"),
        (dict(radius=R, density=RHO, v_max=1.0, overlap=0.5), "overlap"),
        (dict(radius=R, density=RHO, v_max=1.0, overlap=-0.01), "overlap"),
        (dict(radius=R, density=RHO, v_max=0.0), "v_max"),
        (dict(radius=R, mass=-1.0, v_max=1.0), "mass"),
        (dict(radius=R, density=RHO, gravity=9.8), "height"),
        (dict(radius=R, density=RHO, height=1.0), "gravity"),
        (dict(radius=R, density=RHO, pressure=-1.0), "pressure"),
        (dict(radius=R, density=RHO, v_max=1.0, e_n=0.0), "e_n"),
        (dict(radius=R, density=RHO, v_max=1.0, e_t=1.5), "e_t"),
        (dict(radius=R, density=RHO, v_max=1.0, packing=0.0), "packing"),
        (dict(radius=R, density=RHO, v_max=1.0, steps_per_contact=0), "steps_per_contact"),
        (dict(radius=R, density=RHO, v_max=1.0, steps_per_contact=2.5), "steps_per_contact"),
    ],
)
def test_bad_input_raises(kwargs, match):
    radius = kwargs.pop("radius")
    with pytest.raises(ValueError, match=match):
        suggest_parameters(radius, **kwargs)


def test_few_steps_per_contact_warns():
    with pytest.warns(jaxdem.JaxdemWarning, match="steps_per_contact=5"):
        p = _boxfill(steps_per_contact=5)
    assert p.dt == pytest.approx(p.tau / 5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _boxfill(steps_per_contact=10)


def test_large_design_overlap_warns():
    with pytest.warns(jaxdem.OverlapWarning, match="3%"):
        _boxfill(overlap=0.05)


def test_material():
    p = _boxfill(e_t=0.8)
    mat = p.material(mu_s=0.5, mu_r=0.1, mu_t=0.05, beta=0.4)
    assert isinstance(mat, jaxdem.Material)
    assert float(mat.k_n) == pytest.approx(2.827e5, rel=1e-3)
    assert float(mat.k_n) == pytest.approx(p.k_n, rel=1e-6)
    assert float(mat.k_t) == pytest.approx(p.k_t, rel=1e-6)
    assert float(mat.e_n) == pytest.approx(0.5, rel=1e-6)
    assert float(mat.e_t) == pytest.approx(0.8, rel=1e-6)
    for name, value in (("mu_s", 0.5), ("mu_r", 0.1), ("mu_t", 0.05), ("beta", 0.4)):
        assert float(getattr(mat, name)) == pytest.approx(value, rel=1e-6)


def test_frozen_and_printable():
    p = _boxfill()
    assert isinstance(p, ParameterSuggestion)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.k_n = 1.0
    text = str(p)
    for needle in ("kinetic", "k_n", "2.8274e+05", "N/m", "tau", "5.6872e-05", "dt", "kg/s"):
        assert needle in text
    both = str(_boxfill(gravity=1.62, height=0.6))
    assert "<- governs" in both and "free-fall" in both


@pytest.mark.parametrize("e_n", [0.1, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("wall", [False, True])
def test_tau_and_restitution_match_numeric_oscillator(e_n, wall):
    p = _boxfill(e_n=e_n)
    mu, c, tau = (M, p.c_n_wall, p.tau_wall) if wall else (M / 2, p.c_n, p.tau)
    t_num, v_out = _oscillate(p.k_n, c, mu, v0=1.0)
    assert t_num == pytest.approx(tau, rel=5e-3)
    assert -v_out == pytest.approx(e_n, rel=5e-3)


def test_check_parameters_boxfill():
    p = _boxfill()
    report = check_parameters(p.material(), R, M, 2.5e-6, v_max=1.0)
    assert isinstance(report, ParameterCheck)
    assert report.tau == pytest.approx(p.tau, rel=1e-5)
    assert report.tau_wall == pytest.approx(p.tau_wall, rel=1e-5)
    assert report.steps_per_contact == pytest.approx(22.7, rel=1e-2)  # peers: t_c / 22.7
    # undamped: x_max = v sqrt(mu / k_n); k_n was sized for exactly 1% on a wall
    assert report.overlap_fraction_wall == pytest.approx(0.01, rel=1e-5)
    assert report.overlap_fraction == pytest.approx(0.01 / math.sqrt(2), rel=1e-5)
    assert "22.7" in str(report)
    assert check_parameters(p.material(), R, M, p.dt).overlap_fraction is None


def test_check_parameters_warns():
    mat = _boxfill().material()
    with pytest.warns(jaxdem.JaxdemWarning, match="steps per contact"):
        check_parameters(mat, R, M, 1e-5)
    with pytest.warns(jaxdem.OverlapWarning, match="overlap"):
        check_parameters(mat, R, M, 1e-6, v_max=4.0)  # 4% on a wall


def test_check_parameters_array_material_worst_case():
    k = np.array([1e5, 2.827e5 * 4])
    mat = jaxdem.Material(k, np.array([0.5, 0.5]))
    report = check_parameters(mat, R, M, 1e-7, v_max=1.0)
    assert report.tau == pytest.approx(float(contact_duration(k[1], 0.5, M / 2)), rel=1e-5)
    assert report.overlap_fraction_wall == pytest.approx(math.sqrt(M / k[0]) / R, rel=1e-5)
