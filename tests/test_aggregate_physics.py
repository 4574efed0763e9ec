"""Physics of bonded aggregates (docs/model.md), float64 throughout.

- Rest and settling on a frictional floor: a tetrahedron and a cube placed on
  a face stay put; a rod dropped at 30 degrees lands flat; tetrahedra dropped
  vertex down or edge down end on a face. One scene holds all five bodies (one
  compilation), computed once per module.
- Restitution between aggregates: a single contact returns e_n (the dashpots
  use the bodies' reduced mass), n aligned simultaneous contacts return the
  closed form of n springs and dashpots in parallel.
- Angular momentum: conserved with contact torques taken at the contact
  points, not conserved when the forces are applied at the member centres.
- Tidal torque of a point mass on an aggregate: the quadrupole formula
  3 G M / D^3 u x (I u), with an error of order size / D.

Material of the contact tests: member radius 2.5 mm, density 2700 kg/m^3,
k_n = 2.827e5 N/m (contact durations ~0.1 ms).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import zero_crossing

import jaxdem as jd
from jaxdem import shapes
from jaxdem.engine import forces as _forces
from jaxdem.physics.bodies import bodies_from_members, body_sums
from jaxdem.physics.rigid import quat_rotate

R, RHO, K_N, G = 0.0025, 2700.0, 2.827e5, 9.81
M1 = 4.0 / 3.0 * math.pi * RHO * R**3  # member sphere mass [kg]
Z = np.array([0.0, 0.0, 1.0])


# --- quaternion helpers (numpy, (w, x, y, z), body -> space) -----------------------------


def _q_axis(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _q_mul(a, b):
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _q_between(a, b):
    """Shortest rotation taking direction ``a`` to direction ``b`` (not antiparallel)."""
    a, b = np.asarray(a, float) / np.linalg.norm(a), np.asarray(b, float) / np.linalg.norm(b)
    q = np.concatenate([[1.0 + a @ b], np.cross(a, b)])
    return q / np.linalg.norm(q)


def _angle_between(q0, q1):
    """Rotation angle [rad] taking orientation ``q0`` to ``q1`` (well conditioned near 0)."""
    rel = _q_mul(q1, np.concatenate([[q0[0]], -q0[1:]]))
    return 2.0 * math.atan2(np.linalg.norm(rel[1:]), abs(rel[0]))


# --- 1-3. rest and settling on a floor -------------------------------------------------------

# Softer springs than the collision tests: the bodies meet the floor at <= 0.1 m/s, and
# k_n = M (v / x_max)^2 with x_max = 1% R (Schwartz et al. 2012) is ~1e4 N/m for them.
FLOOR_K = 2.827e4  # N/m: peak overlap ~0.6% R at 0.1 m/s, static overlap ~5e-5 R
FLOOR_DT = 1e-5  # s: tau / 50 of one member of a 4-sphere body on the floor
FLOOR_STEPS, FLOOR_SAVE = 30_000, 250  # 300 ms, a snapshot every 2.5 ms
HEIGHT_TET = 2.0 * R * math.sqrt(2.0 / 3.0)  # apex above the opposite face's centres


def _on_floor(shape, quat, xy, gap):
    """Members of ``shape`` turned by ``quat``, the lowest ``gap`` above touching z = 0."""
    p = shape.place(np.zeros(3), quat)
    return p + np.array([xy[0], xy[1], R + gap - p[:, 2].min()])


def _floor_bodies():
    """(name, members) of the scene: two bodies at rest, three dropped from 0.05 R."""
    tet, cube, rod = shapes.tetrahedron(R), shapes.cube(R), shapes.rod(R)
    a, b, c, d = tet.offsets
    # Face (b, c, d) down: vertex a straight up, any yaw.
    face_down = _q_mul(_q_axis(Z, 0.7), _q_between(a, Z))
    # Vertex a down, tilted 40 deg in the mirror plane through edge a-b towards face
    # (a, c, d): it falls onto that face (and rocks).
    q1 = _q_between(a, -Z)
    axis = shapes.rotate(q1, c - d)
    tilts = [_q_mul(_q_axis(axis, s * math.radians(40)), q1) for s in (1, -1)]
    vertex_down = min(tilts, key=lambda q: shapes.rotate(q, -b)[2])  # face normal -b points down
    # Edge a-b down (horizontal), turned 25 deg about it towards one adjacent face (which
    # is then 10 deg from horizontal).
    q2 = _q_between(a + b, -Z)
    edge_down = _q_mul(_q_axis(shapes.rotate(q2, a - b), math.radians(25)), q2)
    rod_30 = _q_mul(_q_axis(Z, 0.4), _q_axis([0, 1, 0], -math.radians(30)))
    return [
        ("tet_rest", _on_floor(tet, face_down, (0.0, 0.0), 0.0)),
        ("cube_rest", _on_floor(cube, _q_axis(Z, 0.3), (0.03, 0.0), 0.0)),
        ("rod", _on_floor(rod, rod_30, (0.0, 0.04), 0.05 * R)),
        ("tet_vertex", _on_floor(tet, vertex_down, (0.04, 0.04), 0.05 * R)),
        ("tet_edge", _on_floor(tet, edge_down, (0.08, 0.04), 0.05 * R)),
    ]


def _run_floor_scene():
    """The floor scene run for 300 ms in float64; numpy snapshots every 2.5 ms.

    Floor and bodies: k_n = 2.827e4 N/m, e_n = 0.3, e_t = 0.5 (tangential and
    rolling springs damped: a body at rest cannot keep ringing), mu_s = 0.5,
    mu_r = 0.05 (an aggregate rolls on its member spheres; without rolling
    resistance a tetrahedron rocking on an edge rolls away for a long time),
    gravity 9.81 m/s^2. The dropped bodies reach ~0.1 m/s while they topple.
    """
    bodies = _floor_bodies()
    pos = np.concatenate([p for _, p in bodies])
    ids = np.repeat(np.arange(len(bodies)), [len(p) for _, p in bodies])
    mat = jd.Material(k_n=FLOOR_K, e_n=0.3, e_t=0.5, mu_s=0.5, mu_r=0.05)
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
        gravity=(0, 0, -G), dt=FLOOR_DT, body_ids=ids, dtype=jnp.float64,
    )  # fmt: skip
    snaps = []

    def record(s):
        b = s.state.bodies
        snaps.append(
            [np.asarray(a) for a in (s.state.time, b.com, b.vel, b.spin(), b.quat, s.state.pos)]
        )

    record(sim)
    sim.run(FLOOR_STEPS, save_every=FLOOR_SAVE, progress=False, callback=record)
    keys = ("t", "com", "vel", "spin", "quat", "pos")
    out = {k: np.stack([s[i] for s in snaps]) for i, k in enumerate(keys)}
    out["index"] = {name: i for i, (name, _) in enumerate(bodies)}
    out["ids"] = ids
    out["mass"] = np.bincount(ids) * M1
    return out


@pytest.fixture(scope="module")
def floor_scene():
    """:func:`_run_floor_scene` once per module (x64 switched on for it, then restored)."""
    previous = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", True)
    try:
        return _run_floor_scene()
    finally:
        jax.config.update("jax_enable_x64", previous)


def _members_z(scene, name, snap=-1):
    return scene["pos"][snap][scene["ids"] == scene["index"][name], 2]


def _assert_at_rest(scene, name, v_tol=1e-6):
    """Final COM speed and rim speed |w| * 4R below ``v_tol`` [m/s].

    A toppling body moves at up to ~0.1 m/s; once it rests on the floor its contact
    vibrations decay at the dashpot rate ~6e3 1/s, so tens of milliseconds after the
    last impact only round-off is left (observed 1e-14 m/s). ``v_tol`` = 1e-6 m/s,
    1e-5 of the toppling speed, is far above round-off and far below any sliding,
    rolling or rocking.
    """
    b = scene["index"][name]
    v = np.linalg.norm(scene["vel"][-1, b])
    rim = np.linalg.norm(scene["spin"][-1, b]) * 4 * R
    assert v < v_tol and rim < v_tol, (name, v, rim)


def test_aggregates_at_rest_on_a_floor_stay_at_rest(floor_scene):
    """A tetrahedron and a cube set on a face on the floor (touching, no overlap; yawed)
    sink to the static overlap x = M g / (n k_n) of their n = 3 or 4 bottom members
    (within 1e-6; observed 3e-11) and then do not move: from 10 ms to 300 ms COM speed
    < 1e-9 m/s, spin < 1e-8 rad/s, COM drift < 1e-10 m (4e-8 R), rotation < 1e-9 rad.

    Tolerance: the settling vibration (amplitude ~x ~ 1e-7 m, ~1e4 rad/s) decays at
    n zeta sqrt(k_n / M) ~ 6e3 1/s, so it is down by e^-60 at 10 ms and what is left is
    round-off. Anything above 1e-9 m/s or 1e-8 rad/s is a real force or torque
    imbalance (e.g. a spurious torque from gravity or from the floor contacts).
    Observed: speeds <= 1e-14 m/s, spins <= 2e-18 rad/s, drift 5e-23 m, rotation 0.
    """
    s = floor_scene
    late = s["t"] >= 10e-3
    for name, n_bottom in (("tet_rest", 3), ("cube_rest", 4)):
        b = s["index"][name]
        assert np.abs(s["vel"][late, b]).max() < 1e-9, name
        assert np.abs(s["spin"][late, b]).max() < 1e-8, name
        com = s["com"][late, b]
        assert np.abs(com - com[0]).max() < 1e-10, name
        quats = s["quat"][late, b]
        assert max(_angle_between(quats[0], q) for q in quats) < 1e-9, name
        z = np.sort(_members_z(s, name))
        x_static = s["mass"][b] * G / (n_bottom * FLOOR_K)
        np.testing.assert_allclose(R - z[:n_bottom], x_static, rtol=1e-6)
        assert np.all(z[n_bottom:] > 2 * R)


def test_rod_dropped_at_an_angle_lands_flat(floor_scene):
    """A 4-sphere rod dropped at 30 degrees to the floor (lowest member 0.05 R above it)
    pivots on its lower end, lands and comes to rest lying flat: all four member centres
    at height R within 1e-3 R (the static overlap is 2.5e-5 R; at 30 degrees the members
    are 0, 1, 2 and 3 R higher than the lowest), at rest (COM speed and rim speed
    < 1e-6 m/s; observed 1e-14). It settles at ~50 ms of the 300 ms run.
    """
    s = floor_scene
    z0 = _members_z(s, "rod", 0)
    assert z0.max() - z0.min() == pytest.approx(6 * R * math.sin(math.radians(30)), rel=1e-9)
    np.testing.assert_allclose(_members_z(s, "rod"), R, rtol=0, atol=1e-3 * R)
    _assert_at_rest(s, "rod")


@pytest.mark.parametrize("name", ["tet_vertex", "tet_edge"])
def test_tetrahedron_dropped_on_a_vertex_or_edge_settles_on_a_face(floor_scene, name):
    """A tetrahedron dropped vertex down (tilted 40 degrees) or edge down (turned 25
    degrees about the edge) topples onto a face and rests there: three members at height
    R, the fourth at R + 2 R sqrt(2/3), both within 1e-3 R, at rest (< 1e-6 m/s).
    At the start one (vertex) or two (edge) members are lowest. Both rock and roll on
    their members before they settle, at ~170 ms (vertex) and ~95 ms (edge) of 300 ms
    (the same within 0.3 ms with dt = 8e-6 s: the outcome is not sensitive to round-off).
    """
    s = floor_scene
    z0 = np.sort(_members_z(s, name, 0))
    n_low = 1 if name == "tet_vertex" else 2
    assert np.all(z0[n_low:] > z0[0] + 0.1 * R)
    z = np.sort(_members_z(s, name))
    np.testing.assert_allclose(z[:3], R, rtol=0, atol=1e-3 * R)
    assert z[3] == pytest.approx(R + HEIGHT_TET, abs=1e-3 * R)
    _assert_at_rest(s, name)


@pytest.mark.slow
def test_tetrahedra_in_random_orientations_settle_on_a_face(x64):
    """Six tetrahedra in random orientations, dropped from 0.05 R onto the floor of the
    floor scene, all end on a face (three members at height R, one at R + 2 R sqrt(2/3),
    within 1e-3 R) and at rest (< 1e-6 m/s) after 500 ms. (They tumble, rock and roll
    on their members: in a sample of eight the last settled after ~230 ms.)
    """
    tet = shapes.tetrahedron(R)
    quats = shapes.random_quaternions(6, seed=3)
    pos = np.concatenate([_on_floor(tet, q, (0.03 * i, 0), 0.05 * R) for i, q in enumerate(quats)])
    ids = np.repeat(np.arange(6), 4)
    mat = jd.Material(k_n=FLOOR_K, e_n=0.3, e_t=0.5, mu_s=0.5, mu_r=0.05)
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
        gravity=(0, 0, -G), dt=FLOOR_DT, body_ids=ids, dtype=jnp.float64,
    )  # fmt: skip
    sim = sim.run(50_000, chunk=2500, progress=False)
    z = np.sort(np.asarray(sim.state.pos)[:, 2].reshape(6, 4), axis=1)
    np.testing.assert_allclose(z[:, :3], R, rtol=0, atol=1e-3 * R)
    np.testing.assert_allclose(z[:, 3], R + HEIGHT_TET, rtol=0, atol=1e-3 * R)
    rim = np.linalg.norm(np.asarray(sim.state.bodies.spin()), axis=1) * 4 * R
    assert np.linalg.norm(np.asarray(sim.state.bodies.vel), axis=1).max() < 1e-6
    assert rim.max() < 1e-6


# --- 4. restitution between aggregates ---------------------------------------------------


def _zeta(e):
    """Damping ratio C / (2 sqrt(k mu)) of the dashpot that gives restitution e."""
    log_e = math.log(e)
    return -log_e / math.sqrt(math.pi**2 + log_e**2)


def _parallel_contacts(e_n, n, mu):
    """(e_eff, tau) of ``n`` identical aligned contacts acting at once on reduced mass mu.

    Each pair has k_n and C_n = 2 zeta sqrt(k_n mu) (zeta from e_n, mu the bodies'
    reduced mass). In parallel: mu x'' = -n k_n x - n C_n x', so omega_0 = sqrt(n k_n /
    mu) and the damping ratio n C_n / (2 sqrt(n k_n mu)) = sqrt(n) zeta. Hence
    e_eff = exp(-pi z / sqrt(1 - z^2)) with z = sqrt(n) zeta, and the duration
    tau = pi / (omega_0 sqrt(1 - z^2)), i.e. 1/sqrt(n) of a single contact's when z << 1.
    """
    z = math.sqrt(n) * _zeta(e_n)
    assert z < 1, "overdamped: the pair would not separate"
    return math.exp(-math.pi * z / math.sqrt(1 - z * z)), math.pi / (
        math.sqrt(n * K_N / mu) * math.sqrt(1 - z * z)
    )


V_REL = 0.5  # approach speed [m/s]; peak overlap 0.5% R (single contact)
E_VALUES = (0.2, 0.5, 0.9)
# (name, n pairs, reduced body mass, approach direction, step phase of the first touch)
CASES = (
    ("dumbbells tip to tip", 1, M1, (1.0, 0.0, 0.0), 0.1),
    ("dumbbells broadside", 2, M1, (0.0, 1.0, 0.0), 0.45),
    ("cubes face to face", 4, 4 * M1, (1.0, 0.0, 0.0), 0.8),
)
TAUS = [_parallel_contacts(e, n, mu)[1] for e in E_VALUES for _, n, mu, _, _ in CASES]
# The shortest contact (broadside, e_n = 0.9) gets 400.37 steps (non-integer: see
# test_collisions.py), the longest (cubes, e_n = 0.2) ~1400.
COLLISION_DT = min(TAUS) / 400.37
COLLISION_STEPS = int(max(TAUS) / COLLISION_DT) + 60


def _collision_set():
    """Three aggregate pairs far apart in free space, each about to collide head-on
    (the first pair touches ~10 steps in); no friction acts (no sliding)."""
    dumbbell, cube, one = shapes.dumbbell(R), shapes.cube(R), np.array([1.0, 0, 0, 0])
    gap = [(10.0 + phase) * V_REL * COLLISION_DT for *_, phase in CASES]
    members = [
        dumbbell.place(np.zeros(3), one),  # along x
        dumbbell.place(np.array([4 * R + gap[0], 0, 0]), one),
        dumbbell.place(np.array([0, 0.05, 0]), one),  # parallel, side by side in y
        dumbbell.place(np.array([0, 0.05 + 2 * R + gap[1], 0]), one),
        cube.place(np.array([0.05, 0, 0]), one),
        cube.place(np.array([0.05 + 4 * R + gap[2], 0, 0]), one),
    ]
    ids = np.repeat(np.arange(6), [len(m) for m in members])
    vel = np.zeros((len(ids), 3))
    for k, (*_, direction, _) in enumerate(CASES):
        vel[ids == 2 * k] = 0.5 * V_REL * np.asarray(direction)
        vel[ids == 2 * k + 1] = -0.5 * V_REL * np.asarray(direction)
    mat = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5)
    return jd.Simulation.create(
        np.concatenate(members), R, density=RHO, velocities=vel, material=mat,
        dt=COLLISION_DT, body_ids=ids, dtype=jnp.float64,
        neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip


@functools.partial(jax.jit, static_argnums=(2, 3))
def _rollout(state, params, system, n_steps):
    """``n_steps`` steps with traced parameters; member positions and times at each."""

    def body(s, _):
        s = jd.step(s, params, system)
        return s, (s.pos, s.time)

    return jax.lax.scan(body, state, None, length=n_steps)


def test_restitution_between_aggregates_single_and_multiple_contacts(x64):
    """Head-on collisions of aggregates in free space.

    Single contact (two dumbbells tip to tip, the contact on the line of centres): the
    COMs part with the e_n asked for, and the contact lasts the binary-collision tau of
    the bodies' reduced mass mu = M/2 (jd.contact_duration), because the dashpot uses
    the body masses (test_aggregates.py::test_body_mass_is_used_by_the_dashpot).

    n aligned contacts at once (two dumbbells side by side meeting broadside, n = 2;
    two cubes face to face, n = 4): the pairs act in parallel, k_eff = n k_n, C_eff =
    n C_n with C_n from e_n and mu, so the damping ratio grows by sqrt(n); the returned
    e and the duration are the closed forms of ``_parallel_contacts``: stiffer and
    more dissipative than asked for.

    Relative velocity of the COMs along the line of centres, out / in; duration from
    the zero crossings of a touching pair's overlap. dt = 1.39e-7 s, tau / 400 of the
    shortest contact, where the O(dt) step-phase error of e (test_collisions.py) is
    <= 0.65% (e_n = 0.2). Tolerances: e within 1% (single) or 1.5% (several, smaller
    e), duration within 1e-3; at e_n = 0.9 (zeta = 0.034) the duration is 1/sqrt(n)
    of a single contact between the same bodies within 0.5%. Measured: e (closed
    form), duration, and duration / tau_1 (a single contact of the same bodies):

        e_n | tip to tip, n = 1    | broadside, n = 2              | cubes, n = 4
        0.2 | 0.2005, 88.25 us, 1  | 0.0708 (0.0706), 72.67, 0.823 | 0.00093 (0.00093), 191.4, 1.084
        0.5 | 0.5002, 80.44 us, 1  | 0.3658 (0.3660), 58.31, 0.725 | 0.2228 (0.2231), 87.04, 0.541
        0.9 | 0.9003, 78.59 us, 1  | 0.8617 (0.8615), 55.60, 0.7075 | 0.8096 (0.8097), 78.72, 0.5008

    Largest deviations from the closed forms: e 0.24%, duration 2.3e-5. (At e_n = 0.2
    the cubes' four pairs are close to critical damping, sqrt(4) zeta = 0.91, and their
    contact lasts longer than a single one.)
    """
    sim = _collision_set()
    ids = np.asarray(sim.state.body)
    np.testing.assert_allclose(sim.state.contact_mass[ids == 4], 8 * M1, rtol=1e-12)
    for e_n in E_VALUES:
        params = eqx.tree_at(lambda p: p.material.e_n, sim.params, jnp.asarray(e_n, jnp.float64))
        final, (pos, t) = _rollout(sim.state, params, sim.system, COLLISION_STEPS)
        assert not bool(final.nbrs.overflow)
        pos, t = np.asarray(pos), np.asarray(t)
        vel, spin = np.asarray(final.bodies.vel), np.asarray(final.bodies.spin())
        e_measured = {}
        for k, (label, n, mu, direction, _) in enumerate(CASES):
            a, b = np.flatnonzero(ids == 2 * k), np.flatnonzero(ids == 2 * k + 1)
            dist = np.linalg.norm(pos[:, a, None] - pos[:, None, b], axis=-1)
            overlap = 2 * R - dist  # (steps, members of a, members of b)
            touching = overlap.max(axis=0) > 0
            assert touching.sum() == n, (label, touching.sum())
            assert overlap[-1].max() < 0, "separated by the end"
            pair = np.unravel_index(np.argmax(overlap.max(axis=0)), touching.shape)
            ov = overlap[:, pair[0], pair[1]]
            t_in = zero_crossing(t, -ov)
            t_out = zero_crossing(t[t > t_in], ov[t > t_in])
            e_out = e_measured[n] = ((vel[2 * k + 1] - vel[2 * k]) @ np.asarray(direction)) / V_REL
            e_pred, tau_pred = _parallel_contacts(e_n, n, mu)
            if n == 1:
                assert e_pred == pytest.approx(e_n, rel=1e-12)
                assert tau_pred == pytest.approx(float(jd.contact_duration(K_N, e_n, mu)))
            tol = 1e-2 if n == 1 else 1.5e-2
            assert e_out == pytest.approx(e_pred, rel=tol), (label, e_n, e_out, e_pred)
            assert t_out - t_in == pytest.approx(tau_pred, rel=1e-3), (label, e_n)
            if e_n == 0.9:  # weak damping: duration ~ 1/sqrt(n)
                tau_1 = float(jd.contact_duration(K_N, e_n, mu))
                assert (t_out - t_in) / tau_1 == pytest.approx(n**-0.5, rel=5e-3), label
            # aligned contacts: no torque, the bodies do not start to spin
            assert np.abs(spin[2 * k : 2 * k + 2]).max() < 1e-9, (label, e_n)
        # the naive expectation "n contacts still give e_n" is far off
        assert e_measured[4] < e_measured[2] < 0.96 * e_n < e_measured[1]


# --- 5. angular momentum and contact-point torques --------------------------------------


def _spinning_dumbbells():
    """Two dumbbells, spinning, offset by 2 mm sideways, about to touch (0.05 mm gap)."""
    mat = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1)
    d = shapes.dumbbell(R)
    q = shapes.random_quaternions(2, seed=1)
    a = d.place(np.zeros(3), q[0])
    b = d.place(np.array([0.0, 0.002, 0.0]), q[1])
    # shift b along +x until its closest member is 2R + gap from one of a's
    rho = a[:, None, :] - b[None, :, :]
    side2 = (2 * R + 5e-5) ** 2 - rho[..., 1] ** 2 - rho[..., 2] ** 2
    shift = np.max(np.where(side2 > 0, rho[..., 0] + np.sqrt(np.maximum(side2, 0)), -np.inf))
    pos = np.concatenate([a, b + [shift, 0.0, 0.0]])
    vel = np.array([[0.5, 0, 0]] * 2 + [[-0.5, 0, 0]] * 2)
    spin = np.array([[0, 0, 30.0]] * 2 + [[10.0, 0, 0]] * 2)
    return jd.Simulation.create(
        pos, R, density=RHO, velocities=vel, spins=spin, material=mat, dt=5e-7,
        body_ids=[0, 0, 1, 1], dtype=jnp.float64,
    )  # fmt: skip


def _angular_momentum(bodies):
    """Total angular momentum about the origin: sum_b M R x V + R(q) (I W) [kg m^2/s]."""
    m, com, v = (np.asarray(x, np.float64) for x in (bodies.mass, bodies.com, bodies.vel))
    own = np.asarray(quat_rotate(bodies.quat, bodies.inertia * bodies.w_body))
    return np.sum(np.cross(com, m[:, None] * v) + own, axis=0)


@jax.jit
def _dL_dt(state, params, system):
    """Per-member contact force F_i and torque T_i (about the centre), and dL/dt about the
    origin with body torques sum (r_i - R) x F_i + T_i (engine) and sum (r_i - R) x F_i
    (forces at the member centres)."""
    f, t, _, _ = _forces.contact_forces(state, params, system, state.vel, state.spin, state.time)
    b = state.bodies
    arm = quat_rotate(b.quat[state.body], b.offsets)
    f_b, t_engine = body_sums(f, t, arm, state.body, b.count)
    _, t_centre = body_sums(f, jnp.zeros_like(t), arm, state.body, b.count)
    orbital = jnp.sum(jnp.cross(b.com, f_b), axis=0)
    return f, orbital + t_engine.sum(0), orbital + t_centre.sum(0)


@pytest.mark.slow  # over a minute on a cold compilation cache
def test_contact_point_torques_conserve_angular_momentum(x64):
    """Two spinning, offset dumbbells collide with friction and rolling/twisting
    resistance. Total L (orbital + body spins, from state.bodies) is conserved to 1e-10
    (observed 7e-14), and at every sampled instant of contact (five, 12.5 us apart):

    - with the engine's torques (contact points) dL/dt = sum_b R_b x F_b + N_b vanishes
      to round-off, < 1e-12 of sum |r_i x F_i| (observed <= 2e-16);
    - with the forces applied at the member centres (N_b = sum (r_i - R_b) x F_i),
      dL/dt = sum r_i x F_i is far from zero (observed 38-47% of that scale) and equals
      minus the missing term sum_i (r_c - r_i) x F_i, r_c the contact point, computed
      here from the geometry (rolling and twisting moments cancel in pairs).
    """
    sim = _spinning_dumbbells()
    l0 = _angular_momentum(sim.state.bodies)
    snaps = []
    sim.run(800, save_every=25, progress=False, callback=snaps.append)
    drift = max(np.abs(_angular_momentum(s.state.bodies) - l0).max() for s in snaps)
    assert drift / np.abs(l0).max() < 1e-10, drift
    v = np.asarray(snaps[-1].state.bodies.vel)
    assert abs(v[0, 0] - 0.5) > 0.05, "they collided"
    checked = 0
    for s in snaps:
        if int(s.state.diagnostics.n_pair_contacts) == 0:
            continue
        f, dl_engine, dl_centre = (np.asarray(x) for x in _dL_dt(s.state, s.params, s.system))
        pos = np.asarray(s.state.pos)
        scale = np.sum(np.linalg.norm(np.cross(pos, f), axis=1))
        assert np.abs(dl_engine).max() < 1e-12 * scale, dl_engine
        assert np.linalg.norm(dl_centre) > 1e-2 * scale, dl_centre
        # the missing lever-arm term, from the geometry of the touching pair
        dist = np.linalg.norm(pos[:2, None] - pos[None, 2:], axis=-1)
        (p,), (n,) = np.nonzero(dist < 2 * R)
        n += 2
        r_c = 0.5 * (pos[p] + pos[n])  # equal radii: l_p = l_n = d / 2
        missing = np.cross(r_c - pos[p], f[p]) + np.cross(r_c - pos[n], f[n])
        np.testing.assert_allclose(f[n], -f[p], rtol=1e-12)
        np.testing.assert_allclose(dl_centre, -missing, rtol=1e-9, atol=1e-12 * scale)
        checked += 1
    assert checked >= 3


@pytest.mark.slow
def test_torques_at_member_centres_break_angular_momentum(x64, monkeypatch):
    """The same collision integrated with the body torque taken with the contact forces
    at the member centres, sum (r_i - R) x F_i (body_sums given zero member torques,
    patched for this test only): linear momentum is still conserved (the forces are
    equal and opposite; observed 4e-21 kg m/s), angular momentum is not: |L - L0| / |L0|
    > 1e-2 after the collision (observed 0.33, against 7e-14 with contact-point torques).
    Slow only because it compiles the patched step (~8 s).
    """
    sim = _spinning_dumbbells()
    l0 = _angular_momentum(sim.state.bodies)
    p0 = np.asarray(sim.state.momentum())
    original = _forces.body_sums

    def at_centres(force, torque, arm, body, n_bodies):
        return original(force, jnp.zeros_like(torque), arm, body, n_bodies)

    monkeypatch.setattr(_forces, "body_sums", at_centres)

    @jax.jit  # traced here, with the patch (a fresh function: no cached trace)
    def advance(state):
        def body(s, _):
            return jd.step(s, sim.params, sim.system), None

        return jax.lax.scan(body, state, None, length=800)[0]

    final = advance(sim.state)
    assert not bool(final.nbrs.overflow)
    v = np.asarray(final.bodies.vel)
    assert abs(v[0, 0] - 0.5) > 0.05, "they collided"
    mass = float(np.asarray(final.bodies.mass).sum())
    assert np.abs(np.asarray(final.momentum()) - p0).max() < 1e-12 * mass
    dl = np.abs(_angular_momentum(final.bodies) - l0).max() / np.abs(l0).max()
    assert dl > 1e-2, dl


# --- 6. tidal torque of a point mass ----------------------------------------------------

G_NEWTON, M_POINT = 6.674e-11, 5.97e24


def _body(shape, quat):
    """Bodies (one) of ``shape`` placed at an arbitrary point, and member masses, positions."""
    pos = shape.place(np.array([0.1, -0.2, 0.3]), quat)
    n = len(pos)
    mass = shape.masses(RHO)
    bodies = bodies_from_members(
        pos, np.zeros((n, 3)), np.zeros((n, 3)), mass, shape.radii, np.zeros(n, int), jnp.float64
    )
    return bodies, mass, pos


def _tidal_torque(bodies, mass, pos, point):
    """Body torque about the COM from F_i = G M m_i (X - r_i) / |X - r_i|^3, reduced with
    body_sums (segment sum over body ids)."""
    rel = point - pos
    force = G_NEWTON * M_POINT * mass[:, None] * rel / np.linalg.norm(rel, axis=1)[:, None] ** 3
    body = jnp.zeros(len(pos), jnp.int32)
    arm = quat_rotate(bodies.quat[body], bodies.offsets)
    _, torque = body_sums(jnp.asarray(force), jnp.zeros((len(pos), 3)), arm, body, 1)
    return np.asarray(torque[0])


def _inertia_tensor(bodies):
    """Space-frame inertia tensor about the COM, R diag(I) R^T, from the engine's body."""
    rot = np.asarray(jax.vmap(lambda v: quat_rotate(bodies.quat[0], v))(jnp.eye(3))).T
    return rot @ np.diag(np.asarray(bodies.inertia[0])) @ rot.T


def _quadrupole(bodies, u, dist):
    """tau = 3 G M / D^3 u x (I u), the leading term of sum_i d_i x F_i with
    X - r_i = D u - d_i: 1/|D u - d|^3 = (1 + 3 u.d / D) / D^3 + ..., sum m_i d_i = 0
    and d x u (u.d) summed with m_i is u x (I u) (the isotropic 2/5 m s^2 and |d|^2 parts
    of I drop out of u x I u)."""
    return 3 * G_NEWTON * M_POINT / dist**3 * np.cross(u, _inertia_tensor(bodies) @ u)


def _tidal_errors(shape, quat, u, multiples):
    bodies, mass, pos = _body(shape, quat)
    com = np.asarray(bodies.com[0])
    size = np.linalg.norm(pos - com, axis=1).max()
    errors = []
    for k in multiples:
        tau = _tidal_torque(bodies, mass, pos, com + k * size * u)
        ana = _quadrupole(bodies, u, k * size)
        errors.append(np.linalg.norm(tau - ana) / np.linalg.norm(ana))
    return np.array(errors)


U = np.array([1.0, 0.4, 0.3]) / np.linalg.norm([1.0, 0.4, 0.3])  # COM -> point mass


def test_tidal_torque_matches_the_quadrupole_formula(x64):
    """Point mass at D = 10, 20, 40, 80 times the aggregate's size (largest member
    distance from the COM). The member sum equals 3 G M / D^3 u x (I u) up to the next
    (octupole) order:

    - an asymmetric 5-sphere aggregate (unequal radii, no centre of symmetry): relative
      error ~ size / D: it halves when D doubles (ratios 1.7-2.3; observed 2.06, 2.03,
      2.02) and D / size x error stays ~2 (observed 2.10, 2.04, 2.01, 1.99; 21% at
      D = 10 size, 2.5% at 80 size);
    - a rod (centrally symmetric: the octupole vanishes): error ~ (size / D)^2, ratios
      3.5-4.5 (observed 4.002, 4.001, 4.000; 1.1% at D = 10 size).

    Sign: the torque turns the rod's long axis towards the point mass (tidal locking).
    """
    q = shapes.random_quaternions(2, seed=11)
    asym = shapes.custom(
        [[0, 0, 0], [2, 0, 0], [4, 0, 0], [0, 2.2, 0], [0.5, 0.5, 1.8]], [1.0, 1.0, 0.8, 1.2, 0.9]
    ).scaled(R)
    multiples = np.array([10.0, 20.0, 40.0, 80.0])
    err = _tidal_errors(asym, q[0], U, multiples)
    ratios = err[:-1] / err[1:]
    assert np.all((ratios > 1.7) & (ratios < 2.3)), ratios
    assert np.all((err * multiples > 1.0) & (err * multiples < 3.0)), err * multiples
    err_rod = _tidal_errors(shapes.rod(R), q[1], U, multiples)
    ratios = err_rod[:-1] / err_rod[1:]
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios
    assert err_rod[0] < 0.02
    # tidal locking: d(axis)/dt = w x axis with w along the torque brings axis towards u
    bodies, mass, pos = _body(shapes.rod(R), q[1])
    axis = pos[-1] - pos[0]
    axis *= np.sign(axis @ U)
    tau = _tidal_torque(bodies, mass, pos, np.asarray(bodies.com[0]) + 20 * 4 * R * U)
    assert np.cross(tau, axis) @ U > 0.1 * np.linalg.norm(tau) * np.linalg.norm(axis)


def test_no_tidal_torque_in_a_uniform_field_or_on_a_sphere(x64):
    """A uniform field (F_i = m_i g) exerts no torque about the COM on a tilted asymmetric
    aggregate (sum m_i d_i = 0; < 1e-12 of sum |d_i||F_i|), and a point mass exerts
    none on a single sphere (its offset from the COM is 0; < 1e-12 of |F| R), while on
    the same aggregate the point mass does exert one."""
    asym = shapes.custom([[0, 0, 0], [2, 0, 0], [4, 0, 0], [0, 2.2, 0]], [1.0, 1.0, 0.8, 1.2])
    bodies, mass, pos = _body(asym.scaled(R), shapes.random_quaternions(1, seed=5)[0])
    body = jnp.zeros(len(pos), jnp.int32)
    arm = quat_rotate(bodies.quat[body], bodies.offsets)
    force = mass[:, None] * np.array([0.3, -2.0, -9.81])
    _, torque = body_sums(jnp.asarray(force), jnp.zeros_like(arm), arm, body, 1)
    scale = np.sum(np.linalg.norm(arm, axis=1) * np.linalg.norm(force, axis=1))
    assert np.abs(np.asarray(torque)).max() < 1e-12 * scale
    com = np.asarray(bodies.com[0])
    tidal = _tidal_torque(bodies, mass, pos, com + 0.1 * U)
    assert np.linalg.norm(tidal) > 0.5 * np.linalg.norm(_quadrupole(bodies, U, 0.1)) > 0
    sphere, m1, p1 = _body(shapes.sphere(R), shapes.random_quaternions(1, seed=6)[0])
    on_sphere = _tidal_torque(sphere, m1, p1, np.asarray(sphere.com[0]) + 0.01 * U)
    f_sphere = G_NEWTON * M_POINT * m1[0] / 0.01**2
    assert np.linalg.norm(on_sphere) < 1e-12 * f_sphere * R  # offset 0 (to round-off)
    assert np.linalg.norm(_quadrupole(sphere, U, 0.01)) < 1e-12 * np.linalg.norm(tidal)
