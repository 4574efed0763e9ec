"""The rubble-pile experiments as commands: progenitors made until settled, spin-up to
disruption, the flyby past the Earth (jaxdem.scenarios.spin_up, .tidal)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import jaxdem as jd
from jaxdem.scenarios._driver import run_scenario
from jaxdem.scenarios.tidal import R_EARTH, RHO_EARTH, distance_at, roche_distance

QUIET = dict(progress=False, vtk=False)


@pytest.fixture(scope="module")
def pile_file(tmp_path_factory):
    """A small settled progenitor (40 spheres), saved as one snapshot."""
    sim, info = jd.make_progenitor(40, seed=1)
    assert info["settled"]
    path = tmp_path_factory.mktemp("pile") / "snap_000000000.h5"
    jd.save_simulation(path, sim)
    return path


@pytest.mark.slow  # a progenitor (30 s) and a run each; the default suite stays < 10 min
def test_progenitor_is_settled_and_at_rest(pile_file):
    """The made pile stopped losing kinetic energy (the rule's own check) and is at rest:
    no momentum, no spin, centre at the origin."""
    pile = jd.load_pile(pile_file)
    st = pile.state
    scale = float(np.sum(np.asarray(st.mass)))
    assert np.abs(np.asarray(st.momentum())).max() < 1e-5 * scale
    shape = jd.bulk_shape(pile)
    assert shape.mass_fraction > 0.9  # a bound pile, not a cloud
    assert np.abs(shape.com).max() < 1e-3 * shape.bulk_radius
    assert 0.3 < shape.bulk_density / 2700.0 < 0.8  # a packing of spheres


@pytest.mark.slow  # a progenitor (30 s) and a run each; the default suite stays < 10 min
def test_spin_up_stops_at_disruption_and_resumes_bit_for_bit(pile_file, tmp_path):
    """A fast spin-up (0.5 critical spins per critical period from 0.9) stops at the
    first check where the bulk radius grew 5% or 5% of the mass was shed; the
    spin ratio is the remnant's measured period there over P_crit. A run cut short and resumed
    writes the same track, bit for bit."""
    opts = dict(pile=str(pile_file), start=0.9, rate=0.5, checks=10, **QUIET)
    full = run_scenario("spin-up", tmp_path / "full", **opts)
    track = jd.read_track(tmp_path / "full")
    over = [e["growth"] >= 0.05 or 1 - e["mass_fraction"] >= 0.05 for e in track]
    assert over[-1] and not any(over[:-1])  # stopped at the first check past a criterion
    assert full["disrupted"] or full["shed"]
    key = "critical_spin_ratio_percent" if full["disrupted"] else "shedding_spin_ratio_percent"
    assert full[key] == pytest.approx(100 * track[-1]["spin_ratio"])
    assert 50 < full[key] < 200
    # spin-up shortens the period while the pile holds together
    assert track[1]["period_s"] < track[0]["period_s"]
    assert (tmp_path / "full" / "spin-up.png").exists()
    assert (tmp_path / "full" / "pile.png").exists()  # before and after
    settings = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert settings["steps_run"] == track[-1]["step"]

    cut = track[len(track) // 2]["step"]
    run_scenario("spin-up", tmp_path / "cut", steps=cut, **opts)
    resumed = run_scenario("spin-up", resume=tmp_path / "cut", steps=full["steps_run"] * 2, **QUIET)
    assert jd.read_track(tmp_path / "cut") == track
    assert resumed[key] == full[key]


@pytest.mark.slow  # a progenitor (30 s) and a run each; the default suite stays < 10 min
def test_flyby_records_distance_and_outcome(pile_file, tmp_path):
    """The flyby passes pericentre at q (to the check spacing), normalises by the
    closed-form Roche distance and reports the outcome back at its start."""
    out = run_scenario(
        "tidal", tmp_path / "t", pile=str(pile_file), start=4.0, resolution=0.05, **QUIET
    )
    track = jd.read_track(tmp_path / "t")
    assert out["roche_m"] == pytest.approx(
        1.26 * R_EARTH * (RHO_EARTH / out["rho_bulk_kg_m3"]) ** (1 / 3), rel=1e-12
    )
    d = np.array([e["distance_m"] for e in track])
    q = 1.2 * R_EARTH
    assert d.min() >= q * (1 - 1e-9)
    assert d.min() <= q + 0.05 * out["roche_m"]  # a check within the spacing of pericentre
    assert d[0] == pytest.approx(4.0 * R_EARTH, rel=1e-6)
    assert d[-1] >= 0.99 * 4.0 * R_EARTH  # back out
    assert out["q_roche_percent"] == pytest.approx(100 * q / out["roche_m"])
    assert 0 < out["tidal_to_self_gravity_at_start"] < 0.2
    assert set(out["final"]) >= {"mass_fraction", "axes_m", "period_s"}
    if out["disrupted"]:
        assert out["disruption_ratio_percent"] >= 100 * q / out["roche_m"] * (1 - 1e-9)
    assert (tmp_path / "t" / "tidal.png").exists() and (tmp_path / "t" / "pile.png").exists()


def test_flyby_distance_matches_the_orbit(x64):
    from jaxdem.gravity.tidal import hyperbolic_orbit

    settings = {"q": 1.2, "v_inf": 6000.0, "t_peri_s": 3000.0}
    gm = 6.674e-11 * 5.972e24
    for t in (0.0, 1000.0, 3000.0, 5500.0):
        pos, _ = hyperbolic_orbit(gm, 1.2 * R_EARTH, 6000.0, t - 3000.0)
        assert distance_at(t, settings) == pytest.approx(float(np.linalg.norm(pos)), rel=1e-12)
    assert roche_distance(RHO_EARTH) == pytest.approx(1.26 * R_EARTH)


@pytest.mark.parametrize(
    ("name", "bad", "match"),
    [
        ("spin-up", {"rate": 0.0}, "--rate"),
        ("spin-up", {"start": 1.2, "max_spin": 1.0}, "--max-spin"),
        ("spin-up", {"n": 3}, "--n"),
        ("spin-up", {"shape": "blob"}, "blob"),
        ("tidal", {"start": 1.0}, "--start"),
        ("tidal", {"v_inf": -1.0}, "--v-inf"),
        ("tidal", {"threshold": math.nan}, "--threshold"),
    ],
)
def test_bad_experiment_settings_are_refused_before_any_work(tmp_path, name, bad, match):
    with pytest.raises(jd.InputError, match=match):
        run_scenario(name, tmp_path / "x", **bad, **QUIET)
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_pile_at_rest_keeps_its_radius_over_a_default_experiment():
    """With no spin-up and no planet, the default progenitor's bulk radius stays
    within 0.5% (the tidal threshold, the tighter of the two) over the length of
    the default spin-up (531,000 steps, 11.3 critical periods, measured to its
    disruption; the flyby is 83,603 steps), checked every critical period."""
    sim, _ = jd.make_progenitor()
    r0 = jd.bulk_shape(sim).bulk_radius
    p_crit = jd.bulk_shape(sim).critical_period
    k = sim.system.gravity.every
    chunk = k * max(1, round(p_crit / float(sim.params.dt) / k))
    for _ in range(11):
        sim = sim.run(chunk, chunk=chunk, progress=False)
        assert abs(jd.bulk_shape(sim).bulk_radius / r0 - 1) < 0.005
