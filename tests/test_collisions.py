"""Closed-form checks of whole collisions (docs/model.md), run through the engine.

Each test scans the step once (``conftest.rollout``), records positions,
velocities and spins at every step and finds the events (contact start and
end, apexes, the onset of rolling, stopping) in numpy by linear
interpolation between steps. Every test runs in float32 and float64 (the
slow stiff bounce in float64 only, see there).

Set-up shared by most tests: a sphere of radius 1 cm and density 2700 kg/m^3
(m = 11.3 g), k_n = 2.827e5 N/m unless stated, so that the contact duration
tau ~ 0.6 ms, and dt a fixed fraction of tau. Tolerances are stated (and
justified) in each test; the physics targets are those of the brief, met with
margins from 2x to over 1000x (the observed errors are quoted).

Simulations that only differ in values share one compilation (the whole step
is traced with the material, dt and gravity as arguments, and ``rollout``
scans in chunks of 1000 steps), which is why all single-sphere tests use one
structure, ``_one_sphere``: rolling and twisting sliders on, with mu_r = 0 or
mu_t = 0 (a zero cap: no moment) where a test does not want them.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import CHUNK, rollout, zero_crossing

import jaxdem as jd

S = 0.01  # radius [m]
RHO = 2700.0  # density [kg/m^3]
MASS = 4.0 / 3.0 * math.pi * RHO * S**3  # [kg]
K_N = 2.827e5  # [N/m]
G = 9.81  # [m/s^2]


def _floor(mat):
    return jd.plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], mat)


def _state_mass(sim):
    return np.asarray(sim.state.mass, np.float64)


def _one_sphere(
    dtype,
    mat,
    pos,
    *,
    dt,
    velocity=(0.0, 0.0, 0.0),
    spin=(0.0, 0.0, 0.0),
    gravity=(0.0, 0.0, -G),
    friction="cundall",
    clip=False,
):
    """One sphere above the floor z = 0 (the shared single-sphere structure)."""
    return jd.Simulation.create(
        [list(pos)],
        S,
        density=RHO,
        velocities=[list(velocity)],
        spins=[list(spin)],
        material=mat,
        walls=_floor(mat),
        gravity=gravity,
        dt=dt,
        dtype=dtype,
        model=jd.ContactModel(friction=friction, clip_attractive=clip, rolling=True, twisting=True),
        neighbors=jd.NeighborSearch(backend="brute"),
        # sliders with zero caps where mu_r or mu_t is 0
    )


# --- 1. head-on binary collision --------------------------------------------------
# With the plain law (ContactModel(onset="step")) the dashpot force jumps from 0 to
# C_n |u_n| when a contact starts and back when it ends, and an explicit step
# cannot place that jump inside the step: the returned e then carries an O(dt)
# error that depends on where the contact starts and ends between two steps (the
# "step phase"). Measured worst case over phases at dt = tau/200: 1.3% (e_n = 0.2),
# 0.56% (0.5), 0.18% (0.8), 2e-5 (1.0), halving with dt; averaged over phases it
# is O(dt^2) (~1e-4). The default law (onset="resolved") weights the dashpot by the
# part of the step spent in contact, and the worst case becomes O(dt^2) too:
# 0.028% (e_n = 0.2), 0.012% (0.5), 0.005% (0.8) at tau/200.
# (When tau/dt is an integer the start and end errors cancel exactly, which
# hides the effect: the set-ups below use tau/dt = N + 0.37.)

N_HEAD_ON = 1000  # steps per head-on run (one compiled chunk)
R_PAIR = 2.5 * S  # radius of the head-on spheres: the pair structure of test_contact_laws.py


def _head_on(dtype, e_n, steps_per_tau, phase, onset="resolved"):
    """Equal spheres at relative speed 1 m/s; returns (e_out, t_contact / tau)."""
    r = R_PAIR
    mat = jd.Material(k_n=K_N, e_n=e_n, mu_s=0.0)
    mu = 0.5 * 4.0 / 3.0 * math.pi * RHO * r**3
    tau = float(jd.contact_duration(K_N, e_n, mu))
    dt = tau / steps_per_tau
    v = 1.0
    gap = (10.0 + phase) * v * dt  # contact starts `phase` of a step after step 10
    sim = jd.Simulation.create(
        [[-r - gap / 2, 0.0, 0.0], [r + gap / 2, 0.0, 0.0]],
        r,
        density=RHO,
        velocities=[[v / 2, 0.0, 0.0], [-v / 2, 0.0, 0.0]],
        material=mat,
        dt=dt,
        dtype=dtype,
        model=jd.ContactModel(rolling=True, twisting=True, onset=onset),
        neighbors=jd.NeighborSearch(
            backend="brute"
        ),  # zero caps (mu_r = mu_t = 0): the shared pair structure
    )
    m = _state_mass(sim)
    tau = float(jd.contact_duration(K_N, e_n, m[0] * m[1] / (m[0] + m[1])))
    assert 20 + 1.1 * tau / dt < N_HEAD_ON
    sim, rec = rollout(sim, N_HEAD_ON)
    pos, vel, t = (rec[k].astype(np.float64) for k in ("pos", "vel", "time"))
    overlap = 2 * r - (pos[:, 1, 0] - pos[:, 0, 0])
    assert overlap[-1] < 0 and overlap.max() > 0
    t_start = zero_crossing(t, -overlap)
    t_end = zero_crossing(t[t > t_start], overlap[t > t_start])
    # Isolated pair: momentum stays zero (up to round-off of m v).
    p = (m[:, None] * vel[-1]).sum(axis=0)
    assert np.abs(p).max() < 100 * np.finfo(dtype).eps * m[0] * v
    e_out = (vel[-1, 1, 0] - vel[-1, 0, 0]) / v  # incoming relative velocity: -v
    return e_out, (t_end - t_start) / tau


@pytest.mark.parametrize("e_n", [0.2, 0.5, 0.8, 1.0])
def test_head_on_collision_restitution_and_duration(dtype, e_n):
    """Two equal spheres (radius 2.5 cm), no friction, no gravity, four step phases.

    Targets: returned e within 0.5% of e_n, contact duration within 1% of
    tau = pi / sqrt(k/mu - (C_n/2mu)^2) with the reduced mass mu = m/2.
    dt = tau/800 keeps the O(dt) step-phase error (above) inside 0.5% for
    e_n = 0.2 (worst case 0.33%); observed here: |e/e_n - 1| <= 2.5e-3 (e_n = 0.2),
    1.1e-3 (0.5), 3.5e-4 (0.8), 3e-5 (1.0); |t_c/tau - 1| <= 7e-5. Contact start
    and end are the zero crossings of the overlap, interpolated linearly
    between steps.
    """
    for phase in (0.1, 0.35, 0.6, 0.85):
        e_out, duration = _head_on(dtype, e_n, 800.37, phase)
        assert abs(e_out / e_n - 1) < 5e-3, (phase, e_out)
        assert abs(duration - 1) < 1e-2, (phase, duration)


@pytest.mark.parametrize("onset, order", [("resolved", 2), ("step", 1)])
def test_head_on_restitution_error_order_in_dt(dtype, onset, order):
    """At the brief's dt = tau/200 the returned e of a single collision depends on
    the step phase: for e_n = 0.5 it stays within 1% (plain law, observed 0.45% over
    these 8 phases; resolved onset 0.012%), averages to e_n within 0.05% over the
    phase, and the worst case falls as dt^order with dt: ratio 2.0 for the plain
    law (accepted 1.6-2.5), 4.0 for the resolved onset (accepted 3.2-5)."""
    phases = np.linspace(0.05, 0.95, 8)
    worst, mean = {}, {}
    for n_tau in (200.37, 400.37):
        err = np.array([_head_on(dtype, 0.5, n_tau, ph, onset)[0] / 0.5 - 1 for ph in phases])
        worst[n_tau], mean[n_tau] = np.abs(err).max(), err.mean()
    assert worst[200.37] < (1e-2 if order == 1 else 3e-4), worst
    assert abs(mean[200.37]) < 5e-4
    ratio = worst[200.37] / worst[400.37]
    assert (1.6 < ratio < 2.5) if order == 1 else (3.2 < ratio < 5.0), worst


# --- 2. bouncing on a plane -------------------------------------------------------


@pytest.mark.parametrize(
    "e_n,steps_per_tau,bounces,tol",
    # e_n = 0.5 runs in the slow job, here and stiffer below
    [(0.8, 100.37, 3, 1e-2), pytest.param(0.5, 200.37, 2, 2e-2, marks=pytest.mark.slow)],
    ids=["e0.8", "e0.5"],
)
def test_bounce_heights_on_a_plane(dtype, e_n, steps_per_tau, bounces, tol):
    """Dropped from h_0 - s = 2 cm onto a frictionless plane: the apexes follow
    h_k - s = e_n^(2k) (h_0 - s).

    Stiff spring k_n = 2.827e6 N/m (peak overlap 0.4% of s at 0.63 m/s). The
    apex of each flight is exact from the last rising step, z + v_z^2 / (2g).
    (The sphere is launched upwards from the floor with sqrt(2 g h_0).)
    Error budget of h_k - s (relative, twice the sum of the per-bounce errors of e):
    - O(dt) step-phase error of e (test above): worst case 0.37% per bounce for
      e_n = 0.8 at tau/100, 0.56% for e_n = 0.5 at tau/200;
    - gravity acting during the contact lowers e by ~0.1 (e_n = 0.8) or ~0.4
      (e_n = 0.5) times g tau / v_impact (measured; 0.3% -> 0.6% from bounce 1 to 2),
      a physical effect of soft contacts that the closed form ignores.
    Tolerances: 1% (e_n = 0.8, 3 bounces; observed <= 0.30%) and 2% (e_n = 0.5,
    2 bounces; observed +0.54%, -0.40% in float64, -0.89%, -0.40% in float32).
    A stiffer, finer slow variant below checks e_n = 0.5 over 3 bounces at 1%.
    """
    _bounce(dtype, 2.827e6, e_n, steps_per_tau, bounces, tol)


@pytest.mark.slow
def test_bounce_heights_on_a_plane_stiff(x64):
    """k_n = 2.827e7 (g tau / v 3x smaller), dt = tau/400: e_n = 0.5, 3 bounces, 1%
    (observed -0.44%, -0.88%, -0.63%). float64 only: with dt = 1.6e-7 s a float32
    position gains ~50 ulps per step and the flights are off by 1.4% from rounding."""
    _bounce(x64, 2.827e7, 0.5, 400.37, 3, 1e-2)


def _bounce(dtype, k_n, e_n, steps_per_tau, bounces, tol):
    # Launched upwards at sqrt(2 g h0) from one step's travel above the touching
    # position (outside the law's onset zone of half a step): flight 0 has its
    # apex at h0 + that lift, then it bounces. (Starting in contact range keeps
    # the structure, hence the compilation, of the other floor tests.)
    mat = jd.Material(k_n=k_n, e_n=e_n, mu_s=0.0)
    dt = float(jd.contact_duration(k_n, e_n, MASS)) / steps_per_tau
    fall = math.sqrt(2 * 0.02 / G)
    lift = G * fall * dt
    h0 = 0.02 + lift
    flights = fall * 2 * (1 + sum(e_n**k for k in range(1, bounces + 1)))
    n_steps = CHUNK * (int(flights / dt) // CHUNK + 1)
    sim = _one_sphere(dtype, mat, (0.0, 0.0, S + lift), dt=dt, velocity=(0.0, 0.0, G * fall))
    sim, rec = rollout(sim, n_steps)
    z = rec["pos"][:, 0, 2].astype(np.float64)
    vz = rec["vel"][:, 0, 2].astype(np.float64)
    apex = np.nonzero((vz[:-1] > 0) & (vz[1:] <= 0))[0][: bounces + 1]
    assert apex.size == bounces + 1
    heights = z[apex] + vz[apex] ** 2 / (2 * G) - S
    # Ballistic flight 0. In float32 the position update z += dt v adds ~300 ulps
    # per step and its rounding accumulates over the 6e4 steps of the flight:
    # 0.03% (dt = tau/100) to 0.14% (tau/200) of h_0, against 1e-9 in float64.
    assert abs(heights[0] / h0 - 1) < (1e-6 if dtype == np.float64 else 3e-3), heights[0]
    expected = h0 * e_n ** (2 * np.arange(1, bounces + 1))
    rel = heights[1:] / expected - 1
    assert np.abs(rel).max() < tol, rel
    assert float(sim.state.diagnostics.max_overlap) < 0.01


# --- shared set-up: one sphere resting on the floor -------------------------------

N_FLOOR = 18_000  # steps of the floor tests below (0.23 s at tau/50)


def _on_floor(dtype, mat, *, velocity=(0.0, 0.0, 0.0), spin=(0.0, 0.0, 0.0), friction="cundall"):
    """A sphere at its static overlap m g / k_n on the floor, dt = tau/50."""
    dt = float(jd.contact_duration(K_N, mat.e_n, MASS)) / 50
    pos = (0.0, 0.0, S - MASS * G / K_N)
    return _one_sphere(dtype, mat, pos, dt=dt, velocity=velocity, spin=spin, friction=friction)


# --- 3. sliding to rolling --------------------------------------------------------


@pytest.mark.parametrize(
    "friction,e_t",
    [
        ("cundall", 1.0),
        ("cundall", 0.5),
        # Its own compilation (the rule is static); the law-level tests in
        # test_contact_laws.py cover the reset rule in the default suite.
        pytest.param("reset", 0.5, marks=pytest.mark.slow),
    ],
    ids=str,
)
def test_sliding_sphere_starts_rolling(dtype, friction, e_t):
    """Launched at u0 = 1 m/s without spin, mu_s = 0.5: kinetic friction mu_s m g
    slows it and spins it up until v = s w at t = 2 u0 / (7 mu_s g) = 58.2 ms,
    speed 5 u0 / 7; then it rolls on.

    Tolerance 1% on both (the brief's). Observed: <= 0.1% on t (the tangential
    spring has to load before the force reaches the cap, a delay of ~k_t-period)
    and <= 0.04% on the speed.

    'reset' needs e_t < 1: with that rule the sliding force is min(mu_s|F_N|, C_t|u_t|),
    and C_t = 0 for e_t = 1 (no kinetic friction at all; see the report).
    """
    u0, mu_s = 1.0, 0.5
    mat = jd.Material(k_n=K_N, e_n=0.5, e_t=e_t, mu_s=mu_s)
    sim = _on_floor(dtype, mat, velocity=(u0, 0.0, 0.0), friction=friction)
    sim, rec = rollout(sim, N_FLOOR)
    t = rec["time"].astype(np.float64)
    v = rec["vel"][:, 0, 0].astype(np.float64)
    w = rec["spin"][:, 0, 1].astype(np.float64)
    slip = v - S * w
    t_roll = 2 * u0 / (7 * mu_s * G)
    assert t[-1] > 2 * t_roll
    t_c = zero_crossing(t, slip)
    v_c = np.interp(t_c, t, v)
    assert abs(t_c / t_roll - 1) < 1e-2, (t_c, t_roll)
    assert abs(v_c / (5 * u0 / 7) - 1) < 1e-2, v_c
    # Rolling without slip from then on, at constant speed.
    later = t > 1.2 * t_roll
    assert np.abs(slip[later]).max() < 1e-2 * u0
    np.testing.assert_allclose(v[later], 5 * u0 / 7, rtol=1e-2)


# --- 4. oblique impact on a wall --------------------------------------------------


@pytest.mark.parametrize("e_n", [1.0, 0.8, 0.5])
def test_oblique_impact_gross_sliding(dtype, e_n):
    """Speed 1 m/s at 60 deg from the normal, mu = 0.1, no gravity:
    tan(60) = 1.73 > (7/2) mu (1 + e) (<= 0.7), so the sphere slides through the
    whole contact and leaves with v_t' = v_t - mu (1 + e) v_n and spin
    w' = (5/2) mu (1 + e) v_n / s about n x t_hat (the rolling sense).

    e is the measured restitution -v_n'/v_n. The tangential direction is
    oblique to the axes, t_hat = (cos 30, sin 30, 0), to test the vector law.
    Stiff k_n = 2.827e7 N/m: the lever arm of the friction is the distance to
    the wall, s - x, which shortens the torque by (pi/4) x_max/s ~ 0.08%.

    Tolerances on |change of v_t| and on w': 0.5% for e = 1; 2% for e < 1 (observed
    1.2% at e = 0.5, 0.07% at e = 0.8) where the dashpot makes F_N jump to C_n v_n
    at first touch and the tangential spring needs ~mu C_n v_n / (k_t v_t) to load
    up to the cap (less impulse). The attractive dashpot tail is clipped
    (clip_attractive=True; no effect at e = 1): without clipping, friction mu |F_N|
    also acts while the contact pulls, which breaks the closed form by +5.5% at
    e = 0.5 and +0.8% at e = 0.8.
    """
    k_n, mu_s, theta, v = 2.827e7, 0.1, math.radians(60.0), 1.0
    t_hat = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    v_n, v_t = v * math.cos(theta), v * math.sin(theta)
    mat = jd.Material(k_n=k_n, e_n=e_n, mu_s=mu_s)
    dt = float(jd.contact_duration(k_n, e_n, MASS)) / 200
    gap = 10.5 * v_n * dt
    velocity = v_t * t_hat + np.array([0.0, 0.0, -v_n])
    sim = _one_sphere(
        dtype,
        mat,
        (0.0, 0.0, S + gap),
        dt=dt,
        velocity=velocity,
        gravity=(0.0, 0.0, 0.0),
        clip=True,
    )
    sim, rec = rollout(sim, 240)
    vel = rec["vel"][-1, 0].astype(np.float64)
    spin = rec["spin"][-1, 0].astype(np.float64)
    assert rec["pos"][-1, 0, 2] > S  # it has left the wall
    e = vel[2] / v_n
    if e_n == 1.0:  # float32: rounding of z (ulp 1e-9 m) over 200 steps of 1.6e-7 m
        assert abs(e - 1.0) < (1e-4 if dtype == np.float64 else 1e-3)
    assert 7 / 2 * mu_s * (1 + e) < math.tan(theta)
    dv_t_expected = -mu_s * (1 + e) * v_n * t_hat
    spin_expected = 2.5 * mu_s * (1 + e) * v_n / S * np.cross([0.0, 0.0, 1.0], t_hat)
    tol = 5e-3 if e_n == 1.0 else 2e-2
    dv_t = vel - v_t * t_hat
    dv_t[2] = 0.0
    np.testing.assert_allclose(
        dv_t, dv_t_expected, rtol=0, atol=tol * np.linalg.norm(dv_t_expected)
    )
    np.testing.assert_allclose(
        spin, spin_expected, rtol=0, atol=tol * np.linalg.norm(spin_expected)
    )
    # Still sliding forwards at separation (gross sliding): contact-point velocity along +t_hat.
    slip = vel + np.cross(spin, [0.0, 0.0, -S])
    assert np.dot(slip, t_hat) > 0


# --- 5. static friction on an incline ---------------------------------------------


def _tilted(sim, tan_alpha, dtype):
    a = math.atan(tan_alpha)
    g = jnp.asarray([G * math.sin(a), 0.0, -G * math.cos(a)], dtype)
    return dataclasses.replace(sim, params=eqx.tree_at(lambda p: p.gravity, sim.params, g))


def _incline_sim(dtype, backend="brute"):
    """A sphere on the floor plus a far-away particle thrown upwards: its motion
    trips the skin criterion, so the neighbour lists are rebuilt (and the
    contact history remapped) every ~1 mm of its flight. The fast variant uses
    the brute-force search (quicker to compile), the slow one the default cell
    backend.

    mu_s = 0.5 and rolling resistance mu_r beta = 0.5 = mu_s: a free sphere does
    not need to slide to move, it rolls (a ball on an incline rolls without
    slipping while mu_s > (2/7) tan(alpha)); with a rolling-moment cap of
    mu_r beta s |F_N| it holds while tan(alpha) < mu_r beta. With mu_r beta = mu_s
    the single threshold is atan(mu_s). e_t = 0.5 damps the tangential spring.
    """
    mat = jd.Material(k_n=K_N, e_n=0.5, e_t=0.5, mu_s=0.5, mu_r=1.0, beta=0.5)
    sim = jd.Simulation.create(
        [[0.0, 0.0, S - MASS * G / K_N], [0.5, 0.0, 0.5]],
        S,
        density=RHO,
        velocities=[[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]],
        material=mat,
        walls=_floor(mat),
        gravity=(0.0, 0.0, -G),
        dt=2.5e-6,
        dtype=dtype,
        neighbors=jd.NeighborSearch(backend=backend),
    )
    return rollout(sim, 2000)[0]  # settle under normal gravity


@pytest.mark.parametrize(
    "n_steps,backend", [(20_000, "brute"), pytest.param(100_000, "cell", marks=pytest.mark.slow)]
)
def test_static_friction_holds_below_friction_angle(dtype, n_steps, backend):
    """tan(alpha) = 0.4 < mu_s = 0.5: after the elastic response to the tilt has
    died out (20000 steps) the sphere stays put for n_steps more steps
    (1e5 in the slow variant) while the neighbour list is rebuilt hundreds of times.

    Bound: displacement below 1e-6 s over the run, in both dtypes (the brief's
    bound, also met in float32). Observed: 2.2e-9 s (float64) and 2.4e-9 s
    (float32), in 2e4 steps with 64 rebuilds (brute) and in 1e5 steps with 247
    rebuilds (cell), all of it the tail of the tilt transient; over the second
    half of the run the sphere does not move at all (0 in both dtypes). The
    second bound (late drift) leaves float32 ~10 ulps of the coordinate.
    """
    sim = _incline_sim(dtype, backend)
    sim, _ = rollout(_tilted(sim, 0.4, dtype), 20_000)
    x_ref = np.asarray(sim.state.pos[0], np.float64)
    builds = int(sim.state.nbrs.n_builds)
    sim, rec = rollout(sim, n_steps)
    assert not bool(sim.state.nbrs.overflow)
    assert int(sim.state.nbrs.n_builds) - builds > n_steps / 1000  # rebuilds happened
    disp = np.abs(rec["pos"][:, 0].astype(np.float64) - x_ref).max() / S
    assert disp < 1e-6, disp
    late = rec["pos"][n_steps // 2 :, 0].astype(np.float64)
    late_drift = np.abs(late - late[0]).max() / S
    assert late_drift < (1e-9 if dtype == np.float64 else 1e-6), late_drift
    assert int(sim.state.diagnostics.n_wall_contacts) == 1


def test_sliding_above_friction_angle(dtype):
    """tan(alpha) = 0.7 > mu_s: the sphere slides down with a = g (sin a - mu_s cos a)
    (the rolling-moment cap mu_r beta s F_N = mu_s s F_N balances the friction
    torque, so it does not spin up). Tolerance 1% (observed 1e-9 relative)."""
    sim = _tilted(_incline_sim(dtype), 0.7, dtype)
    sim, rec = rollout(sim, 20_000)
    t = rec["time"].astype(np.float64)
    vx = rec["vel"][:, 0, 0].astype(np.float64)
    a = math.atan(0.7)
    expected = G * (math.sin(a) - 0.5 * math.cos(a))
    later = slice(5000, None)  # after the tangential spring has loaded
    slope = np.polyfit(t[later], vx[later], 1)[0]
    assert abs(slope / expected - 1) < 1e-2, (slope, expected)
    assert np.ptp(rec["pos"][:, 0, 2]) < 1e-3 * S  # stays on the plane


# --- 7. rolling and twisting resistance -------------------------------------------


@pytest.mark.parametrize("mu_r", [0.1, 0.0])
def test_rolling_resistance_stops_a_rolling_sphere(dtype, mu_r):
    """A sphere rolling without slip at v0 = 5 cm/s, rolling friction mu_r = 0.1,
    beta = 0.5. While it rolls, the rolling spring-dashpot sits at its cap
    M = mu_r beta R* F_N with R* = s (wall) and F_N = m g. Friction F (at the
    contact, arm s) and M both act; no slip (a = s dw/dt):
        m a = F,   I dw/dt = -s F - M   =>   a = -M s / (I + m s^2) = -(5/7) mu_r beta g,
    so it stops after t = v0 / |a| = 0.143 s, d = v0^2 / (2|a|) = 3.57 mm.

    Tolerance 2% on both (the brief asks ~10%; observed 5e-5). After stopping it
    rocks on the rolling spring with |v| < 1% v0. Without resistance (mu_r = 0)
    it rolls on at v0 (within 0.1%).
    """
    v0, beta = 0.05, 0.5
    mat = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5, mu_r=mu_r, beta=beta)
    sim = _on_floor(dtype, mat, velocity=(v0, 0.0, 0.0), spin=(0.0, v0 / S, 0.0))
    sim, rec = rollout(sim, N_FLOOR)
    t = rec["time"].astype(np.float64)
    x = rec["pos"][:, 0, 0].astype(np.float64)
    v = rec["vel"][:, 0, 0].astype(np.float64)
    if mu_r == 0.0:
        np.testing.assert_allclose(v, v0, rtol=1e-3)
        return
    decel = 5.0 / 7.0 * mu_r * beta * G
    t_stop, d_stop = v0 / decel, v0**2 / (2 * decel)
    assert t[-1] > 1.3 * t_stop
    t_c = zero_crossing(t, v)
    assert abs(t_c / t_stop - 1) < 2e-2, (t_c, t_stop)
    assert abs(np.interp(t_c, t, x) / d_stop - 1) < 2e-2
    assert np.abs(v[t > 1.1 * t_stop]).max() < 1e-2 * v0
    assert abs(x[-1] / d_stop - 1) < 2e-2


@pytest.mark.parametrize("mu_t", [0.5, 0.0])
def test_twisting_resistance_stops_a_spinning_sphere(dtype, mu_t):
    """A sphere resting on the floor spins at w0 = 20 rad/s about the normal.
    Sliding friction cannot act (the contact point does not move); the twisting
    slider's cap M_t = mu_t beta R* mu_s F_N decelerates it uniformly:
    t_stop = I w0 / M_t = 65 ms. Tolerance 2% on t_stop (observed 3e-4); after it,
    |w| < 1% w0. Without twisting resistance the spin persists exactly (1e-6)."""
    w0, beta, mu_s = 20.0, 0.5, 0.5
    mat = jd.Material(k_n=K_N, e_n=0.5, e_t=0.5, mu_s=mu_s, mu_t=mu_t, beta=beta)
    sim = _on_floor(dtype, mat, spin=(0.0, 0.0, w0))
    sim, rec = rollout(sim, N_FLOOR)
    t = rec["time"].astype(np.float64)
    w = rec["spin"][:, 0, 2].astype(np.float64)
    if mu_t == 0.0:
        np.testing.assert_allclose(w, w0, rtol=1e-6)
        return
    inertia = float(sim.state.inertia[0])
    m = float(sim.state.mass[0])
    t_stop = inertia * w0 / (mu_t * beta * S * mu_s * m * G)
    assert t[-1] > 1.3 * t_stop
    assert abs(zero_crossing(t, w) / t_stop - 1) < 2e-2
    assert np.abs(w[t > 1.1 * t_stop]).max() < 1e-2 * w0
    np.testing.assert_allclose(rec["pos"][-1, 0, :2], 0.0, atol=1e-6 * S)
