"""Checks at creation: the time step against the stability limit, initial overlaps,
the precision guard (jaxdem.engine.checks)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from conftest import rollout

import jaxdem as jd
from jaxdem.engine.checks import critical_omega_dt
from jaxdem.physics.bodies import contact_inertia, mass_properties
from jaxdem.shapes import SHAPES

S, RHO, K_N = 0.01, 2700.0, 2.827e5
MASS = 4.0 / 3.0 * math.pi * RHO * S**3


def _pair(dt, e_n=0.5, v=1.0, dtype=None, gap=None):
    mat = jd.Material(k_n=K_N, e_n=e_n, mu_s=0.5)
    gap = 0.25 * S if gap is None else gap
    return jd.Simulation.create(
        [[-S - gap, 0.0, 0.0], [S + gap, 0.0, 0.0]], S, density=RHO,
        velocities=[[v / 2, 0, 0], [-v / 2, 0, 0]], material=mat, dt=dt, dtype=dtype,
        neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip


def _tau(e_n=0.5):
    return float(jd.contact_duration(K_N, e_n, MASS / 2))


def test_critical_step_closed_forms_without_damping():
    """Position springs: leapfrog's 2. History springs (S += u_pred dt with the
    predicted velocity v + dt a): the map x' = x + h v + h^2 a, v' = v + h/2 (a + a')
    has trace 2 - 2 h^2 + ... and loses stability at h = sqrt(2)."""
    assert abs(critical_omega_dt(0.0, False) - 2.0) < 1e-6
    assert abs(critical_omega_dt(0.0, True) - math.sqrt(2.0)) < 1e-6
    # damping lowers the limit of the explicit predictor
    assert critical_omega_dt(0.2) < critical_omega_dt(0.1) < 2.0
    assert critical_omega_dt(0.2, True) < critical_omega_dt(0.0, True)


def test_critical_step_is_the_true_limit_of_the_step(x64):
    """A sphere resting on a floor (sustained contact, reduced mass m): just below
    the computed limit of the normal mode a perturbation of its rest overlap decays
    (observed: to 2e-11 of itself in 300 steps); just above it the step's flip
    oscillation grows until the contact's nonlinearity caps it (observed: 2.2 times
    the perturbation), and at 1.3 times the limit the sphere is thrown off the
    floor. Built at a safe dt, then dt is set (the creation check refuses these)."""
    e_n, g = 0.5, 9.81
    mat = jd.Material(k_n=K_N, e_n=e_n, mu_s=0.0)
    rest = MASS * g / K_N  # equilibrium overlap
    sim = jd.Simulation.create(
        [[0.0, 0.0, S - 0.8 * rest]], S, density=RHO, material=mat, gravity=(0, 0, -g),
        walls=jd.plane((0, 0, 0), (0, 0, 1), mat), dt=_tau(e_n) / 50,
        neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip
    fn = -2 * math.log(e_n) / math.sqrt(math.pi**2 + math.log(e_n) ** 2)
    limit = critical_omega_dt(fn / 2) / math.sqrt(K_N / MASS)
    growth, height = {}, {}
    for factor in (0.97, 1.03, 1.3):
        s = jd.Simulation(sim.state, jd.set_param(sim.params, "dt", factor * limit), sim.system)
        _, rec = rollout(s, 300, fields=("pos",), chunk=300)
        z = rec["pos"][:, 0, 2]
        growth[factor] = np.abs(z - (S - rest))[-20:].max() / (0.2 * rest)
        height[factor] = (z.max() - S) / rest
    assert growth[0.97] < 1e-6 and growth[1.03] > 1.0, growth
    assert height[1.3] > 10.0, height  # launched: many rest overlaps above contact


def test_time_step_above_the_stability_limit_is_refused():
    """dt = 2 tau made a pair approaching at 1 m/s leave at 24 m/s; now refused."""
    with pytest.raises(jd.InputError, match="stability limit") as err:
        _pair(2 * _tau())
    assert "normal springs of particle pairs" in str(err.value) and "dt <=" in str(err.value)


def test_coarse_time_step_warns_below_ten_steps_per_contact():
    with pytest.warns(jd.JaxdemWarning, match="only .* steps"):
        _pair(_tau() / 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _pair(_tau() / 20)


def test_stiff_walls_are_checked_too():
    """A wall ten thousand times stiffer than the particles sets the limit."""
    mat = jd.Material(k_n=K_N, e_n=0.5)
    stiff = jd.Material(k_n=1e4 * K_N, e_n=0.5)
    args = dict(density=RHO, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), stiff))
    with pytest.raises(jd.InputError, match="particle-wall contacts"):
        jd.Simulation.create([[0.0, 0.0, 2 * S]], S, dt=_tau() / 50, **args)


@pytest.mark.parametrize("name", ["sphere", "dumbbell", "tetrahedron", "cube", "diamond"])
def test_felt_masses_bound_the_rigid_body_from_below(name):
    """A force along e at rho from the centre of mass accelerates that point as
    1 / m_eff = 1 / M + (rho x e)^T I^-1 (rho x e). Sampled over 50,000 normal
    directions (rho = d) and surface points with tangents (rho = d + s n), the
    smallest m_eff is never below the bounds of contact_inertia; the normal
    bound is attained (observed to 1e-4; tetrahedron 1.931 m, cube 3.556 m), and
    for a free sphere the bounds are m and m / 3.5."""
    shape = SHAPES[name](0.01)
    s = np.asarray(shape.radii, np.float64)
    m, body = s**3, np.zeros(len(s), int)
    m_n, m_t, moment = contact_inertia(shape.offsets, m, s, body)
    mass, com, inertia = mass_properties(shape.offsets, m, s, body)
    inv, d = np.linalg.inv(inertia[0]), shape.offsets - com[0]
    rng = np.random.default_rng(1)
    n = rng.normal(size=(50_000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = np.cross(n, rng.normal(size=n.shape))
    t /= np.linalg.norm(t, axis=1, keepdims=True)

    def felt(rho, e):
        c = np.cross(rho, e)
        return 1.0 / np.max(1.0 / mass[0] + np.einsum("ni,ij,nj->n", c, inv, c))

    for k in range(len(s)):
        normal, tangential = felt(d[k], n), felt(d[k] + s[k] * n, t)
        assert m_n[k] <= normal * (1 + 1e-9) and normal <= m_n[k] * (1 + 1e-4), (normal, m_n[k])
        assert m_t[k] <= tangential * (1 + 1e-9), (tangential, m_t[k])
        assert moment[k] <= np.linalg.eigvalsh(inertia[0])[0] * (1 + 1e-12)
    if name == "sphere":
        np.testing.assert_allclose(
            [m_n[0], m_t[0], moment[0]], [m[0], m[0] / 3.5, 0.4 * m[0] * s[0] ** 2]
        )


def test_initial_overlap_beyond_half_a_radius_names_the_pair():
    pos = np.array([[0.0, 0.0, 0.0], [3 * S, 0.0, 0.0], [4.1 * S, 0.0, 0.0], [8 * S, 0, 0]])
    mat = jd.Material(k_n=K_N, e_n=0.5)
    with pytest.raises(jd.OverlapError, match="particles 1 and 2 overlap by 90.0%"):
        jd.Simulation.create(pos, S, density=RHO, material=mat, dt=_tau() / 50)
    floor = jd.plane((0, 0, 0), (0, 0, 1), mat)
    with pytest.raises(jd.OverlapError, match="particle 0 overlaps wall 0 .* by 70.0%"):
        jd.Simulation.create([[0.0, 0.0, 0.3 * S]], S, density=RHO, material=mat,
                             walls=floor, dt=_tau() / 50)  # fmt: skip
    # 10% is allowed (the run warns about overlaps above 3% later)
    jd.Simulation.create(pos[:2] * [1, 0, 0] * 0.95 / 1.5, S, density=RHO, material=mat,
                         dt=_tau() / 50)  # fmt: skip


def test_precision_guard_warns_far_from_the_origin():
    """A single-float position at 1e5 m resolves 8e-3 m; the float pair resolves the
    overlap of a grain's weight (5e-7 m) only to 1e-4 m at 1e10 m from the origin."""
    mat = jd.Material(k_n=K_N, e_n=0.5)
    near = [[0.0, 0.0, 0.0], [2.001 * S, 0.0, 0.0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jd.Simulation.create(near, S, density=RHO, material=mat, gravity=(0, 0, -9.81),
                             dt=_tau() / 50)  # fmt: skip
    far = np.asarray(near) + 1e10
    with pytest.warns(jd.PrecisionWarning, match="resolve pair displacements"):
        jd.Simulation.create(far, S, density=RHO, material=mat, gravity=(0, 0, -9.81),
                             dt=_tau() / 50)  # fmt: skip
