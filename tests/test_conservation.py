"""Invariants of an isolated system (docs/model.md), in float32 and float64.

- Linear and angular momentum are conserved to round-off with every
  dissipative and frictional model switched on: pair forces are evaluated once
  per pair in a canonical orientation (exactly opposite on the two sides) and
  torques are taken at the contact point, so the only error left is
  floating-point rounding of the per-particle updates.
- Without damping and friction the total energy (kinetic + normal-spring
  potential) is conserved to the order of the leapfrog: the largest energy
  error over a run falls as dt^2.

"Round-off" here means: the drift after ``n`` steps is at most a small multiple
of ``eps * n * scale``, where ``eps`` is the dtype's machine epsilon
(1.2e-7 / 2.2e-16) and ``scale`` the sum of the magnitudes of the
contributions (sum_i m_i |v_i| for momentum; sum_i |r_i x m_i v_i| + I_i |w_i|
about the centre of mass for angular momentum).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.01
RHO = 2700.0


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    """Run the test in one float dtype; x64 is switched for the test only."""
    previous = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", request.param == "float64")
    try:
        yield np.dtype(request.param)
    finally:
        jax.config.update("jax_enable_x64", previous)


def gas(seed=0, speed=0.2, spin=20.0):
    """48 spheres (radii 0.9-1 R) on a 4 x 4 x 3 lattice of spacing 2.02 R (gaps
    0.02-0.22 R, none closed) with random velocities and spins and a net drift:
    every sphere collides within a few ms. Positions and radii are the same for
    every seed (so is the neighbour-list structure: one compilation); the
    velocities and spins differ."""
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(3), indexing="ij"), -1)
    pos = g.reshape(-1, 3) * 2.02 * R
    n = len(pos)
    radius = rng.uniform(0.9, 1.0, n) * R
    radius[0] = R
    pos = pos + rng.uniform(-0.005 * R, 0.005 * R, pos.shape)
    rng = np.random.default_rng(seed)
    vel = rng.normal(0.0, speed, (n, 3)) + np.array([0.05, -0.02, 0.03])
    spins = rng.normal(0.0, spin, (n, 3))
    return pos, radius, vel, spins


def make_sim(dtype, material, dt, seed=0, **kw):
    """Rolling and twisting are on for every material (with mu_r = mu_t = 0 their
    sliders cap the moments at zero), so all the tests in this file share one
    compiled step per dtype."""
    pos, radius, vel, spins = gas(seed)
    sim = jd.Simulation.create(
        pos,
        radius,
        density=RHO,
        velocities=vel,
        spins=spins,
        material=material,
        dt=dt,
        model=jd.ContactModel(rolling=True, twisting=True),
        neighbors=jd.NeighborSearch(skin=0.2 * R, capacity=16),
        dtype=dtype,
        **kw,
    )
    return with_fixed_capacities(sim, capacity=16, pair_capacity=400, wall_capacity=1)


def with_fixed_capacities(sim, **capacities):
    """``sim`` with lists rebuilt at exactly these capacities (``create`` sizes
    them from the initial counts, which differ from seed to seed: each size
    would be a new compilation)."""
    return sim.with_neighbor_config(dataclasses.replace(sim.system.neighbors, **capacities))


def momentum_scales(state):
    m = np.asarray(state.mass, np.float64)
    v = np.asarray(state.vel, np.float64)
    r = np.asarray(state.pos, np.float64)
    com = np.sum(m[:, None] * r, axis=0) / np.sum(m)
    p_scale = np.sum(m * np.linalg.norm(v, axis=1))
    orbital = np.linalg.norm(np.cross(r - com, m[:, None] * v), axis=1)
    spin = np.asarray(state.inertia, np.float64) * np.linalg.norm(np.asarray(state.spin), axis=1)
    return com, p_scale, np.sum(orbital + spin)


# -- stepping with an energy record ---------------------------------------------------
def _energy(s, params):
    """Kinetic + normal-spring potential energy [J] (no friction, no damping).

    The potential is summed over all N^2 pairs (N = 48), independent of the
    neighbour-list layout.
    """
    d = jnp.linalg.norm(s.pos[:, None, :] - s.pos[None, :, :], axis=-1)
    x = s.radius[:, None] + s.radius[None, :] - d
    x = jnp.where(jnp.eye(s.radius.shape[0], dtype=bool), 0.0, jnp.maximum(x, 0.0))
    return s.kinetic_energy() + 0.25 * params.material.k_n * jnp.sum(x * x)  # pairs twice


_energy_jit = jax.jit(_energy)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _energy_chunk(state, params, system, n_steps: int):
    """``n_steps`` steps; the total energy after each one."""

    def body(s, _):
        s = jd.step(s, params, system)
        return s, _energy(s, params)

    return jax.lax.scan(body, state, None, length=n_steps)


def max_energy_error(sim, total_time, chunk=250):
    """Largest |E(t) - E(0)| / E(0) over ``total_time`` (every step)."""
    dt = float(sim.params.dt)
    n_steps = round(total_time / dt)
    assert n_steps % chunk == 0, n_steps
    state = sim.state
    e0 = float(_energy_jit(state, sim.params))
    worst = 0.0
    for _ in range(n_steps // chunk):
        state, e = _energy_chunk(state, sim.params, sim.system, chunk)
        worst = max(worst, float(np.max(np.abs(np.asarray(e, np.float64) - e0))))
    assert not bool(state.nbrs.overflow)
    return worst / e0, state


# -- tests -------------------------------------------------------------------------
@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_momentum_and_angular_momentum_conserved(precision):
    mat = jd.Material(k_n=2e5, e_n=0.5, e_t=0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1)
    sim = make_sim(precision, mat, dt=1e-5)
    assert sim.state.pos.dtype == precision

    state, params, system = sim.state, sim.params, sim.system
    com, p_scale, l_scale = momentum_scales(state)
    p0 = np.asarray(state.momentum(), np.float64)
    l0 = np.asarray(state.angular_momentum(com), np.float64)
    ke0 = float(state.kinetic_energy())
    eps = float(np.finfo(precision).eps)

    n_chunks, chunk = 60, 25
    dp, dl, contacts = [], [], []
    for _ in range(n_chunks):
        state, _ = _energy_chunk(state, params, system, chunk)
        dp.append(np.abs(np.asarray(state.momentum(), np.float64) - p0).max())
        dl.append(np.abs(np.asarray(state.angular_momentum(com), np.float64) - l0).max())
        contacts.append(int(state.diagnostics.n_pair_contacts))
    n_steps = n_chunks * chunk
    assert not bool(state.nbrs.overflow)
    assert float(state.diagnostics.max_overlap) < 0.03

    # The test is meaningful: many collisions, energy dissipated, spins changed.
    assert sum(contacts) >= 20
    assert float(state.kinetic_energy()) < 0.8 * ke0
    assert np.abs(np.asarray(state.spin) - np.asarray(sim.state.spin)).max() > 5.0

    # Round-off: measured |dP| / (eps n P_scale) = 4e-4 / 3e-4 and |dL| / (eps n
    # L_scale) = 0.04 / 0.01 (float32 / float64), i.e. |dP| / P_scale = 8e-8 /
    # 9e-17 and |dL| / L_scale = 7e-6 / 4e-15: rounding (a real violation would
    # not shrink with eps). The bound eps n scale is 2e-4 / 3e-13 of the scale.
    assert max(dp) <= eps * n_steps * p_scale, (max(dp), eps * n_steps * p_scale)
    assert max(dl) <= eps * n_steps * l_scale, (max(dl), eps * n_steps * l_scale)


def _elastic_material():
    # k_n = 1e5 N/m, spheres of 8-11 g: tau = 0.63-0.75 ms per collision.
    return jd.Material(k_n=1e5, e_n=1.0, e_t=1.0, mu_s=0.0)


def energy_convergence(dtype, dts, total_time, seeds):
    """Ensemble mean over ``seeds`` of the largest relative energy error, per dt."""
    errors = np.zeros((len(seeds), len(dts)))
    for a, seed in enumerate(seeds):
        for b, dt in enumerate(dts):
            with warnings.catch_warnings():  # tau/9 is coarse on purpose (a convergence study)
                warnings.filterwarnings("ignore", "dt = .* steps", jd.JaxdemWarning)
                sim = make_sim(dtype, _elastic_material(), dt=dt, seed=seed)
            errors[a, b], _ = max_energy_error(sim, total_time, chunk=25)
    mean = errors.mean(axis=0)
    slope = np.polyfit(np.log(dts), np.log(mean), 1)[0]
    return mean, slope


def test_energy_conserved_to_second_order(precision):
    """Largest energy error over 4 ms (each sphere collides) falls as dt^2.

    A single run is noisy: a linear spring switches on with a kink at contact,
    so each collision leaves an O(dt^2) residual whose constant depends on the
    phase of the step at which the contact ends. The mean over 8 gases
    (random velocities and spins) is not. dt = tau/9 ... tau/140 in float64;
    float32 stops one halving earlier, where its floor (~1e-5: the rounding of
    the overlap in float32 coordinates) begins. Measured ratios per halving:
    4.0, 3.3, 4.5, 3.6 (float64); 4.0, 3.3, 4.7 (float32).
    """
    n_dt = 5 if precision == np.float64 else 4
    dts = 8e-5 / 2.0 ** np.arange(n_dt)
    errors, slope = energy_convergence(precision, dts, total_time=0.004, seeds=range(8))
    ratios = errors[:-1] / errors[1:]
    assert 1.8 < slope < 2.2, (slope, errors)
    assert np.all((ratios > 2.8) & (ratios < 5.7)), ratios
    assert errors[0] < 3e-3  # 0.15% at tau / 9 already
