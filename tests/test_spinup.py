"""The spin-up increment (jaxdem.engine.spinup): exactly dL per application about the
centre of mass, linear momentum unchanged, and a rigid pile's period L / I."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine.spinup import pile_frame, spin_up_kick

S, RHO = 0.01, 2000.0


def _cloud(body_ids=None, n=12, seed=0):
    """Spheres on a sparse lattice (no contacts), moving at random."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = 0.1 * g + [5.0, -3.0, 2.0]
    if body_ids is not None:  # pairs of touching spheres form dumbbells
        pos = np.repeat(pos, 2, axis=0) + np.tile([[0, 0, 0], [2 * S, 0, 0]], (n, 1))
    vel = rng.normal(0, 0.01, pos.shape)
    return jd.Simulation.create(
        pos, S, density=RHO, velocities=vel, body_ids=body_ids, material=jd.Material(k_n=1e3),
        dt=1e-4,
    )  # fmt: skip


def _momenta(state):
    com = np.asarray(pile_frame(state)[0])
    return np.asarray(state.angular_momentum(com)), np.asarray(state.momentum())


@pytest.mark.parametrize("aggregates", [False, True], ids=["spheres", "dumbbells"])
def test_kick_adds_exactly_dL_and_no_momentum(dtype, aggregates):
    """dL = 3e-9 kg m^2/s along a tilted axis: the change of the total angular
    momentum about the centre of mass is dL e to round-off of L (float64: 1e-12
    relative; float32: 1e-5), and the linear momentum does not change."""
    sim = _cloud(np.repeat(np.arange(12), 2) if aggregates else None)
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    l0, p0 = _momenta(sim.state)
    dL = 3e-9
    kicked = jax.jit(spin_up_kick)(sim.state, dL * axis)
    l1, p1 = _momenta(kicked)
    scale = np.linalg.norm(l0) + dL
    tol = 1e-12 if dtype == "float64" else 1e-5
    np.testing.assert_allclose(l1 - l0, dL * axis, atol=tol * scale)
    np.testing.assert_allclose(p1, p0, atol=tol * np.abs(p0).max())
    if aggregates:  # members still move rigidly with their bodies
        st = jd.Simulation(kicked, sim.params, sim.system).state
        b = st.bodies
        np.testing.assert_allclose(
            np.asarray(st.spin), np.asarray(b.spin())[np.asarray(st.body)], rtol=10 * tol, atol=0
        )


def test_rigid_pile_period_follows_L_over_I(x64):
    """One rigid aggregate of 27 spheres kicked 50 times about its axis of largest
    moment, with 20 steps between kicks: its spin period is 2 pi I / L(t) to
    round-off after every kick (the body is rigid, so I is constant)."""
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = 2 * S * g * [1.0, 1.2, 1.5]
    sim = jd.Simulation.create(
        pos, S, density=RHO, body_ids=np.zeros(27, int), material=jd.Material(k_n=1e3), dt=1e-4
    )
    shape = jd.bulk_shape(sim)
    axis = shape.directions[:, 2]
    i3 = float(np.linalg.eigvalsh(shape.inertia)[2])
    dL = 1e-7
    kick = jax.jit(spin_up_kick)
    periods = []
    for k in range(1, 51):
        sim = jd.Simulation(kick(sim.state, dL * axis), sim.params, sim.system)
        sim = jd.advance(sim, 20)
        periods.append(jd.bulk_shape(sim).period / (2 * math.pi * i3 / (k * dL)))
    np.testing.assert_allclose(periods, 1.0, rtol=1e-9)
