"""Box filling (Marohnic et al. 2023, Sect. 3.3): grains dropped from a cloud into an open box.

Open box 10 cm x 10 cm (floor and four walls), member spheres of radius
0.25 cm, density 2700 kg/m^3, lunar gravity 1.62 m/s^2, e_n = 0.5,
mu_s = 0.5. ``--shape`` picks the grains: free spheres (the default, laid on
a staggered lattice) or rigid aggregates of Fig. 1 of Marohnic et al. (2023) (dumbbell,
diamond, tetrahedron, rod, cube) in random orientations, or ``mixed``: the
five aggregate shapes in equal shares of member spheres (Marohnic et al.'s (2023) "mixed
aggregates", no free spheres). Aggregates start from a random loose cloud
(random sequential addition, no two members overlapping). ``--n`` counts
member spheres: the default (1000) finishes in minutes on 2 CPU cores;
``--n 6400`` is the size of Marohnic et al. (2023). Headline quantity: the kinetic energy
falling as the bed settles, and the bed's height and packing fraction.
"""

from __future__ import annotations

import math

import numpy as np

from .._errors import InputError
from . import _packing
from ._base import Scenario, figure

MIXED = _packing.MIXED
CLOUD_FRACTION = 0.2  # solid fraction of the initial aggregate cloud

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


def grain_counts(shape: str, n: int) -> dict[str, int]:
    """Grains of each shape with (about) ``n`` member spheres in all."""
    return _packing.grain_counts(shape, n, MIXED)


def cloud(shapes, box: float, fraction: float = CLOUD_FRACTION, seed: int = 0):
    """Random loose packing of ``shapes`` above the floor of a ``box``-wide box
    (:func:`jaxdem.scenarios._packing.random_packing` in a growing column)."""
    return _packing.random_packing(shapes, _packing.Column(box), fraction, seed)


class BoxFill(Scenario):
    name = "box-fill"
    description = "spheres or aggregates dropped into an open 10 cm x 10 cm box under lunar gravity"

    @staticmethod
    def add_arguments(parser):
        parser.add_argument(
            "--n", type=int, default=1000, help="number of (member) spheres (1000; seed: 6400)"
        )
        _packing.add_shape_argument(parser)
        parser.add_argument(
            "--steps", type=int, default=None, help="total steps (default: --time / dt)"
        )
        parser.add_argument(
            "--time", type=float, default=None,
            help="simulated time [s] (spheres: 0.3; aggregates: fall time of the cloud + 0.3)",
        )  # fmt: skip
        parser.add_argument("--dt", type=float, default=None, help="time step [s] (suggested)")
        parser.add_argument(
            "--spacing", type=float, default=0.006,
            help="sphere lattice spacing in x, y [m] (0.006; spheres only)",
        )  # fmt: skip
        parser.add_argument("--seed", type=int, default=0, help="seed of the initial positions")

    def validate(self, settings):
        if settings["n"] < 1:
            raise InputError(f"--n must be >= 1, got {settings['n']}.")
        _packing.check_shape(settings.get("shape", "sphere"))
        if not settings["spacing"] >= 2 * RADIUS:
            raise InputError(f"--spacing must be >= {2 * RADIUS} m (no initial overlaps).")
        for key in ("time", "dt"):
            value = settings.get(key)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise InputError(f"--{key} must be > 0, got {value}.")
        if settings.get("steps") is not None and settings["steps"] < 0:
            raise InputError(f"--steps must be >= 0, got {settings['steps']}.")

    def build(self, settings):
        import jaxdem as jd

        from ..fit.parameters import suggest_parameters

        self.validate(settings)
        n = settings["n"]
        shape = settings.get("shape", "sphere")
        body_ids = None
        if shape == "sphere":
            pos = lattice(n, RADIUS, BOX, settings["spacing"], settings["seed"])
        else:
            pos, body_ids = self.grains(shape, n, settings["seed"])
        v_max = max(math.sqrt(2 * GRAVITY * float(pos[:, 2].max())), 0.1)
        sug = suggest_parameters(
            RADIUS, density=DENSITY, v_max=v_max, e_n=0.5, steps_per_contact=25
        )
        mat = sug.material(mu_s=0.5)
        dt = settings.get("dt") or sug.dt
        settings["dt"] = float(dt)
        settings["k_n"] = float(sug.k_n)
        if settings.get("time") is None:
            # Aggregates start from a taller cloud and take longer to stop rocking.
            fall = math.sqrt(2 * float(pos[:, 2].max()) / GRAVITY)
            settings["time"] = 0.3 if body_ids is None else round(fall + 0.3, 3)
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
            body_ids=body_ids,
            dtype=settings.get("dtype"),
        )

    @staticmethod
    def grains(shape: str, n: int, seed: int):
        """Member positions and body ids of a random cloud of ``shape`` grains."""
        pos, _, body_ids = cloud(_packing.grains(shape, n, RADIUS, MIXED, seed), BOX, seed=seed)
        return pos, body_ids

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
            "shape": settings.get("shape", "sphere"),
            "n_spheres": int(st.n),
            "n_grains": int(st.n if st.bodies is None else st.bodies.count),
            "kinetic_energy_J": float(st.kinetic_energy()),
            "bed_height_m": height,
            "packing_fraction": vol / (BOX * BOX * height) if height > 0 else 0.0,
            "pair_contacts": int(st.diagnostics.n_pair_contacts),
            "wall_contacts": int(st.diagnostics.n_wall_contacts),
            "neighbor_builds": int(st.nbrs.n_builds),
        }

    def plot(self, series, path, settings):
        t = [s["time_s"] for s in series]
        fig, ax = figure(1, 2, figsize=(9, 3.5), constrained_layout=True)
        ax[0].semilogy(t, [max(s["kinetic_energy_J"], 1e-16) for s in series], "o-")
        ax[0].set(xlabel="time [s]", ylabel="kinetic energy [J]", title="settling")
        ax[1].plot(t, [100 * s["bed_height_m"] for s in series], "o-", color="C1")
        ax[1].set(xlabel="time [s]", ylabel="bed height [cm]", title=_title(settings))
        fig.savefig(path, dpi=120)


def _title(settings) -> str:
    shape = settings.get("shape", "sphere")
    if shape == "sphere":
        return f"{settings['n']} spheres"
    counts = grain_counts(shape, settings["n"])
    members = sum(c * _n_spheres(k) for k, c in counts.items())
    what = "mixed aggregates" if shape == "mixed" else f"{shape}s"
    return f"{sum(counts.values())} {what} ({members} spheres)"


def _n_spheres(name: str) -> int:
    from .. import shapes as _shapes

    return _shapes.get_shape(name).n_spheres
