"""Capacity policy of the neighbour lists: how big they are made, and how they grow.

Lists have static sizes (part of ``System``), so every change of capacity
recompiles the step. :func:`fit` sizes them for the counts of a fresh build
plus headroom; :func:`grow` enlarges the ones that overflowed by a fixed
factor at least (2, the pair list 1.25), so the number of recompilations
stays logarithmic in the final size;
:func:`resize_state` carries a state (contact history included) over to new
capacities. ``Simulation.run`` and ``Ensemble.run`` grow and redo a chunk
whenever a list overflowed (``jaxdem.engine.runner``).
"""

from __future__ import annotations

import dataclasses
import math

from ..neighbors import lists as nb
from ..neighbors.lists import NeighborConfig
from .state import State

# Neighbour capacities are sized to the counts found times this factor. The
# pair list gets less: every entry is evaluated each step, so its padding
# costs time (measured: 1.3x padding made the settled 6400-sphere step 28%
# slower than none), while an overflow only costs one reallocation.
HEADROOM = 1.3
PAIR_HEADROOM = 1.1
# An overflowing list grows by at least this factor. The pair list grows by
# less than the others for the same reason it gets less headroom: doubling it
# when a settled bed of 1000 spheres went from 3000 to 3050 pairs left the
# step evaluating 6000 entries, 1.1-1.9x slower than at 3450
# (benchmarks/README.md, "Pair capacity after an overflow").
GROWTH = 2.0
PAIR_GROWTH = 1.25


def _room(count, headroom, extra):
    return int(math.ceil(int(count) * headroom)) + extra


def fit(cfg: NeighborConfig, nbrs, headroom: float = HEADROOM) -> NeighborConfig:
    """Capacities for the counts of ``nbrs`` plus headroom (shrinks or grows).

    Floors sized for a dense packing (8 later neighbours and 3 pairs per
    particle, half the particles at a wall if there are walls) spare a loose
    initial state, such as a lattice about to collapse into a pile, a string
    of reallocations: each one recompiles the step.
    """
    n = nbrs.ref_pos.shape[0]
    walled = int(nbrs.ref_wall.shape[-2] > 0)  # no walls: no floor for them
    return dataclasses.replace(
        cfg,
        capacity=max(_room(nbrs.max_count, headroom, 2), 8),
        pair_capacity=max(_room(nbrs.n_pairs, PAIR_HEADROOM * headroom / HEADROOM, 64), 3 * n),
        wall_capacity=max(_room(nbrs.n_wall_pairs, headroom, 16), walled * (n // 2) + 16),
        cell_capacity=max(_room(nbrs.max_occupancy, 1.0, 2), 6),
    )


def grow(cfg: NeighborConfig, nbrs, headroom: float = HEADROOM) -> NeighborConfig:
    """Capacities grown where ``nbrs`` overflowed, and enough for its counts.

    Each overflowing list grows by at least ``GROWTH`` (the pair list
    ``PAIR_GROWTH``), which keeps the number of reallocations (recompilations)
    logarithmic. When a cell overflowed the other counts may be low, so the
    per-particle and pair capacities grow too.
    """
    sized = fit(cfg, nbrs, headroom)
    cell = int(nbrs.max_occupancy) > cfg.cell_capacity
    slots = cell or int(nbrs.max_count) > cfg.capacity
    pairs = cell or int(nbrs.n_pairs) > cfg.pair_capacity
    walls = int(nbrs.n_wall_pairs) > cfg.wall_capacity
    if bool(nbrs.overflow) and not (slots or pairs or walls):
        # The overflow happened at an earlier rebuild of the chunk, whose counts are
        # gone: which list is unknown, so grow them all (else the chunk would be redone
        # with the same capacities forever).
        cell = slots = pairs = walls = True

    def new(current, needed, overflowed, factor=GROWTH):
        return max(math.ceil(current * factor), needed) if overflowed else current

    return dataclasses.replace(
        cfg,
        capacity=new(cfg.capacity, sized.capacity, slots),
        pair_capacity=new(cfg.pair_capacity, sized.pair_capacity, pairs, PAIR_GROWTH),
        wall_capacity=new(cfg.wall_capacity, sized.wall_capacity, walls),
        cell_capacity=new(cfg.cell_capacity, sized.cell_capacity, cell),
    )


def resize_state(state: State, cfg: NeighborConfig) -> State:
    """Grow the state's lists to the capacities of ``cfg`` (history kept)."""
    nbrs, pairs, walls = nb.resize(state.nbrs, state.contacts.pairs, state.contacts.walls, cfg)
    contacts = type(state.contacts)(pairs=pairs, walls=walls)
    return dataclasses.replace(state, nbrs=nbrs, contacts=contacts)
