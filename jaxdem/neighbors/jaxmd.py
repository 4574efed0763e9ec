"""Neighbour candidates from ``jax_md.partition.neighbor_list`` (the plain-JAX baseline).

Imported only from :func:`jaxdem.neighbors.lists.build` when
``cfg.backend == "jaxmd"``, so ``import jaxdem`` never imports jax-md.

jax-md's ``neighbor_fn.allocate`` reads positions to size its buffers and
cannot be traced; here the buffers are sized from the static
:class:`~jaxdem.NeighborConfig` instead: a template ``NeighborList`` (cell
capacity ``cfg.cell_capacity``, ``27 * cell_capacity`` candidate columns) is
built in Python at trace time and handed to ``neighbor_fn.update``, which is
jittable. jax-md's own skin logic is switched off (``dr_threshold = 0``:
every call rebuilds); jaxdem's step decides when to rebuild.

The grid always has at least 3 cells of side >= ``cfg.cell_size`` along each
axis, the limit below which jax-md silently falls back to all N^2 pairs (a
too-small periodic box raises instead). The candidates are returned in both
directions; ``build`` keeps the pairs ``j > p`` that pass its exact test.

Cost of one rebuild (``jax.jit(build)``, jittered cubic lattice, 2 loaded CPU
cores, median of 7): 10 ms at N = 1e3 and 150 ms at N = 1e4, about twice the
``"cell"`` backend (5 ms, 70 ms); ``import jax_md`` itself takes ~5 s.

Free space. jax-md's cell list is periodic: cell indices are taken modulo the
grid, so a coordinate outside the grid folds back in. We *use* that fold as a
spatial hash, like the ``"cell"`` backend does: positions are shifted so the
lowest particle sits half a cell inside the grid (no negative coordinate, whose
truncation toward zero would make the first cell two cells wide), the grid
spans about ``cfg.table_size`` cells (the cell backend's hash-table size), and
a particle beyond it lands in an aliased cell. An alias only adds far-away
candidates, which the free-space distance test removes; true neighbours are
always in adjacent (mod-grid) cells, so none is lost. The only cost of a
spread-out system is a higher cell occupancy, which is measured and reported,
so a full cell sets ``overflow`` and the driver grows ``cell_capacity`` (the
knob :func:`jaxdem.engine.capacity.grow` has). Flagging "left the grid" instead
would ask for a reallocation that cannot enlarge a grid fixed by the config.
Shifted coordinates are clipped to 2^24 cells (a contraction, so again no
neighbour is lost) to keep jax-md's int32 cell index from overflowing.

Periodic box ``[0, L)^3``: the grid is the box itself and the metric is
``space.periodic(L)`` (minimum image, like :func:`jaxdem.neighbors.lists.displacement`).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax_md import partition, space

from .._errors import InputError

__all__ = ["candidates_jaxmd", "grid_for"]

# jax-md's pre-filter keeps pairs closer than cutoff; the exact per-pair test
# (s_i + s_j + skin) is applied afterwards by build(). The pre-filter cutoff is
# a hair above the largest pair reach (cfg.cell_size) so that a pair exactly at
# reach is never dropped by rounding in jax-md's shifted coordinates.
_CUTOFF_SLACK = 1e-4
_CLIP_CELLS = float(1 << 24)


def grid_for(cfg) -> tuple[np.ndarray, bool]:
    """Static grid ``box`` (``(1, 3)`` side lengths [m]) and whether it is periodic."""
    cell = float(cfg.cell_size)
    if not cell > 0:
        raise InputError(f"jaxmd neighbour backend: cell_size must be > 0, got {cell}.")
    if cfg.periodic_box is not None:
        box = np.asarray(cfg.periodic_box, np.float64)
        cells = np.floor(box / cell)
        if np.any(cells < 3):
            raise InputError(
                f"periodic box {tuple(cfg.periodic_box)} is smaller than 3 cells of "
                f"{cell:g} m (2 max radius + skin) along some axis: jax-md would fall back "
                "to all N^2 pairs. Use neighbor_backend='brute' or a larger box."
            )
        return box.reshape(1, 3), True
    side = max(3, round(cfg.table_size ** (1.0 / 3.0)))
    length = side * cell
    if math.floor(length / cell) < side:  # rounding: keep exactly `side` cells
        length = math.nextafter(length, math.inf)
    return np.full((1, 3), length), False


def candidates_jaxmd(pos: Array, radius: Array, cfg) -> tuple[Array, Array, Array]:
    """Candidate neighbours from jax-md's Dense cell-list neighbour list.

    Args:
        pos: ``(N, 3)`` positions [m].
        radius: ``(N,)`` radii [m] (unused: the cutoff is the static
            ``cfg.cell_size``, which must be >= ``2 max(radius) + skin``).
        cfg: :class:`~jaxdem.NeighborConfig` with ``backend="jaxmd"``.

    Returns:
        ``cand`` ``(C, N)`` int32 candidate indices (column ``p`` lists
        particles within the cutoff of ``p``; ``N`` marks an empty slot),
        ``occupancy`` (int32, the largest number of particles in one cell)
        and ``overflow`` (bool, a cell held more than ``cfg.cell_capacity``).
    """
    del radius
    n = pos.shape[0]
    box, periodic = grid_for(cfg)
    cell = float(cfg.cell_size)
    cutoff = cell * (1.0 + _CUTOFF_SLACK)
    if periodic:
        side = jnp.asarray(box[0], pos.dtype)
        displacement, _ = space.periodic(side)
        x = jnp.mod(pos, side)
    else:
        displacement, _ = space.free()
        lo = jnp.min(pos, axis=0) - 0.5 * cell
        x = jnp.clip(pos - lo, 0.0, _CLIP_CELLS * cell)

    width = max(1, min(27 * cfg.cell_capacity, n - 1))
    neighbor_fn = partition.neighbor_list(
        displacement,
        box,
        cutoff,
        dr_threshold=0.0,
        capacity_multiplier=1.0,
        format=partition.NeighborListFormat.Dense,
    )
    cell_list_fn = partition.cell_list(box, cell)
    template = partition.NeighborList(
        idx=jnp.full((n, width), n, jnp.int32),
        reference_position=x,
        error=partition.PartitionError(jnp.zeros((), jnp.uint8)),
        cell_list_capacity=cfg.cell_capacity,
        max_occupancy=width,
        format=partition.NeighborListFormat.Dense,
        cell_size=cutoff,
        cell_list_fn=cell_list_fn,
        update_fn=neighbor_fn.update,
    )
    nbrs = neighbor_fn.update(x, template)
    occupancy = jnp.max(partition.count_cell_filling(x, box, cell)).astype(jnp.int32)
    code = nbrs.error.code
    overflow = (
        code & (partition.PEC.CELL_LIST_OVERFLOW | partition.PEC.NEIGHBOR_LIST_OVERFLOW)
    ) > 0
    overflow = overflow | (occupancy > cfg.cell_capacity)
    return nbrs.idx.T.astype(jnp.int32), occupancy, overflow
