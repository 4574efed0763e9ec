"""Walls: prescribed oscillation, a sphere riding / launched by a shaken floor,
momentum transfer from a moving wall, open and closed boxes (jaxdem.physics.walls).
"""

from __future__ import annotations

import functools
import math
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.01
RHO = 2700.0
MASS = 4.0 / 3.0 * math.pi * RHO * R**3
G = 9.81


# -- prescribed motion -----------------------------------------------------------------
def _oscillating_walls(kind):
    mat = jd.Material(k_n=1e4)
    if kind == "box":
        return jd.box((0, 0, 0), (0.1, 0.1, 0.2), mat).oscillating((0.0, 0.0, 0.01), 54.2), (
            (0.0, 0.0, 0.01),
            54.2,
            0.0,
        )
    amp, omega, phase = (0.003, -0.002, 0.001), 31.0, 0.7
    return jd.plane((0.0, 0.0, 0.05), (0, 1, 1), mat).oscillating(amp, omega, phase), (
        amp,
        omega,
        phase,
    )


@pytest.mark.parametrize("kind", ["box", "plane"])
def test_wall_motion_is_the_prescribed_sinusoid(kind):
    walls, (amp, omega, phase) = _oscillating_walls(kind)
    t = np.linspace(0.0, 0.5, 101)
    pos = np.stack([np.asarray(walls.position(ti)) for ti in t])  # (T, W, 3)
    vel = np.stack([np.asarray(walls.velocity(ti)) for ti in t])
    point = np.asarray(walls.point, np.float64)
    amp = np.asarray(amp, np.float64)
    arg = omega * t + phase
    expect_pos = point[None] + amp * np.sin(arg)[:, None, None]
    expect_vel = amp * omega * np.cos(arg)[:, None, None] + 0 * point[None]
    # exact up to the float32 rounding of the phase w t + phi (|w t| <= 27 rad here)
    tol = 8 * np.finfo(np.float32).eps * (1 + np.abs(arg).max())
    np.testing.assert_allclose(pos, expect_pos, rtol=0, atol=tol * (np.abs(point).max() + 1))
    np.testing.assert_allclose(vel, expect_vel, rtol=0, atol=tol * np.abs(amp).max() * omega)
    # velocity is the time derivative of position (autodiff, at a few times)
    for ti in (0.0, 0.123, 0.4):
        dpos = jax.jacfwd(walls.position)(jnp.asarray(ti))
        np.testing.assert_allclose(dpos, walls.velocity(ti), rtol=1e-5, atol=1e-7)
    # normals do not move
    np.testing.assert_array_equal(
        np.asarray(walls.normal), np.asarray(_oscillating_walls(kind)[0].normal)
    )


def test_oscillation_of_added_walls_is_per_wall():
    mat = jd.Material(k_n=1e4)
    floor = jd.plane((0, 0, 0), (0, 0, 1), mat).oscillating((0, 0, 0.01), 10.0)
    side = jd.plane((0.1, 0, 0), (-1, 0, 0), mat)
    walls = floor + side
    assert walls.count == 2
    v = np.asarray(walls.velocity(0.0))
    np.testing.assert_allclose(v[0], [0, 0, 0.1], rtol=1e-6)
    np.testing.assert_array_equal(v[1], 0.0)
    np.testing.assert_allclose(
        np.asarray(walls.position(math.pi / 20)), [[0, 0, 0.01], [0.1, 0, 0]]
    )


# -- one sphere and one moving wall ------------------------------------------------------
CHUNK = 500


@functools.partial(jax.jit, static_argnums=(2, 3))
def _rollout(state, params, system, n_steps: int):
    def body(s, _):
        s = jd.step(s, params, system)
        return s, (s.pos, s.vel, s.time, s.diagnostics.n_wall_contacts)

    return jax.lax.scan(body, state, None, length=n_steps)


def record(sim, n_steps):
    """Every step's ``pos (T, N, 3)``, ``vel``, ``time (T,)`` and wall-contact count."""
    assert n_steps % CHUNK == 0
    state, out = sim.state, []
    for _ in range(n_steps // CHUNK):
        state, rec = _rollout(state, sim.params, sim.system, CHUNK)
        out.append(jax.tree.map(np.asarray, rec))
    pos, vel, t, n_wall = (np.concatenate(x) for x in zip(*out, strict=True))
    return pos, vel, t.astype(np.float64), n_wall


def one_sphere_on(wall, pos, vel, *, gravity, dt, e_n=0.5, k_n=2e4):
    """A single sphere and a single (moving) plane: every test below shares one
    compilation (walls, material and gravity are traced parameters)."""
    mat = jd.Material(k_n=k_n, e_n=e_n, mu_s=0.5)
    point, normal, amp, omega, phase = wall
    walls = jd.plane(point, normal, mat).oscillating(amp, omega, phase)
    return jd.Simulation.create(
        np.asarray([pos], float),
        R,
        density=RHO,
        velocities=np.asarray([vel], float),
        material=mat,
        walls=walls,
        gravity=(0.0, 0.0, -gravity),
        dt=dt,
        neighbors=jd.NeighborSearch(skin=0.2 * R, capacity=2),
    )


def floor_ride(gamma, n_steps=4000, dt=4e-5):
    """A sphere at rest on a floor shaken vertically at 15.8 Hz with
    A w^2 = gamma g, started in its quasi-static equilibrium."""
    omega = 99.0
    amp = gamma * G / omega**2
    k_n = 2e4
    sag = MASS * G / k_n  # static overlap
    sim = one_sphere_on(
        ((0, 0, 0), (0, 0, 1), (0, 0, amp), omega, 0.0),
        (0.0, 0.0, R - sag),
        (0.0, 0.0, amp * omega),  # moving with the floor at t = 0
        gravity=G,
        dt=dt,
        k_n=k_n,
    )
    pos, vel, t, n_wall = record(sim, n_steps)
    floor = amp * np.sin(omega * t)
    floor_vel = amp * omega * np.cos(omega * t)
    floor_acc = -amp * omega**2 * np.sin(omega * t)
    return dict(
        pos=pos[:, 0], vel=vel[:, 0], t=t, n_wall=n_wall, floor=floor, floor_vel=floor_vel,
        floor_acc=floor_acc, amp=amp, omega=omega, sag=sag, k_n=k_n,
    )  # fmt: skip


def test_sphere_rides_gently_shaken_floor():
    """A w^2 = 0.5 g: the sphere never leaves the floor and follows it; the
    overlap is the quasi-static one, m (g + a_floor) / k (contact frequency
    13x the drive)."""
    r = floor_ride(gamma=0.5)
    assert r["t"][-1] > 2.5 * 2 * math.pi / r["omega"]  # 2.5 periods
    assert np.all(r["n_wall"] == 1), "lost contact with the floor"
    gap = r["pos"][:, 2] - r["floor"]
    expect = R - MASS * (G + r["floor_acc"]) / r["k_n"]
    settled = r["t"] > 2 * math.pi / r["omega"]  # after one period (start-up transient)
    err = np.abs(gap - expect)[settled]
    assert err.max() < 0.1 * r["sag"], (err.max(), r["sag"])
    np.testing.assert_allclose(
        r["vel"][settled, 2], r["floor_vel"][settled], atol=0.02 * r["amp"] * r["omega"]
    )
    # it moved with the full amplitude, not a fraction of it
    np.testing.assert_allclose(np.ptp(r["pos"][settled, 2]), 2 * r["amp"], rtol=0.02)
    np.testing.assert_allclose(r["pos"][:, :2], 0.0, atol=1e-9)


def test_sphere_is_launched_when_floor_acceleration_exceeds_g():
    """A w^2 = 2 g: the floor pulls away faster than gravity; the sphere
    leaves it near sin(wt) = 1/2 and flies above the floor's highest point."""
    r = floor_ride(gamma=2.0)
    n_wall = r["n_wall"]
    assert np.any(n_wall == 0), "never launched"
    first_flight = np.argmax(n_wall == 0)
    phase = (r["omega"] * r["t"][first_flight]) % (2 * math.pi)
    # take-off where -A w^2 sin(wt) = -g, i.e. wt = pi/6 (a contact of finite
    # stiffness lets go slightly later)
    assert math.pi / 6 <= phase < math.pi / 6 + 0.25, phase
    assert r["pos"][:, 2].max() > r["amp"] + R  # above the floor's top
    # free flight is ballistic: a = -g while clear of the floor (farther from it
    # than the contact law's onset zone, half a step's relative travel)
    dt = np.diff(r["t"]).mean()
    gap = r["pos"][:, 2] - r["floor"] - R
    free = gap > 0.5 * np.abs(r["vel"][:, 2] - r["floor_vel"]) * dt
    flying = np.nonzero(free[1:-1] & free[:-2] & free[2:])[0] + 1
    assert flying.size > 100
    acc = (r["vel"][flying + 1, 2] - r["vel"][flying - 1, 2]) / (2 * dt)
    np.testing.assert_allclose(acc, -G, rtol=1e-3)


@pytest.mark.parametrize("e_n", [0.3, 0.8, 1.0])
def test_moving_wall_kicks_resting_sphere(e_n):
    """A wall moving at V (infinite mass) hits a sphere at rest, no gravity:
    it leaves at (1 + e_n) V. The wall is an x-plane shaken slowly (w tau ~ 5e-3,
    so V is constant to 1e-5 during the contact)."""
    omega, speed = 2.0, 0.1
    amp = speed / omega
    sim = one_sphere_on(
        ((0, 0, 0), (1, 0, 0), (amp, 0, 0), omega, 0.0),
        (R, 0.0, 0.0),  # touching, contact starts at t = 0
        (0.0, 0.0, 0.0),
        gravity=0.0,
        dt=1e-5,
        e_n=e_n,
    )
    pos, vel, t, n_wall = record(sim, 1000)  # 10 ms: contact lasts ~2.5 ms
    assert n_wall[0] == 1 and n_wall[-1] == 0
    v_out = vel[-1, 0, 0]
    np.testing.assert_allclose(v_out, (1 + e_n) * speed, rtol=0.01)
    np.testing.assert_allclose(vel[-1, 0, 1:], 0.0, atol=1e-9)
    assert pos[-1, 0, 0] > amp * np.sin(omega * t[-1]) + R  # ahead of the wall


# -- boxes -----------------------------------------------------------------------------
def test_open_and_closed_box_wall_count():
    mat = jd.Material(k_n=1e4)
    lo, hi = (0.0, -0.05, 0.0), (0.1, 0.05, 0.3)
    open_box = jd.box(lo, hi, mat)
    closed = jd.box(lo, hi, mat, open_top=False)
    assert open_box.count == 5 and closed.count == 6
    np.testing.assert_array_equal(np.asarray(open_box.normal[0]), [0, 0, 1])  # floor first
    np.testing.assert_array_equal(np.asarray(closed.normal[-1]), [0, 0, -1])  # the lid
    np.testing.assert_allclose(np.asarray(closed.point[-1]), hi)
    # every wall faces the inside: the centre is on the positive side of each
    centre = 0.5 * (np.asarray(lo) + np.asarray(hi))
    side = np.sum((centre - np.asarray(closed.point)) * np.asarray(closed.normal), axis=1)
    assert np.all(side > 0)
    with pytest.raises(ValueError):
        jd.box(hi, lo, mat)


BOX_LO, BOX_HI = np.zeros(3), np.full(3, 0.08)


def _box_gas(lid_height):
    """20 spheres heading up in a closed 8 cm box whose lid is at ``lid_height``."""
    rng = np.random.default_rng(5)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)[:20]
    pos = 0.015 + g * 0.025 + rng.uniform(-0.002, 0.002, (20, 3))
    vel = rng.normal(0.0, 0.5, (20, 3))
    vel[:, 2] = np.abs(vel[:, 2]) + 0.2  # everyone heads for the top
    mat = jd.Material(k_n=1e6, e_n=0.8, mu_s=0.3)
    hi = np.array([BOX_HI[0], BOX_HI[1], lid_height])
    return jd.Simulation.create(
        pos,
        R,
        density=RHO,
        velocities=vel,
        material=mat,
        walls=jd.box(BOX_LO, hi, mat, open_top=False),
        dt=2e-5,  # tau / 16 for a wall contact: plenty for a containment test
        neighbors=jd.NeighborSearch(skin=0.2 * R, capacity=8),
    )


@pytest.mark.parametrize("lid", ["closed", "lid-far-away"])
def test_spheres_cannot_escape_closed_box(lid):
    """Closed box: every centre stays inside (to the 3% overlap allowance). Control
    (same structure, one compilation): with the lid 10 m up, most spheres leave
    through the top while sides and floor still hold them."""
    closed = lid == "closed"
    sim = _box_gas(BOX_HI[2] if closed else 10.0)
    inside = (BOX_LO + R - 0.03 * R, BOX_HI - R + 0.03 * R)
    escaped = np.zeros(20, bool)
    for _ in range(4):
        sim = sim.run(2000, chunk=2000, progress=False)  # 0.16 s in all
        x = np.asarray(sim.state.pos)
        escaped |= x[:, 2] > BOX_HI[2]
        if closed:
            assert np.all((x >= inside[0]) & (x <= inside[1])), "a sphere left the closed box"
    assert np.all(x[:, :2] >= inside[0][:2]) and np.all(x[:, :2] <= inside[1][:2])
    assert np.all(x[:, 2] >= inside[0][2])
    if closed:
        assert not escaped.any()
    else:
        assert escaped.sum() >= 5, "without a lid, spheres heading up should leave"


def test_a_sphere_behind_a_wall_or_an_empty_entry_feels_nothing():
    """Out of reach, whatever the resolved onset's dashpot would say at x = 0."""
    from jaxdem.engine import forces
    from jaxdem.physics.contact import ContactHistory, ContactModel
    from jaxdem.physics.vec import V3

    mat = jd.Material(k_n=1e3, e_n=0.5, mu_s=0.5)
    walls = jd.plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), mat)
    col = lambda *rows: V3(*jnp.asarray(np.array(rows, np.float32).T))  # noqa: E731
    # behind the floor by two radii, and a sphere touching it, both moving down fast
    particles = forces.Particles(
        col([0.0, 0.0, -0.002], [0.1, 0.0, 0.0009]), col([0.0] * 3, [0.0] * 3),
        col([0.0, 0.0, -1.0], [0.0, 0.0, -1.0]), col([0.0] * 3, [0.0] * 3),
        jnp.full(2, 0.001, jnp.float32), jnp.zeros(2, jnp.float32), jnp.ones(2, jnp.float32),
    )  # fmt: skip

    class Lists(typing.NamedTuple):
        wall_p: jax.Array
        wall_w: jax.Array

    lists = Lists(jnp.asarray([0, 1, 2], jnp.int32), jnp.zeros(3, jnp.int32))  # 2: empty

    hist = ContactHistory.zeros((3,), jnp.float32)
    for fn in (forces._wall_forces_law, forces.wall_forces):
        f, t, h, count, _ = fn(ContactModel(), walls, 0.0, 1e-4, particles, lists, hist)
        assert float(f[0, 2]) == 0.0 and float(f[1, 2]) > 0  # only the touching one is pushed
        assert int(count) == 1
        np.testing.assert_array_equal(h.slip.x[::2], 0.0)
