"""Property-based tests (hypothesis) of the contact law and the step, in float64.

For random pair geometries, velocities, spins, histories and parameters:
the forces on the two particles are equal and opposite and their moments
balance; the tangential force never exceeds mu_s |F_N|; the rolling and
twisting moments never exceed their caps; an isolated dissipative collision
never gains energy. One compilation serves every example (all numbers are
traced).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import jaxdem as jd
from jaxdem.engine.forces import Particles, pair_forces
from jaxdem.neighbors.lists import NeighborConfig
from jaxdem.physics.contact import ContactGeometry, ContactHistory, ContactModel, contact_law
from jaxdem.physics.vec import V3

pytestmark = pytest.mark.usefixtures("x64")
# derandomized: CI sees the same examples on every run (a failure is reproducible)
SETTINGS = settings(
    max_examples=60, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip
MODELS = [ContactModel(friction=f, rolling=True, twisting=True) for f in ("cundall", "reset")]


def finite(lo, hi):
    """Finite floats in [lo, hi]; magnitudes below 1e-30 become zero.

    No contact has an overlap or a velocity of 1e-168 m, and squares of such numbers
    leave the float64 range, so the caps below would compare underflowed norms.
    """
    floats = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    return floats.map(lambda x: 0.0 if abs(x) < 1e-30 else x)


vector = st.tuples(finite(-1, 1), finite(-1, 1), finite(-1, 1))
unit = vector.filter(lambda v: np.linalg.norm(v) > 0.1).map(
    lambda v: np.asarray(v) / np.linalg.norm(v)
)
material = st.builds(
    dict,
    k_n=finite(1e3, 1e7), e_n=finite(0.05, 1.0), e_t=finite(0.05, 1.0), mu_s=finite(0.0, 1.5),
    mu_r=finite(0.0, 0.5), mu_t=finite(0.0, 0.5), beta=finite(0.1, 1.0), kt_ratio=finite(0.1, 1.0),
)  # fmt: skip


def _material(p):
    return jd.Material(
        p["k_n"], p["e_n"], k_t=p["kt_ratio"] * p["k_n"], e_t=p["e_t"], mu_s=p["mu_s"],
        mu_r=p["mu_r"], mu_t=p["mu_t"], beta=p["beta"],
    )  # fmt: skip


def _v3(a):
    return V3(*(jnp.asarray(a[..., k]) for k in range(3)))


def _norm(v):
    """|v| without underflow: numpy squares the components, and (1e-162)^2 is zero."""
    scale = np.max(np.abs(v))
    return 0.0 if scale == 0 else scale * np.linalg.norm(v / scale)


@functools.partial(jax.jit, static_argnums=0)
def _law(model, mat, dt, geom, hist):
    return contact_law(model, mat, dt, geom, hist)


@given(
    mat=material, n_hat=unit, overlap=finite(-1e-4, 1e-3), u=vector, w_rel=vector,
    w_mean=vector, slip=vector, roll=vector, twist=finite(-1, 1), r_eff=finite(1e-3, 1e-1),
    mass=finite(1e-4, 1.0), history_scale=finite(0.0, 1e-3), model=st.sampled_from(MODELS),
)  # fmt: skip
@example(  # found by hypothesis 6.155: |F_N| ~ 1e-162, whose square numpy underflows
    mat=dict(k_n=589825.0, e_n=1.0, e_t=1.0, mu_s=0.75, mu_r=0.0, mu_t=0.0, beta=1.0,
    kt_ratio=1.0), n_hat=np.array([0.0, 0.0, 1.0]), overlap=3.552981341364645e-168,
    u=(0.0, 1.0, 0.0), w_rel=(0.0,) * 3, w_mean=(0.0,) * 3, slip=(0.0,) * 3, roll=(0.0,) * 3,
    twist=0.0, r_eff=0.0625, mass=1.0, history_scale=0.0, model=MODELS[0],
)  # fmt: skip
@SETTINGS
def test_law_respects_its_caps(
    mat, n_hat, overlap, u, w_rel, w_mean, slip, roll, twist, r_eff, mass, history_scale, model
):
    """|F_t| <= mu_s |F_N|, |M_r| <= mu_r beta R* |F_N|, |M_t| <= mu_t beta R* mu_s |F_N|."""
    m = _material(mat)
    dt = 1e-5
    geom = ContactGeometry(
        n_hat=_v3(n_hat), overlap=jnp.asarray(overlap), u=_v3(np.asarray(u) * 10),
        w_rel=_v3(np.asarray(w_rel) * 100), w_mean=_v3(np.asarray(w_mean) * 100),
        arm_coef=jnp.asarray(0.0), r_eff=jnp.asarray(r_eff), mass=jnp.asarray(mass),
    )  # fmt: skip
    tangent = lambda v: np.asarray(v) - np.dot(v, n_hat) * n_hat  # noqa: E731
    hist = ContactHistory(
        _v3(tangent(slip) * history_scale), _v3(tangent(roll) * history_scale),
        jnp.asarray(twist * history_scale),
    )  # fmt: skip
    force, f_t, moment, _ = _law(model, m, dt, geom, hist)
    force, f_t, moment = (np.array([c for c in (v.x, v.y, v.z)]) for v in (force, f_t, moment))
    f_n = force - f_t
    fn_abs = _norm(f_n)
    tol = 1e-9 * max(fn_abs, 1e-300) + 1e-300
    assert _norm(f_t) <= mat["mu_s"] * fn_abs + tol
    # f_t in the tangent plane, to round-off of the whole force (u_t = u - (u.n) n
    # keeps a normal residue of order eps |u|)
    assert abs(np.dot(f_t, n_hat)) <= 1e-12 * (_norm(force) + tol)
    br = mat["beta"] * r_eff
    m_twist = np.dot(moment, n_hat)
    m_roll = moment - m_twist * n_hat
    assert _norm(m_roll) <= mat["mu_r"] * br * fn_abs + tol * br
    assert abs(m_twist) <= mat["mu_t"] * br * mat["mu_s"] * fn_abs + tol * br
    if overlap < -abs(np.dot(np.asarray(u) * 10, n_hat)) * dt:  # apart, beyond the onset zone
        assert np.all(force == 0) and np.all(moment == 0)


CFG = NeighborConfig(capacity=1, pair_capacity=1, wall_capacity=1, skin=0.0, cell_size=1.0)


class _Pair(NamedTuple):  # the part of a NeighborList the pair law reads
    lo: jax.Array
    hi: jax.Array


@functools.partial(jax.jit, static_argnums=0)
def _pair(model, mat, dt, particles, hist):
    lists = _Pair(jnp.array([0]), jnp.array([1]))
    return pair_forces(model, CFG, mat, dt, particles, lists, hist)


@given(
    mat=material, n_hat=unit, overlap_frac=finite(-0.01, 0.05), r=st.tuples(finite(1e-3, 1e-2),
    finite(1e-3, 1e-2)), m=st.tuples(finite(1e-4, 1.0), finite(1e-4, 1.0)), v=st.tuples(vector,
    vector), w=st.tuples(vector, vector), origin=vector, model=st.sampled_from(MODELS),
)  # fmt: skip
@SETTINGS
def test_pair_forces_are_equal_and_opposite_and_moments_balance(
    mat, n_hat, overlap_frac, r, m, v, w, origin, model
):
    """F_0 = -F_1 bit for bit; r_0 x F_0 + T_0 + r_1 x F_1 + T_1 = 0 to round-off."""
    r = np.asarray(r)
    d = (r.sum()) * (1 - overlap_frac)
    p0 = np.asarray(origin) * 0.1
    pos = np.stack([p0, p0 + d * n_hat])
    particles = Particles(
        _v3(pos), _v3(np.zeros((2, 3))), _v3(np.asarray(v) * 2), _v3(np.asarray(w) * 200),
        jnp.asarray(r), jnp.asarray(np.asarray(m)), jnp.zeros(2),
    )  # fmt: skip
    hist = ContactHistory.zeros((1,), jnp.float64)
    force, torque, *_ = _pair(model, _material(mat), 1e-5, particles, hist)
    force, torque = np.asarray(force), np.asarray(torque)
    np.testing.assert_array_equal(force[0], -force[1])
    total = np.cross(pos, force).sum(axis=0) + torque.sum(axis=0)
    scale = np.abs(np.cross(pos, force)).max() + np.abs(torque).max() + 1e-300
    assert np.abs(total).max() <= 1e-10 * scale


def _collision_sim(r, m, v, w, mat):
    """Two spheres approaching head-on-ish along x, rolling and twisting on."""
    gap = 0.02 * min(r)
    pos = np.array([[0.0, 0.0, 0.0], [r[0] + r[1] + gap, 0.0, 0.0]])
    e_n = float(mat.e_n)
    mu = m[0] * m[1] / (m[0] + m[1])
    tau = float(jd.contact_duration(float(mat.k_n), e_n, mu))
    return jd.Simulation.create(
        pos, r, masses=m, velocities=v, spins=w, material=mat, dt=tau / 100,
        model=jd.ContactModel(rolling=True, twisting=True),
        neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip


@functools.lru_cache(maxsize=1)
def _template():
    mat = jd.Material(1e5, 0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1)
    v = [[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]]
    return _collision_sim([0.01, 0.01], [0.01, 0.01], v, [[0, 0, 0], [0, 0, 0]], mat)


@pytest.mark.slow  # 60 collisions through the whole step: 40 s
@given(
    mat=material.filter(lambda p: p["e_n"] <= 0.9), r=st.tuples(finite(0.005, 0.02),
    finite(0.005, 0.02)), m=st.tuples(finite(1e-3, 0.1), finite(1e-3, 0.1)),
    lateral=st.tuples(finite(-0.5, 0.5), finite(-0.5, 0.5)), w=st.tuples(vector, vector),
)  # fmt: skip
@SETTINGS
def test_isolated_dissipative_collision_never_gains_energy(mat, r, m, lateral, w):
    """e_n <= 0.9: after the spheres separate, the kinetic energy (translation and
    rotation) is at most the initial one (no energy enters an isolated pair)."""
    v = np.array([[1.0, lateral[0], lateral[1]], [-1.0, 0.0, 0.0]])
    spins = np.asarray(w) * 50.0
    sim = _collision_sim(list(r), list(m), v, spins, _material(mat))
    base = _template()
    sim = jd.Simulation(sim.state, sim.params, base.system)  # one compiled structure
    mu = m[0] * m[1] / (m[0] + m[1])
    tau = float(jd.contact_duration(mat["k_n"], mat["e_n"], mu))
    steps = int(math.ceil((0.02 * min(r) / 2.0 + 3 * tau * 1.0) / float(sim.params.dt)))
    steps = 100 * (steps // 100 + 1)
    out = jd.advance(sim, steps, throw=False)
    gap = np.linalg.norm(np.diff(np.asarray(out.state.pos), axis=0)) - sum(r)
    assert gap > 0, "still in contact: run longer"
    ke0 = float(sim.state.kinetic_energy())
    ke1 = float(out.state.kinetic_energy())
    assert ke1 <= ke0 * (1 + 1e-9), (ke0, ke1)
