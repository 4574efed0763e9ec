"""Gravitational collapse (Marohnic et al. 2023, Sect. 3.3): a cloud settles into a rubble pile.

A loose, nearly stationary cloud of spheres or rigid aggregates (``--shape``,
as in ``box-fill``) of 50 m member spheres (density 2700 kg/m^3) collapses
under its own gravity (direct sum, impulse multiple time stepping with
``Gravity.auto``) into a settled, self-gravitating rubble pile. Contacts:
e_n = 0.5, mu_s = 0.5, mu_r = 0.05, with k_n and dt from
``suggest_parameters`` for the infall speed and the pile's central pressure.
``--spin`` gives the cloud a solid-body rotation, in units of the cloud's
critical spin ``sqrt(G M / R^3)``.

Headline outputs: the pile's bulk radius, bulk density and packing fraction,
and the total energy and angular momentum over time (``collapse.png``). The
default (500 spheres, 3 free-fall times) finishes in a few minutes on 2 CPU
cores; ``--n 20000 --shape mixed`` is the size of Marohnic et al. (2023).
"""

from __future__ import annotations

import math

import numpy as np

from .._errors import InputError
from . import _packing
from ._base import Scenario, figure

RADIUS = 50.0  # m
DENSITY = 2700.0  # kg/m^3
G = 6.674e-11  # jaxdem.G_SI, as a literal: `jaxdem run collapse --help` needs no JAX
FRACTION = 0.15  # solid fraction of the initial cloud
MIXED = _packing.MIXED


def free_fall_time(density: float) -> float:
    """Free-fall time ``sqrt(3 pi / (32 G rho))`` of a uniform cloud of mean ``density``."""
    return math.sqrt(3.0 * math.pi / (32.0 * G * density))


def pile_properties(pos, radius, mass, density: float) -> dict:
    """Bulk radius, density and packing fraction of the bound pile.

    The pile's centre is its mass-weighted centre; grains farther than twice
    the median distance are escapees and left out. The bulk radius is
    ``sqrt(5/3)`` times the RMS distance of the members (exact for a uniform
    ball) plus one member radius (the members' centres lie one radius inside
    the surface).
    """
    pos, radius, mass = (np.asarray(a, np.float64) for a in (pos, radius, mass))
    centre = np.sum(mass[:, None] * pos, axis=0) / mass.sum()
    d = np.linalg.norm(pos - centre, axis=1)
    bound = d <= 2.0 * np.median(d)
    centre = np.sum(mass[bound, None] * pos[bound], axis=0) / mass[bound].sum()
    d = np.linalg.norm(pos[bound] - centre, axis=1)
    r_bulk = math.sqrt(5.0 / 3.0 * np.mean(d**2)) + float(np.mean(radius[bound]))
    m = float(mass[bound].sum())
    rho_bulk = m / (4.0 / 3.0 * math.pi * r_bulk**3)
    return {
        "bulk_radius_m": r_bulk,
        "bulk_density_kg_m3": rho_bulk,
        "packing_fraction": rho_bulk / density,
        "bound_fraction": float(bound.mean()),
    }


class Collapse(Scenario):
    name = "collapse"
    description = "a cloud of spheres or aggregates collapses under self-gravity into a rubble pile"

    @staticmethod
    def add_arguments(parser):
        parser.add_argument(
            "--n", type=int, default=500, help="number of (member) spheres (500; seed: 20000)"
        )
        _packing.add_shape_argument(parser)
        parser.add_argument(
            "--time", type=float, default=None,
            help="simulated time [s] (default: 3 free-fall times of the cloud)",
        )  # fmt: skip
        parser.add_argument(
            "--steps", type=int, default=None, help="total steps (default: --time / dt)"
        )
        parser.add_argument("--dt", type=float, default=None, help="time step [s] (suggested)")
        parser.add_argument(
            "--spin", type=float, default=0.0,
            help="solid-body spin of the cloud, in units of sqrt(G M / R^3) (0)",
        )  # fmt: skip
        parser.add_argument(
            "--every", type=int, default=None,
            help="steps between gravity kicks (default: Gravity.auto, 200 per t_dyn)",
        )  # fmt: skip
        parser.add_argument(
            "--fraction", type=float, default=FRACTION,
            help=f"solid fraction of the initial cloud ({FRACTION})",
        )  # fmt: skip
        parser.add_argument("--seed", type=int, default=0, help="seed of the initial cloud")

    def validate(self, settings):
        if settings["n"] < 2:
            raise InputError(f"--n must be >= 2, got {settings['n']}.")
        _packing.check_shape(settings.get("shape", "sphere"))
        if not math.isfinite(settings["spin"]) or abs(settings["spin"]) >= 1:
            raise InputError(
                f"--spin must be in (-1, 1) (critical spin units), got {settings['spin']}."
            )
        fraction = settings.get("fraction", FRACTION)
        if not 0 < fraction <= 0.35:
            raise InputError(f"--fraction must be in (0, 0.35] (a loose cloud), got {fraction}.")

    def build(self, settings):
        import jaxdem as jd

        from ..fit.parameters import suggest_parameters
        from ..shapes import sphere

        self.validate(settings)
        n, shape = settings["n"], settings.get("shape", "sphere")
        grains = (
            [sphere(RADIUS)] * n
            if shape == "sphere"
            else _packing.grains(shape, n, RADIUS, MIXED, settings["seed"])
        )
        fraction = settings.get("fraction", FRACTION)
        pos, _, body = _packing.random_packing(grains, _packing.Ball(), fraction, settings["seed"])
        n = len(pos)
        m_sphere = DENSITY * 4.0 / 3.0 * math.pi * RADIUS**3
        mass = n * m_sphere
        r_cloud = float(np.max(np.linalg.norm(pos, axis=1))) + RADIUS
        omega = settings["spin"] * math.sqrt(G * mass / r_cloud**3)
        vel = np.cross([0.0, 0.0, omega], pos)
        # Contacts must hold the infall speed and the settled pile's central pressure.
        r_pile = r_cloud * (fraction / 0.6) ** (1.0 / 3.0)
        v_in = math.sqrt(2.0 * G * mass * (1.0 / r_pile - 1.0 / r_cloud))
        rho_pile = 0.6 * DENSITY
        pressure = 2.0 * math.pi / 3.0 * G * rho_pile**2 * r_pile**2
        k_max = 0.0
        for regime in ({"v_max": v_in}, {"pressure": pressure}):
            sug = suggest_parameters(
                RADIUS, density=DENSITY, e_n=0.5, steps_per_contact=25, **regime
            )
            if sug.k_n > k_max:
                k_max, best = sug.k_n, sug
        mat = best.material(mu_s=0.5, mu_r=0.05)
        dt = settings.get("dt") or best.dt
        every = settings.get("every")
        gravity = (
            jd.Gravity.auto(dt, DENSITY, G=G) if every is None else jd.Gravity(every=int(every))
        )
        rho_cloud = mass / (4.0 / 3.0 * math.pi * r_cloud**3)
        t_ff = free_fall_time(rho_cloud)
        # Angular momentum of the cloud spinning at its critical rate: the scale of L.
        l_scale = 0.4 * mass * r_cloud**2 * math.sqrt(G * mass / r_cloud**3)
        settings.update(
            dt=float(dt), k_n=float(best.k_n), every=gravity.every, t_ff_s=t_ff, L_scale=l_scale
        )
        if settings.get("time") is None:
            settings["time"] = round(3.0 * t_ff, 1)
        if settings.get("steps") is None:
            # A multiple of 10 kick intervals, so the ten snapshot chunks are equal.
            unit = 10 * gravity.every
            settings["steps"] = unit * max(1, int(math.ceil(settings["time"] / dt / unit)))
        # (the driver rounds a given --steps up to a multiple of the kick interval)
        return jd.Simulation.create(
            pos,
            RADIUS,
            density=DENSITY,
            velocities=vel,
            material=mat,
            dt=dt,
            body_ids=None if shape == "sphere" else body,
            self_gravity=gravity,
            G=G,
            dtype=settings.get("dtype"),
        )

    def summarize(self, sim, settings):
        from ..gravity.field import gravity_potential_energy

        st = sim.state
        energy_kin = float(st.kinetic_energy())
        energy_pot = float(gravity_potential_energy(st.pos, st.mass, sim.params.softening, G=G))
        spin = np.asarray(st.angular_momentum(np.asarray(sim.state.pos).mean(0)), np.float64)
        return {
            "time_s": float(st.time),
            "steps": int(st.step_count),
            "shape": settings.get("shape", "sphere"),
            "n_spheres": int(st.n),
            "n_grains": int(st.n if st.bodies is None else st.bodies.count),
            **pile_properties(st.pos, st.radius, st.mass, DENSITY),
            "kinetic_energy_J": energy_kin,
            "potential_energy_J": energy_pot,
            "total_energy_J": energy_kin + energy_pot,
            "angular_momentum_kg_m2_s": [float(x) for x in spin],
            "momentum_kg_m_s": [float(x) for x in np.asarray(st.momentum())],
            "pair_contacts": int(st.diagnostics.n_pair_contacts),
            "gravity_every": int(sim.system.gravity.every),
        }

    def report(self, series, settings):
        from .piles import SETTLED_RULE, is_settled

        ke = [s["kinetic_energy_J"] for s in series]
        return {
            "settled": bool(is_settled(ke, series[-1]["potential_energy_J"])),
            "settled_rule": SETTLED_RULE,
        }

    def plot(self, series, path, settings):
        t = np.array([s["time_s"] for s in series]) / settings["t_ff_s"]
        fig, ax = figure(1, 3, figsize=(13, 3.6), constrained_layout=True)
        e0 = abs(series[0]["total_energy_J"]) or 1.0
        for key, label in (("kinetic_energy_J", "kinetic"), ("potential_energy_J", "potential"),
                           ("total_energy_J", "total")):  # fmt: skip
            ax[0].plot(t, [s[key] / e0 for s in series], "o-", label=label)
        ax[0].set(xlabel="time / free-fall time", ylabel="energy / |E_0|", title="energy")
        ax[0].legend()
        lz = np.array([s["angular_momentum_kg_m2_s"] for s in series])
        ax[1].plot(t, np.linalg.norm(lz, axis=1) / settings["L_scale"], "o-", color="C3")
        ax[1].set(xlabel="time / free-fall time", ylabel="|L| / L_crit",
                  title="angular momentum (L_crit: cloud at critical spin)")  # fmt: skip
        ax[2].plot(t, [s["bulk_radius_m"] for s in series], "o-", color="C2")
        ax[2].set(xlabel="time / free-fall time", ylabel="bulk radius [m]")
        ax[2].set_title(f"{series[-1]['n_grains']} grains: packing "
                        f"{series[-1]['packing_fraction']:.2f}")  # fmt: skip
        fig.savefig(path, dpi=120)


def make_progenitor(
    n: int = 500, shape: str = "sphere", seed: int = 0, *, dtype=None, extend: int = 3,
    progress: bool = False, **options,
):  # fmt: skip
    """A settled rubble pile made in memory: the ``collapse`` scenario's run with these
    settings, continued by a fifth of its length at a time (at most ``extend``
    times) until its kinetic energy has stopped falling
    (:func:`jaxdem.is_settled`, checked every tenth of the run), then put at
    rest (:func:`jaxdem.pile_at_rest`).

    ``options``: further ``collapse`` settings (``dt``, ``every``, ``fraction``...;
    equal ``dt`` and ``every`` make progenitors that stack into one
    :class:`jaxdem.Ensemble`). Returns ``(sim, info)``: ``info`` holds
    ``settled``, the kinetic energies at the checks, the steps run and the
    collapse's settings.

    Raises:
        SimulationError: still not settled after ``extend`` extensions.
    """
    from .._errors import SimulationError
    from ..gravity.field import gravity_potential_energy
    from .piles import SETTLED_RULE, is_settled, pile_at_rest

    scenario = Collapse()
    settings = scenario.settings(n=n, shape=shape, seed=seed, dtype=dtype, **options)
    scenario.validate(settings)
    sim = scenario.build(settings)
    k = sim.system.gravity.every
    chunk = k * max(settings["steps"] // (10 * k), 1)
    ke = [float(sim.state.kinetic_energy())]
    rounds = 10
    for i in range(10 + 2 * extend):
        sim = sim.run(chunk, chunk=chunk, progress=progress)
        ke.append(float(sim.state.kinetic_energy()))
        if i + 1 < rounds:
            continue
        st = sim.state
        pot = float(gravity_potential_energy(st.pos, st.mass, sim.params.softening, G=G))
        if is_settled(ke, pot):
            info = {
                "settled": True, "settled_rule": SETTLED_RULE, "kinetic_energy_J": ke,
                "steps": int(st.step_count), "collapse": settings,
            }  # fmt: skip
            return pile_at_rest(sim), info
        rounds += 2
    raise SimulationError(
        f"the collapse of {n} {shape} spheres (seed {seed}) is not settled after "
        f"{int(sim.state.step_count)} steps ({SETTLED_RULE}; kinetic energy "
        f"{ke[-3]:.3g} -> {ke[-1]:.3g} J). Make the progenitor with `jaxdem run collapse` "
        "and a longer --time, and pass it with --pile."
    )
