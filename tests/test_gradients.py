"""Reverse-mode gradients through trajectories (float64 against central differences).

Three spheres on a floor that shakes vertically: one is launched with
backspin (it slides, then rolls under rolling friction, and hits the second),
one spins about the vertical (twisting friction), one rests against it. The
contacts with the floor last the whole run, so the normal, tangential,
rolling and twisting springs and their Coulomb caps all act on the outcome.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.005
NAMES = ("k_n", "e_n", "e_t", "mu_s", "mu_r", "mu_t")
THETA = (1e3, 0.6, 0.7, 0.3, 0.05, 0.1)
V0 = 0.3
AMPLITUDE = 1e-4


def _sim():
    mat = jd.Material(k_n=THETA[0], e_n=0.6, e_t=0.7, mu_s=0.3, mu_r=0.05, mu_t=0.1)
    floor = jd.plane((0, 0, 0), (0, 0, 1), mat).oscillating((0, 0, AMPLITUDE), 100.0)
    z = R - 1.3e-5  # resting overlap under gravity
    pos = [[0, 0, z], [0.02, 5e-4, z], [0.02 + 2 * R - 1e-5, 1e-3, z]]
    return jd.Simulation.create(
        pos, R, density=2500.0, velocities=[[V0, 0, 0], [0, 0, 0], [0, 0, 0]],
        spins=[[0, -20.0, 0], [0, 0, 15.0], [0, 0, 0]], material=mat, walls=floor,
        gravity=(0, 0, -9.81), dt=1e-4, dtype=np.float64,
    )  # fmt: skip


WEIGHTS = np.random.default_rng(0).normal(size=(3, 3))


def _outcome(sim, x, n_steps, checkpoint=False):
    """A weighted sum of final positions, velocities and spins; ``x`` = 6 params, v0, amplitude."""
    params = sim.params
    for name, value in zip(NAMES, x[:6], strict=True):
        params = jd.set_param(params, name, value)
    params = jd.set_param(params, "walls.amplitude", jnp.stack([0.0, 0.0, x[7]])[None])
    state = sim.state
    state = state.__class__(**{**vars(state), "vel": state.vel.at[0, 0].set(x[6])})
    out = jd.advance(jd.Simulation(state, params, sim.system), n_steps, checkpoint=checkpoint)
    s = out.state
    w = jnp.asarray(WEIGHTS)
    return 100 * jnp.sum(w * s.pos) + jnp.sum(w * s.vel) + 1e-3 * jnp.sum(w * s.spin)


X0 = np.array(THETA + (V0, AMPLITUDE))
LABELS = NAMES + ("initial velocity", "wall amplitude")


@pytest.fixture(scope="module")
def sim():
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield _sim()
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_gradients_match_central_differences(x64, sim):
    f = jax.jit(lambda x: _outcome(sim, x, 2000))
    x0 = jnp.asarray(X0)
    grad = np.asarray(jax.grad(f)(x0))
    final = jd.advance(sim, 2000).state
    assert int(final.nbrs.n_builds) > 10  # neighbour lists were rebuilt along the way
    assert int(final.diagnostics.n_wall_contacts) == 3  # floor contacts lasted throughout
    for i, label in enumerate(LABELS):
        # The law is continuous with kinks where a contact enters its onset zone
        # (ContactModel.onset): a step of 1e-6 X0 straddled one for the initial
        # velocity (one-sided slopes 19.6603 and 19.6694, pathwise 19.66031);
        # at 1e-7 the central difference is 19.66031.
        h = 1e-7 * X0[i]
        e = np.zeros_like(X0)
        e[i] = h
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert fd != 0, label
        assert abs(grad[i] - fd) <= 1e-4 * abs(fd), f"d/d{label}: grad {grad[i]} vs FD {fd}"


@pytest.mark.slow  # minutes on a cold compilation cache
def test_checkpointed_gradients_equal_plain_and_jit_equals_no_jit(x64, sim):
    x0 = jnp.asarray(X0)
    plain = np.asarray(jax.grad(lambda x: _outcome(sim, x, 600))(x0))
    # Segments of 7 steps: 85 checkpointed segments and a remainder of 5 steps.
    ck = np.asarray(jax.grad(lambda x: _outcome(sim, x, 600, 7))(x0))
    np.testing.assert_allclose(ck, plain, rtol=1e-12, atol=0)
    jitted = np.asarray(jax.jit(jax.grad(lambda x: _outcome(sim, x, 2)))(x0))
    with jax.disable_jit():  # every primitive eagerly, op by op
        eager = np.asarray(jax.grad(lambda x: _outcome(sim, x, 2))(x0))
    np.testing.assert_allclose(eager, jitted, rtol=1e-9, atol=1e-15 * np.abs(jitted).max())


@pytest.mark.slow
def test_gradient_through_ten_thousand_steps_with_checkpointing(x64, sim):
    """1e4 steps (1 s: the slide, the collision, rolling to rest), sqrt(n) checkpoints."""
    f = jax.jit(lambda x: _outcome(sim, x, 10_000, checkpoint=True))
    x0 = jnp.asarray(X0)
    grad = np.asarray(jax.grad(f)(x0))
    assert np.all(np.isfinite(grad))
    for i in (3, 4):  # mu_s, mu_r
        h = 1e-6 * X0[i]
        e = np.zeros_like(X0)
        e[i] = h
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert abs(grad[i] - fd) <= 1e-4 * abs(fd), f"d/d{LABELS[i]}: {grad[i]} vs {fd}"


@pytest.mark.slow  # 40 s of compilation per law; the default suite must stay under 10 min cold
@pytest.mark.parametrize("friction", ["cundall", "reset"])
def test_gradients_finite_at_contact_onset_and_at_rest(x64, friction):
    """A sphere exactly touching the floor (overlap 0) at rest: every gradient is finite."""
    mat = jd.Material(k_n=1e3, e_n=0.5, e_t=0.5, mu_s=0.3, mu_r=0.1, mu_t=0.1)
    sim = jd.Simulation.create(
        [[0, 0, R], [3 * R, 0, R]], R, density=2500.0, material=mat,
        walls=jd.plane((0, 0, 0), (0, 0, 1), mat), dt=1e-4,
        model=jd.ContactModel(friction=friction),
        dtype=np.float64,
    )  # fmt: skip

    def f(theta):
        params = sim.params
        for name, value in zip(NAMES, theta, strict=True):
            params = jd.set_param(params, name, value)
        s = jd.advance(jd.Simulation(sim.state, params, sim.system), 5).state
        return jnp.sum(s.pos) + jnp.sum(s.spin)

    grad = np.asarray(jax.grad(f)(jnp.asarray(THETA)))
    assert np.all(np.isfinite(grad)), grad


@pytest.mark.slow  # minutes on a cold compilation cache
def test_float32_gradient_through_a_jittered_pile_is_finite():
    """Tiny tangential slips (1e-12 m) must not overflow the history carry's derivative."""
    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.4)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = 0.01 + 0.0095 * g + np.random.default_rng(0).uniform(-1e-3, 1e-3, g.shape)
    sim = jd.Simulation.create(
        pos, 0.004, density=2500.0, material=mat, walls=jd.box((0, 0, 0), (0.05, 0.05, 1), mat),
        gravity=(0, 0, -9.81), dt=2e-5, dtype=np.float32,
    )  # fmt: skip

    def f(x):
        params = jd.set_param(jd.set_param(sim.params, "e_n", x[0]), "mu_s", x[1])
        out = jd.advance(jd.Simulation(sim.state, params, sim.system), 40)
        return jnp.sum(out.state.pos[:, 0] * jnp.arange(sim.state.n))

    grad = np.asarray(jax.grad(f)(jnp.asarray([0.5, 0.4], jnp.float32)))
    assert np.all(np.isfinite(grad)) and grad[0] != 0, grad


# --- derivatives that used to be silently wrong --------------------------------------


def _rebound(e_n=0.7, onset="resolved"):
    """A sphere hitting a plane at 1 m/s, no gravity, dt = tau / 800.37."""
    r, rho, k = 0.01, 2700.0, 1e5
    m = 4 / 3 * np.pi * rho * r**3
    mat = jd.Material(k_n=k, e_n=e_n, mu_s=0.0)
    dt = float(jd.contact_duration(k, e_n, m)) / 800.37
    sim = jd.Simulation.create(
        [[0, 0, r + 0.37 * dt]], r, density=rho, velocities=[[0, 0, -1.0]], material=mat,
        walls=jd.plane((0, 0, 0), (0, 0, 1), mat), dt=dt, model=jd.ContactModel(onset=onset),
        neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip
    return sim, 1300


@pytest.mark.slow  # 30 s per law; the default suite must stay under 10 min cold
@pytest.mark.parametrize("onset", ["resolved", "step"])
def test_pathwise_derivative_at_contact_exit_is_the_trend(x64, onset):
    """d v_out / d e_n against the secant over e_n in 0.65..0.75 (the exit moves by
    tens of steps). Resolved onset (default): 0.99985 against 0.99974 (1.1e-4). The
    plain law (onset="step"), whose force jumps from -C v_n to 0 when the overlap
    closes, gives 0.974 against 1.005: 3% off, a bias Gauss-Newton errors inherit."""
    sim, n = _rebound(onset=onset)

    def v_out(e):
        p = jd.set_param(sim.params, "e_n", e)
        return jd.advance(jd.Simulation(sim.state, p, sim.system), n).state.vel[0, 2]

    es = np.linspace(0.65, 0.75, 11)
    outs = np.asarray(jax.vmap(v_out)(jnp.asarray(es)))
    secant = np.polyfit(es, outs, 1)[0]
    pathwise = float(jax.grad(v_out)(0.7))
    if onset == "resolved":
        assert abs(pathwise / secant - 1) < 1e-3, (pathwise, secant)
    else:
        assert abs(pathwise / secant - 1) > 1e-2, (pathwise, secant)


def _rolling_ball(**kw):
    r, rho, k = 0.005, 2500.0, 2e4
    mat = jd.Material(k_n=k, e_n=0.5, mu_s=0.5, mu_r=0.0)
    m = 4 / 3 * np.pi * rho * r**3
    floor = jd.plane((0, 0, 0), (0, 0, 1), mat)
    return jd.Simulation.create(
        [[0, 0, r - m * 9.81 / k]], r, density=rho, material=mat, walls=floor,
        gravity=(0, 0, -9.81), velocities=[[0.2, 0, 0]], spins=[[0, 0.2 / r, 0]], dt=2e-5, **kw,
    )  # fmt: skip


def _distance(sim, mu_r, steps):
    p = jd.set_param(sim.params, "mu_r", mu_r)
    return jd.advance(jd.Simulation(sim.state, p, sim.system), steps).state.pos[0, 0]


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_rolling_follows_mu_r_set_after_creation(x64):
    """Created with mu_r = 0 (rolling used to be static structure: off for good),
    then mu_r set to 0.1: the rolling resistance acts (the ball rolls less far).
    An explicit rolling=False refuses a nonzero mu_r."""
    sim = _rolling_ball()
    free, resisted = float(_distance(sim, 0.0, 2000)), float(_distance(sim, 0.1, 2000))
    assert resisted < free - 1e-4, (free, resisted)  # observed 8.00 mm against 7.72 mm
    off = _rolling_ball(model=jd.ContactModel(rolling=False))
    with_mu_r = jd.Simulation(off.state, jd.set_param(off.params, "mu_r", 0.1), off.system)
    with pytest.raises(jd.InputError, match="rolling term is switched off"):
        jd.advance(with_mu_r, 10)


@pytest.mark.slow  # a reverse pass over 2000 steps: 30 s on a cold cache
def test_gradient_with_respect_to_mu_r_at_zero_is_not_zero(x64):
    """Traced parameters switch the rolling term on: d(distance)/d(mu_r) at mu_r = 0
    is the one-sided slope of the full law (before: exactly 0)."""
    sim = _rolling_ball()
    slope = float(jax.grad(lambda mu: _distance(sim, mu, 2000))(0.0))
    one_sided = (float(_distance(sim, 1e-6, 2000)) - float(_distance(sim, 0.0, 2000))) / 1e-6
    assert slope < 0 and abs(slope / one_sided - 1) < 1e-3, (slope, one_sided)


def test_gathered_particle_columns_differentiate_as_plain_gathers(x64):
    """``Particles.take``'s gather (``engine/forces.py::_gather_columns``) gathers the
    moving columns' tangents as rows: forward mode, reverse mode and ``vmap`` give
    the derivatives of plain column gathers, with repeated indices and a column that
    is not differentiated (a radius)."""
    from jaxdem.engine.forces import _gather_columns

    rng = np.random.default_rng(0)
    moving = tuple(jnp.asarray(rng.normal(size=10)) for _ in range(3))
    fixed = jnp.asarray(rng.uniform(1.0, 2.0, 10))
    k = jnp.asarray([3, 0, 9, 3, 5, 3])

    def loss(cols, gather):
        a, b, c, r = gather((cols[0], cols[1], fixed, cols[2]), k)
        return jnp.sum(jnp.sin(a) * r + b**2 * c)

    plain = lambda cols, k: tuple(x[k] for x in cols)  # noqa: E731
    for fn in (jax.grad, lambda f: jax.vmap(jax.grad(f))):
        batch = moving if fn is jax.grad else tuple(jnp.stack([m, 2 * m]) for m in moving)
        got = fn(lambda cols: loss(cols, _gather_columns))(batch)
        want = fn(lambda cols: loss(cols, plain))(batch)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-13, atol=1e-13)
    tangent = tuple(jnp.asarray(rng.normal(size=10)) for _ in range(3))
    _, got = jax.jvp(lambda *cols: loss(cols, _gather_columns), moving, tangent)
    _, want = jax.jvp(lambda *cols: loss(cols, plain), moving, tangent)
    np.testing.assert_allclose(got, want, rtol=1e-13)
