"""YORP-like spin-up of a rubble pile to disruption (Marohnic et al. 2023, Sect. 4.1).

A progenitor (``--pile DIR``, the folder of a ``jaxdem run collapse``; by
default one is made in memory from ``--n``, ``--shape`` and ``--seed`` and run
until its kinetic energy has stopped falling) is put at rest and given a
rigid rotation of ``--start`` times the nominal critical spin
``omega_crit = 2 pi / P_crit``, ``P_crit = sqrt(3 pi / (G rho_bulk))`` of the
progenitor. Then every step adds the same angular momentum ``dL`` about the
pile's axis of largest moment, as rigid-rotation velocity and spin increments
about the centre of mass (``jaxdem.with_spin_up``), at ``--rate`` critical
spins per critical period: ``dL / dt = rate I_max omega_crit / P_crit``.

Every ``P_crit / --checks`` the largest remnant is analysed
(``jaxdem.bulk_shape``: friends-of-friends, equivalent ellipsoid, spin). The
pile is *disrupted* when its bulk radius has grown by ``--threshold`` (5%)
over the progenitor's; the run stops there, or once the remnant has shed
``--shed`` (5%) of the pile's mass (small piles flatten and shed grains at
the equator with little change of the equivalent ellipsoid's volume, so
their bulk radius may never grow 5%; the spin ratio at shedding is reported
too). Reported: the remnant's spin
period at disruption and the critical spin ratio ``P / P_crit`` in percent
(above 100%: easier to disrupt than the nominal fluid value). The measured
spin, not the applied ``dL``, gives the ratio, so the rounding of the tiny
per-step increments in float32 changes the rate of spin-up, not the result.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .._errors import InputError
from . import _packing
from ._base import Scenario, figure


def add_pile_arguments(parser) -> None:
    """The progenitor options shared by ``spin-up`` and ``tidal``."""
    parser.add_argument(
        "--pile", default=None,
        help="progenitor: a `jaxdem run collapse` output folder (default: make one in "
        "memory from --n, --shape, --seed)",
    )  # fmt: skip
    parser.add_argument("--n", type=int, default=300, help="member spheres of a made pile (300)")
    _packing.add_shape_argument(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of a made pile's cloud")


def check_pile_settings(settings) -> None:
    if settings["pile"] is None:
        if settings["n"] < 10:
            raise InputError(f"--n must be >= 10 member spheres for a pile, got {settings['n']}.")
        _packing.check_shape(settings.get("shape", "sphere"))


def progenitor(settings):
    """The pile at rest for the settings, and its bulk shape; records both in ``settings``."""
    from .collapse import make_progenitor
    from .piles import load_pile

    if settings["pile"] is not None:
        sim = load_pile(settings["pile"], dtype=settings.get("dtype"))
        settings["progenitor"] = str(settings["pile"])
    else:
        sim, info = make_progenitor(
            settings["n"], settings.get("shape", "sphere"), settings["seed"],
            dtype=settings.get("dtype"),
        )  # fmt: skip
        settings["progenitor"] = f"made: {info['steps']} collapse steps, settled"
    return sim, record_pile(sim, settings)


def record_pile(sim, settings):
    """The bulk shape of the progenitor ``sim``, recorded in ``settings``."""
    from .bulk import bulk_shape

    shape = bulk_shape(sim)
    settings.update(
        R0_m=shape.bulk_radius, rho_bulk=shape.bulk_density, P_crit_s=shape.critical_period,
        n_spheres=int(sim.state.n), n_grains=shape.n_bodies, dt=float(sim.params.dt),
    )  # fmt: skip
    return shape


def remnant_track(sim, settings) -> dict:
    """Bulk radius growth, period and mass of the largest remnant."""
    from .bulk import bulk_shape

    b = bulk_shape(sim, G=float(sim.params.G))
    return {
        "bulk_radius_m": b.bulk_radius,
        "growth": b.bulk_radius / settings["R0_m"] - 1.0,
        "period_s": b.period,
        "spin_ratio": b.period / settings["P_crit_s"],
        "mass_fraction": b.mass_fraction,
        "axes_m": [float(x) for x in b.axes],
        "com_m": [float(x) for x in b.com],
    }


def pile_picture(directory, path, title: str) -> None:
    """PNG of the pile before (first snapshot) and after (latest) the experiment,
    projected on the progenitor's longest and shortest principal axes about each
    remnant's centre; grains coloured by body, shed ones grey."""
    from ..io import files as _io
    from ..io.checkpoint import load_simulation
    from .bulk import bulk_shape

    snaps = _io.list_snapshots(directory)
    if not snaps:
        return
    sims = [load_simulation(snaps[0])[0], load_simulation(snaps[-1])[0]]
    shapes = [bulk_shape(sim, G=float(sim.params.G)) for sim in sims]
    axes = shapes[0].directions[:, [0, 2]]
    fig, ax = figure(1, 2, figsize=(10, 4.8), constrained_layout=True)
    for a, sim, shape, label in zip(ax, sims, shapes, ("before", "after"), strict=True):
        st = sim.state
        pos = np.asarray(st.pos, np.float64) + np.asarray(st.pos_lo, np.float64)
        xy = (pos - shape.com) @ axes
        member = np.zeros(len(pos), bool)
        member[shape.members] = True
        body = np.asarray(st.body)
        a.scatter(*xy[~member].T, s=6, color="0.6", label="shed")
        a.scatter(*xy[member].T, s=6, c=body[member] % 10, cmap="tab10", label="largest remnant")
        a.set_aspect("equal")
        a.set(xlabel="along the longest axis [m]", ylabel="along the shortest axis [m]")
        a.set_title(f"{label}: t = {float(st.time):.4g} s, remnant {shape.mass_fraction:.0%}")
    ax[1].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)


def shed_of(entry) -> float:
    """Fraction of the pile's mass outside the largest remnant."""
    return 1.0 - entry["mass_fraction"]


def first_crossing(track, threshold):
    """The first track entry whose growth reached ``threshold``, or None."""
    return next((e for e in track if e["growth"] >= threshold), None)


class PileExperiment(Scenario):
    """What ``spin-up`` and ``tidal`` share: a progenitor (``--pile`` or made), then the
    subclass's ``prepare``; checks every ``settings["check_steps"]``."""

    def build(self, settings):
        self.validate(settings)
        return self.prepare(*progenitor(settings), settings)

    def prepare(self, sim, shape, settings):
        """The experiment on the progenitor ``sim`` (at rest; ``shape`` its
        :class:`jaxdem.BulkShape`) for the settings (``progenitor`` recorded them)."""
        raise NotImplementedError

    def check_every(self, settings):
        return settings["check_steps"]

    @staticmethod
    def set_checks(sim, settings, interval_s: float, duration_s: float) -> None:
        """``check_steps``: ``interval_s`` in whole gravity kick intervals; ``steps`` (unless
        given): ``duration_s`` in whole checks."""
        k, dt = sim.system.gravity.every, settings["dt"]
        check = k * max(1, round(interval_s / dt / k))
        if settings.get("steps") is None:
            settings["steps"] = check * max(1, math.ceil(duration_s / dt / check))
        settings["check_steps"] = int(check)


class SpinUp(PileExperiment):
    name = "spin-up"
    description = "a rubble pile spun up by constant angular-momentum increments until it sheds"

    @staticmethod
    def add_arguments(parser):
        add_pile_arguments(parser)
        parser.add_argument(
            "--start", type=float, default=0.5,
            help="initial spin, in units of the nominal critical spin 2 pi / P_crit (0.5, "
            "below a fluid body's limit 0.58)",
        )  # fmt: skip
        parser.add_argument(
            "--rate", type=float, default=0.05,
            help="spin-up rate: critical spins gained per critical period (0.05)",
        )  # fmt: skip
        parser.add_argument(
            "--threshold", type=float, default=0.05,
            help="disruption: growth of the largest remnant's bulk radius (0.05 = 5%%)",
        )  # fmt: skip
        parser.add_argument(
            "--shed", type=float, default=0.05,
            help="also stop once the largest remnant has lost this fraction of the pile's "
            "mass (0.05)",
        )  # fmt: skip
        parser.add_argument(
            "--max-spin", type=float, default=1.5,
            help="stop undisrupted at this spin, in critical spins (1.5)",
        )  # fmt: skip
        parser.add_argument(
            "--checks", type=int, default=40, help="bulk-shape checks per critical period (40)"
        )
        parser.add_argument(
            "--steps", type=int, default=None, help="step limit (default: to --max-spin)"
        )

    def validate(self, settings):
        check_pile_settings(settings)
        for key, low, high in (("start", 0.0, 2.0), ("rate", 0.0, 1.0),
                               ("threshold", 0.0, 1.0), ("shed", 0.0, 1.0)):  # fmt: skip
            v = settings[key]
            if not (math.isfinite(v) and low <= v < high) or (key != "start" and v == 0):
                raise InputError(f"--{key} must be in ({low}, {high}), got {v}.")
        if not settings["max_spin"] > settings["start"]:
            raise InputError(
                f"--max-spin ({settings['max_spin']}) must exceed --start ({settings['start']})."
            )
        if settings["checks"] < 1:
            raise InputError(
                f"--checks must be >= 1 per critical period, got {settings['checks']}."
            )

    def prepare(self, sim, shape, settings):
        from ..engine.spinup import pile_frame, spin_up_kick
        from .piles import with_spin_up

        p_crit = settings["P_crit_s"]
        omega_crit = 2.0 * math.pi / p_crit
        _, _, inertia = pile_frame(sim.state)
        inertia = np.asarray(inertia, np.float64)
        axis = np.linalg.eigh(inertia)[1][:, 2]
        i_max = float(axis @ inertia @ axis)
        kick = spin_up_kick(sim.state, settings["start"] * omega_crit * (inertia @ axis))
        sim = dataclasses.replace(sim, state=kick).initialized()
        rate = settings["rate"] * i_max * omega_crit / p_crit  # [kg m^2 / s^2]
        sim = with_spin_up(sim, rate * axis)
        t_max = (settings["max_spin"] - settings["start"]) / settings["rate"] * p_crit
        self.set_checks(sim, settings, p_crit / settings["checks"], t_max)
        settings.update(dL_rate=rate, I_max=i_max, axis=axis.tolist())
        return sim

    def track(self, sim, settings):
        return remnant_track(sim, settings)

    def finished(self, track, settings):
        if not track:
            return False
        last = track[-1]
        return last["growth"] >= settings["threshold"] or shed_of(last) >= settings["shed"]

    def report(self, series, settings):
        hit = first_crossing(series, settings["threshold"])
        shed = next((e for e in series if shed_of(e) >= settings["shed"]), None)
        fastest = min(e["spin_ratio"] for e in series)  # the shortest period the pile held
        out = {"disrupted": hit is not None, "P_crit_s": settings["P_crit_s"],
               "R0_m": settings["R0_m"], "rho_bulk_kg_m3": settings["rho_bulk"],
               "shed": shed is not None, "fastest_spin_ratio_percent": 100.0 * fastest}  # fmt: skip
        if hit is not None:
            out.update(
                period_at_disruption_s=hit["period_s"],
                critical_spin_ratio_percent=100.0 * hit["spin_ratio"],
                time_to_disruption_s=hit["time_s"],
                remnant_mass_fraction=hit["mass_fraction"],
            )
        if shed is not None:  # a pile can shed mass at the equator before it swells
            out.update(
                shedding_spin_ratio_percent=100.0 * shed["spin_ratio"],
                time_to_shedding_s=shed["time_s"],
            )
        return out

    def summarize(self, sim, settings):
        st = sim.state
        return {
            "time_s": float(st.time), "steps": int(st.step_count),
            "shape": settings.get("shape", "sphere"), "n_spheres": int(st.n),
            "n_grains": settings["n_grains"], **remnant_track(sim, settings),
        }  # fmt: skip

    def plot(self, series, path, settings):
        ratio = np.array([e["spin_ratio"] for e in series])
        radius = np.array([e["bulk_radius_m"] for e in series])
        fig, ax = figure(figsize=(6, 4), constrained_layout=True)
        ax.plot(100.0 * ratio, radius, ".-")
        ax.axhline(settings["R0_m"] * (1 + settings["threshold"]), color="C3", ls="--",
                   label=f"disruption: +{settings['threshold']:.0%}")  # fmt: skip
        ax.axvline(100.0, color="0.5", ls=":", label="nominal critical period")
        ax.set(xlabel="spin period / P_crit [%]", ylabel="bulk radius [m]",
               title=f"spin-up: {settings['n_grains']} grains "
               f"({settings.get('shape', 'sphere')})")  # fmt: skip
        ax.invert_xaxis()  # time runs left to right: the period shortens
        ax.legend()
        fig.savefig(path, dpi=120)
        path = Path(path)
        pile_picture(path.parent, path.parent / "pile.png", "spin-up: the pile before and after")
