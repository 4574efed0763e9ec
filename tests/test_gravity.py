"""Self-gravity: the direct sum, its reverse-mode rule, point masses, and gravity in the step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import shapes
from jaxdem.engine.integrate import _impulse
from jaxdem.gravity.field import gravity_accelerations, gravity_potential_energy


def _reference(x, m, eps):
    """Float64 NumPy direct sum (pairs with themselves excluded)."""
    d = x[None, :, :] - x[:, None, :]
    s2 = np.sum(d * d, axis=-1) + eps**2
    np.fill_diagonal(s2, np.inf)
    return np.sum(m[None, :, None] * d / s2[..., None] ** 1.5, axis=1)


def _cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)) + 5.0, rng.uniform(0.5, 1.5, n)


@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_direct_sum_matches_float64_reference(dtype, eps):
    x, m = _cloud(700)
    a = gravity_accelerations(jnp.asarray(x, dtype), jnp.asarray(m, dtype), eps, G=1.0, block=64)
    ref = _reference(x, m, eps)
    err = np.linalg.norm(np.asarray(a, np.float64) - ref, axis=1) / np.linalg.norm(ref, axis=1)
    tol = 1e-12 if dtype == jnp.float64 else 2e-5  # round-off of a 700-term sum
    assert a.dtype == dtype and np.sqrt(np.mean(err**2)) < tol / 10 and err.max() < tol


def test_block_size_does_not_change_the_result(x64):
    x, m = _cloud(301)
    a = [gravity_accelerations(x, m, 0.01, G=1.0, block=b) for b in (1, 7, 64, 301, 1000)]
    for other in a[1:]:
        np.testing.assert_allclose(other, a[0], rtol=1e-12, atol=0)


def test_custom_reverse_rule_equals_plain_autodiff(x64):
    x, m = _cloud(120, seed=1)
    w = np.random.default_rng(2).normal(size=(120, 3))
    n = x.shape[0]
    eye = jnp.eye(n, dtype=bool)

    def plain(x, m, eps):
        d = x[None, :, :] - x[:, None, :]
        s2 = jnp.where(eye, 1.0, jnp.sum(d * d, -1) + eps**2)
        k = jnp.where(eye, 0.0, m[None, :] / s2**1.5)
        return jnp.sum(k[..., None] * d, axis=1)

    def loss(fn):
        return lambda x, m, eps: jnp.sum(w * fn(x, m, eps) ** 2) + jnp.sum(fn(x, m, eps))

    ours = jax.grad(loss(lambda *a: gravity_accelerations(*a, G=1.0, block=32)), (0, 1, 2))
    auto = jax.grad(loss(plain), (0, 1, 2))
    for a, b in zip(ours(x, m, 0.1), auto(x, m, 0.1), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(np.max(np.abs(b))))


def test_direct_sum_under_vmap_and_jit(x64):
    x, m = _cloud(50)
    batch = jnp.stack([x, x + 1.0, 2 * x])
    fn = jax.jit(jax.vmap(lambda p: gravity_accelerations(p, m, 0.0, G=1.0, block=16)))
    out = fn(batch)
    for p, a in zip(batch, out, strict=True):
        np.testing.assert_allclose(a, _reference(np.asarray(p), m, 0.0), rtol=1e-11)


def _fibonacci_ball(n_shells=6, n_total=12000, radius=1.0):
    """A quasi-uniform ball: Fibonacci points on concentric shells, equal masses."""
    r = radius * (np.arange(n_shells) + 0.5) / n_shells
    counts = np.maximum(np.round(n_total * r**2 / np.sum(r**2)).astype(int), 1)
    pts = []
    for rk, c in zip(r, counts, strict=True):
        k = np.arange(c) + 0.5
        z = 1 - 2 * k / c
        phi = np.pi * (1 + 5**0.5) * k
        rho = np.sqrt(1 - z**2)
        pts.append(rk * np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z]))
    return np.concatenate(pts)


def test_shell_theorem_inside_and_outside_a_uniform_ball(x64):
    """A uniform ball pulls like a point mass outside it and like the enclosed mass inside."""
    ball = _fibonacci_ball()
    n, total = len(ball), 1.0
    # Probes midway between shells (shell k sits at (k + 0.5) / 6).
    probes = np.array([[1 / 3, 0, 0], [0, 0.5, 0], [0, 0, -5 / 6], [0, 0, 2.0], [3.0, 0, 0]])
    pos = np.concatenate([ball, probes])
    mass = np.concatenate([np.full(n, total / n), np.zeros(len(probes))])  # massless probes
    a = np.asarray(gravity_accelerations(pos, mass, 0.0, G=1.0, block=1024))[n:]
    d = np.linalg.norm(probes, axis=1)
    shells_inside = np.linalg.norm(ball, axis=1) < d[:, None]
    enclosed = total * shells_inside.mean(axis=1)  # the discrete ball's own enclosed mass
    expected = -enclosed[:, None] * probes / d[:, None] ** 3
    err = np.linalg.norm(a - expected, axis=1) / np.linalg.norm(expected, axis=1)
    assert err.max() < 5e-3, err
    # and the enclosed mass is the continuum ball's (d / R)^3 to within the shell discreteness
    np.testing.assert_allclose(enclosed[d < 1], d[d < 1] ** 3, rtol=0.1)


def test_potential_energy_matches_pair_sum(x64):
    x, m = _cloud(90)
    for eps in (0.0, 0.2):
        d = np.linalg.norm(x[None] - x[:, None], axis=-1)
        iu = np.triu_indices(90, 1)
        ref = -np.sum(m[iu[0]] * m[iu[1]] / np.sqrt(d[iu] ** 2 + eps**2))
        u = gravity_potential_energy(x, m, eps, G=1.0, block=16)
        np.testing.assert_allclose(u, ref, rtol=1e-12)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="method"):
        gravity_accelerations(np.zeros((2, 3)), np.ones(2), method="fmmm")
    with pytest.raises(ValueError, match="shape"):
        gravity_accelerations(np.zeros((2, 2)), np.ones(2))
    with pytest.raises(ValueError, match="every"):
        jd.Gravity(every=0)
    with pytest.raises(ValueError, match="point masses must be finite and > 0"):
        jd.PointMasses.create([[0.0, 0, 0]], [0.0])


# ------------------------------------------------------------- gravity in the step


def _kepler_pair(every=1, dtype=jnp.float64, shape=shapes.tetrahedron):
    """Two aggregates (G = 1, each of mass 1) on a circular orbit of separation 10.

    Regular tetrahedra have isotropic inertia, so no quadrupole tidal torque:
    the orbit stays Keplerian to (size / separation)^3.
    """
    s = 0.25
    d = shape(s)
    q = shapes.random_quaternions(2, seed=3)
    sep, m_body = 10.0, 1.0
    pos = np.concatenate([d.place([-sep / 2, 0, 0], q[0]), d.place([sep / 2, 0, 0], q[1])])
    k = d.n_spheres
    v = 0.5 * np.sqrt(2 * m_body / sep)  # each body about the common COM
    vel = np.array([[0, -v, 0]] * k + [[0, v, 0]] * k)
    period = 2 * np.pi * np.sqrt(sep**3 / (2 * m_body))
    sim = jd.Simulation.create(
        # The bodies never touch on this orbit; k_n is soft enough for the time step,
        # which Simulation.create checks against the stiffest possible contact.
        pos, s, masses=m_body / k, velocities=vel, material=jd.Material(k_n=1e-2),
        dt=period / 400, body_ids=np.repeat([0, 1], k), self_gravity=jd.Gravity(every=every),
        G=1.0, dtype=dtype,
    )  # fmt: skip
    return sim, period


def _energy(state, params):
    u = gravity_potential_energy(state.pos, state.mass, params.softening, G=params.G)
    return state.kinetic_energy() + u


@pytest.mark.slow  # 40,000 steps, 21 s; the default suite steps this pair in the next test
def test_kepler_orbit_of_two_aggregates(x64):
    """100 orbits: energy and L bounded at leapfrog level, period as Kepler's third law."""
    sim, period = _kepler_pair()
    e0, l0 = _energy(sim.state, sim.params), np.asarray(sim.state.angular_momentum())

    def body(st, _):
        st = jd.step(st, sim.params, sim.system)
        return st, (st.time, st.bodies.com[1, 1], _energy(st, sim.params))

    end, (ts, ys, es) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=40000))(sim.state)
    drift = float(jnp.max(jnp.abs(es - e0)) / jnp.abs(e0))
    assert drift < 1e-4  # leapfrog at 400 steps per orbit: ~ (2 pi / 400)^2 / 2
    np.testing.assert_allclose(end.angular_momentum(), l0, rtol=1e-10, atol=1e-12)
    # Period from upward zero crossings of body 1's y coordinate.
    ts, ys = np.asarray(ts), np.asarray(ys)
    up = np.nonzero((ys[:-1] < 0) & (ys[1:] >= 0))[0]
    t_cross = ts[up] - ys[up] * (ts[up + 1] - ts[up]) / (ys[up + 1] - ys[up])
    assert len(up) >= 99
    np.testing.assert_allclose(np.diff(t_cross), period, rtol=2e-4)


def test_impulse_scheme_with_k_1_is_the_plain_scheme(x64):
    """r-RESPA with k = 1 reproduces the plain leapfrog (no contacts: to round-off).

    The two order their sums differently: after 400 steps their positions (of
    size 5, ulp 9e-16) differ by 0.7e-12 with XLA's rotation, 1.0e-12 with the
    rotation kernel's sines."""
    plain, _ = _kepler_pair()
    split, _ = _kepler_pair(every=2)  # initialised with the field kept out of the forces
    a = plain.run(400, chunk=100, progress=False).state

    def body(s, _):
        return _impulse(s, split.params, split.system, 1), None

    b = jax.jit(lambda s: jax.lax.scan(body, s, None, length=400)[0])(split.state)
    np.testing.assert_allclose(b.pos, a.pos, rtol=0, atol=2e-12)
    np.testing.assert_allclose(b.vel, a.vel, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_impulse_scheme_converges_at_second_order(x64):
    """The error of r-RESPA in the kick interval k dt is leapfrog's: ~ (k dt)^2."""
    sim, period = _kepler_pair(shape=shapes.sphere)
    a = [_kepler_pair(every=k, shape=shapes.sphere)[0].run(2000, progress=False) for k in (1, 2, 4)]
    ref = a[0].state.pos
    e2 = float(jnp.max(jnp.abs(a[1].state.pos - ref)))
    e4 = float(jnp.max(jnp.abs(a[2].state.pos - ref)))
    assert 4.0 < e4 / e2 < 6.5  # (4^2 - 1) / (2^2 - 1) = 5 for an error ~ (k dt)^2
    with pytest.raises(ValueError, match="multiple of Gravity"):
        a[1].run(15, progress=False)
    with pytest.raises(ValueError, match="impulse_step"):
        jd.step(a[1].state, a[1].params, a[1].system)


def _grazing_pair(every, density=1.0, radius=1.0, dt_per_tdyn=2000):
    """Two touching-size spheres (G = 1) in a circular orbit at separation 4 radii."""
    m = density * 4 / 3 * np.pi * radius**3
    sep = 4 * radius
    v = 0.5 * np.sqrt(2 * m / sep)
    dt = 1 / np.sqrt(density) / dt_per_tdyn
    grav = jd.Gravity.auto(dt, density, G=1.0) if every == "auto" else jd.Gravity(every=every)
    sim = jd.Simulation.create(
        [[-sep / 2, 0, 0], [sep / 2, 0, 0]], radius, masses=m, velocities=[[0, -v, 0], [0, v, 0]],
        material=jd.Material(k_n=1e3), dt=dt, self_gravity=grav, G=1.0, dtype=jnp.float64,
    )  # fmt: skip
    period = 2 * np.pi * np.sqrt(sep**3 / (2 * m))
    return sim, int(round(period / dt))


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_default_kick_rule_keeps_orbits(x64):
    """``Gravity.auto`` (200 kicks per dynamical time): a grazing orbit's phase after 5
    orbits unchanged to 1e-4 rad (measured: 3.4e-5)."""
    auto, per_orbit = _grazing_pair("auto")
    assert auto.system.gravity.every == 10
    n = 5 * per_orbit // 10 * 10
    a = _grazing_pair(1)[0].run(n, progress=False).state.pos
    b = auto.run(n, progress=False).state.pos
    assert float(jnp.max(jnp.abs(a - b))) < 1e-4 * 2.0  # radius 2 about the COM


def _collapsing_cloud(n=64, every=1, dtype=jnp.float64, seed=0, dt=0.001, spin=0.01):
    """Spheres of radius 1 in a loose cloud collapsing under their own gravity (G = 1)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = 3.0 * (grid - grid.mean(0)) + rng.uniform(-0.3, 0.3, (n, 3))
    vel = 0.02 * rng.normal(size=(n, 3)) + spin * np.cross([0, 0, 1.0], pos)
    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.5)  # contact time 0.016: dt = 1/16 of it
    return jd.Simulation.create(
        pos, 1.0, masses=1.0, velocities=vel, material=mat, dt=dt,
        self_gravity=every if isinstance(every, jd.Gravity) else jd.Gravity(every=every), G=1.0,
        dtype=dtype,
    )  # fmt: skip


def test_isolated_collapse_conserves_momentum_and_angular_momentum(x64):
    sim = _collapsing_cloud()
    p0, l0 = np.asarray(sim.state.momentum()), np.asarray(sim.state.angular_momentum())
    sim = sim.run(6000, progress=False)
    assert int(sim.state.diagnostics.n_pair_contacts) > 20, "the cloud collapsed into contact"
    scale_p = float(jnp.sum(sim.state.mass * jnp.linalg.norm(sim.state.vel, axis=1)))
    assert np.max(np.abs(np.asarray(sim.state.momentum()) - p0)) < 1e-13 * scale_p
    l1 = np.asarray(sim.state.angular_momentum())
    assert np.linalg.norm(l1 - l0) < 1e-6 * np.linalg.norm(l0)


def test_point_mass_pulls_and_is_pulled(x64):
    """A particle and a point mass fall towards each other; momentum is shared."""
    pm = jd.PointMasses.create([[10.0, 0, 0]], 3.0)
    sim = jd.Simulation.create(
        [[0.0, 0, 0]], 0.1, masses=1.0, material=jd.Material(k_n=1.0), dt=1e-3,
        point_masses=pm, G=1.0,
    )  # fmt: skip
    assert sim.system.gravity is not None and not sim.system.gravity.self_gravity
    np.testing.assert_allclose(sim.state.acc[0], [3.0 / 100, 0, 0], rtol=1e-12)
    sim = sim.run(1000, progress=False)
    p = sim.state.momentum() + sim.state.points.mass[0] * sim.state.points.vel[0]
    np.testing.assert_allclose(p, 0.0, atol=1e-15)
    # Free fall from rest for t = 1: x = a t^2 / 2 to first order in the motion.
    np.testing.assert_allclose(sim.state.pos[0, 0], 0.5 * 0.03, rtol=2e-2)
    np.testing.assert_allclose(sim.state.points.pos[0, 0], 10 - 0.5 * 0.01, rtol=1e-4)


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_gravity_snapshot_resumes(tmp_path, x64):
    sim = _collapsing_cloud(n=27, every=5)
    sim = dataclasses.replace(sim, state=dataclasses.replace(sim.state, points=None)).run(
        50, progress=False
    )
    path = jd.save_simulation(tmp_path / "g.h5", sim)
    back, _ = jd.load_simulation(path)
    assert back.system.gravity == sim.system.gravity
    a = sim.run(50, progress=False).state
    b = back.run(50, progress=False).state
    np.testing.assert_array_equal(a.pos, b.pos)


def _bulk_radius(state):
    r = state.pos - jnp.mean(state.pos, axis=0)
    return float(jnp.sqrt(jnp.mean(jnp.sum(r * r, axis=1))))


@pytest.mark.slow
def test_default_kick_rule_keeps_a_settled_pile(x64):
    """A 27-sphere pile settled with k = 1 and continued with the rule's k stays as it is."""
    dt = 0.001
    rule = jd.Gravity.auto(dt, 1.0 / (4 / 3 * np.pi), G=1.0)  # unit spheres of unit mass
    assert rule.every > 5
    pile = _collapsing_cloud(n=27, dt=dt, spin=0.0).run(15000, progress=False)
    st = pile.state
    u = abs(float(gravity_potential_energy(st.pos, st.mass, 0.0, G=1.0)))
    assert float(st.kinetic_energy()) < 1e-3 * u, "the pile came to rest"
    split = dataclasses.replace(pile, system=dataclasses.replace(pile.system, gravity=rule))
    a = pile.run(5000, progress=False).state
    b = split.initialized().run(5000, progress=False).state
    assert float(b.kinetic_energy()) < 1e-3 * u
    # The pile still creeps (KE ~ 1e-4 |U|) and grain-scale rearrangements are chaotic,
    # so compare what is not: its size, and that the kicks inject no energy.
    assert abs(_bulk_radius(b) / _bulk_radius(a) - 1) < 2e-3  # measured 7e-4
    assert float(b.kinetic_energy()) < 2 * float(a.kinetic_energy())


@pytest.mark.slow
def test_fast_tree_in_the_step_follows_the_direct_sum(tmp_path):
    """A collapsing cloud with Gravity(method='fast'): close to direct, plan rebuilt as it moves."""
    fast = _collapsing_cloud(n=200, every=jd.Gravity(method="fast", margin=0.02), dtype=None)
    assert fast.state.gravity_plan is not None
    direct = _collapsing_cloud(n=200, dtype=None)
    plan0 = fast.state.gravity_plan
    a = direct.run(1000, progress=False).state
    b_sim = fast.run(1000, chunk=100, progress=False)
    b = b_sim.state
    assert b.gravity_plan is not plan0  # rebuilt between chunks once particles moved
    scale = float(jnp.max(jnp.linalg.norm(a.pos - a.pos.mean(0), axis=1)))
    dev = np.asarray(jnp.linalg.norm(a.pos - b.pos, axis=1))
    # Force errors ~5e-4; collisions amplify differences for the few grains in contact.
    assert np.quantile(dev, 0.9) < 1e-4 * scale
    np.testing.assert_allclose(b.kinetic_energy(), a.kinetic_energy(), rtol=1e-2)
    # snapshots leave the plan out; a loaded run rebuilds it
    back, _ = jd.load_simulation(jd.save_simulation(tmp_path / "f.h5", b_sim))
    assert back.state.gravity_plan is None
    assert back.run(200, progress=False).state.gravity_plan is not None
