"""Progenitors at rest, spin-up and the free-falling frame inside the step
(jaxdem.scenarios.piles, jaxdem.engine.spinup, jaxdem.gravity.tidal)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine.spinup import pile_frame
from jaxdem.gravity.tidal import hyperbolic_orbit

S, RHO = 0.01, 2000.0
GM_EARTH, R_EARTH = 3.986004e14, 6.371e6


def _cloud(body_ids=None, n=12, seed=0, spin=0.0, **kw):
    """Spheres (or dumbbells) on a sparse lattice, far from the origin, moving at
    random about a common drift and a rigid rotation; no contacts."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = 0.1 * g
    if body_ids is not None:
        pos = np.repeat(pos, 2, axis=0) + np.tile([[0, 0, 0], [2 * S, 0, 0]], (n, 1))
    centre = pos.mean(0)
    vel = rng.normal(0, 0.01, pos.shape) + [0.3, -0.2, 0.1]
    vel += np.cross([0.0, 0.0, spin], pos - centre)
    return jd.Simulation.create(
        pos + [5.0, -3.0, 2.0], S, density=RHO, velocities=vel, body_ids=body_ids,
        material=jd.Material(k_n=1e3), dt=1e-4, **kw,
    )  # fmt: skip


def _pairwise(state):
    p = np.asarray(state.pos, np.float64) + np.asarray(state.pos_lo, np.float64)
    return np.linalg.norm(p[:, None] - p[None], axis=-1)


# spheres run in the slow job: the dumbbells' pile is the general case (body sums)
@pytest.mark.parametrize(
    "aggregates", [pytest.param(False, marks=pytest.mark.slow), True], ids=["spheres", "dumbbells"]
)
def test_pile_at_rest_has_no_momentum_and_no_spin(dtype, aggregates):
    """Centre of mass at the origin, momentum and angular momentum zero (to
    round-off of the cloud's own), clock zero; the shape is unchanged."""
    sim = _cloud(np.repeat(np.arange(12), 2) if aggregates else None, spin=2.0)
    rest = jd.pile_at_rest(sim)
    st = rest.state
    tol = 1e-12 if dtype == "float64" else 1e-6
    com = np.asarray(pile_frame(st)[0])
    assert np.abs(com).max() < tol * 10
    p_scale = float(np.sum(np.asarray(st.mass))) * 0.3
    assert np.abs(np.asarray(st.momentum())).max() < tol * p_scale
    l_scale = p_scale * 0.3
    assert np.abs(np.asarray(st.angular_momentum(com))).max() < 10 * tol * l_scale
    assert int(st.step_count) == 0 and float(st.time) == 0.0
    np.testing.assert_allclose(_pairwise(st), _pairwise(sim.state), atol=10 * tol)


@pytest.mark.parametrize("aggregates", [False, True], ids=["spheres", "dumbbells"])
def test_spin_up_adds_rate_dt_every_step(dtype, aggregates):
    """An isolated cloud (no contacts, no gravity; internal speeds 1 cm/s) spun up
    at a constant rate gains exactly rate * dt of angular momentum per step
    (float64: 1e-10 relative after 200 steps) and keeps its linear momentum.
    In float32 each step's velocity increment (here 1.5e-6 m/s) is rounded at
    the velocities' resolution (5e-10 m/s at 1 cm/s): observed 1.4e-6 relative
    (spheres) and 1.4e-5 (dumbbells); at 100 times smaller increments 0.16%
    and 0.9% (docs/rubble_piles.md)."""
    sim = jd.pile_at_rest(_cloud(np.repeat(np.arange(12), 2) if aggregates else None))
    rate = np.array([1.0, -2.0, 2.0]) * 1e-4
    sim = jd.with_spin_up(sim, rate)
    out = jd.advance(sim, 200)
    st = out.state
    com = np.asarray(pile_frame(st)[0])
    gained = np.asarray(st.angular_momentum(com), np.float64)
    tol = 1e-10 if dtype == "float64" else 1e-4
    np.testing.assert_allclose(gained, 200 * 1e-4 * rate, rtol=0, atol=tol * 200e-4 * 3e-4)
    assert np.abs(np.asarray(st.momentum())).max() < (1e-12 if dtype == "float64" else 1e-7)


def test_spin_up_scalar_rate_is_about_the_axis_of_largest_moment(x64):
    sim = jd.pile_at_rest(_cloud())
    _, _, inertia = pile_frame(sim.state)
    axis = np.linalg.eigh(np.asarray(inertia))[1][:, 2]
    rate = np.asarray(jd.with_spin_up(sim, 3e-6).params.spin_up)
    assert abs(abs(rate @ axis) - 3e-6) < 1e-18
    assert not jd.with_spin_up(sim, 0.0).system.spin_up
    with pytest.raises(jd.InputError, match="spin-up rate"):
        jd.with_spin_up(sim, [1.0, np.nan, 0.0])


def _frame(sim, encounter):
    return jd.with_encounter(sim, encounter)


def test_single_particle_feels_the_difference_of_point_mass_fields(x64):
    """At the start of a flyby (clock 0, pile at R(-t_peri)), a particle 300 m from
    the frame's centre accelerates by -GM [(R+x)/|R+x|^3 - R/|R|^3]."""
    enc = jd.flyby(GM_EARTH, 1.2 * R_EARTH, 3000.0, start=5 * R_EARTH)
    x = np.array([300.0, -100.0, 50.0])
    sim = jd.Simulation.create([x], 1.0, density=RHO, material=jd.Material(k_n=1e3), dt=0.1)
    sim = _frame(sim, enc).initialized()
    R = np.asarray(hyperbolic_orbit(GM_EARTH, enc.q, enc.v_inf, -enc.t_peri)[0])
    assert np.linalg.norm(R) == pytest.approx(5 * R_EARTH, rel=1e-9)
    r = R + x
    expected = -GM_EARTH * (r / np.linalg.norm(r) ** 3 - R / np.linalg.norm(R) ** 3)
    np.testing.assert_allclose(np.asarray(sim.state.acc)[0], expected, rtol=1e-6)


def test_pair_at_pericentre_is_stretched_by_2GMd_over_r3(x64):
    """Two spheres d = 100 m apart along the planet's direction at the moment of
    pericentre separate at 2 G M d / q^3 (first order in d / q)."""
    q, d = 1.2 * R_EARTH, 100.0
    enc = jd.Encounter(GM=GM_EARTH, q=q, v_inf=3000.0, t_peri=0.0)
    pos = [[0.5 * d, 0, 0], [-0.5 * d, 0, 0]]
    sim = jd.Simulation.create(pos, 1.0, density=RHO, material=jd.Material(k_n=1e3), dt=0.1)
    acc = np.asarray(_frame(sim, enc).initialized().state.acc)
    assert (acc[0] - acc[1])[0] == pytest.approx(2 * GM_EARTH * d / q**3, rel=1e-4)


def test_far_from_the_planet_the_frame_changes_nothing(dtype):
    """A small cloud 1e4 Earth radii from an Earth-mass planet: 500 steps in the
    free-falling frame equal 500 steps without the planet, to round-off of the
    positions (the tidal acceleration there is ~1e-12 of the cloud's speeds per step)."""
    sim = _cloud(spin=1.0)
    enc = jd.flyby(GM_EARTH, 1e4 * R_EARTH, 3000.0, start=2e4 * R_EARTH)
    plain = jd.advance(sim, 500).state
    framed = jd.advance(_frame(sim, enc), 500).state
    eps = np.finfo(np.dtype(dtype)).eps
    np.testing.assert_allclose(
        np.asarray(framed.pos), np.asarray(plain.pos), rtol=0, atol=50 * eps * 5.0
    )


def test_flyby_refuses_bad_geometry():
    with pytest.raises(jd.InputError, match="beyond the pericentre"):
        jd.flyby(GM_EARTH, 2 * R_EARTH, 3000.0, start=R_EARTH)
    with pytest.raises(jd.InputError, match="v_inf"):
        jd.flyby(GM_EARTH, 2 * R_EARTH, -1.0, start=5 * R_EARTH)


def test_load_pile_from_a_snapshot(tmp_path, x64):
    """A saved self-gravitating pile loads at rest; a folder without snapshots and
    a run without self-gravity are refused with the fix."""
    sim = _cloud(self_gravity=True, G=1.0, spin=1.0)
    jd.save_simulation(tmp_path / "snap_000000000.h5", sim)
    with pytest.raises(jd.InputError, match="not settled"):
        jd.load_pile(tmp_path)  # one snapshot cannot show the energy has stopped falling
    pile = jd.load_pile(tmp_path, require_settled=False)
    np.testing.assert_array_equal(
        np.asarray(jd.load_pile(tmp_path / "snap_000000000.h5").state.pos),
        np.asarray(pile.state.pos),
    )  # a snapshot file is taken as it is
    assert np.abs(np.asarray(pile.state.momentum())).max() < 1e-12
    np.testing.assert_allclose(_pairwise(pile.state), _pairwise(sim.state), atol=1e-12)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(jd.InputError, match="jaxdem run collapse"):
        jd.load_pile(empty)
    plain = tmp_path / "plain"
    plain.mkdir()
    jd.save_simulation(plain / "snap_000000000.h5", _cloud())
    with pytest.raises(jd.InputError, match="no self-gravity"):
        jd.load_pile(plain)
    assert math.isfinite(float(pile.state.kinetic_energy()))


def test_settled_rule():
    """Settled: kinetic energy fell by less than 20% over the last two snapshot
    intervals, or is at the floor; still falling (or too few snapshots) is not."""
    assert not jd.is_settled([10.0, 5.0], -1.0)
    assert not jd.is_settled([10.0, 5.0, 2.0, 1.0], -1.0)  # halving: still falling
    assert jd.is_settled([10.0, 1.0, 0.9, 0.85], -1.0)
    assert jd.is_settled([10.0, 1.0, 1.2, 0.95], -1.0)  # fluctuating at a floor
    assert jd.is_settled([1.0, 1e-3, 1e-6, 1e-10], -1.0)  # below 1e-9 |E_pot|
    assert not jd.is_settled([1.0, 1e-3, 1e-6, 1e-8], -1.0)


def test_load_pile_refuses_a_pile_still_settling(tmp_path, x64):
    """A folder whose last three snapshots show the kinetic energy still halving is
    refused, naming the rule and the resume command; slowed to a floor, accepted."""
    sim = _cloud(self_gravity=True, G=1.0)

    def save(i, scale):
        st = dataclasses.replace(sim.state, vel=sim.state.vel * scale, step_count=i)
        jd.save_simulation(tmp_path / f"snap_{i:09d}.h5", dataclasses.replace(sim, state=st))

    for i, scale in enumerate((1.0, 0.7, 0.4)):
        save(i, scale)
    with pytest.raises(jd.InputError, match="not settled.*--resume"):
        jd.load_pile(tmp_path)
    save(3, 0.39)
    save(4, 0.39)
    assert jd.load_pile(tmp_path).state.n == sim.state.n
