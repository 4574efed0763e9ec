"""A rubble pile flies past the Earth and is pulled apart by tides (Marohnic et al. 2023,
Sect. 4.2).

The progenitor (as for ``spin-up``: ``--pile DIR`` or made in memory) starts at
rest at ``--start`` Earth radii from an Earth-mass point mass (5.972e24 kg,
radius 6371 km) on the way in of a hyperbolic orbit with pericentre ``--q``
Earth radii (1.2) and speed at infinity ``--v-inf`` (6 km/s by default: a
slow encounter, where tides act longest; the paper does not state its value).
The grains are integrated in the pile's free-falling frame (``jaxdem.gravity.tidal``:
the orbit in closed form, the tidal field without cancellation), so contact
geometry keeps float32's resolution however far the planet is.

The largest remnant is analysed every ``--resolution`` Roche distances of
travel at pericentre speed. Reported: the distance from the planet at which
its bulk radius has grown by ``--threshold`` (0.5%), as a percentage of the
Roche distance ``d = 1.26 R_E (rho_E / rho_m)^(1/3)`` with ``rho_m`` the
progenitor's bulk density (the paper's "disruption ratio"; the pile is
inbound or outbound, both are stated), and the outcome when the pile is back
at its starting distance: remnant mass fraction, shape and spin.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._errors import InputError
from ._base import figure
from .spin_up import (
    PileExperiment,
    add_pile_arguments,
    check_pile_settings,
    first_crossing,
    pile_picture,
)

G = 6.674e-11  # jaxdem.G_SI (a literal: `--help` needs no JAX)
M_EARTH = 5.972e24  # kg
R_EARTH = 6.371e6  # m
RHO_EARTH = M_EARTH / (4.0 / 3.0 * math.pi * R_EARTH**3)  # 5514 kg/m^3


def roche_distance(rho_m: float, radius: float = R_EARTH, rho_planet: float = RHO_EARTH):
    """``1.26 R (rho_M / rho_m)^(1/3)`` [m]."""
    return 1.26 * radius * (rho_planet / rho_m) ** (1.0 / 3.0)


def distance_at(t: float, settings) -> float:
    """Distance from the planet [m] at time ``t`` of the flyby (in closed form)."""
    gm, q, v = G * M_EARTH, settings["q"] * R_EARTH, settings["v_inf"]
    a = gm / v**2
    e = 1.0 + q / a
    mean = math.sqrt(gm / a**3) * (t - settings["t_peri_s"])
    h = math.asinh(mean / e)
    for _ in range(60):
        h -= (e * math.sinh(h) - h - mean) / (e * math.cosh(h) - 1.0)
    return a * (e * math.cosh(h) - 1.0)


class Tidal(PileExperiment):
    name = "tidal"
    description = "a rubble pile flies past the Earth on a hyperbola and is reshaped by tides"

    @staticmethod
    def add_arguments(parser):
        add_pile_arguments(parser)
        parser.add_argument(
            "--q", type=float, default=1.2, help="pericentre distance in Earth radii (1.2)"
        )
        parser.add_argument(
            "--v-inf", type=float, default=6000.0, help="speed at infinity [m/s] (6000)"
        )
        parser.add_argument(
            "--start", type=float, default=10.0,
            help="starting (and final) distance in Earth radii (10)",
        )  # fmt: skip
        parser.add_argument(
            "--threshold", type=float, default=0.005,
            help="disruption: growth of the largest remnant's bulk radius (0.005 = 0.5%%)",
        )  # fmt: skip
        parser.add_argument(
            "--resolution", type=float, default=0.005,
            help="checks every this many Roche distances of travel at pericentre (0.005)",
        )  # fmt: skip
        parser.add_argument(
            "--steps", type=int, default=None, help="steps (default: back to --start)"
        )

    def validate(self, settings):
        check_pile_settings(settings)
        for key in ("q", "v_inf", "threshold", "resolution"):
            v = settings[key]
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"--{key.replace('_', '-')} must be a finite number > 0, got {v}.")
        if not settings["start"] > settings["q"]:
            raise InputError(
                f"--start ({settings['start']} Earth radii) must lie beyond the pericentre "
                f"--q ({settings['q']})."
            )

    def prepare(self, sim, shape, settings):
        from .piles import flyby, with_encounter

        gm, q = G * M_EARTH, settings["q"] * R_EARTH
        start = settings["start"] * R_EARTH
        enc = flyby(gm, q, settings["v_inf"], start)
        sim = with_encounter(sim, enc)
        d_roche = roche_distance(shape.bulk_density)
        v_peri = math.sqrt(settings["v_inf"] ** 2 + 2.0 * gm / q)
        self.set_checks(sim, settings, settings["resolution"] * d_roche / v_peri, 2.0 * enc.t_peri)
        # Tidal stretching at the start against the pile's surface gravity.
        ratio = 2.0 * gm * shape.bulk_radius / start**3 / (G * shape.mass / shape.bulk_radius**2)
        settings.update(
            t_peri_s=float(enc.t_peri), roche_m=d_roche, v_peri=v_peri,
            tidal_to_self_gravity_at_start=ratio,
        )  # fmt: skip
        return sim

    def track(self, sim, settings):
        from .spin_up import remnant_track

        t = int(sim.state.step_count) * settings["dt"]  # the step's own clock
        r = distance_at(t, settings)
        return {
            "distance_m": r,
            "distance_roche": r / settings["roche_m"],
            "inbound": bool(t < settings["t_peri_s"]),
            **remnant_track(sim, settings),
        }

    def report(self, series, settings):
        hit = first_crossing(series, settings["threshold"])
        last = series[-1]
        out = {
            "disrupted": hit is not None, "roche_m": settings["roche_m"],
            "rho_bulk_kg_m3": settings["rho_bulk"], "R0_m": settings["R0_m"],
            "q_roche_percent": 100.0 * settings["q"] * R_EARTH / settings["roche_m"],
            "tidal_to_self_gravity_at_start": settings["tidal_to_self_gravity_at_start"],
            "final": {k: last[k] for k in ("mass_fraction", "axes_m", "period_s", "growth")},
        }  # fmt: skip
        if hit is not None:
            out.update(
                disruption_distance_m=hit["distance_m"],
                disruption_ratio_percent=100.0 * hit["distance_roche"],
                disrupted_inbound=hit["inbound"],
            )
        return out

    def summarize(self, sim, settings):
        st = sim.state
        return {
            "time_s": float(st.time), "steps": int(st.step_count),
            "shape": settings.get("shape", "sphere"), "n_spheres": int(st.n),
            "n_grains": settings["n_grains"], **self.track(sim, settings),
        }  # fmt: skip

    def plot(self, series, path, settings):
        r = np.array([e["distance_roche"] for e in series])
        radius = np.array([e["bulk_radius_m"] for e in series])
        inbound = np.array([e["inbound"] for e in series])
        fig, ax = figure(figsize=(6, 4), constrained_layout=True)
        ax.plot(r[inbound], radius[inbound], ".-", label="inbound")
        ax.plot(r[~inbound], radius[~inbound], ".-", label="outbound")
        ax.axvline(1.0, color="0.5", ls=":", label="Roche distance")
        ax.axhline(settings["R0_m"] * (1 + settings["threshold"]), color="C3", ls="--",
                   label=f"disruption: +{settings['threshold']:.1%}")  # fmt: skip
        ax.set(xlabel="distance from the Earth / Roche distance", ylabel="bulk radius [m]",
               title=f"flyby at q = {settings['q']} R_E: {settings['n_grains']} grains "
               f"({settings.get('shape', 'sphere')})")  # fmt: skip
        ax.legend()
        fig.savefig(path, dpi=120)
        path = Path(path)
        pile_picture(path.parent, path.parent / "pile.png", "flyby: the pile before and after")
