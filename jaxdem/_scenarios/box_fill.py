"""Box filling (seed Sect. 3.3): spheres dropped from a loose lattice into an open box.

Open box 10 cm x 10 cm (floor and four walls), spheres of radius 0.25 cm,
density 2700 kg/m^3, lunar gravity 1.62 m/s^2, e_n = 0.5, mu_s = 0.5. The
default is small (1000 spheres) so it finishes in minutes on 2 CPU cores;
``--n 6400`` is the seed's profiling size. Headline quantity: the kinetic
energy falling as the bed settles, and the bed's height and packing fraction.
"""

from __future__ import annotations

import math

import numpy as np

from ._base import Scenario

BOX = 0.1  # m
RADIUS = 0.0025  # m
DENSITY = 2700.0  # kg/m^3
GRAVITY = 1.62  # m/s^2 (the Moon)


def lattice(n: int, radius: float, box: float, spacing: float, seed: int = 0):
    """``n`` positions on a jittered square lattice filling the box floor first."""
    per_side = max(int(box // spacing), 1)
    layers = math.ceil(n / per_side**2)
    z_spacing = max(0.75 * spacing, 2.2 * radius)  # layers never touch
    ii, jj, kk = np.meshgrid(
        np.arange(per_side), np.arange(per_side), np.arange(layers), indexing="ij"
    )
    pts = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    pts = pts[np.lexsort((pts[:, 0], pts[:, 1], pts[:, 2]))][:n]
    xy0 = 0.5 * (box - (per_side - 1) * spacing)
    pos = np.empty((n, 3))
    # Odd layers are shifted by half a spacing, so no sphere balances on another.
    shift = 0.25 * spacing * (pts[:, 2] % 2)[:, None]
    pos[:, :2] = xy0 + pts[:, :2] * spacing + shift
    pos[:, 2] = 2.0 * radius + pts[:, 2] * z_spacing
    rng = np.random.default_rng(seed)
    pos += rng.uniform(-0.1 * radius, 0.1 * radius, pos.shape)
    return pos


class BoxFill(Scenario):
    name = "box-fill"
    description = "spheres dropped into an open 10 cm x 10 cm box under lunar gravity"

    @staticmethod
    def add_arguments(parser):
        parser.add_argument("--n", type=int, default=1000, help="number of spheres (1000)")
        parser.add_argument(
            "--steps", type=int, default=None, help="total steps (default: --time / dt)"
        )
        parser.add_argument("--time", type=float, default=0.3, help="simulated time [s] (0.3)")
        parser.add_argument("--dt", type=float, default=None, help="time step [s] (suggested)")
        parser.add_argument(
            "--spacing", type=float, default=0.006, help="lattice spacing in x, y [m] (0.006)"
        )
        parser.add_argument("--seed", type=int, default=0, help="lattice jitter seed")

    def build(self, settings):
        import jaxdem as jd

        from .._demparams import suggest_parameters

        n = settings["n"]
        if n < 1:
            raise ValueError(f"--n must be >= 1, got {n}.")
        spacing = settings["spacing"]
        if spacing < 2 * RADIUS:
            raise ValueError(f"--spacing must be >= {2 * RADIUS} m (no initial overlaps).")
        pos = lattice(n, RADIUS, BOX, spacing, settings["seed"])
        v_max = max(math.sqrt(2 * GRAVITY * float(pos[:, 2].max())), 0.1)
        sug = suggest_parameters(
            RADIUS, density=DENSITY, v_max=v_max, e_n=0.5, steps_per_contact=25
        )
        mat = sug.material(mu_s=0.5)
        dt = settings.get("dt") or sug.dt
        settings["dt"] = float(dt)
        settings["k_n"] = float(sug.k_n)
        if settings.get("steps") is None:
            # A multiple of 10, so the ten snapshot chunks are equal (one compilation).
            settings["steps"] = 10 * int(math.ceil(settings["time"] / dt / 10))
        return jd.Simulation.create(
            pos,
            RADIUS,
            density=DENSITY,
            material=mat,
            walls=jd.box((0.0, 0.0, 0.0), (BOX, BOX, 1.0), mat, open_top=True),
            gravity=(0.0, 0.0, -GRAVITY),
            dt=dt,
            dtype=settings.get("dtype"),
        )

    def summarize(self, sim, settings):
        st = sim.state
        pos = np.asarray(st.pos, np.float64)
        r = np.asarray(st.radius, np.float64)
        top = pos[:, 2] + r
        # Bed height: where the upper 5% of the grains sit (robust to a few on top).
        height = float(np.quantile(top, 0.95))
        vol = float(np.sum(4.0 / 3.0 * np.pi * r**3))
        return {
            "time_s": float(st.time),
            "steps": int(st.step_count),
            "n_spheres": int(st.n),
            "kinetic_energy_J": float(st.kinetic_energy()),
            "bed_height_m": height,
            "packing_fraction": vol / (BOX * BOX * height) if height > 0 else 0.0,
            "pair_contacts": int(st.diagnostics.n_pair_contacts),
            "wall_contacts": int(st.diagnostics.n_wall_contacts),
            "neighbor_builds": int(st.nbrs.n_builds),
        }

    def plot(self, series, path, settings):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = [s["time_s"] for s in series]
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
        ax[0].semilogy(t, [max(s["kinetic_energy_J"], 1e-16) for s in series], "o-")
        ax[0].set(xlabel="time [s]", ylabel="kinetic energy [J]", title="settling")
        ax[1].plot(t, [100 * s["bed_height_m"] for s in series], "o-", color="C1")
        ax[1].set(xlabel="time [s]", ylabel="bed height [cm]", title=f"{settings['n']} spheres")
        fig.savefig(path, dpi=120)
        plt.close(fig)
