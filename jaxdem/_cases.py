"""Calibration demonstrations: synthetic measurements from hidden true parameters.

Each builder returns a :class:`Case`: a differentiable ``model(params)``, the
"measurements" it produces at the hidden ``truth``, a ``start`` 30% off and
the ``bounds`` to fit within. ``jd.calibrate(case.model, case.measured,
case.start, bounds=case.bounds)`` should recover ``truth``.

- :func:`rebound_case` (a): a sphere dropped on a floor; its successive
  rebound heights give ``e_n``.
- :func:`runout_case` (b): a sphere launched along a floor slides, then
  rolls to rest; its position over time gives ``mu_s`` and ``mu_r``.
- :func:`repose_case` (c): aggregates poured in a narrow slot settle into
  a heap; its height profile gives ``mu_s``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._ensemble import set_param
from ._material import Material
from ._runner import trajectory
from ._simulation import Simulation
from ._walls import plane

__all__ = ["Case", "rebound_case", "runout_case"]

G = 9.81


@dataclasses.dataclass(frozen=True)
class Case:
    """A calibration problem with a known answer.

    Attributes:
        name: short label.
        model: ``model(params: dict) -> prediction`` (differentiable).
        truth: the hidden parameters that made ``measured``.
        start: where the fit starts (30% off the truth).
        bounds: per parameter, for :func:`jaxdem.calibrate`.
        measured: the synthetic measurements, ``model(truth)``.
        sim: the simulation template the model varies.
        describe: what ``measured`` holds.
    """

    name: str
    model: Callable
    truth: dict
    start: dict
    bounds: dict
    measured: np.ndarray
    sim: Simulation
    describe: str


def _with(sim: Simulation, values: dict) -> Simulation:
    params = sim.params
    for name, value in values.items():
        params = set_param(params, name, value)
    return dataclasses.replace(sim, params=params)


def rebound_case(
    e_n: float = 0.7, *, bounces: int = 4, drop: float = 0.05, offset: float = -0.3, dtype=None
) -> Case:
    """(a) Rebound heights of a dropped sphere -> ``e_n``.

    A 1 cm glass bead (2500 kg/m^3, ``k_n`` = 1e4 N/m) falls ``drop`` metres
    onto a floor. The measurement is the height of its first ``bounces``
    apexes in one continuous run. An apex is found where the vertical
    velocity changes sign in flight; its height ``z + v_z^2 / 2g`` is exact
    for ballistic flight.

    The model predicts each rebound from the measured height before it
    (multiple shooting: ``bounces`` one-collision runs in one ``vmap``),
    because the gradient of a later bounce through the earlier ones is
    dominated by where each contact starts within a time step (see
    docs/gradients.md); one collision from rest has an exact gradient.
    """
    radius, dt = 0.01, 1e-4
    mat = Material(k_n=1e4, e_n=e_n, mu_s=0.5)
    sim = Simulation.create(
        [[0.0, 0.0, radius + drop]], radius, density=2500.0, material=mat,
        walls=plane((0, 0, 0), (0, 0, 1), mat), gravity=(0, 0, -G), dt=dt, smooth_onset=True,
        dtype=dtype,
    )  # fmt: skip

    def steps_for(n_apexes, height):  # enough for n_apexes with e_n up to 0.95
        flight = np.sqrt(2 * height / G)
        return int(np.ceil(flight * (1 + 2 * sum(0.95**k for k in range(1, n_apexes + 1))) / dt))

    def observe(state):
        return state.pos[0, 2], state.vel[0, 2]

    def apexes(s, n_steps, n_apexes):
        _, (z, vz) = trajectory(s, n_steps, observe)
        apex = (vz[:-1] > 0) & (vz[1:] <= 0)
        idx = jnp.nonzero(apex, size=n_apexes, fill_value=n_steps - 2)[0] + 1
        return z[idx] - radius + vz[idx] ** 2 / (2 * G)

    # The experiment: one drop, `bounces` rebounds.
    measured = np.asarray(
        jax.jit(lambda: apexes(_with(sim, {"e_n": e_n}), steps_for(bounces, drop), bounces))()
    )
    starts = jnp.asarray(np.concatenate([[drop], measured[:-1]]), sim.state.pos.dtype)
    one = steps_for(1, drop)

    def model(p):
        def rebound(height):
            s = _with(sim, p)
            pos = s.state.pos.at[0, 2].set(radius + height)
            s = dataclasses.replace(s, state=dataclasses.replace(s.state, pos=pos))
            return apexes(s, one, 1)[0]

        return jax.vmap(rebound)(starts)

    truth = {"e_n": e_n}
    return Case(
        name="rebound",
        model=model,
        truth=truth,
        start={"e_n": e_n * (1 + offset)},
        bounds={"e_n": (0.0, 1.0)},
        measured=measured,
        sim=sim,
        describe=f"heights [m] of the first {bounces} rebound apexes after a {drop} m drop",
    )


def runout_case(
    mu_s: float = 0.3,
    mu_r: float = 0.2,
    *,
    speed: float = 0.5,
    duration: float = 0.8,
    samples: int = 80,
    offset: tuple = (0.3, -0.3),
    dtype=None,
) -> Case:
    """(b) Run-out of a sphere launched along a floor -> ``mu_s`` and ``mu_r``.

    A 1 cm bead starts at ``speed`` m/s without spin. It slides, decelerating
    at ``mu_s g``, until it rolls (at 5/7 of ``speed``, after
    ``2 speed / (7 mu_s g)``), then rolls to rest under the rolling
    resistance (deceleration about ``mu_r beta g / 1.4``). The measurement is
    its position ``x(t)`` at ``samples`` times over ``duration``: the slide
    fixes ``mu_s``, the run-out ``mu_r``.
    """
    radius, dt = 0.01, 2e-4
    mat = Material(k_n=1e3, e_n=0.5, mu_s=mu_s, mu_r=mu_r)
    rest = 2500.0 * 4 / 3 * np.pi * radius**3 * G / 1e3  # static overlap m g / k_n
    sim = Simulation.create(
        [[0.0, 0.0, radius - rest]], radius, density=2500.0, velocities=[[speed, 0.0, 0.0]],
        material=mat, walls=plane((0, 0, 0), (0, 0, 1), mat), gravity=(0, 0, -G), dt=dt,
        rolling=True, neighbor_backend="brute", dtype=dtype,
    )  # fmt: skip
    n_steps = int(round(duration / dt))
    every = n_steps // samples
    n_steps = every * samples

    def observe(state):
        return state.pos[0, 0]

    def model(p):
        return trajectory(_with(sim, p), n_steps, observe, every=every)[1]

    truth = {"mu_s": mu_s, "mu_r": mu_r}
    measured = np.asarray(jax.jit(model)(truth))
    start = {k: v * (1 + o) for (k, v), o in zip(truth.items(), offset, strict=True)}
    return Case(
        name="runout",
        model=model,
        truth=truth,
        start=start,
        bounds={"mu_s": (0.0, None), "mu_r": (0.0, None)},
        measured=measured,
        sim=sim,
        describe=f"position x [m] at {samples} times over {duration} s after a {speed} m/s launch",
    )
