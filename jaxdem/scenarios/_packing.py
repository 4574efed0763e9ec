"""Loose random initial packings of rigid grains (random sequential addition).

Each grain (a :class:`jaxdem.shapes.Shape`, in the order given) gets a
uniformly random orientation and a uniformly random centre inside a region
sized to hold all grains at a target solid fraction; a grain whose members
would overlap an already placed member (or leave the region) is redrawn, and
the region grows by 10% in volume after 200 failures in a row. Member
overlaps are found with a hash grid of cell = one member diameter.
"""

from __future__ import annotations

import math

import numpy as np

from .._errors import InputError

__all__ = ["random_packing", "Column", "Ball", "SHAPE_CHOICES", "MIXED"]

SHAPE_CHOICES = ("sphere", "dumbbell", "diamond", "tetrahedron", "rod", "cube", "mixed")
MIXED = (
    "dumbbell",
    "diamond",
    "tetrahedron",
    "rod",
    "cube",
)  # the mix of Marohnic et al. (2023): no free spheres


def add_shape_argument(parser) -> None:
    """The scenarios' ``--shape`` option."""
    parser.add_argument(
        "--shape", choices=SHAPE_CHOICES, default="sphere",
        help="grains: free spheres, one aggregate shape, or mixed aggregates (sphere)",
    )  # fmt: skip


def check_shape(shape: str) -> None:
    if shape not in SHAPE_CHOICES:
        raise InputError(f"unknown --shape {shape!r}; choose one of {', '.join(SHAPE_CHOICES)}.")


class Column:
    """The footprint ``[0, side]^2`` of a box, from ``z = 0`` up to a height that grows."""

    def __init__(self, side: float):
        self.side = side

    def start(self, volume: float, fraction: float) -> float:
        return volume / (fraction * self.side * self.side)

    def check(self, extent: float, name: str) -> None:
        if 2.0 * extent >= self.side:
            raise InputError(f"a {name} ({2 * extent:.3g} m across) does not fit the box.")

    def sample(self, rng, extent: float, height: float) -> np.ndarray:
        xy = rng.uniform(extent, self.side - extent, 2)
        return np.array([*xy, rng.uniform(extent, max(height, 2.0 * extent) - extent)])

    def grow(self, height: float) -> float:
        return 1.1 * height


class Ball:
    """A sphere about the origin whose radius grows."""

    def start(self, volume: float, fraction: float) -> float:
        return (3.0 * volume / (4.0 * math.pi * fraction)) ** (1.0 / 3.0)

    def check(self, extent: float, name: str) -> None:
        pass

    def sample(self, rng, extent: float, radius: float) -> np.ndarray:
        r = max(radius - extent, 0.0) * rng.uniform() ** (1.0 / 3.0)
        u = rng.normal(size=3)
        return r * u / np.linalg.norm(u)

    def grow(self, radius: float) -> float:
        return 1.1 ** (1.0 / 3.0) * radius


def random_packing(shapes, region, fraction: float, seed: int = 0, fixed=None):
    """Place ``shapes`` in ``region`` (:class:`Column` or :class:`Ball`) without overlaps.

    ``fixed``: ``(positions (k, 3), radii (k,))`` of spheres already in place
    (an intruder), which the grains avoid; they are not returned.

    Returns:
        ``(positions (N, 3), radii (N,), body_ids (N,))``, bodies in the order given.
    """
    from .. import shapes as _shapes

    rng = np.random.default_rng(seed)
    r_max = max(float(s.radii.max()) for s in shapes)
    volume = sum(float(np.sum(4.0 / 3.0 * np.pi * s.radii**3)) for s in shapes)
    size = region.start(volume, fraction)
    cell = 2.0 * r_max
    grid: dict[tuple, list[int]] = {}
    centres, radii, bodies = [], [], []
    gap = 1e-3 * r_max  # members start apart by at least this much
    skip = 0
    if fixed is not None:  # large spheres: entered in every cell they reach
        for p, r in zip(np.asarray(fixed[0], float), np.asarray(fixed[1], float), strict=True):
            lo = np.floor((p - r - r_max) / cell).astype(int)
            hi = np.floor((p + r + r_max) / cell).astype(int)
            for key in np.ndindex(*(hi - lo + 1)):
                grid.setdefault(tuple(lo + np.asarray(key)), []).append(len(centres))
            centres.append(p)
            radii.append(float(r))
            bodies.append(-1)
            skip += 1
    for b, shape in enumerate(shapes):
        extent = shape.extent
        region.check(extent, shape.name)
        fails = 0
        while True:
            q = _shapes.random_quaternions(1, seed=rng)[0]
            pts = shape.place(region.sample(rng, extent, size), q)
            keys = [tuple(k) for k in np.floor(pts / cell).astype(int)]
            if not _overlaps(pts, shape.radii, keys, grid, centres, radii, gap):
                break
            fails += 1
            if fails % 200 == 0:
                size = region.grow(size)
        for p, r, k in zip(pts, shape.radii, keys, strict=True):
            grid.setdefault(k, []).append(len(centres))
            centres.append(p)
            radii.append(float(r))
            bodies.append(b)
    return np.array(centres[skip:]), np.array(radii[skip:]), np.array(bodies[skip:])


def _overlaps(pts, rad, keys, grid, centres, radii, gap) -> bool:
    for p, r, (i, j, k) in zip(pts, rad, keys, strict=True):
        near = [m for di in (-1, 0, 1) for dj in (-1, 0, 1) for dk in (-1, 0, 1)
                for m in grid.get((i + di, j + dj, k + dk), ())]  # fmt: skip
        if near:
            d = np.linalg.norm(np.asarray([centres[m] for m in near]) - p, axis=1)
            if np.any(d < np.asarray([radii[m] for m in near]) + r + gap):
                return True
    return False


def grain_counts(shape: str, n: int, mixed: tuple[str, ...]) -> dict[str, int]:
    """Grains of each shape with (about) ``n`` member spheres in all (``mixed``: equal shares)."""
    from .. import shapes as _shapes

    names = mixed if shape == "mixed" else (shape,)
    share = n // len(names)
    counts = {k: share // _shapes.get_shape(k).n_spheres for k in names}
    if sum(counts.values()) == 0:
        smallest = min(names, key=lambda k: _shapes.get_shape(k).n_spheres)
        raise InputError(
            f"--n {n} is too small for --shape {shape}: a {smallest} alone has "
            f"{_shapes.get_shape(smallest).n_spheres} spheres."
        )
    return counts


def grains(shape: str, n: int, radius: float, mixed: tuple[str, ...], seed: int):
    """The shapes (scaled to member ``radius``) of a ``shape`` run with ``n`` members, shuffled."""
    from .. import shapes as _shapes

    counts = grain_counts(shape, n, mixed)
    out = [_shapes.get_shape(k, radius=radius) for k, c in counts.items() for _ in range(c)]
    order = np.random.default_rng(seed).permutation(len(out))  # mixed: shapes interleaved
    return [out[i] for i in order]
