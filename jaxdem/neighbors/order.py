"""An order of the particle arrays in which neighbours sit close in memory.

The step never reorders particles (``engine/state.py``), so the order they
are created in is the order every gather of the contact loop follows. Spheres
listed in the order they were poured (a LIGGGHTS dump, an insertion
sequence) put a particle's neighbours anywhere in the arrays, and each pair
then reads from a different cache line; row-major over cells the neighbours
along one axis are adjacent and along the others a fixed stride apart
(benchmarks/README.md, "Particle order along a space-filling curve", and
"Aggregates through the kernel": 1.46x at 10^6 spheres in random order).
LAMMPS and LIGGGHTS sort their atoms the same way every 1000 steps
(``atom_modify sort``).
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError

__all__ = ["spatial_order"]


def spatial_order(positions, body_ids=None, *, cell_size=None) -> np.ndarray:
    """A permutation of the particles, row-major over cells (x fastest, then y, z).

    Apply it to every per-particle array before :meth:`jaxdem.Simulation.create`
    (``positions[order]``, ``velocities[order]``, ``radii[order]``,
    ``body_ids[order]``): the physics is unchanged; what changes is how often
    the contact loop misses the cache.

    Args:
        positions: ``(N, 3)`` particle centres.
        body_ids: ``(N,)`` body of every particle, or None (free spheres).
            Bodies are ordered by the mean position of their members, and each
            body's members stay together, in their given order.
        cell_size: side of the cells [m]; default twice the side of the cube
            each body (or sphere) would fill in the particles' bounding box.

    Returns:
        ``(N,)`` integer indices; ties keep the given order (a stable sort).
    """
    pos = np.asarray(positions, np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
        raise InputError(f"positions must be a non-empty (N, 3) array, got shape {pos.shape}.")
    if not np.all(np.isfinite(pos)):
        raise InputError("positions contain NaN or infinite values; fix them before ordering.")
    n = pos.shape[0]
    if body_ids is None:
        body = np.arange(n)
    else:
        body = np.asarray(body_ids)
        if body.shape != (n,) or not np.issubdtype(body.dtype, np.integer):
            raise InputError(
                f"body_ids must be ({n},) integers (one per position), got {body.dtype} "
                f"{body.shape}."
            )
        if body.min() < 0:
            raise InputError("body_ids must be non-negative integers.")
    ids, first, member_of = np.unique(body, return_index=True, return_inverse=True)
    counts = np.bincount(member_of)
    centre = np.stack([np.bincount(member_of, pos[:, k]) for k in range(3)], 1) / counts[:, None]
    low, span = centre.min(0), np.ptp(centre, axis=0)
    if cell_size is None:
        volume = float(np.prod(np.maximum(span, np.max(span) * 1e-3 + 1e-300)))
        cell_size = 2.0 * (volume / ids.size) ** (1.0 / 3.0)
    cell_size = float(cell_size)
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise InputError(f"cell_size must be a positive length, got {cell_size}.")
    cell = np.floor((centre - low) / cell_size).astype(np.int64)
    dims = cell.max(0) + 1
    key = (cell[:, 2] * dims[1] + cell[:, 1]) * dims[0] + cell[:, 0]
    # bodies by cell, ties in the order their first member appears
    rank = np.empty(ids.size, np.int64)
    rank[np.lexsort((first, key))] = np.arange(ids.size)
    return np.lexsort((np.arange(n), rank[member_of])).astype(np.int64)
