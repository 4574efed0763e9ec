"""The Brazil nut scenario: rise-time measurement, shaken walls that keep their
contacts, and the scenario end to end on a tiny bed (jaxdem.scenarios.brazil_nut)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import jaxdem as jd
from jaxdem.scenarios.brazil_nut import rise_time

D = 0.005  # one grain diameter [m]


def test_rise_time_of_a_jump_is_one_cycle():
    h = np.r_[np.full(10, 0.015), np.full(15, 0.045)]
    r = rise_time(h, min_rise=D)
    assert r["rose"] and r["rise_cycles"] == 1
    assert (r["leave_cycle"], r["reach_cycle"]) == (10, 10)
    assert r["initial_height_m"] == pytest.approx(0.015)
    assert r["final_height_m"] == pytest.approx(0.045)


def test_no_rise_is_reported_as_such():
    rng = np.random.default_rng(0)
    h = 0.015 + 0.001 * rng.standard_normal(50)  # noise well below a grain diameter
    r = rise_time(h, min_rise=D)
    assert not r["rose"] and "rise_cycles" not in r


def test_noisy_linear_rise_measures_ninety_percent_of_the_climb():
    """Flat for 10 cycles, a linear climb over 20, flat for 20; noise of 3% of the rise:
    the 5%-95% rise time is 0.9 x 20 = 18 cycles, to a cycle or two."""
    rng = np.random.default_rng(1)
    k = np.arange(50)
    h = 0.015 + 0.03 * np.clip((k - 10) / 20, 0.0, 1.0) + 0.0009 * rng.standard_normal(50)
    r = rise_time(h, min_rise=D)
    assert r["rose"]
    assert abs(r["rise_cycles"] - 18) <= 2, r
    # a dip back below the low threshold before the climb moves the start, not a blip
    h2 = h.copy()
    h2[5] += 0.01
    assert rise_time(h2, min_rise=D)["leave_cycle"] == r["leave_cycle"]


def test_rise_time_needs_enough_cycles():
    with pytest.raises(jd.InputError, match="cycle averages"):
        rise_time([0.0, 0.01, 0.02], min_rise=D)


R = 0.003
RHO = 2700.0


@pytest.mark.slow  # ~1 min on one core: 20 cycles of a compiled step
def test_sphere_on_a_sideways_shaken_floor_moves_with_it():
    """Static friction holds a sphere on a floor shaken sideways at 0.3 g (mu_s = 0.5, no
    rolling resistance needed: the sphere is at rest on the floor, which carries it): over
    twenty cycles it follows the floor without slip or drift."""
    omega, gamma, g = 60.0, 0.3, 9.8
    amp = gamma * g / omega**2
    m = 4 / 3 * math.pi * R**3 * RHO
    k_n = 2e4
    mat = jd.Material(k_n=k_n, e_n=0.5, mu_s=0.5, mu_r=0.5)
    floor = jd.plane((0, 0, 0), (0, 0, 1), mat).oscillating((amp, 0, 0), omega)
    sim = jd.Simulation.create(
        [[0.0, 0.0, R - m * g / k_n]], R, density=RHO, velocities=[[amp * omega, 0, 0]],
        material=mat, walls=floor, gravity=(0, 0, -g), dt=2e-5,
    )  # fmt: skip
    period = 2 * math.pi / omega
    steps = int(round(period / 2e-5))
    xs, floors = [], []
    for _ in range(20):
        sim = sim.run(steps, chunk=steps, progress=False)
        t = float(sim.state.time)
        xs.append(float(sim.state.pos[0, 0]))
        floors.append(amp * math.sin(omega * t))
        assert int(sim.state.diagnostics.n_wall_contacts) == 1
    slip = np.asarray(xs) - np.asarray(floors)
    assert np.ptp(slip) < 0.02 * amp, slip  # no drift from cycle to cycle
    assert abs(slip[-1]) < 0.05 * amp


@pytest.mark.slow  # ~40 s on one core: 96 checked chunks
def test_shaken_column_keeps_every_grain_and_every_wall_contact():
    """Six spheres stacked in a narrow open box shaken at A w^2 / g = 3 for 6 cycles:
    no sphere leaves the box, the wall list never overflows, and every sphere that
    overlaps a wall is counted as a wall contact (none is lost between rebuilds, however
    fast the walls move)."""
    omega, gamma, g = 54.2, 3.0, 9.8
    amp = gamma * g / omega**2
    side = 2.6 * R
    sug = jd.suggest_parameters(R, density=RHO, v_max=2.0, e_n=0.5, steps_per_contact=25)
    mat = sug.material(mu_s=0.5)
    walls = jd.box((0, 0, 0), (side, side, 1.0), mat).oscillating((0, 0, amp), omega)
    z = R + 2.05 * R * np.arange(6)
    pos = np.c_[np.full(6, side / 2) + 0.01 * R * np.arange(6), np.full(6, side / 2), z]
    sim = jd.Simulation.create(pos, R, density=RHO, material=mat, walls=walls,
                               gravity=(0, 0, -g), dt=sug.dt)  # fmt: skip
    period = 2 * math.pi / omega
    every = int(round(period / sug.dt / 16))
    for _ in range(6 * 16):
        sim = sim.run(every, chunk=every, progress=False)
        st = sim.state
        assert not bool(st.nbrs.overflow)
        t = float(st.time)
        wall_pos = np.asarray(sim.params.walls.position(t), np.float64)
        normal = np.asarray(sim.params.walls.normal, np.float64)
        x = np.asarray(st.pos, np.float64) + np.asarray(st.pos_lo, np.float64)
        dist = x @ normal.T - np.sum(wall_pos * normal, axis=1)
        assert np.all(dist > 0), "a sphere left the box"
        touching = int(np.sum(dist < R))
        assert int(st.diagnostics.n_wall_contacts) == touching


@pytest.mark.slow  # about a minute: pour, settle and shake a tiny bed
def test_brazil_nut_scenario_end_to_end(tmp_path):
    out = tmp_path / "bn"
    s = jd.run_scenario("brazil-nut", out, n=120, box=0.03, intruder_radius=0.006, cycles=1,
                        samples=4, progress=False)  # fmt: skip
    assert s["n_spheres"] == 121 and s["n_grains"] == 120
    assert s["acceleration_ratio"] == pytest.approx(0.01 * 54.2**2 / 9.8)
    track = jd.read_track(out)
    assert len(track) == 5 and all(0 < e["intruder_m"] < 0.05 for e in track)
    assert (out / "brazil-nut.png").exists()
    jd.run_scenario("brazil-nut", tmp_path / "again", bed=str(out), cycles=1, samples=4,
                            progress=False)  # fmt: skip
    first = jd.read_track(out)[0]
    assert jd.read_track(tmp_path / "again")[0]["intruder_m"] == pytest.approx(first["intruder_m"])
    with pytest.raises(jd.InputError, match="intruder-radius"):
        jd.run_scenario("brazil-nut", tmp_path / "bad", intruder_radius=0.001)
    assert not (tmp_path / "bad").exists()
