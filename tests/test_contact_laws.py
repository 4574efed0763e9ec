"""Unit tests of the per-contact law (docs/model.md) and of its lift to pairs.

Two layers:

- ``contact_law`` called alone on batches of hand-made contacts: damping
  coefficient, normal force, Coulomb cap of both friction rules, the reset
  rule's spring, gradients at the kinks.
- The engine's force evaluation through the public API (``Simulation.create``
  evaluates the accelerations of the initial state; ``conftest.rollout`` advances):
  action-reaction bit for bit, angular-momentum balance, spinning spheres and
  "gears", and the kinematics of the rolling rate.

Every test runs in float32 and float64 (``dtype`` fixture, conftest.py), except
the finite-difference gradient check (float64 only: differences need the digits).
Tolerances are relative to the natural scale of each quantity and are a few
hundred ulps of the dtype unless stated otherwise.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import CHUNK, rollout, tree_allclose

import jaxdem as jd
from jaxdem.physics import contact as C
from jaxdem.physics import vec as V

S = 0.01  # sphere radius [m]
RHO = 2700.0  # density [kg/m^3]
K_N = 2.827e5  # normal stiffness [N/m]
MASS = 4.0 / 3.0 * math.pi * RHO * S**3


def eps(dtype):
    return float(np.finfo(dtype).eps)


# --- calling the law directly ------------------------------------------------
# The law's vector layout is internal (component-first arrays, or the V3
# component triple); these adapters keep the tests independent of it.


def vin(a):
    """numpy ``(3, ...)`` -> the law's vector type."""
    a = jnp.asarray(a)
    return V.V3.from_array(a) if hasattr(V, "V3") else a


def vout(v):
    """The law's vector type -> numpy ``(3, ...)``."""
    return np.asarray(v.stack()) if hasattr(v, "stack") else np.asarray(v)


def geometry(n_hat, overlap, u, *, w_rel=None, w_mean=None, arm_coef=0.0, r_eff=S / 2, mass=None):
    shape = np.shape(overlap)
    z = np.zeros((3,) + shape)
    full = lambda a: jnp.broadcast_to(jnp.asarray(a, jnp.result_type(float)), shape)  # noqa: E731
    return C.ContactGeometry(
        n_hat=vin(n_hat),
        overlap=full(overlap),
        u=vin(u),
        w_rel=vin(z if w_rel is None else w_rel),
        w_mean=vin(z if w_mean is None else w_mean),
        arm_coef=full(arm_coef),
        r_eff=full(r_eff),
        mass=full(MASS / 2 if mass is None else mass),
    )


def history(slip=None, roll=None, twist=None, shape=()):
    z = np.zeros((3,) + tuple(shape))
    return C.ContactHistory(
        vin(z if slip is None else slip),
        vin(z if roll is None else roll),
        jnp.asarray(np.zeros(shape) if twist is None else twist, jnp.result_type(float)),
    )


def law(model, mat, dt, geom, hist):
    force, f_t, moment, new = jax.jit(C.contact_law, static_argnums=0)(model, mat, dt, geom, hist)
    return vout(force), vout(f_t), vout(moment), new


def random_unit(rng, n):
    v = rng.normal(size=(3, n))
    return v / np.linalg.norm(v, axis=0)


def tangent(v, n_hat):
    return v - np.sum(v * n_hat, axis=0) * n_hat


def damping(k, e, mu):
    """Closed form C = -2 ln(e) sqrt(k mu / (pi^2 + ln(e)^2)) (Schwartz et al. 2012)."""
    le = np.log(e)
    return -2.0 * le * np.sqrt(k * mu / (np.pi**2 + le**2))


def onset_weight(x, u_n, dt, onset="resolved"):
    """Weight of the dashpot: the part of the step spent in contact (docs/model.md).

    ``onset="resolved"``: ``1/2 + x / (|u_n| dt)`` within half a step's travel of
    ``x = 0``, else 1 in contact and 0 apart; ``"step"``: 1 in contact.
    """
    touching = np.where(x > 0, 1.0, 0.0)
    if onset == "step":
        return touching
    travel = np.abs(u_n) * dt
    zone = np.abs(x) < 0.5 * travel
    return np.where(zone, 0.5 + x / np.where(zone, travel, 1.0), touching)


# --- 8. pieces of the law ------------------------------------------------------


def test_damping_coefficient_and_duration_closed_form(dtype):
    e = np.array([0.05, 0.2, 0.5, 0.8, 0.99, 1.0])
    k = np.array([1e3, 2.827e5, 1e7, 5.0, 3.3e4, 1e9])
    mu = np.array([1e-3, MASS / 2, 2.0, 0.3, 1e-6, 7.0])
    c = np.asarray(
        jd.damping_coefficient(jnp.asarray(k, dtype), jnp.asarray(e, dtype), jnp.asarray(mu, dtype))
    )
    assert c.dtype == dtype
    np.testing.assert_allclose(c, damping(k, e, mu), rtol=20 * eps(dtype))
    assert c[-1] == 0.0  # e = 1: no dashpot
    tau = np.asarray(
        jd.contact_duration(jnp.asarray(k, dtype), jnp.asarray(e, dtype), jnp.asarray(mu, dtype))
    )
    # pi / sqrt(k/mu - (C/2mu)^2) simplifies to sqrt(mu/k) sqrt(pi^2 + ln(e)^2).
    np.testing.assert_allclose(
        tau, np.sqrt(mu / k) * np.sqrt(np.pi**2 + np.log(e) ** 2), rtol=50 * eps(dtype)
    )


@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("onset", ["resolved", "step"])
def test_normal_force_closed_form(dtype, clip, onset):
    """F_N = k x - w C_n u_n with the onset weight w (a third of these contacts are
    within half a step's travel of x = 0, where w < 1 and the law acts before the
    spheres touch); zero beyond."""
    rng = np.random.default_rng(1)
    n = 64
    dt = 1e-6
    n_hat = random_unit(rng, n)
    x = rng.uniform(-1e-4, 1e-3, n) * S  # some not touching
    u_n = rng.uniform(-2.0, 2.0, n)  # < 0: approaching
    mu = rng.uniform(0.2, 2.0, n) * MASS
    e_n = 0.3
    mat = jd.Material(k_n=K_N, e_n=e_n, mu_s=0.0)
    model = C.ContactModel(clip_attractive=clip, onset=onset)
    force, f_t, moment, hist = law(
        model, mat, dt, geometry(n_hat, x, u_n * n_hat, mass=mu), history(shape=(n,))
    )
    w = onset_weight(x, u_n, dt, onset)
    f_mag = K_N * np.maximum(x, 0.0) - w * damping(K_N, e_n, mu) * u_n  # repulsive > 0
    if clip:
        f_mag = np.maximum(f_mag, 0.0)
    expected = np.where(w > 0, -f_mag, 0.0) * n_hat  # on p, n_hat points p -> n
    np.testing.assert_allclose(force, expected, rtol=0, atol=200 * eps(dtype) * np.abs(f_mag).max())
    assert np.all(f_t == 0) and np.all(moment == 0)
    if not clip:  # the attractive dashpot tail is kept: some contacts pull
        assert np.any((x > 0) & (f_mag < 0))
    if onset == "resolved":  # not vacuous: contacts inside the onset zone, touching or not
        assert np.sum((w > 0) & (w < 1) & (x < 0)) >= 3 and np.sum((w < 1) & (x > 0)) >= 3


def _random_contacts(rng, n, scale_slip):
    """Touching contacts with random normals, velocities and (tangent) springs."""
    n_hat = random_unit(rng, n)
    x = rng.uniform(1e-5, 1e-3, n) * S
    u = rng.normal(size=(3, n)) * rng.choice([0.0, 1e-3, 1.0], size=n)
    slip = tangent(rng.normal(size=(3, n)), n_hat) * scale_slip * rng.uniform(0, 1, n)
    return n_hat, x, u, slip


@pytest.mark.parametrize("friction", ["cundall", "reset"])
@pytest.mark.parametrize("e_t", [1.0, 0.4])
def test_friction_never_exceeds_coulomb(dtype, friction, e_t):
    rng = np.random.default_rng(2)
    n = 400
    n_hat, x, u, slip = _random_contacts(rng, n, scale_slip=1e-3 * S)
    mat = jd.Material(k_n=K_N, e_n=0.4, e_t=e_t, mu_s=0.5, mu_r=0.3, mu_t=0.2)
    model = C.ContactModel(friction=friction, rolling=True, twisting=True)
    w = rng.normal(size=(3, n)) * 10.0
    geom = geometry(n_hat, x, u, w_rel=w, w_mean=0.5 * w, arm_coef=rng.normal(size=n) * 50.0)
    force, f_t, moment, _ = law(model, mat, 2.5e-6, geom, history(slip=slip, shape=(n,)))
    f_n = force - f_t
    f_n_abs = np.linalg.norm(f_n, axis=0)
    # f_t lies in the tangent plane and f_n along the normal.
    scale = np.linalg.norm(force, axis=0) + 1e-30
    assert np.all(np.abs(np.sum(f_t * n_hat, axis=0)) <= 100 * eps(dtype) * scale)
    assert np.all(np.linalg.norm(tangent(f_n, n_hat), axis=0) <= 100 * eps(dtype) * scale)
    ft_abs = np.linalg.norm(f_t, axis=0)
    assert np.all(ft_abs <= 0.5 * f_n_abs * (1 + 100 * eps(dtype)))
    # The test is not vacuous: many contacts sit at the cap (for 'reset' with
    # e_t = 1 the sliding force is C_t |u_t| = 0, so they sit below it).
    at_cap = np.isclose(ft_abs, 0.5 * f_n_abs, rtol=1e-4)
    assert at_cap.sum() > (n // 10 if (friction, e_t) != ("reset", 1.0) else -1)


def _trial_and_cap(mat_np, n_hat, x, u, slip, dt, mu):
    u_t = tangent(u, n_hat)
    c_n = damping(mat_np["k_n"], mat_np["e_n"], mu)
    c_t = damping(mat_np["k_t"], mat_np["e_t"], mu)
    u_n = np.sum(u * n_hat, axis=0)
    f_n = mat_np["k_n"] * x - onset_weight(x, u_n, dt) * c_n * u_n
    s_new = slip + u_t * dt
    trial = mat_np["k_t"] * s_new + c_t * u_t
    return u_t, c_t, s_new, trial, mat_np["mu_s"] * np.abs(f_n)


@pytest.mark.parametrize("friction", ["cundall", "reset"])
def test_slip_rule_after_coulomb_limit(dtype, friction):
    """'reset': where the trial force exceeds the cap the spring is exactly zero and
    F_T = min(mu_s|F_N|, C_t|u_t|) t_hat; 'cundall': the spring is rescaled so that
    |k_t S + C_t u_t| = mu_s |F_N| and F_T is the trial force scaled to the cap.
    Below the cap both keep S + u_t dt and F_T = k_t S + C_t u_t."""
    rng = np.random.default_rng(3)
    n = 400
    dt = 2.5e-6
    n_hat, x, u, slip = _random_contacts(rng, n, scale_slip=2e-3 * S)
    p = dict(k_n=K_N, e_n=0.4, k_t=2.0 / 7.0 * K_N, e_t=0.3, mu_s=0.5)
    mat = jd.Material(k_n=p["k_n"], e_n=p["e_n"], e_t=p["e_t"], mu_s=p["mu_s"])
    model = C.ContactModel(friction=friction)
    # No mean spin about the normal, so carrying the (tangent) spring is the identity.
    _, f_t, _, new = law(model, mat, dt, geometry(n_hat, x, u), history(slip=slip, shape=(n,)))
    new_slip = vout(new.slip)
    u_t, c_t, s_new, trial, cap = _trial_and_cap(p, n_hat, x, u, slip, dt, MASS / 2)
    size = np.linalg.norm(trial, axis=0)
    over = size > cap * (1 + 1e-3)
    under = size < cap * (1 - 1e-3)
    assert over.sum() > n // 10 and under.sum() > n // 10
    tol = 1e3 * eps(dtype)
    ft_scale = np.maximum(size, cap)
    np.testing.assert_allclose(f_t[:, under], trial[:, under], rtol=0, atol=tol * ft_scale.max())
    np.testing.assert_allclose(
        new_slip[:, under], s_new[:, under], rtol=0, atol=tol * np.abs(s_new).max()
    )
    if friction == "reset":
        assert np.all(new_slip[:, over] == 0.0)
        u_abs = np.linalg.norm(u_t, axis=0)
        mag = np.minimum(cap, c_t * u_abs)
        expected = np.where(u_abs > 0, mag / np.where(u_abs > 0, u_abs, 1.0), 0.0) * u_t
        np.testing.assert_allclose(
            f_t[:, over], expected[:, over], rtol=0, atol=tol * ft_scale.max()
        )
    else:
        spring = p["k_t"] * new_slip + c_t * u_t
        np.testing.assert_allclose(np.linalg.norm(spring[:, over], axis=0), cap[over], rtol=tol)
        np.testing.assert_allclose(
            f_t[:, over],
            (trial * cap / np.where(size > 0, size, 1.0))[:, over],
            rtol=0,
            atol=tol * ft_scale.max(),
        )


def _kink_cases(dtype):
    """Contacts (one per column) at the non-smooth points of the law."""
    nz = np.array([0.0, 0.0, 1.0])
    cap_slip = 0.5 * K_N * 1e-4 * S / (2.0 / 7.0 * K_N)  # |k_t S| = mu_s k_n x exactly
    cases = {
        # name: (overlap, u, slip, w_rel)
        "onset": (1e-9 * S, np.zeros(3), np.zeros(3), np.zeros(3)),
        "onset_moving": (
            1e-9 * S,
            np.array([0.3, 0.0, -1.0]),
            np.zeros(3),
            np.array([1.0, 2.0, 3.0]),
        ),
        "touch_exactly_zero": (
            0.0,
            np.array([0.3, 0.0, -1.0]),
            np.zeros(3),
            np.array([1.0, 2.0, 3.0]),
        ),
        "at_coulomb_cap": (1e-4 * S, np.zeros(3), np.array([cap_slip, 0.0, 0.0]), np.zeros(3)),
        "sliding": (
            1e-4 * S,
            np.array([1.0, 0.5, 0.0]),
            np.array([1e-6, 0.0, 0.0]),
            np.array([0.0, 20.0, 5.0]),
        ),
        "sticking": (
            1e-4 * S,
            np.array([1e-4, 0.0, 0.0]),
            np.array([1e-9, 0.0, 0.0]),
            np.array([0.0, 1e-3, 1e-3]),
        ),
        "separating_tail": (1e-7 * S, np.array([0.0, 0.0, 2.0]), np.zeros(3), np.zeros(3)),
    }
    cols = [cases[k] for k in cases]
    x = np.array([c[0] for c in cols])
    u, slip, w = (np.stack([c[i] for c in cols], axis=1) for i in (1, 2, 3))
    n_hat = np.repeat(nz[:, None], len(cols), axis=1)
    return list(cases), n_hat, x, u, slip, w


@pytest.mark.parametrize("friction", ["cundall", "reset"])
@pytest.mark.parametrize("e_n", [0.5, 1.0])
def test_gradients_finite_at_kinks(dtype, friction, e_n):
    names, n_hat, x, u, slip, w = _kink_cases(dtype)
    model = C.ContactModel(friction=friction, rolling=True, twisting=True)
    geom = geometry(n_hat, x, u, w_rel=w, w_mean=0.5 * w, arm_coef=-10.0)
    hist = history(slip=slip, shape=x.shape)
    weights = jnp.asarray(np.random.default_rng(4).normal(size=(4, 3, x.size)))

    def per_contact(k_n, e_n, mu_s):
        mat = jd.Material(k_n=k_n, e_n=e_n, e_t=0.5, mu_s=mu_s, mu_r=0.2, mu_t=0.1)
        force, f_t, moment, new = C.contact_law(model, mat, 2.5e-6, geom, hist)
        vecs = [force, f_t, moment, new.slip]
        stacked = [v.stack() if hasattr(v, "stack") else v for v in vecs]
        return sum(jnp.sum(wt * v, axis=0) for wt, v in zip(weights, stacked, strict=True))

    args = tuple(jnp.asarray(a, dtype) for a in (K_N, e_n, 0.5))
    jac = jax.jit(jax.jacobian(per_contact, argnums=(0, 1, 2)))(*args)
    for name_arg, g in zip(("k_n", "e_n", "mu_s"), jac, strict=True):
        g = np.asarray(g)
        bad = [names[i] for i in np.nonzero(~np.isfinite(g))[0]]
        assert not bad, f"non-finite d/d{name_arg} at {bad}"
    # Sliding: dF_T/dmu_s = |F_N| is nonzero (the gradient really flows through the cap).
    assert np.asarray(jac[2])[names.index("sliding")] != 0


def test_gradients_match_finite_differences(x64):
    """Away from the kinks the law is smooth: jax.grad agrees with central differences."""
    rng = np.random.default_rng(5)
    n = 32
    n_hat, x, u, slip = _random_contacts(rng, n, scale_slip=1e-3 * S)
    w = rng.normal(size=(3, n)) * 10.0
    geom = geometry(n_hat, x, u, w_rel=w, w_mean=0.5 * w, arm_coef=rng.normal(size=n) * 50.0)
    hist = history(slip=slip, shape=(n,))
    model = C.ContactModel(rolling=True, twisting=True)
    weights = jnp.asarray(rng.normal(size=(3, n)))

    def energy(p):
        mat = jd.Material(k_n=p[0], e_n=p[1], e_t=0.5, mu_s=p[2], mu_r=0.2, mu_t=0.1)
        force, _, moment, _ = C.contact_law(model, mat, 2.5e-6, geom, hist)
        vecs = [v.stack() if hasattr(v, "stack") else v for v in (force, moment)]
        return jnp.sum(weights * vecs[0]) + 100.0 * jnp.sum(weights * vecs[1])

    energy = jax.jit(energy)
    p0 = jnp.asarray([K_N, 0.5, 0.5])
    grad = np.asarray(jax.jit(jax.grad(energy))(p0))
    rel_step = 1e-6
    fd = []
    for i in range(3):
        h = rel_step * float(p0[i])
        dp = jnp.zeros(3).at[i].set(h)
        fd.append((float(energy(p0 + dp)) - float(energy(p0 - dp))) / (2 * h))
    # Central differences: truncation ~h^2, round-off ~1e-16 / 1e-6; no contact
    # crosses a kink within +-1e-6 relative change (checked by the agreement).
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())


# --- engine-level: action-reaction, angular momentum ------------------------


# All pair simulations share one static structure (largest radius R_MAX, brute
# neighbour search, rolling and twisting on), so they share compilations: only
# values (material, dt, radii, states) differ between tests.
R_MAX = 2.5 * S


def _pair_sim(dtype, r, radii, v, w, *, masses=None, mat=None, friction="cundall", dt=2.5e-6):
    assert max(radii) == R_MAX
    mat = mat or jd.Material(k_n=K_N, e_n=0.5, e_t=0.5, mu_s=0.4, mu_r=0.2, mu_t=0.3)
    return jd.Simulation.create(
        np.asarray(r),
        np.asarray(radii),
        masses=masses,
        density=None if masses is not None else RHO,
        velocities=np.asarray(v),
        spins=np.asarray(w),
        material=mat,
        dt=dt,
        dtype=dtype,
        model=jd.ContactModel(friction=friction, rolling=True, twisting=True),
        neighbors=jd.NeighborSearch(backend="brute"),
    )


def _random_touching_pair(rng, radii, overlap_frac=0.01, origin=(0.3, -0.2, 0.5)):
    n_hat = random_unit(rng, 1)[:, 0]
    d = (radii[0] + radii[1]) * (1 - overlap_frac)
    r0 = np.asarray(origin) + rng.normal(size=3) * 0.01
    return np.stack([r0, r0 + d * n_hat]), n_hat


@pytest.mark.parametrize("friction", ["cundall", "reset"])
def test_pair_forces_are_exactly_opposite(dtype, friction):
    """Equal masses, different radii: a_1 == -a_0 bit for bit (the pair law is
    evaluated once in a canonical orientation), before and after history builds up."""
    rng = np.random.default_rng(6)
    radii = np.array([S, R_MAX])
    r, _ = _random_touching_pair(rng, radii)
    v = rng.normal(size=(2, 3)) * 0.1
    w = rng.normal(size=(2, 3)) * 20.0
    sim = _pair_sim(dtype, r, radii, v, w, masses=MASS, friction=friction)
    assert int(sim.state.diagnostics.n_pair_contacts) == 1
    _, rec = rollout(sim, CHUNK)  # one compiled chunk; the first steps are in contact
    for acc in [np.asarray(sim.state.acc)] + list(rec["acc"][:3]):
        assert np.any(acc != 0)
        np.testing.assert_array_equal(acc[1], -acc[0])


@pytest.mark.parametrize("friction", ["cundall", "reset"])
def test_pair_angular_momentum_balance(dtype, friction):
    """sum_i (r_i x F_i + T_i) = 0: the tangential force acts at the contact point
    (arms l_p + l_n = d) and rolling/twisting moments are equal and opposite."""
    rng = np.random.default_rng(7)
    radii = np.array([0.6 * R_MAX, R_MAX])
    r, _ = _random_touching_pair(rng, radii, overlap_frac=0.02)
    v = rng.normal(size=(2, 3)) * 0.2
    w = rng.normal(size=(2, 3)) * 30.0
    sim = _pair_sim(dtype, r, radii, v, w, friction=friction)
    assert sim.system.model.rolling and sim.system.model.twisting
    st = sim.state
    _, rec = rollout(sim, CHUNK)
    m = np.asarray(st.mass, np.float64)[:, None]
    inertia = np.asarray(st.inertia, np.float64)[:, None]
    states = [(st.pos, st.acc, st.ang_acc)] + [
        (rec["pos"][i], rec["acc"][i], rec["ang_acc"][i]) for i in range(3)
    ]
    for pos, acc, ang_acc in states:
        force = m * np.asarray(acc, np.float64)
        torque = inertia * np.asarray(ang_acc, np.float64)
        pos = np.asarray(pos, np.float64)
        moments = np.cross(pos, force) + torque
        scale = np.abs(np.cross(pos, force)).max() + np.abs(torque).max()
        assert np.abs(torque).max() > 1e-3 * scale  # torques are not negligible
        np.testing.assert_allclose(moments.sum(axis=0), 0.0, atol=300 * eps(dtype) * scale)
        np.testing.assert_allclose(
            force.sum(axis=0), 0.0, atol=50 * eps(dtype) * np.abs(force).max()
        )


def test_contact_history_survives_a_forced_rebuild(dtype):
    """docs/model.md: the history belongs to the pair. A slow oblique, spinning
    collision is interrupted mid-contact by a forced neighbour-list rebuild; the
    run goes on bit for bit as without it."""
    radii = np.array([R_MAX, R_MAX])
    d0 = 2 * R_MAX + 0.3e-2 * 300 * 1e-6  # touches after ~300 steps at 3 mm/s
    r = np.array([[0.0, 0.0, 0.0], [d0, 0.0, 0.0]])
    v = np.array([[0.0, 0.0, 0.0], [-3e-3, 1e-3, -2e-3]])
    w = np.array([[0.0, 1.0, 2.0], [3.0, 0.0, -1.0]])
    sim = _pair_sim(dtype, r, radii, v, w, dt=1e-6)
    sim, _ = rollout(sim, CHUNK)
    hist = sim.state.contacts.pairs
    assert int(sim.state.diagnostics.n_pair_contacts) == 1
    assert np.abs(vout(hist.slip)).max() > 0 and np.abs(vout(hist.roll)).max() > 0
    rebuilt = sim.rebuild_neighbors()
    assert int(rebuilt.state.nbrs.n_builds) == int(sim.state.nbrs.n_builds) + 1
    _, plain = rollout(sim, CHUNK)
    _, after = rollout(rebuilt, CHUNK)
    assert tree_allclose(plain, after, rtol=0.0)


# --- 6. spinning spheres slide, gears do not ------------------------------------


def _lever_arms(r, radii):
    d = float(np.linalg.norm(r[1] - r[0]))
    l_p = (radii[0] ** 2 - radii[1] ** 2 + d**2) / (2 * d)
    return d, l_p, d - l_p


@pytest.mark.parametrize("radius_ratio", [1.0, 2.5])
def test_same_sense_spins_slide_against_each_other(dtype, radius_ratio):
    """Both spin +w about y, centres along x: the surfaces at the contact move in
    opposite directions, u = (l_p + l_n) w (x cross y) = d w z. The first force
    evaluation (spring S = u_t dt) gives F_T = (k_t dt + C_t) u_t on p, minus that on n,
    and both torques oppose the spins."""
    radii = np.array([R_MAX / radius_ratio, R_MAX])
    d0 = (radii.sum()) * 0.99
    r = np.array([[0.0, 0.0, 0.0], [d0, 0.0, 0.0]])
    w0 = 10.0
    spins = np.array([[0.0, w0, 0.0], [0.0, w0, 0.0]])
    mat = jd.Material(k_n=K_N, e_n=0.5, e_t=0.5, mu_s=0.5)
    sim = _pair_sim(dtype, r, radii, np.zeros((2, 3)), spins, mat=mat)
    st = sim.state
    force = np.asarray(st.mass, np.float64)[:, None] * np.asarray(st.acc, np.float64)
    f_t = force.copy()
    f_t[:, 0] = 0.0  # tangential = perpendicular to the x axis
    mu = float(st.mass[0] * st.mass[1] / (st.mass[0] + st.mass[1]))
    d, l_p, l_n = _lever_arms(np.asarray(st.pos, np.float64), np.asarray(st.radius, np.float64))
    u_t = d * w0 * np.array([0.0, 0.0, 1.0])
    expected = (2.0 / 7.0 * K_N * 2.5e-6 + damping(2.0 / 7.0 * K_N, 0.5, mu)) * u_t
    assert np.linalg.norm(expected) < 0.5 * abs(force[0, 0])  # below the Coulomb cap: a spring
    np.testing.assert_allclose(f_t[0], expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(f_t[1], -f_t[0], rtol=1e-5, atol=1e-7 * np.abs(expected).max())
    torque_y = np.asarray(st.inertia)[:, None] * np.asarray(st.ang_acc)
    assert torque_y[0, 1] < 0 and torque_y[1, 1] < 0  # friction brakes both spins
    np.testing.assert_allclose(torque_y[:, 1], [-l_p * expected[2], -l_n * expected[2]], rtol=1e-4)
    spin1 = rollout(sim, CHUNK)[1]["spin"][0]  # after one step
    assert spin1[0, 1] < w0 and spin1[1, 1] < w0


@pytest.mark.parametrize("radius_ratio", [1.0, 2.5])
def test_counter_rotating_gears_feel_no_friction(dtype, radius_ratio):
    """w_p l_p = -w_n l_n: the surfaces move together at the contact (u = 0), so no
    tangential force and no torque, however large the friction coefficient."""
    radii = np.array([R_MAX / radius_ratio, R_MAX])
    r = np.array([[0.0, 0.0, 0.0], [radii.sum() * 0.99, 0.0, 0.0]], dtype)
    _, l_p, l_n = _lever_arms(r.astype(np.float64), radii.astype(dtype).astype(np.float64))
    w0 = 10.0
    spins = np.array([[0.0, w0, 0.0], [0.0, -w0 * l_p / l_n, 0.0]])
    mat = jd.Material(k_n=K_N, e_n=0.5, e_t=0.5, mu_s=1.0)
    sim = _pair_sim(dtype, r, radii, np.zeros((2, 3)), spins, mat=mat)
    st = sim.state
    force = np.asarray(st.mass, np.float64)[:, None] * np.asarray(st.acc, np.float64)
    torque = np.asarray(st.inertia, np.float64)[:, None] * np.asarray(st.ang_acc, np.float64)
    f_n = abs(force[0, 0])
    assert f_n > 0
    # The sliding case above gives |F_T| ~ 0.05 |F_N|; here only round-off of u remains.
    assert np.abs(force[:, 1:]).max() <= 1e3 * eps(dtype) * f_n
    assert np.abs(torque).max() <= 1e3 * eps(dtype) * f_n * S
    # One step later the pair has been pushed apart by ~a dt^2 ~ 1e-8 m, which
    # changes the lever arms (unequal radii) by ~1e-6 relative: the gear
    # condition then holds to that level only.
    spin1 = rollout(sim, CHUNK)[1]["spin"][0]  # after one step
    np.testing.assert_allclose(spin1, spins, rtol=1e-6, atol=1e3 * eps(dtype) * w0)


# --- 9. rolling-rate kinematics -------------------------------------------------
# v_r = w_rel_t + ((l_p - l_n) / (2 l_p l_n)) (n_hat x u). It is read back from the
# engine: with mu_s = 0 (no tangential force), e_n = 1 (no rolling damper), no
# twisting and an unreachable rolling cap, the first force evaluation's moment on
# p is M_r = k_r theta_r with theta_r = v_r dt, k_r = k_n (beta R*)^2.

BETA = 0.5
DT = 2.5e-6


def _rolling_rate(dtype, r, radii, v, w, walls=None):
    # mu_t = 0: the twisting slider is on (shared structure) but its cap is 0.
    mat = jd.Material(k_n=K_N, e_n=1.0, mu_s=0.0, mu_r=1e12, mu_t=0.0, beta=BETA)
    if walls is None:
        sim = _pair_sim(dtype, r, radii, v, w, mat=mat)
    else:
        sim = jd.Simulation.create(
            np.asarray(r),
            np.asarray(radii),
            density=RHO,
            velocities=np.asarray(v),
            spins=np.asarray(w),
            material=mat,
            walls=walls,
            dt=DT,
            dtype=dtype,
            model=jd.ContactModel(rolling=True, twisting=True),
            neighbors=jd.NeighborSearch(backend="brute"),
        )
    st = sim.state
    torque = np.asarray(st.inertia, np.float64)[:, None] * np.asarray(st.ang_acc, np.float64)
    radius = np.asarray(st.radius, np.float64)
    r_eff = radius[0] if walls is not None else radius[0] * radius[1] / radius.sum()
    k_r = K_N * (BETA * r_eff) ** 2
    return torque / (k_r * DT), sim


def _migration_rolling_rate(r, radii, v, w, h=1e-7):
    """(d / (l_p l_n)) n_hat x (mean velocity of the contact point over the two surfaces).

    The contact point c = r_p + l_p n_hat; its velocity relative to the material
    of body b at c is m_b = c' - (v_b + w_b x (c - r_b)). Their mean is the
    rolling velocity of Kuhn & Bagi (2004); c' by central differences.
    """

    def contact(t):
        rp, rn = r[0] + v[0] * t, r[1] + v[1] * t
        d = np.linalg.norm(rn - rp)
        l_p = (radii[0] ** 2 - radii[1] ** 2 + d**2) / (2 * d)
        return rp + l_p * (rn - rp) / d

    c = contact(0.0)
    c_dot = (contact(h) - contact(-h)) / (2 * h)
    m = [c_dot - (v[b] + np.cross(w[b], c - r[b])) for b in (0, 1)]
    d = np.linalg.norm(r[1] - r[0])
    n_hat = (r[1] - r[0]) / d
    l_p = np.linalg.norm(c - r[0])
    return (d / (l_p * (d - l_p))) * np.cross(n_hat, 0.5 * (m[0] + m[1]))


def test_rolling_rate_zero_for_rigid_motion(dtype):
    """The pair moving as one rigid body (translation + rotation) does not roll."""
    rng = np.random.default_rng(8)
    radii = np.array([S, R_MAX])
    r, _ = _random_touching_pair(rng, radii)
    r = r.astype(dtype).astype(np.float64)
    omega = rng.normal(size=3) * 20.0
    v_com = rng.normal(size=3) * 0.3
    v = v_com + np.cross(omega, r - r[0])
    w = np.stack([omega, omega])
    v_r, sim = _rolling_rate(dtype, r, radii, v, w)
    assert int(sim.state.diagnostics.n_pair_contacts) == 1
    np.testing.assert_allclose(v_r, 0.0, atol=1e3 * eps(dtype) * np.linalg.norm(omega))


def test_rolling_rate_of_sphere_rolling_around_fixed_sphere(dtype):
    """A small sphere rolling without slip on a fixed big one (unequal radii):
    v_r = tangential part of its spin (the unequal-arm term vanishes with u = 0)."""
    rng = np.random.default_rng(9)
    radii = np.array([R_MAX, R_MAX / 5.0])  # p: big, fixed; n: small, rolling on it
    r, n_hat = _random_touching_pair(rng, radii)
    r = r.astype(dtype).astype(np.float64)
    d, l_p, l_n = _lever_arms(r, radii.astype(dtype).astype(np.float64))
    n_hat = (r[1] - r[0]) / d
    w_n = rng.normal(size=3) * 20.0
    v_n = -l_n * np.cross(n_hat, w_n)  # no slip: v_n + l_n n_hat x w_n = 0
    v = np.stack([np.zeros(3), v_n])
    w = np.stack([np.zeros(3), w_n])
    v_r, _ = _rolling_rate(dtype, r, radii, v, w)
    w_t = w_n - np.dot(w_n, n_hat) * n_hat
    np.testing.assert_allclose(v_r[0], w_t, rtol=0, atol=1e-4 * np.linalg.norm(w_t))
    np.testing.assert_allclose(v_r[1], -w_t, rtol=0, atol=1e-4 * np.linalg.norm(w_t))


@pytest.mark.parametrize("radius_ratio", [1.0, 0.4, 3.0])
def test_rolling_rate_is_mean_contact_migration(dtype, radius_ratio):
    """General motion: v_r equals (d/(l_p l_n)) n_hat x (m_p + m_n)/2, the mean rate at
    which the contact point moves over the two surfaces (Kuhn & Bagi 2004 rolling).
    This fixes the sign of the unequal-arm term: +(l_p - l_n)/(2 l_p l_n) with u the
    velocity of n's surface relative to p's; for equal radii the term vanishes."""
    rng = np.random.default_rng(10)
    radii = np.array(
        [R_MAX, R_MAX * radius_ratio] if radius_ratio <= 1 else [R_MAX / radius_ratio, R_MAX]
    )
    r, _ = _random_touching_pair(rng, radii, overlap_frac=0.005)
    r = r.astype(dtype).astype(np.float64)
    radii_d = radii.astype(dtype).astype(np.float64)
    v = rng.normal(size=(2, 3)) * 0.5
    w = rng.normal(size=(2, 3)) * 30.0
    v_r, _ = _rolling_rate(dtype, r, radii, v, w)
    expected = _migration_rolling_rate(r, radii_d, v, w)
    tol = (1e-4 if dtype == np.float32 else 1e-7) * np.linalg.norm(expected)
    np.testing.assert_allclose(v_r[0], expected, rtol=0, atol=tol)
    np.testing.assert_allclose(v_r[1], -expected, rtol=0, atol=tol)
    if radius_ratio != 1.0:  # the arm term matters here: w_rel_t alone is wrong
        d, l_p, l_n = _lever_arms(r, radii_d)
        n_hat = (r[1] - r[0]) / d
        w_rel = w[1] - w[0]
        assert np.linalg.norm(w_rel - np.dot(w_rel, n_hat) * n_hat - expected) > 100 * tol


def test_rolling_rate_on_a_wall(dtype):
    """Wall limit (l_n -> infinity): v_r = -w_t - (1/(2 l_p)) n_hat x u_t
    = (1/l_p) n_hat x (m_p + m_wall)/2; rolling without slip gives v_r = -w_t."""
    rng = np.random.default_rng(11)
    mat = jd.Material(k_n=K_N, e_n=1.0, mu_s=0.0, mu_r=1e12, beta=BETA)
    walls = jd.plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], mat)
    z = S * (1 - 0.005)
    r = np.array([[0.01, -0.02, z]], dtype).astype(np.float64)
    v = rng.normal(size=(1, 3)) * 0.5
    w = rng.normal(size=(1, 3)) * 30.0
    v_r, _ = _rolling_rate(dtype, r, [S], v, w, walls=walls)
    l_p = r[0, 2]
    n_hat = np.array([0.0, 0.0, -1.0])
    c = r[0] + l_p * n_hat
    c_dot = np.array([v[0, 0], v[0, 1], 0.0])  # the contact point stays on the wall below r
    m_p = c_dot - (v[0] + np.cross(w[0], c - r[0]))
    expected = (1.0 / l_p) * np.cross(n_hat, 0.5 * (m_p + c_dot))
    tol = (1e-4 if dtype == np.float32 else 1e-7) * np.linalg.norm(expected)
    np.testing.assert_allclose(v_r[0], expected, rtol=0, atol=tol)
    # Rolling without slip: the surface point v - l_p n_hat x w is at rest, then v_r = -w_t.
    w_t = np.array([w[0, 0], w[0, 1], 0.0])
    v_roll = (l_p * np.cross(n_hat, w[0]))[None]
    v_r, _ = _rolling_rate(dtype, r, [S], v_roll, w, walls=walls)
    np.testing.assert_allclose(v_r[0], -w_t, rtol=0, atol=1e-4 * np.linalg.norm(w_t))
