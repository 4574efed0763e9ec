"""Rubble piles as the start of an experiment: progenitors, spin-up and flybys.

A *progenitor* is the settled pile of a ``collapse`` run (its last snapshot).
:func:`load_pile` reads it and puts it at rest: centre of mass at the origin,
no net momentum, no spin (``L = 0`` about the centre of mass), clock at zero.
:func:`with_spin_up` adds angular momentum every step (:mod:`jaxdem.engine.spinup`,
Marohnic et al. 2023, Sect. 4.1); :func:`with_encounter` flies the pile past a
planet in its free-falling frame (:mod:`jaxdem.gravity.tidal`, Sect. 4.2).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._errors import InputError
from ..engine.simulation import Simulation, split_positions
from ..engine.spinup import pile_frame, spin_up_kick
from ..engine.system import Encounter
from ..io import files as _io

__all__ = [
    "load_pile", "pile_at_rest", "with_spin_up", "with_encounter", "flyby", "is_settled",
    "SETTLED_DROP", "SETTLED_FLOOR",
]  # fmt: skip

# A pile is settled when its kinetic energy has stopped falling: over the last
# two snapshot intervals (a fifth of a default run) it fell by less than
# SETTLED_DROP, or it is below SETTLED_FLOOR times the gravitational binding
# energy (residual jitter at round-off).
SETTLED_DROP = 0.2
SETTLED_FLOOR = 1e-9
SETTLED_RULE = (
    f"kinetic energy fell by less than {SETTLED_DROP:.0%} over the last two snapshot "
    f"intervals, or is below {SETTLED_FLOOR:g} of |potential energy|"
)


def is_settled(kinetic, potential) -> bool:
    """Whether a series of kinetic energies (one per snapshot, oldest first) has
    stopped falling, by the rule ``SETTLED_RULE``; ``potential`` is the pile's
    (negative) gravitational energy at the last one. Needs three snapshots."""
    ke = [float(x) for x in kinetic]
    if len(ke) < 3:
        return False
    if ke[-1] <= SETTLED_FLOOR * abs(float(potential)):
        return True
    return ke[-1] >= (1.0 - SETTLED_DROP) * ke[-3]


def _recentred(hi, lo, centre):
    """Float pair ``hi + lo - centre``, rounded once from float64."""
    dtype = np.asarray(hi).dtype
    pos = np.asarray(hi, np.float64) + np.asarray(lo, np.float64) - centre
    return tuple(jnp.asarray(a) for a in split_positions(pos, dtype))


def pile_at_rest(sim: Simulation) -> Simulation:
    """``sim`` moved to its centre-of-mass frame and stopped: the centre of mass at
    the origin, zero net momentum, zero angular momentum about the centre (the
    rigid rotation ``omega = I^-1 L`` removed), time and step count zero.

    Relative motions other than the rigid rotation, and the contact history,
    are kept: a settled pile stays settled.
    """
    st = sim.state
    com, v_com, _ = pile_frame(st)
    centre = np.asarray(com, np.float64)
    pos, pos_lo = _recentred(st.pos, st.pos_lo, centre)
    zero = jnp.zeros_like(st.time)
    st = dataclasses.replace(
        st, pos=pos, pos_lo=pos_lo, vel=st.vel - v_com, time=zero, time_lo=zero,
        step_count=jnp.zeros_like(st.step_count),
    )  # fmt: skip
    if st.bodies is not None:
        b = st.bodies
        com_b, com_lo = _recentred(b.com, b.com_lo, centre)
        st = dataclasses.replace(
            st, bodies=dataclasses.replace(b, com=com_b, com_lo=com_lo, vel=b.vel - v_com)
        )
    ang = st.angular_momentum(jnp.zeros(3, st.pos.dtype))
    st = spin_up_kick(st, -ang)
    out = dataclasses.replace(sim, state=st).rebuild_neighbors()
    return out.with_gravity_plan(rebuild=True).initialized()


def load_pile(path, *, dtype=None, require_settled: bool = True) -> Simulation:
    """A progenitor: the latest snapshot of a run folder (or a snapshot file), at rest.

    ``path``: the output folder of ``jaxdem run collapse`` (its latest
    snapshot is taken) or one ``snap_*.h5`` file. ``dtype``: refuse a
    snapshot of another precision (``None`` takes the stored one; a float64
    snapshot needs ``jax_enable_x64``). ``require_settled``: for a folder,
    refuse a pile whose kinetic energy is still falling over its last three
    snapshots (:func:`is_settled`). See :func:`pile_at_rest`.
    """
    from ..io.checkpoint import load_simulation

    path = Path(path)
    if path.is_dir():
        snaps = _io.list_snapshots(path)
        if not snaps:
            raise InputError(
                f"{path}: no snapshot (snap_*.h5) in this folder; make a progenitor with "
                "`jaxdem run collapse --out DIR` first."
            )
        folder, path = path, snaps[-1]
    else:
        folder = None
    if not path.exists():
        raise InputError(f"{path}: no such file or folder (a collapse run's output folder).")
    sim, _ = load_simulation(path)
    stored = np.dtype(sim.state.pos.dtype)
    if dtype is not None and np.dtype(dtype) != stored:
        raise InputError(f"{path} holds a {stored} pile; asked for {np.dtype(dtype)}.")
    if sim.system.gravity is None or not sim.system.gravity.self_gravity:
        raise InputError(
            f"{path}: this run has no self-gravity, so it is not a rubble pile; use the "
            "output of `jaxdem run collapse`."
        )
    if folder is not None and require_settled:
        _check_settled(folder, _io.list_snapshots(folder)[-3:], load_simulation)
    return pile_at_rest(sim)


def _check_settled(folder, snaps, load_simulation) -> None:
    from ..gravity.field import gravity_potential_energy

    sims = [load_simulation(p)[0] for p in snaps]
    ke = [float(x.state.kinetic_energy()) for x in sims]
    last = sims[-1]
    pot = float(
        gravity_potential_energy(
            last.state.pos, last.state.mass, last.params.softening, G=float(last.params.G)
        )
    )
    if not is_settled(ke, pot):
        step = int(last.state.step_count)
        raise InputError(
            f"{folder}: the pile is not settled ({SETTLED_RULE}: kinetic energy over the "
            f"last snapshots {', '.join(f'{x:.3g}' for x in ke)} J). Run the collapse "
            f"longer (`jaxdem run collapse --resume {folder} --steps {2 * step}`), or pass "
            "require_settled=False to take it as it is."
        )


def _positive(name, value, unit):
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a finite number > 0 [{unit}], got {value}.")
    return value


def with_spin_up(sim: Simulation, rate) -> Simulation:
    """``sim`` gaining angular momentum at ``rate`` every step (:mod:`jaxdem.engine.spinup`).

    ``rate``: ``(3,)`` [kg m^2/s^2], the angular momentum added per second
    about the pile's centre of mass as rigid rotation (``dL = rate * dt`` per
    step), or a scalar along the pile's axis of largest moment. Zero turns the
    forcing off (no cost).
    """
    rate = np.asarray(rate, np.float64)
    if rate.ndim == 0:
        _, _, inertia = pile_frame(sim.state)
        axis = np.linalg.eigh(np.asarray(inertia, np.float64))[1][:, 2]
        axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
        rate = float(rate) * axis
    if rate.shape != (3,) or not np.all(np.isfinite(rate)):
        raise InputError(f"spin-up rate must be a finite scalar or (3,) vector, got {rate}.")
    on = bool(np.any(rate != 0))
    params = dataclasses.replace(sim.params, spin_up=jnp.asarray(rate, sim.params.spin_up.dtype))
    return dataclasses.replace(
        sim, params=params, system=dataclasses.replace(sim.system, spin_up=on)
    )


def flyby(GM: float, q: float, v_inf: float, start: float) -> Encounter:
    """The encounter of a hyperbolic flyby that starts at distance ``start`` [m] on
    the way in: ``t_peri`` is the time from there to pericentre ``q``.

    On the hyperbola ``r = |a| (e cosh H - 1)``, ``t = (e sinh H - H) / n``
    (``|a| = GM / v_inf^2``, ``e = 1 + q / |a|``, ``n = sqrt(GM / |a|^3)``).
    """
    GM, q = _positive("GM", GM, "m^3/s^2"), _positive("q", q, "m")
    v_inf, start = _positive("v_inf", v_inf, "m/s"), _positive("start", start, "m")
    if start <= q:
        raise InputError(f"start ({start:.4g} m) must lie beyond the pericentre q ({q:.4g} m).")
    a = GM / v_inf**2
    e = 1.0 + q / a
    h = math.acosh((start / a + 1.0) / e)
    t_peri = (e * math.sinh(h) - h) / math.sqrt(GM / a**3)
    return Encounter(GM=GM, q=q, v_inf=v_inf, t_peri=t_peri)


def with_encounter(sim: Simulation, encounter: Encounter | None) -> Simulation:
    """``sim`` in the free-falling frame of ``encounter`` (``None`` switches it off)."""
    on = encounter is not None
    if on:
        dtype = sim.params.dt.dtype
        values = (encounter.GM, encounter.q, encounter.v_inf, encounter.t_peri)
        enc = Encounter(*(jnp.asarray(x, dtype) for x in values))
        params = dataclasses.replace(sim.params, encounter=enc)
    else:
        params = sim.params
    return dataclasses.replace(sim, params=params, system=dataclasses.replace(sim.system, tidal=on))
