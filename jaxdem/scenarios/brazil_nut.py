"""The Brazil nut effect (Marohnic et al. 2023, Sect. 4.3; Rosato et al. 1987).

A large intruder (a sphere of ``--intruder-radius`` 1.5 cm, or an
axisymmetric dumbbell of two spheres of two thirds that radius, as long as
the sphere is wide) starts at the bottom centre of an open-topped box with a
``--box`` (10 cm) square base. A bed of ``--n`` (4000) member spheres of
0.25 cm, free spheres or aggregates (``--shape``), is poured on it from a
loose random cloud and settled under Earth gravity (``--gravity`` 9.8 m/s^2).
Then the whole container oscillates vertically, ``z(t) = A sin(omega t)``
(``--amplitude`` 1 cm, ``--omega`` 54.2 rad/s: ``A omega^2 / g`` = 3.0), for
``--cycles`` (50). Every particle has density 2700 kg/m^3 and gravel-like
friction (``GRAVEL``).

Every ``1 / --samples`` of a cycle the heights above the (moving) floor are
recorded: the intruder's centre of mass and the median of the other grains'
centres of mass. The rise time (:func:`rise_time`) is measured on the
cycle averages. The first snapshot of a run is the settled bed at the start
of shaking; ``--bed DIR`` starts another shaking run from it.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .._errors import InputError
from . import _packing
from ._base import Scenario, figure

__all__ = ["BrazilNut", "rise_time", "GRAVEL"]

GRAIN_RADIUS = 0.0025  # m
DENSITY = 2700.0  # kg/m^3
# Gravel-like contact parameters of Zhang et al. (2017, Icarus 294:98, Table 2):
# static, rolling and twisting friction 1.0, shape parameter beta 1.0, with
# normal and tangential restitution 0.55.
GRAVEL = {"mu_s": 1.0, "mu_r": 1.0, "mu_t": 1.0, "beta": 1.0, "e_n": 0.55, "e_t": 0.55}
CLOUD_FRACTION = 0.2  # solid fraction of the poured cloud
SETTLE_FLOOR = 1e-4  # settled: kinetic energy below this times M g (grain diameter), or
# fallen less than SETTLED_DROP (the progenitors' rule, jaxdem.scenarios.piles) over two chunks
INTRUDERS = ("sphere", "dumbbell")
_LYING = (np.array([1.0, 0, 0, 0]), np.array([0.5**0.5, 0, 0.5**0.5, 0]))  # as made, turned on y
_BED_KEYS = ("n", "shape", "intruder", "intruder_radius", "box", "gravity", "seed")


def rise_time(heights, *, min_rise: float, leave: float = 0.05, reach: float = 0.95,
              initial_cycles: int = 2, final_cycles: int = 5) -> dict:  # fmt: skip
    """The rise of an intruder from its cycle-averaged heights (one per cycle, oldest first).

    The initial height ``h0`` is the mean of the first ``initial_cycles``, the
    final height ``hf`` the mean of the last ``final_cycles``. The intruder
    *rose* if ``hf - h0 >= min_rise`` [m] (the scenario uses one grain
    diameter). It *reaches* the top at the first cycle whose height is at
    least ``h0 + reach (hf - h0)`` and *leaves* the bottom after the last cycle
    before that whose height is at most ``h0 + leave (hf - h0)``; the rise time
    counts the cycles from leaving to reaching, both included (for a linear
    climb, 90% of its duration with the defaults; for a jump, one cycle). Noise before the climb
    does not count as leaving, because the last dip below the low threshold
    is taken.

    Returns ``rose`` and, if it rose, ``rise_cycles``, ``leave_cycle`` (the
    first cycle above the low threshold for good) and ``reach_cycle``, with
    ``initial_height_m`` and ``final_height_m`` in every case.
    """
    h = np.asarray(heights, np.float64)
    if h.ndim != 1 or h.size < initial_cycles + final_cycles:
        raise InputError(
            f"rise_time needs at least {initial_cycles + final_cycles} cycle averages, "
            f"got {h.size}: run more cycles."
        )
    h0, hf = float(np.mean(h[:initial_cycles])), float(np.mean(h[-final_cycles:]))
    out = {"initial_height_m": h0, "final_height_m": hf, "rose": False}
    rise = hf - h0
    if not rise >= min_rise:
        return out
    reached = np.nonzero(h >= h0 + reach * rise)[0]
    top = int(reached[0])
    low = np.nonzero(h[:top] <= h0 + leave * rise)[0]
    leave_at = int(low[-1]) + 1 if low.size else 0
    out.update(rose=True, rise_cycles=top - leave_at + 1, leave_cycle=leave_at, reach_cycle=top)
    return out


def _intruder_shape(kind: str, radius: float):
    from .. import shapes as _shapes

    if kind == "sphere":
        return _shapes.sphere(radius)
    # as long as the sphere is wide: two members of 2/3 the radius, centres 2/3 apart
    return _shapes.dumbbell(2.0 * radius / 3.0)


def bed_shapes(settings):
    """Name of every grain's shape in body order (the intruder last), reproduced from
    the settings (``shape``, ``n``, ``seed``)."""
    grains = _packing.grains(
        settings["shape"], settings["n"], GRAIN_RADIUS, _packing.MIXED, settings["seed"]
    )
    return [g.name for g in grains]


class BrazilNut(Scenario):
    name = "brazil-nut"
    description = "a large intruder rising through a vertically shaken bed of grains"

    @staticmethod
    def add_arguments(parser):
        parser.add_argument("--n", type=int, default=4000, help="member spheres in the bed (4000)")
        _packing.add_shape_argument(parser)
        parser.add_argument(
            "--intruder",
            choices=INTRUDERS,
            default="sphere",
            help="intruder: a sphere, or an axisymmetric dumbbell (sphere)",
        )
        parser.add_argument(
            "--intruder-radius",
            type=float,
            default=0.015,
            help="intruder radius (half length of a dumbbell) [m] (0.015)",
        )
        parser.add_argument("--box", type=float, default=0.1, help="side of the square base [m]")
        parser.add_argument("--amplitude", type=float, default=0.01, help="shaking amplitude [m]")
        parser.add_argument("--omega", type=float, default=54.2, help="angular frequency [rad/s]")
        parser.add_argument("--cycles", type=int, default=50, help="shaking cycles (50)")
        parser.add_argument("--gravity", type=float, default=9.8, help="gravity [m/s^2] (9.8)")
        parser.add_argument("--samples", type=int, default=16, help="height samples per cycle (16)")
        parser.add_argument(
            "--settle-max",
            type=float,
            default=2.0,
            help="longest settling of the poured bed [s] (2)",
        )
        parser.add_argument(
            "--bed",
            default=None,
            help="start from the settled bed of an earlier brazil-nut run folder",
        )
        parser.add_argument("--seed", type=int, default=0, help="seed of the poured cloud")
        parser.add_argument("--dt", type=float, default=None, help="time step [s] (suggested)")
        parser.add_argument("--steps", type=int, default=None, help="(set from --cycles)")

    def validate(self, settings):
        _packing.check_shape(settings["shape"])
        if settings["intruder"] not in INTRUDERS:
            raise InputError(
                f"--intruder must be one of {INTRUDERS}, got {settings['intruder']!r}."
            )
        for key in ("intruder_radius", "box", "amplitude", "omega", "gravity", "settle_max"):
            value = settings[key]
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(f"--{key.replace('_', '-')} must be > 0, got {value!r}.")
        if settings.get("dt") is not None and not settings["dt"] > 0:
            raise InputError(f"--dt must be > 0, got {settings['dt']}.")
        for key, least in (("n", 1), ("cycles", 1), ("samples", 2)):
            if settings[key] < least:
                raise InputError(f"--{key} must be >= {least}, got {settings[key]}.")
        if not settings["intruder_radius"] > 2 * GRAIN_RADIUS:
            raise InputError(
                f"--intruder-radius ({settings['intruder_radius']} m) must exceed the grains' "
                f"diameter ({2 * GRAIN_RADIUS} m)."
            )
        if not 2 * settings["intruder_radius"] < settings["box"]:
            raise InputError(
                f"the intruder ({2 * settings['intruder_radius']} m across) does not fit "
                f"--box {settings['box']} m."
            )
        _packing.grain_counts(settings["shape"], settings["n"], _packing.MIXED)

    # -- the bed -------------------------------------------------------------
    def build(self, settings):
        self.validate(settings)
        if settings.get("bed"):
            sim = self._load_bed(settings)
        else:
            sim = self._settled_bed(settings)
        period = 2.0 * math.pi / settings["omega"]
        per_sample = max(int(math.ceil(period / settings["samples"] / float(sim.params.dt))), 1)
        dt = period / (settings["samples"] * per_sample)  # whole steps per sample
        per_cycle = per_sample * settings["samples"]
        settings.update(dt=dt, check_steps=per_sample, steps_per_cycle=per_cycle)
        settings["steps"] = settings["cycles"] * settings["steps_per_cycle"]
        return self._shaken(sim, settings)

    def _settled_bed(self, settings):
        import jaxdem as jd

        from ..fit.parameters import suggest_parameters

        box, r_int = settings["box"], settings["intruder_radius"]
        intruder = _intruder_shape(settings["intruder"], r_int)
        q = min(_LYING, key=lambda q: intruder_height(intruder, q))  # a dumbbell lies flat
        ipos = intruder.place(np.array([box / 2, box / 2, intruder_height(intruder, q)]), q)
        grains = _packing.grains(
            settings["shape"], settings["n"], GRAIN_RADIUS, _packing.MIXED, settings["seed"]
        )
        pos, radius, body = _packing.random_packing(
            grains, _packing.Column(box), CLOUD_FRACTION, settings["seed"],
            fixed=(ipos, intruder.radii),
        )  # fmt: skip
        # the intruder last (the neighbour search pairs it directly: NeighborConfig.n_large)
        pos = np.vstack([pos, ipos])
        radius = np.concatenate([radius, intruder.radii])
        body = np.concatenate([body, np.full(intruder.n_spheres, body.max() + 1)])
        g, a, w = settings["gravity"], settings["amplitude"], settings["omega"]
        fall = math.sqrt(2.0 * float(pos[:, 2].max()) / g)
        v_max = max(2.0 * a * w, math.sqrt(2.0 * g * float(pos[:, 2].max())))
        sug = suggest_parameters(
            GRAIN_RADIUS, density=DENSITY, v_max=v_max, e_n=GRAVEL["e_n"], e_t=GRAVEL["e_t"],
            steps_per_contact=25,
        )  # fmt: skip
        mat = sug.material(**{k: v for k, v in GRAVEL.items() if k not in ("e_n", "e_t")})
        settings["k_n"] = float(sug.k_n)
        all_single = body.max() + 1 == body.shape[0]
        sim = jd.Simulation.create(
            pos, radius, density=DENSITY, material=mat,
            walls=jd.box((0.0, 0.0, 0.0), (box, box, 1.0), mat, open_top=True),
            gravity=(0.0, 0.0, -g), dt=settings.get("dt") or sug.dt,
            body_ids=None if all_single else body, dtype=settings.get("dtype"),
        )  # fmt: skip
        return _settle(sim, fall, settings)

    def _load_bed(self, settings):
        from ..io import files as _io
        from ..io.checkpoint import load_simulation
        from ._driver import stored_run

        stored = stored_run(Path(settings["bed"]), self.name)["settings"]
        snaps = _io.list_snapshots(Path(settings["bed"]))
        for key in _BED_KEYS:
            if key in stored:
                settings[key] = stored[key]  # the bed's, whatever the defaults say
        settings.update(k_n=stored.get("k_n"), settle_s=stored.get("settle_s"))
        sim = load_simulation(snaps[0])[0]
        if int(sim.state.step_count) != 0:
            raise InputError(f"--bed {settings['bed']}: its first snapshot is not a settled bed.")
        return dataclasses.replace(sim, params=dataclasses.replace(sim.params, walls=_fixed(sim)))

    def _shaken(self, sim, settings):
        import jax
        import jax.numpy as jnp

        st = sim.state
        walls = _fixed(sim).oscillating((0.0, 0.0, settings["amplitude"]), settings["omega"])
        walls = jax.tree.map(lambda x: jnp.asarray(x, st.pos.dtype), walls)
        zero = jnp.zeros_like(st.time)
        count = jnp.zeros_like(st.step_count)
        st = dataclasses.replace(st, time=zero, time_lo=zero, step_count=count)
        dt = jnp.asarray(settings["dt"], st.pos.dtype)
        params = dataclasses.replace(sim.params, walls=walls, dt=dt)
        return dataclasses.replace(sim, state=st, params=params).rebuild_neighbors().initialized()

    # -- checks --------------------------------------------------------------
    def check_every(self, settings):
        return settings["check_steps"]

    def track(self, sim, settings):
        return heights(sim, settings)

    def report(self, series, settings):
        cycles = cycle_averages(series, settings)
        if len(cycles["intruder_m"]) < 7:
            return {"rise": None, "cycles_run": len(cycles["intruder_m"])}
        rise = rise_time(cycles["intruder_m"], min_rise=2.0 * GRAIN_RADIUS)
        return {
            "rise": rise, "rise_cycles": rise.get("rise_cycles"), "rose": rise["rose"],
            "cycles_run": len(cycles["intruder_m"]),
            "initial_bed_height_m": series[0]["bed_height_m"] if series else None,
            "final_grain_median_m": cycles["grains_m"][-1],
        }  # fmt: skip

    def summarize(self, sim, settings):
        h = heights(sim, settings)
        st = sim.state
        return {
            "time_s": float(st.time), "steps": int(st.step_count), "shape": settings["shape"],
            "intruder": settings["intruder"], "n_spheres": int(st.n),
            "n_grains": int(st.n if st.bodies is None else st.bodies.count) - 1,
            "acceleration_ratio": settings["amplitude"] * settings["omega"] ** 2
            / settings["gravity"],
            "settle_s": settings.get("settle_s"), **h,
            "kinetic_energy_J": float(st.kinetic_energy()),
        }  # fmt: skip

    def frame_fields(self, sim, settings):
        """Per-particle fields for ParaView: ``shape`` (index into
        ``SHAPE_CHOICES``: 0 sphere ... 5 cube) and ``intruder`` (1 on the intruder)."""
        names = bed_shapes(settings)
        body = np.asarray(sim.state.body)
        code = np.array([_packing.SHAPE_CHOICES.index(k) for k in names] + [-1])
        intruder = (body == body.max()).astype(np.int32)
        shape = code[np.minimum(body, code.shape[0] - 1)]
        shape[intruder == 1] = _packing.SHAPE_CHOICES.index(settings["intruder"])
        return {"shape": shape.astype(np.int32), "intruder": intruder}

    def plot(self, series, path, settings):
        if not series:
            return
        period = 2.0 * math.pi / settings["omega"]
        t = np.array([s["time_s"] for s in series]) / period
        cyc = cycle_averages(series, settings)
        k = np.arange(len(cyc["intruder_m"])) + 0.5
        fig, ax = figure(figsize=(6.5, 4), constrained_layout=True)
        ax.plot(t, 100 * np.array([s["intruder_m"] for s in series]), color="C3", lw=0.5, alpha=0.4)
        ax.plot(k, 100 * np.asarray(cyc["intruder_m"]), "-", color="C3", label="intruder")
        ax.plot(k, 100 * np.asarray(cyc["grains_m"]), "--", color="C0", label="median grain")
        ax.axhline(100 * series[0]["bed_height_m"], color="k", ls="--", lw=1,
                   label="initial bed height")  # fmt: skip
        ax.set(xlabel="cycles", ylabel="height above the floor [cm]",
               title=f"{settings['shape']} bed, {settings['intruder']} intruder")  # fmt: skip
        ax.legend(loc="best")
        fig.savefig(path, dpi=120)


def intruder_height(shape, q) -> float:
    """Height of the intruder's centre resting on the floor (lowest member touching z = 0)."""
    pts = shape.place(np.zeros(3), q)
    return float(np.max(shape.radii - pts[:, 2]))


def _fixed(sim):
    """The simulation's walls, standing still."""
    import jax.numpy as jnp

    w = sim.params.walls
    return dataclasses.replace(w, amplitude=jnp.zeros_like(w.amplitude))


def _settle(sim, fall: float, settings):
    """Run the poured bed until its kinetic energy is below ``SETTLE_FLOOR`` M g d or
    has stopped falling (by less than ``SETTLED_DROP`` over two chunks of 0.05 s)."""
    from .piles import SETTLED_DROP

    dt = float(sim.params.dt)
    chunk = max(int(round(0.05 / dt)), 1)
    first = max(int(math.ceil((fall + 0.1) / dt)), chunk)
    sim = sim.run(first, chunk=chunk, progress=False)
    mass = float(np.sum(np.asarray(sim.state.mass)))
    floor = SETTLE_FLOOR * mass * settings["gravity"] * 2.0 * GRAIN_RADIUS
    ke = [float(sim.state.kinetic_energy())]
    while ke[-1] > floor and not (len(ke) >= 3 and ke[-1] >= (1.0 - SETTLED_DROP) * ke[-3]):
        if float(sim.state.time) >= settings["settle_max"]:
            raise InputError(
                f"the poured bed has not settled after {settings['settle_max']} s (kinetic "
                f"energy {ke[-1]:.3g} J, settled below {floor:.3g} J): raise --settle-max."
            )
        sim = sim.run(chunk, chunk=chunk, progress=False)
        ke.append(float(sim.state.kinetic_energy()))
    settings["settle_s"] = round(float(sim.state.time), 4)
    return sim


def _body_centres(sim):
    """Centres of mass ``(B, 3)`` of the bodies (the intruder last) and the floor height."""
    st = sim.state
    if st.bodies is not None:
        com = np.asarray(st.bodies.com, np.float64) + np.asarray(st.bodies.com_lo, np.float64)
    else:
        com = np.asarray(st.pos, np.float64) + np.asarray(st.pos_lo, np.float64)
    floor = float(np.asarray(sim.params.walls.position(st.time))[0, 2])
    return com, floor


def heights(sim, settings) -> dict:
    """Heights above the floor [m]: the intruder's centre of mass, the median of the
    grains' centres of mass, and the bed (where the upper 5% of the grains' tops are)."""
    com, floor = _body_centres(sim)
    st = sim.state
    top = np.asarray(st.pos[:, 2], np.float64) + np.asarray(st.radius, np.float64) - floor
    grains = np.asarray(st.body) < com.shape[0] - 1
    return {
        "intruder_m": float(com[-1, 2] - floor),
        "grains_m": float(np.median(com[:-1, 2]) - floor),
        "bed_height_m": float(np.quantile(top[grains], 0.95)),
        "floor_m": floor,
    }


def cycle_averages(series, settings) -> dict:
    """Mean heights over each whole cycle of the track (the starting sample excluded)."""
    per = settings["samples"]
    rows = series[1:]
    whole = len(rows) // per
    out = {}
    for key in ("intruder_m", "grains_m"):
        h = np.array([r[key] for r in rows[: whole * per]], np.float64).reshape(whole, per)
        out[key] = [float(x) for x in h.mean(axis=1)]
    return out
