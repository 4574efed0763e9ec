"""Calibration demonstrations: synthetic measurements from hidden true parameters.

Each builder returns a :class:`Case`: a differentiable ``model(params)``, the
"measurements" it produces at the hidden ``truth``, a ``start`` 30% off and
the ``bounds`` to fit within. ``jd.calibrate(case.model, case.measured,
case.start, bounds=case.bounds)`` should recover ``truth``.

- :func:`rebound_case` (a): a sphere dropped on a floor; its successive
  rebound heights give ``e_n``.
- :func:`runout_case` (b): a sphere launched along a floor slides, then
  rolls to rest; its position over time gives ``mu_s`` and ``mu_r``.
- :func:`repose_case` (c): columns of aggregates collapse into heaps; the
  mean height and spread of the settled heaps, averaged over an ensemble of
  random columns, give ``mu_s``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import shapes as _shapes
from .._errors import InputError
from ..engine.compiler import jit
from ..engine.ensemble import _CAPACITIES, Ensemble, set_param
from ..engine.runner import trajectory
from ..engine.simulation import Simulation
from ..neighbors.lists import NeighborSearch
from ..physics.contact import ContactModel
from ..physics.material import Material
from ..physics.walls import plane
from .calibrate import calibrate, finite_difference_model

__all__ = ["Case", "rebound_case", "runout_case", "repose_case"]

G = 9.81


@dataclasses.dataclass(frozen=True)
class Case:
    """A calibration problem with a known answer.

    Attributes:
        name: short label.
        model: ``model(params: dict) -> prediction`` (differentiable); a
            stochastic one (case c) also takes ``model(params, draw)``, each
            draw a fresh realization (see ``calibrate(method="pooled")``).
        truth: the hidden parameters that made ``measured``.
        start: where the fit starts (30% off the truth).
        bounds: per parameter, for :func:`jaxdem.calibrate`.
        measured: the synthetic measurements, ``model(truth)``.
        sim: the simulation template the model varies.
        describe: what ``measured`` holds.
        sigma: the measurements' standard errors where they are statistical,
            else ``None``.
        options: further keyword arguments for :func:`jaxdem.calibrate`.
    """

    name: str
    model: Callable
    truth: dict
    start: dict
    bounds: dict
    measured: np.ndarray
    sim: Simulation
    describe: str
    sigma: np.ndarray | None = None
    options: dict = dataclasses.field(default_factory=dict)

    def calibrate(self, **kwargs):
        """``jaxdem.calibrate`` of this case from ``start`` (``kwargs`` override the options)."""
        kw = {"bounds": self.bounds, "sigma": self.sigma, **self.options, **kwargs}
        return calibrate(self.model, self.measured, self.start, **kw)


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
        walls=plane((0, 0, 0), (0, 0, 1), mat), gravity=(0, 0, -G), dt=dt,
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
        jit(lambda: apexes(_with(sim, {"e_n": e_n}), steps_for(bounces, drop), bounces))()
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
        model=ContactModel(rolling=True), neighbors=NeighborSearch(backend="brute"), dtype=dtype,
    )  # fmt: skip
    n_steps = int(round(duration / dt))
    every = n_steps // samples
    n_steps = every * samples

    def observe(state):
        return state.pos[0, 0]

    def model(p):
        return trajectory(_with(sim, p), n_steps, observe, every=every)[1]

    truth = {"mu_s": mu_s, "mu_r": mu_r}
    measured = np.asarray(jit(model)(truth))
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


def _column(shape: _shapes.Shape, grid: tuple, seed: int) -> np.ndarray:
    """Member centres of a ``grid = (nx, ny, nz)`` column of randomly turned ``shape``s.

    Grains sit on a lattice with a gap of 0.1 member radius at least, jittered
    by up to 0.1 radius; the lowest member touches the floor ``z = 0``.
    """
    rng = np.random.default_rng(seed)
    r = float(shape.radii.max())
    spacing = 2 * shape.extent + 0.2 * r
    nx, ny, nz = grid
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    centres = idx.reshape(-1, 3) * spacing + rng.uniform(-0.1 * r, 0.1 * r, (nx * ny * nz, 3))
    pos = shape.place(centres, _shapes.random_quaternions(len(centres), seed=seed)).reshape(-1, 3)
    pos[:, :2] -= pos[:, :2].mean(axis=0)
    pos[:, 2] -= pos[:, 2].min() - r
    return pos


def _heap(state) -> jax.Array:
    """(mean height, RMS horizontal distance from the heap's axis) of the grains' centres."""
    com = state.bodies.com
    xy = com[:, :2] - jnp.mean(com[:, :2], axis=0)
    return jnp.stack([jnp.mean(com[:, 2]), jnp.sqrt(jnp.mean(jnp.sum(xy**2, axis=1)))])


def repose_case(
    mu_s: float = 0.3,
    *,
    members: int = 32,
    experiments: int | None = None,
    draws: int = 8,
    grid: tuple = (2, 2, 4),
    shape: str = "tetrahedron",
    steps: int = 10_000,
    rel_step: float = 0.1,
    offset: float = 0.3,
    seed: int = 0,
    progress: bool = False,
    dtype=None,
) -> Case:
    """(c) Heaps of collapsed aggregate columns -> ``mu_s``.

    A column of ``grid`` randomly turned ``shape`` aggregates (5 mm member
    spheres, 2500 kg/m^3, ``k_n`` = 5e4 N/m so that overlaps stay below 3%,
    ``e_n`` = 0.1) collapses onto a floor and settles for ``steps`` steps of
    0.05 ms (by 0.5 s the heap's shape has stopped changing; the step is
    within the stability limit of the lightest rigid contact, see
    jaxdem.engine.checks). The friction coefficient (grains and floor) sets
    how far the column spreads. The measurement is the mean over
    ``experiments`` random columns (default ``draws * members``, rounded up
    to whole batches of ``members``) of the settled heap's mean grain height
    and RMS radius; ``sigma`` is its standard error.

    The model is stochastic: ``model(params, draw=0)`` is the same mean over
    ``members`` other random columns, a fresh set for every ``draw`` (column
    seeds ``draw * members`` on, the experiment's from 10^7, all shifted by
    ``seed * 10^9``), so model and "experiment" differ by sampling
    noise, as a real measurement would. Each parameter set runs all of a
    draw's columns from the same initial states (common random numbers) as
    one packed system (``Ensemble.advance(shared=...)``), and every draw (and
    every experiment batch) runs through one compilation, its columns'
    states an argument. A single heap is useless for gradients: its shape is
    a staircase in ``mu_s`` (flat while the contacts stick, a jump where one
    slips; see docs/gradients.md), so the model's derivative is a central
    difference over ``rel_step`` (see :func:`jaxdem.finite_difference_model`).

    The fit (``options``) is ``calibrate(method="pooled", max_iter=draws)``:
    the start runs draw 0 at 3 values of ``mu_s`` (the central difference),
    then draws ``1 .. draws`` one value each, and the estimate is the mean
    of the roots the draws point to, so every column run near the root
    counts. Its standard deviation is about ``s sqrt(1 / experiments + 1 /
    (draws members))``, with ``s`` the spread of one column's heap in units
    of ``mu_s`` (0.10-0.11 measured; benchmarks/README.md, "Calibration case
    (c)"): two standard deviations inside 2% of ``mu_s`` = 0.3 take about
    ``experiments = draws * members`` = 2700 columns at ``s`` = 0.11.
    """
    radius, dt = 0.005, 5e-5
    grain = _shapes.get_shape(shape, radius=radius)
    if members < 2:
        raise InputError("repose_case: members must be >= 2 (a spread).")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise InputError(f"repose_case: seed must be an integer >= 0, got {seed!r}.")
    if isinstance(draws, bool) or int(draws) != draws or draws < 2:
        raise InputError(f"repose_case: draws must be an integer >= 2, got {draws!r}.")
    experiments = draws * members if experiments is None else int(experiments)
    if experiments < 2:
        raise InputError("repose_case: experiments must be >= 2 (a spread).")
    batches = -(-experiments // members)
    experiments = batches * members
    n_grains = int(np.prod(grid))
    body_ids = np.repeat(np.arange(n_grains), grain.n_spheres)
    mat = Material(k_n=5e4, e_n=0.1, mu_s=mu_s)
    # A skin of 0.4 radius: the collapse is fast, and rebuilding less often pays
    # for the longer lists (48 columns: 1.75 against 2.4 ms a step with the
    # default 0.2, in separate processes, so within this machine's two speeds).
    search = NeighborSearch(skin=0.4 * radius)

    def column_sim(j):
        return Simulation.create(
            _column(grain, grid, int(seed) * 10**9 + j), radius, density=2500.0, material=mat,
            walls=plane((0, 0, 0), (0, 0, 1), mat), gravity=(0, 0, -G), dt=dt, body_ids=body_ids,
            neighbors=search, dtype=dtype,
        )  # fmt: skip

    def settled(ens, value):
        ens = dataclasses.replace(ens, params=set_param(ens.params, "mu_s", value))
        # Chunks of a fifth: a list that overflows is grown and only its chunk redone.
        return ens.run(steps, chunk=max(steps // 5, 1), progress=progress)

    # Lists large enough for the friction range of a fit: those of a few columns
    # at either end of the range, with a margin. Sized before anything else runs,
    # so that no draw grows its lists (a recompilation and a chunk run again).
    probe = Ensemble.stack([column_sim(j) for j in range(min(members, 16))])
    grown = [
        settled(probe, v).system.neighbors
        for v in (mu_s * (1 - offset) ** 2, mu_s * (1 + offset) ** 2)
    ]
    cfg = dataclasses.replace(
        grown[0],
        **{f: int(1.5 * max(getattr(g, f) for g in grown)) + 1 for f in _CAPACITIES},
    )  # fmt: skip

    def columns(first_seed):
        return Ensemble.stack(
            [column_sim(first_seed + j).with_neighbor_config(cfg) for j in range(members)]
        )

    template = columns(0)
    one = template.member(0).params

    def heaps_at(state, value):
        """(members, 2) heaps of the columns ``state`` settled at ``mu_s = value``."""
        ens = dataclasses.replace(template, state=state)  # traced clocks pack (checked)
        ens = ens.advance(steps, shared=set_param(one, "mu_s", value), throw=False)
        heaps = jax.vmap(_heap)(ens.state)
        # A list that overflowed dropped contacts: poison the result rather than fit it.
        return jnp.where(jnp.any(ens.state.nbrs.overflow), jnp.nan, heaps)

    def batched(p, state):
        # One parameter set after another, each all columns packed into one system.
        return jax.lax.map(lambda v: jnp.mean(heaps_at(state, v), axis=0), p["mu_s"])

    mean_heap = finite_difference_model(batched, rel_step)
    settle_draw = jit(mean_heap)  # one compilation for every draw (states an argument)
    settle_columns = jit(heaps_at)
    last = {}  # the latest draw's columns, built on the host when first asked for

    def model(p, draw: int = 0):
        if draw == 0:
            return mean_heap(p, template.state)
        if last.get("draw") != draw:
            last.update(draw=draw, state=columns(draw * members).state)
        return settle_draw(p, last["state"])

    # The experiment: batches of `members` columns at the true mu_s (seeds apart
    # from every draw's), through the same compiled step as the model's draws.
    heaps = []
    for b in range(batches):
        lab = columns(10_000_000 + b * members)
        h = np.asarray(settle_columns(lab.state, jnp.asarray(mu_s, template.state.pos.dtype)))
        if not np.all(np.isfinite(h)):  # lists overflowed: grow them and run it again
            h = np.asarray(jax.vmap(_heap)(settled(lab, mu_s).state))
        heaps.append(h)
    heaps = np.concatenate(heaps).astype(np.float64)
    measured = heaps.mean(axis=0)
    sigma = heaps.std(axis=0, ddof=1) / np.sqrt(experiments)

    truth = {"mu_s": mu_s}
    return Case(
        name="repose",
        model=model,
        truth=truth,
        start={"mu_s": mu_s * (1 + offset)},
        bounds={"mu_s": (0.0, None)},
        measured=measured,
        sim=template.member(0),
        describe=(
            f"mean grain height and RMS radius [m] of the heaps of {experiments} collapsed "
            f"{grid} columns of {shape}s, after {steps * dt:.2g} s"
        ),
        sigma=sigma,
        options={"method": "pooled", "max_iter": int(draws)},
    )
