"""Box filling (seed Sect. 3.3): grains dropped from a loose cloud into an open box.

Open box 10 cm x 10 cm (floor and four walls), member spheres of radius
0.25 cm, density 2700 kg/m^3, lunar gravity 1.62 m/s^2, e_n = 0.5,
mu_s = 0.5. ``--shape`` picks the grains: free spheres (the default, laid on
a staggered lattice) or rigid aggregates of the seed's Fig. 1 (dumbbell,
diamond, tetrahedron, rod, cube) in random orientations, or ``mixed``: the
five aggregate shapes in equal shares of member spheres (the seed's "mixed
aggregates", no free spheres). Aggregates start from a random loose cloud
(random sequential addition, no two members overlapping). ``--n`` counts
member spheres: the default (1000) finishes in minutes on 2 CPU cores;
``--n 6400`` is the seed's size. Headline quantity: the kinetic energy
falling as the bed settles, and the bed's height and packing fraction.
"""

from __future__ import annotations

import math

import numpy as np

from ._base import Scenario

SHAPE_CHOICES = ("sphere", "dumbbell", "diamond", "tetrahedron", "rod", "cube", "mixed")
MIXED = ("dumbbell", "diamond", "tetrahedron", "rod", "cube")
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
    from .. import _shapes

    names = MIXED if shape == "mixed" else (shape,)
    share = n // len(names)
    counts = {k: share // _shapes.get_shape(k).n_spheres for k in names}
    if sum(counts.values()) == 0:
        smallest = min(names, key=lambda k: _shapes.get_shape(k).n_spheres)
        raise ValueError(
            f"--n {n} is too small for --shape {shape}: a {smallest} alone has "
            f"{_shapes.get_shape(smallest).n_spheres} spheres."
        )
    return counts


def cloud(shapes, box: float, fraction: float = CLOUD_FRACTION, seed: int = 0):
    """Random sequential addition of rigid grains above the floor of a ``box``-wide box.

    Each grain (a :class:`~jaxdem.Shape`, in the order given) gets a uniformly
    random orientation and a uniformly random position inside a column of the
    box's footprint, tall enough to hold the grains at solid ``fraction``; a
    grain whose members would overlap an already placed member (or a wall) is
    redrawn, and the column grows by 10% after 200 failures in a row.

    Returns:
        ``(positions (N, 3), radii (N,), body_ids (N,))``, bodies in order.
    """
    from .. import _shapes

    rng = np.random.default_rng(seed)
    r_max = max(float(s.radii.max()) for s in shapes)
    volume = sum(float(np.sum(4.0 / 3.0 * np.pi * s.radii**3)) for s in shapes)
    height = volume / (fraction * box * box)
    cell = 2.0 * r_max
    grid: dict[tuple, list[int]] = {}
    centres, radii, bodies = [], [], []
    gap = 1e-3 * r_max  # members start apart by at least this much
    for b, shape in enumerate(shapes):
        extent = float(np.max(np.linalg.norm(shape.offsets, axis=1) + shape.radii))
        if 2.0 * extent >= box:
            raise ValueError(f"a {shape.name} ({2 * extent:.3g} m across) does not fit the box.")
        fails = 0
        while True:
            q = _shapes.random_quaternions(1, seed=rng)[0]
            com = np.array([*rng.uniform(extent, box - extent, 2),
                            rng.uniform(extent, max(height, 2.0 * extent) - extent)])  # fmt: skip
            pts = shape.place(com, q)
            keys = [tuple(k) for k in np.floor(pts / cell).astype(int)]
            if not _overlaps(pts, shape.radii, keys, grid, centres, radii, gap):
                break
            fails += 1
            if fails % 200 == 0:
                height *= 1.1
        for p, r, k in zip(pts, shape.radii, keys, strict=True):
            grid.setdefault(k, []).append(len(centres))
            centres.append(p)
            radii.append(float(r))
            bodies.append(b)
    return np.array(centres), np.array(radii), np.array(bodies)


def _overlaps(pts, rad, keys, grid, centres, radii, gap) -> bool:
    for p, r, (i, j, k) in zip(pts, rad, keys, strict=True):
        near = [m for di in (-1, 0, 1) for dj in (-1, 0, 1) for dk in (-1, 0, 1)
                for m in grid.get((i + di, j + dj, k + dk), ())]  # fmt: skip
        if near:
            d = np.linalg.norm(np.asarray([centres[m] for m in near]) - p, axis=1)
            if np.any(d < np.asarray([radii[m] for m in near]) + r + gap):
                return True
    return False


class BoxFill(Scenario):
    name = "box-fill"
    description = "spheres dropped into an open 10 cm x 10 cm box under lunar gravity"

    @staticmethod
    def add_arguments(parser):
        parser.add_argument(
            "--n", type=int, default=1000, help="number of (member) spheres (1000; seed: 6400)"
        )
        parser.add_argument(
            "--shape", choices=SHAPE_CHOICES, default="sphere",
            help="grains: free spheres, one aggregate shape, or mixed aggregates (sphere)",
        )  # fmt: skip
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

    def build(self, settings):
        import jaxdem as jd

        from .._demparams import suggest_parameters

        n = settings["n"]
        if n < 1:
            raise ValueError(f"--n must be >= 1, got {n}.")
        shape = settings.get("shape", "sphere")
        if shape not in SHAPE_CHOICES:
            choices = ", ".join(SHAPE_CHOICES)
            raise ValueError(f"unknown --shape {shape!r}; choose one of {choices}.")
        body_ids = None
        if shape == "sphere":
            spacing = settings["spacing"]
            if spacing < 2 * RADIUS:
                raise ValueError(f"--spacing must be >= {2 * RADIUS} m (no initial overlaps).")
            pos = lattice(n, RADIUS, BOX, spacing, settings["seed"])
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
        from .. import _shapes

        counts = grain_counts(shape, n)
        grains = [_shapes.get_shape(k, radius=RADIUS) for k, c in counts.items() for _ in range(c)]
        order = np.random.default_rng(seed).permutation(len(grains))  # mixed: shapes interleaved
        pos, _, body_ids = cloud([grains[i] for i in order], BOX, seed=seed)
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
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = [s["time_s"] for s in series]
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
        ax[0].semilogy(t, [max(s["kinetic_energy_J"], 1e-16) for s in series], "o-")
        ax[0].set(xlabel="time [s]", ylabel="kinetic energy [J]", title="settling")
        ax[1].plot(t, [100 * s["bed_height_m"] for s in series], "o-", color="C1")
        ax[1].set(xlabel="time [s]", ylabel="bed height [cm]", title=_title(settings))
        fig.savefig(path, dpi=120)
        plt.close(fig)


def _title(settings) -> str:
    shape = settings.get("shape", "sphere")
    if shape == "sphere":
        return f"{settings['n']} spheres"
    counts = grain_counts(shape, settings["n"])
    members = sum(c * _n_spheres(k) for k, c in counts.items())
    what = "mixed aggregates" if shape == "mixed" else f"{shape}s"
    return f"{sum(counts.values())} {what} ({members} spheres)"


def _n_spheres(name: str) -> int:
    from .. import _shapes

    return _shapes.get_shape(name).n_spheres
