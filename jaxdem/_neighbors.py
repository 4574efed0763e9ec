"""Neighbour lists with fixed per-particle slots, a Verlet skin and overflow flags.

Layout: ``idx`` has shape ``(K, N)``: column ``p`` lists the (up to ``K``)
particles within ``s_p + s_j + skin`` of ``p``; empty slots hold ``N``. Each
particle sums its own slots, so contact forces need gathers but no
scatter-add (XLA's CPU backend is slow at scatters).

Backends (chosen by name in :class:`NeighborConfig`):

- ``"cell"`` (default): particles are binned into cubic cells of side
  ``cell_size`` (>= the largest pair cutoff) keyed by a spatial hash of the
  integer cell coordinates, so free space is unbounded; candidates come from
  the 27 surrounding cells, each holding at most ``cell_capacity`` particles.
  In a periodic box the hash is the exact linear cell index.
- ``"brute"``: all N^2 pairs; the reference for tests and tiny systems.
- ``"jaxmd"``: ``jax_md.partition.neighbor_list`` (optional dependency).

A build never drops a neighbour silently: when a cell holds more than
``cell_capacity`` particles or a particle has more than ``K`` neighbours the
sticky ``overflow`` flag is set, and the driver reallocates and redoes the
work (``Simulation.run``).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._contact import ContactHistory

__all__ = ["NeighborConfig", "NeighborList", "build", "needs_rebuild", "remap_history"]

_HASH_PRIMES = (73856093, 19349663, 83492791)


class NeighborConfig(eqx.Module):
    """Static structure of the neighbour search.

    Attributes:
        capacity: slots per particle ``K``.
        skin: Verlet skin [m]; the list is rebuilt when a particle has moved
            more than ``skin / 2`` since the last build.
        cell_size: cell side [m], at least ``2 max(radius) + skin``.
        cell_capacity: most particles per cell (``"cell"`` backend).
        table_size: hash-table size, a power of two (``"cell"`` backend).
        periodic_box: box side lengths for a periodic domain ``[0, L)^3``,
            or ``None`` for free space.
        backend: ``"cell"``, ``"brute"`` or ``"jaxmd"``.
    """

    capacity: int = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    cell_size: float = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True, default=16)
    table_size: int = eqx.field(static=True, default=1 << 14)
    periodic_box: tuple[float, float, float] | None = eqx.field(static=True, default=None)
    backend: Literal["cell", "brute", "jaxmd"] = eqx.field(static=True, default="cell")

    def __check_init__(self):
        if self.backend not in ("cell", "brute", "jaxmd"):
            raise ValueError(
                f"unknown neighbour backend {self.backend!r}; choose 'cell', 'brute' or 'jaxmd'."
            )
        if self.periodic_box is not None:
            small = [b for b in self.periodic_box if b < 3 * self.cell_size]
            if small and self.backend == "cell":
                raise ValueError(
                    f"periodic box {self.periodic_box} is smaller than 3 cells of "
                    f"{self.cell_size:g} m along some axis; use backend='brute' or a larger box."
                )

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        assert self.periodic_box is not None
        return tuple(max(int(b // self.cell_size), 1) for b in self.periodic_box)


class NeighborList(eqx.Module):
    """Slots plus the bookkeeping of the skin criterion.

    Attributes:
        idx: ``(K, N)`` int32 neighbour indices, ``N`` marks an empty slot.
        ref_pos: ``(N, 3)`` positions at the last build.
        overflow: sticky flag: some build since the last reallocation lost
            neighbours (results after it are invalid and must be redone).
        n_builds: number of builds so far (int32).
        max_count: largest neighbour count of any particle at the last build.
        max_occupancy: largest number of particles in one cell at the last build.
    """

    idx: Array
    ref_pos: Array
    overflow: Array
    n_builds: Array
    max_count: Array
    max_occupancy: Array


def displacement(a, b, cfg: NeighborConfig):
    """``a - b`` with the minimum-image convention in a periodic box; ``(3, ...)``."""
    d = a - b
    if cfg.periodic_box is not None:
        box = jnp.asarray(cfg.periodic_box, d.dtype).reshape((3,) + (1,) * (d.ndim - 1))
        d = d - box * jnp.round(d / box)
    return d


def needs_rebuild(pos: Array, nbrs: NeighborList, cfg: NeighborConfig) -> Array:
    """True when some particle moved more than half the skin since the last build."""
    d = displacement(pos.T, nbrs.ref_pos.T, cfg)
    return jnp.max(jnp.sum(d * d, axis=0)) > (0.5 * cfg.skin) ** 2


def _compact(cand, mask, n, capacity):
    """Keep the masked candidates of each column, sorted, in ``capacity`` slots."""
    keyed = jnp.where(mask, cand, n)
    count = jnp.sum(mask, axis=0)
    width = keyed.shape[0]
    if width < capacity:
        keyed = jnp.concatenate([keyed, jnp.full((capacity - width, n), n, keyed.dtype)])
    idx = -jax.lax.top_k(-keyed.T, capacity)[0].T
    return idx.astype(jnp.int32), jnp.max(count, initial=0)


def _pair_mask(pos_t, radius, body, cand, cfg):
    """Which candidates ``cand`` (C, N) are real neighbours of each column's particle."""
    n = radius.shape[0]
    safe = jnp.minimum(cand, n - 1)
    d = displacement(pos_t[:, safe], pos_t[:, None, :], cfg)
    reach = radius[None, :] + radius[safe] + cfg.skin
    own = jnp.arange(n)[None, :]
    return (
        (cand < n)
        & (cand != own)
        & (body[safe] != body[None, :])
        & (jnp.sum(d * d, axis=0) < reach**2)
    )


def _cell_keys(cells, cfg: NeighborConfig):
    if cfg.periodic_box is not None:
        g = jnp.asarray(cfg.grid_shape, cells.dtype).reshape((3,) + (1,) * (cells.ndim - 1))
        c = jnp.mod(cells, g)
        return (c[0] * g[1] + c[1]) * g[2] + c[2]
    h = (cells[0] * _HASH_PRIMES[0]) ^ (cells[1] * _HASH_PRIMES[1]) ^ (cells[2] * _HASH_PRIMES[2])
    return h & (cfg.table_size - 1)


def _candidates_cell(pos_t, cfg: NeighborConfig):
    """``(27 M, N)`` candidate indices and the largest cell occupancy."""
    n = pos_t.shape[1]
    cells = jnp.floor(pos_t / cfg.cell_size).astype(jnp.int32)
    keys = _cell_keys(cells, cfg)
    order = jnp.argsort(keys)
    sorted_keys = keys[order]
    offsets = jnp.stack(
        jnp.meshgrid(*([jnp.arange(-1, 2, dtype=jnp.int32)] * 3), indexing="ij")
    ).reshape(3, 27)
    nkeys = _cell_keys(cells[:, None, :] + offsets[:, :, None], cfg)  # (27, N)
    # Two offsets can share a key (hash collision, small periodic grid): visit once.
    earlier = jnp.tril(jnp.ones((27, 27), bool), k=-1)
    dup = jnp.any((nkeys[:, None, :] == nkeys[None, :, :]) & earlier[:, :, None], axis=1)
    start = jnp.searchsorted(sorted_keys, nkeys, side="left")
    stop = jnp.searchsorted(sorted_keys, nkeys, side="right")
    stop = jnp.where(dup, start, stop)
    occupancy = jnp.max(stop - start)
    slot = start[:, None, :] + jnp.arange(cfg.cell_capacity)[None, :, None]
    cand = jnp.where(slot < stop[:, None, :], order[jnp.minimum(slot, n - 1)], n)
    return cand.reshape(27 * cfg.cell_capacity, n), occupancy


def _candidates_brute(n):
    return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, n))


def build(pos: Array, radius: Array, body: Array, cfg: NeighborConfig, n_builds=0) -> NeighborList:
    """Build the neighbour list from scratch at positions ``pos`` ``(N, 3)``."""
    n = pos.shape[0]
    pos_t = pos.T
    if cfg.backend == "cell":
        cand, occupancy = _candidates_cell(pos_t, cfg)
        cell_overflow = occupancy > cfg.cell_capacity
    elif cfg.backend == "brute":
        cand, occupancy = _candidates_brute(n), jnp.asarray(n, jnp.int32)
        cell_overflow = jnp.asarray(False)
    else:
        from ._neighbors_jaxmd import candidates_jaxmd

        cand, occupancy, cell_overflow = candidates_jaxmd(pos, radius, cfg)
    mask = _pair_mask(pos_t, radius, body, cand, cfg)
    idx, max_count = _compact(cand, mask, n, cfg.capacity)
    overflow = cell_overflow | (max_count > cfg.capacity)
    return NeighborList(
        idx=idx,
        ref_pos=pos,
        overflow=overflow,
        n_builds=jnp.asarray(n_builds, jnp.int32) + 1,
        max_count=max_count.astype(jnp.int32),
        max_occupancy=jnp.asarray(occupancy, jnp.int32),
    )


def remap_history(old_idx: Array, new_idx: Array, hist: ContactHistory) -> ContactHistory:
    """Move each pair's history from its old slot to its new one (keyed by the pair).

    A pair present in both lists keeps its history bit for bit; a new pair
    starts at zero. ``old_idx`` and ``new_idx`` may have different capacities.
    """
    n = new_idx.shape[1]
    match = (new_idx[:, None, :] == old_idx[None, :, :]) & (new_idx[:, None, :] < n)

    def move(h):  # h: (..., K_old, N) -> (..., K_new, N)
        return jnp.sum(jnp.where(match, h[..., None, :, :], 0), axis=-2)

    return jax.tree.map(move, hist)


def resize(nbrs: NeighborList, hist: ContactHistory, capacity: int):
    """Pad (or keep) the slot axis to ``capacity`` without losing any pair."""
    k, n = nbrs.idx.shape
    if capacity < k:
        raise ValueError("resize only grows the neighbour capacity")
    pad = capacity - k
    idx = jnp.concatenate([nbrs.idx, jnp.full((pad, n), n, nbrs.idx.dtype)])
    hist = jax.tree.map(
        lambda h: jnp.concatenate([h, jnp.zeros(h.shape[:-2] + (pad, n), h.dtype)], axis=-2),
        hist,
    )
    return eqx.tree_at(lambda s: s.idx, nbrs, idx), hist
