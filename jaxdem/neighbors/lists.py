"""Neighbour lists: a half pair list and a particle-wall list, with a Verlet skin.

Layout (all capacities static, sentinel ``N`` for an empty entry):

- ``lo``, ``hi`` ``(P,)``: the pairs within ``s_p + s_j + skin``, each once
  from its lower index ``lo`` (sorted by ``lo``, at most ``K`` per particle:
  a build collects each particle's neighbours ``j > p`` in ``K`` slots and
  flattens them); the contact law runs over this list, so its cost scales with the number of
  near pairs, not with ``K N``. Measured on XLA's CPU backend: evaluating
  only the ~22k near pairs of the settled 6400-sphere box and scatter-adding
  the results is several times faster than evaluating fixed ``(K, N)``
  slots from both sides (benchmarks/README.md).
- ``wall_p``, ``wall_w`` ``(Q,)``: particle-wall pairs within ``s_p + skin``
  of the wall plane.

Backends for the candidate search (chosen by name in :class:`NeighborConfig`):

- ``"cell"`` (default): particles are binned into cubic cells of side
  ``cell_size`` (>= the largest pair reach) keyed by a spatial hash of the
  integer cell coordinates, so free space is unbounded; candidates come from
  the 27 surrounding cells, each holding at most ``cell_capacity``
  particles. In a periodic box the hash is the exact linear cell index.
- ``"brute"``: all N^2 pairs; the reference for tests and tiny systems.
- ``"jaxmd"``: ``jax_md.partition.neighbor_list`` (optional dependency).

A build never drops a neighbour silently: when a cell, a particle's slots,
the pair list or the wall list would overflow, the sticky ``overflow`` flag is
set, and the driver grows the capacities and redoes the work
(``Simulation.run``). Contact history is keyed by the pair and carried from
the old lists to the new ones by :func:`remap_history`.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError
from ..physics import vec as V
from ..physics.contact import ContactHistory
from ..physics.vec import V3

__all__ = [
    "NeighborConfig", "NeighborList", "NeighborSearch", "build", "cell_pairs", "largest_motion",
    "needs_rebuild",
    "remap_history",
]  # fmt: skip

_HASH_PRIMES = (73856093, 19349663, 83492791, 49979687)


class NeighborConfig(eqx.Module):
    """Static structure of the neighbour search.

    Attributes:
        capacity: slots per particle ``K`` (neighbours with a higher index).
        pair_capacity: length ``P`` of the pair list.
        wall_capacity: length ``Q`` of the particle-wall list.
        skin: Verlet skin [m]; the list is rebuilt when a particle has moved
            more than ``skin / 2`` since the last build (less one step's
            travel, see :func:`needs_rebuild`).
        cell_size: cell side [m], at least ``2 max(radius) + skin``.
        cell_capacity: most particles per cell (``"cell"`` backend).
        table_size: hash-table size, a power of two (``"cell"`` backend).
        periodic_box: box side lengths for a periodic domain ``[0, L)^3``,
            or ``None`` for free space.
        backend: ``"cell"``, ``"brute"`` or ``"jaxmd"``.
        n_large: the last ``n_large`` particles are much larger than the rest
            (a boulder or an intruder in a bed of grains; ``"cell"`` backend):
            the cells are sized for the others, and every particle is tested
            against the large ones directly (``n_large`` extra candidates per
            particle), instead of cells of twice the largest radius holding
            hundreds of grains each. ``Simulation.create`` sets it.
        groups: the particles form ``groups`` equal consecutive blocks that
            are never neighbours of one another (``"cell"`` and ``"brute"``
            backends): the members of an ensemble packed into one long
            particle axis (:mod:`jaxdem.engine.packing`). Each block has its
            own cells (the block number is part of the cell key), so the
            search costs what it costs for the blocks one by one.
    """

    capacity: int = eqx.field(static=True)
    pair_capacity: int = eqx.field(static=True)
    wall_capacity: int = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    cell_size: float = eqx.field(static=True)
    cell_capacity: int = eqx.field(static=True, default=16)
    table_size: int = eqx.field(static=True, default=1 << 14)
    periodic_box: tuple[float, float, float] | None = eqx.field(static=True, default=None)
    backend: Literal["cell", "brute", "jaxmd"] = eqx.field(static=True, default="cell")
    n_large: int = eqx.field(static=True, default=0)
    groups: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        _check_backend(self.backend)
        if self.groups > 1 and (self.backend == "jaxmd" or self.n_large):
            raise InputError(
                f"NeighborConfig(groups={self.groups}) needs backend 'cell' or 'brute' and no "
                f"large particles (got backend={self.backend!r}, n_large={self.n_large})."
            )
        if self.periodic_box is not None:
            small = [b for b in self.periodic_box if b < 3 * self.cell_size]
            if small and self.backend == "cell":
                raise InputError(
                    f"periodic box {self.periodic_box} is smaller than 3 cells of "
                    f"{self.cell_size:g} m along some axis; use backend='brute' or a larger box."
                )

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        assert self.periodic_box is not None
        return tuple(max(int(b // self.cell_size), 1) for b in self.periodic_box)

    @property
    def keys_repeat(self) -> bool:
        """Whether two of a particle's 27 cells can share a key: the hash of free
        space, or a periodic grid under 3 cells along an axis."""
        return self.periodic_box is None or min(self.grid_shape) < 3


class NeighborSearch(eqx.Module):
    """How :meth:`jaxdem.Simulation.create` searches for neighbours (the user's choices).

    ``Simulation.create(..., neighbors=jd.NeighborSearch(backend="brute"))``.
    Everything else of the search (cell size, list lengths, hash table) is
    derived from the particles and kept in the :class:`NeighborConfig` of
    ``Simulation.system.neighbors``.

    Attributes:
        backend: ``"cell"`` (default; a spatial hash of cubic cells, free space
            unbounded), ``"brute"`` (all N^2 pairs; tests and tiny systems) or
            ``"jaxmd"`` (``jax_md.partition``, optional).
        skin: Verlet skin [m]; ``None`` (default) is 20% of the largest radius
            (of the small ones when a few much larger particles come last).
        capacity: initial neighbour slots per particle; ``None`` (default) sizes
            them from the first build with headroom. Either way the lists grow
            when they overflow, and the chunk that overflowed is redone.
    """

    backend: Literal["cell", "brute", "jaxmd"] = eqx.field(static=True, default="cell")
    skin: float | None = eqx.field(static=True, default=None)
    capacity: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        _check_backend(self.backend)
        if self.skin is not None and not _non_negative(self.skin):
            raise InputError(f"NeighborSearch: skin must be >= 0 [m], got {self.skin!r}.")
        cap = self.capacity
        if cap is not None and (isinstance(cap, bool) or int(cap) != cap or cap < 1):
            raise InputError(
                f"NeighborSearch: capacity must be a positive integer (slots), got {cap!r}."
            )


def _check_backend(backend) -> None:
    if backend not in ("cell", "brute", "jaxmd"):
        raise InputError(
            f"unknown neighbour backend {backend!r}; choose 'cell', 'brute' or 'jaxmd'."
        )


def _non_negative(x) -> bool:
    try:
        return float(x) >= 0
    except (TypeError, ValueError):
        return False


class NeighborList(eqx.Module):
    """The lists plus the bookkeeping of the skin criterion.

    Attributes:
        lo, hi: ``(P,)`` int32 pair list (``lo < hi``, sorted by ``lo``, at
            most ``K`` entries per ``lo``; ``N``: empty entry).
        wall_p, wall_w: ``(Q,)`` int32 particle and wall of each
            particle-wall candidate (``N`` / ``0`` when empty).
        ref_pos: ``(N, 3)`` particle positions at the last build.
        ref_wall: ``(W, 3)`` wall reference points at the last build.
        overflow: sticky flag: some build since the last reallocation lost
            neighbours (results after it are invalid and must be redone).
        n_builds: number of builds so far (int32).
        max_count: largest per-particle count at the last build.
        max_occupancy: largest number of particles in one cell at the last build.
        n_pairs, n_wall_pairs: entries used in the pair and wall lists.
    """

    lo: Array
    hi: Array
    wall_p: Array
    wall_w: Array
    ref_pos: Array
    ref_wall: Array
    overflow: Array
    n_builds: Array
    max_count: Array
    max_occupancy: Array
    n_pairs: Array
    n_wall_pairs: Array


def displacement(a, b, cfg: NeighborConfig):
    """``a - b`` (:class:`V3` or ``(3, ...)`` arrays), minimum image when periodic."""
    return minimum_image(a - b, cfg)


def minimum_image(d, cfg: NeighborConfig):
    """The periodic image of the separation ``d`` nearest zero (``d`` itself if not periodic)."""
    if cfg.periodic_box is None:
        return d
    if isinstance(d, V3):
        box = cfg.periodic_box
        return V3(*(c - L * jnp.round(c / L) for c, L in zip((d.x, d.y, d.z), box, strict=True)))
    box = jnp.asarray(cfg.periodic_box, d.dtype).reshape((3,) + (1,) * (d.ndim - 1))
    return d - box * jnp.round(d / box)


def largest_motion(pos: Array, ref_pos: Array, vel: Array, cfg: NeighborConfig):
    """The largest squared displacement since the build and the largest squared speed.

    ``pos``, ``ref_pos``, ``vel`` ``(N, 3)``; the displacement is the minimum
    image when periodic. Both maxima are NaN if any value is.
    ``jaxdem/engine/pair_kernel.py`` computes the same in one pass on the CPU.
    """
    d = pos - ref_pos  # rows, as the state holds them: no transposed copies
    if cfg.periodic_box is not None:
        box = jnp.asarray(cfg.periodic_box, d.dtype)
        d = d - box * jnp.round(d / box)
    return jnp.max(jnp.sum(d * d, axis=1), initial=0.0), jnp.max(
        jnp.sum(vel * vel, axis=1), initial=0.0
    )


def needs_rebuild(
    moved_sq, wall_pos: Array, nbrs: NeighborList, cfg: NeighborConfig, reach=0.0
) -> Array:
    """True when a particle or a wall moved more than ``(skin - reach) / 2`` since the build.

    ``moved_sq`` is the particles' largest squared displacement since the
    build (:func:`largest_motion`). ``reach`` [m] is how far ahead of touching
    a pair must already be listed: the contact law acts from half a step's
    normal travel before contact (``ContactModel.onset="resolved"``), so the
    step passes ``dt`` times the largest particle speed plus the largest wall
    speed. Every pair (and particle-wall pair) missing from the lists is then
    farther apart than that.
    """
    limit = jnp.maximum(0.5 * (cfg.skin - reach), 0.0) ** 2
    moved = moved_sq > limit
    if wall_pos.shape[0]:
        moved = moved | (jnp.max(jnp.sum((wall_pos - nbrs.ref_wall) ** 2, axis=1)) > limit)
    return moved


def _compact_into(lists, cand, mask, capacity):
    """Append the masked candidates ``cand`` ``(C, N)`` of each column to ``lists``.

    ``lists = (idx, count)``: ``idx`` ``(capacity N,)`` holds slot ``k`` of
    column ``p`` at ``k N + p`` and ``count`` ``(N,)`` the candidates kept so
    far. Row by row in a loop, each kept candidate takes its column's next
    slot (in order); those beyond the capacity are dropped but counted, so the
    caller sees overflow. The loop holds no ``(C, N)`` running count, and each
    row's scatter is in place (with a cumulative count over the rows and one
    scatter of ``C N`` the build held 162 B per sphere of temporaries against
    130 and took 1.3-1.5x as long; ``benchmarks/README.md``, "History for the
    terms in use").
    """
    n = lists[1].shape[0]
    column = jnp.arange(n, dtype=jnp.int32)

    def row(c, lists):
        idx, count = lists
        keep = mask[c]
        flat = jnp.where(keep & (count < capacity), count * n + column, capacity * n)
        idx = idx.at[flat].set(cand[c].astype(jnp.int32), mode="drop")
        return idx, count + keep.astype(jnp.int32)

    return jax.lax.fori_loop(0, cand.shape[0], row, lists)


def large_tail(radius, most: int = 64) -> int:
    """How many of the last particles are *large*: each more than twice the radius of
    every particle before them (at most ``most``; 0 if none). Their pairs are found
    directly, not through cells (:class:`NeighborConfig` ``n_large``)."""
    r = np.asarray(radius, np.float64)
    n = r.shape[0]
    if n < 2:
        return 0
    tail_min = np.minimum.accumulate(r[::-1])[::-1]  # min of r[i:]
    head_max = np.maximum.accumulate(r)  # max of r[:i + 1]
    for k in range(min(most, n - 1), 0, -1):
        if tail_min[n - k] > 2.0 * head_max[n - k - 1]:
            return k
    return 0


def cell_reach(radius, cfg: NeighborConfig) -> float:
    """The smallest cell side that finds every pair of the cell search: twice the
    largest radius among the particles binned for pairs (the small ones), plus the skin."""
    r = np.asarray(radius, np.float64)
    r = r[: r.shape[0] - cfg.n_large] if cfg.n_large and cfg.backend == "cell" else r
    return 2.0 * float(np.max(r, initial=0.0)) + cfg.skin


def group_of(index, n: int, groups: int):
    """Block of particle ``index`` among ``n`` split into ``groups`` (NeighborConfig.groups)."""
    return index // (n // groups)


def _pair_mask(pos_t, radius, body, cand, cfg, margin):
    """Which candidates ``cand`` (C, N) are neighbours ``j > p`` of their column's particle."""
    n = radius.shape[0]
    safe = jnp.minimum(cand, n - 1)
    p = V3(*(c[None, :] for c in pos_t))
    d = displacement(V3(*(c[safe] for c in pos_t)), p, cfg)
    reach = radius[None, :] + radius[safe] + margin
    own = jnp.arange(n)[None, :]
    mask = (cand < n) & (cand > own) & (body[safe] != body[None, :]) & (V.norm_sq(d) < reach**2)
    if cfg.groups > 1:  # a hash collision can bring another block's particles
        mask = mask & (group_of(safe, n, cfg.groups) == group_of(own, n, cfg.groups))
    return mask


def _cell_keys(cells, cfg: NeighborConfig, group=0):
    """Key of each cell ``(3, ...)`` int32, of block ``group`` (``NeighborConfig.groups``)."""
    if cfg.periodic_box is not None:
        g = jnp.asarray(cfg.grid_shape, cells.dtype).reshape((3,) + (1,) * (cells.ndim - 1))
        c = jnp.mod(cells, g)
        return ((group * g[0] + c[0]) * g[1] + c[1]) * g[2] + c[2]
    h = (cells[0] * _HASH_PRIMES[0]) ^ (cells[1] * _HASH_PRIMES[1]) ^ (cells[2] * _HASH_PRIMES[2])
    if cfg.groups > 1:
        h = h ^ (group * _HASH_PRIMES[3])
    return h & (cfg.table_size - 1)


_OFFSETS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij")).reshape(3, 27)


def _cell_blocks(pos_t, cfg: NeighborConfig):
    """The cell search's candidates, one block per neighbour cell.

    Returns ``block(b)``, the ``(M, N)`` candidates in the ``b``-th of the 27
    cells around each particle (``M = cell_capacity``; ``N``: empty), and the
    largest cell occupancy. The caller evaluates the blocks one at a time, and
    each block computes its cells' keys itself, so the search holds ``M N``
    candidates at once, not ``27 M N`` (at 10^6 spheres the difference is 2.3
    KB per sphere; benchmarks/README.md, "Scale"). In a periodic box of at
    least 3 cells along each axis the 27 keys are distinct cells; in free
    space two can share a hash key, and :func:`_drop_repeats` removes the
    candidates that brings twice.
    """
    n = pos_t.shape[1]
    # A product with the reciprocal side, rounded once: XLA turns a division by a
    # constant into that product anyway, and the compiled search
    # (engine.pair_kernel.cell_pairs) bins by the same numbers.
    if cfg.periodic_box is None:
        inv_side = jnp.asarray(1.0 / cfg.cell_size, pos_t.dtype)
    else:  # cells tile the box exactly: side L / floor(L / cell_size) >= cell_size
        inv_side = jnp.asarray(
            [g / b for b, g in zip(cfg.periodic_box, cfg.grid_shape, strict=True)], pos_t.dtype
        )[:, None]
    cells = jnp.floor(pos_t * inv_side).astype(jnp.int32)
    group = group_of(jnp.arange(n, dtype=jnp.int32), n, cfg.groups) if cfg.groups > 1 else 0
    keys = _cell_keys(cells, cfg, group)
    order = jnp.argsort(keys)
    n_keys = (
        cfg.table_size if cfg.periodic_box is None else cfg.groups * int(np.prod(cfg.grid_shape))
    )
    counts = jnp.zeros((n_keys,), jnp.int32).at[keys].add(1)
    starts = jnp.cumsum(counts) - counts  # first sorted position of each key
    offsets = jnp.asarray(_OFFSETS, jnp.int32)

    def block(b):
        key = _cell_keys(cells + offsets[:, b, None], cfg, group)
        start = starts[key]
        stop = start + counts[key]
        slot = start[None, :] + jnp.arange(cfg.cell_capacity)[:, None]
        return jnp.where(slot < stop[None, :], order[jnp.minimum(slot, n - 1)], n)

    # Every occupied cell is visited by its own particles: the largest count is
    # the largest occupancy any particle sees.
    return block, jnp.max(counts)


def _drop_repeats(idx, n):
    """``idx`` ``(K, N)`` with each column's repeated entries emptied (``n``).

    Two of a particle's 27 neighbour cells can share a hash key (free space;
    a periodic box under 3 cells wide), and then the same candidates come from
    both: the first is kept. The duplicates took slots, so the count that
    checks the capacity counts them too (an overflow, if any, is reported).
    """
    k = idx.shape[0]

    def drop(r, idx):
        row = idx[r]
        seen = jnp.any((idx == row[None, :]) & (jnp.arange(k)[:, None] < r), axis=0)
        return idx.at[r].set(jnp.where(seen, n, row))

    return jax.lax.fori_loop(1, k, drop, idx)


def _candidates_brute(n):
    return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, n))


def _flatten_pairs(idx, capacity):
    """The valid slots of ``idx`` ``(K, N)`` as a flat ``(capacity,)`` list, ``p``-major.

    Returns ``lo``, ``hi`` and the number of pairs. Each place of the list
    finds its column by a binary search in the prefix sum of the columns'
    counts, and its entry as the column's valid slot of its rank (slots may
    have holes, :func:`_drop_repeats`): every temporary is one value per
    place, none per slot. A scatter of the slots to their places held three
    ``(K, N)`` arrays (140 B per sphere at ``K = 8``, against 60;
    ``benchmarks/README.md``, "History for the terms in use").
    """
    k, n = idx.shape
    per = jnp.sum(idx < n, axis=0, dtype=jnp.int32)
    ends = jnp.cumsum(per)  # one past each column's last place
    place = jnp.arange(capacity, dtype=jnp.int32)
    col = jnp.searchsorted(ends, place, side="right").astype(jnp.int32)
    listed = col < n  # places past the last pair stay empty
    col = jnp.minimum(col, n - 1)
    rank = place - (ends[col] - per[col])
    hi, seen = jnp.full((capacity,), n, jnp.int32), jnp.zeros((capacity,), jnp.int32)
    for r in range(k):  # the column's valid slot number ``rank``
        slot = idx[r, col]
        valid = slot < n
        hi = jnp.where(valid & (seen == rank), slot, hi)
        seen = seen + valid
    return jnp.where(listed, col, n), jnp.where(listed, hi, n), ends[-1]


def _wall_candidates(pos, radius, wall_pos, wall_normal, cfg, margin):
    """Particle-wall pairs within ``s_p + skin`` of the plane, sorted by (p, w)."""
    n, w = pos.shape[0], wall_pos.shape[0]
    q = cfg.wall_capacity
    if w == 0:
        empty = jnp.full((q,), n, jnp.int32)
        return empty, jnp.zeros((q,), jnp.int32), jnp.asarray(0, jnp.int32)
    dist = jnp.einsum("nk,wk->nw", pos, wall_normal) - jnp.sum(wall_pos * wall_normal, axis=1)
    r = radius[:, None]
    near = (dist < r + margin) & (dist > -r - margin)  # (N, W), p-major
    flat = near.reshape(-1)
    rank = jnp.cumsum(flat) - 1
    target = jnp.where(flat, rank, q)
    ps = jnp.repeat(jnp.arange(n, dtype=jnp.int32), w)
    ws = jnp.tile(jnp.arange(w, dtype=jnp.int32), n)
    wall_p = jnp.full((q,), n, jnp.int32).at[target].set(ps, mode="drop")
    wall_w = jnp.zeros((q,), jnp.int32).at[target].set(ws, mode="drop")
    return wall_p, wall_w, jnp.sum(flat).astype(jnp.int32)


def cell_pairs(pos: Array, radius: Array, body: Array, cfg: NeighborConfig, margin):
    """The ``"cell"`` backend's pair list: the candidates of each particle's 27
    cells (and every large particle, ``cfg.n_large``) within ``margin`` of touching.

    Returns ``lo``, ``hi`` ``(P,)`` (particle by particle, empty entries ``N``),
    the number of pairs found (more than ``P`` if they overflow), the largest
    count of a particle's neighbours (more than ``cfg.capacity`` if they
    overflow) and the largest cell occupancy (more than ``cfg.cell_capacity``
    if the cells overflow). This is the reference of the compiled CPU search
    (``jaxdem.engine.pair_kernel.cell_pairs``), which gives the same lists.
    """
    n = pos.shape[0]
    pos_t = pos.T
    first = n - cfg.n_large  # cells pair the small particles; the large ones come below
    own = jnp.arange(n)[None, :]

    def keep(lists, cand):
        mask = _pair_mask(pos_t, radius, body, cand, cfg, margin)
        if first < n:
            mask = mask & (cand < first) & (own < first)
        return _compact_into(lists, cand, mask, cfg.capacity)

    lists = (jnp.full((cfg.capacity * n,), n, jnp.int32), jnp.zeros((n,), jnp.int32))
    block, occupancy = _cell_blocks(pos_t, cfg)
    lists = jax.lax.fori_loop(0, 27, lambda b, ls: keep(ls, block(b)), lists)
    if cfg.keys_repeat:
        lists = (_drop_repeats(lists[0].reshape(cfg.capacity, n), n).reshape(-1), lists[1])
    if first < n:  # every particle meets the large ones directly
        large = jnp.arange(first, n, dtype=jnp.int32)[:, None]
        extra = jnp.broadcast_to(large, (cfg.n_large, n))
        mask = _pair_mask(pos_t, radius, body, extra, cfg, margin)
        lists = _compact_into(lists, extra, mask, cfg.capacity)
    lo, hi, n_pairs = _flatten_pairs(lists[0].reshape(cfg.capacity, n), cfg.pair_capacity)
    return lo, hi, n_pairs, jnp.max(lists[1], initial=0), occupancy


def build(
    pos: Array,
    radius: Array,
    body: Array,
    cfg: NeighborConfig,
    wall_pos: Array | None = None,
    wall_normal: Array | None = None,
    n_builds=0,
    reach=0.0,
    search=cell_pairs,
) -> NeighborList:
    """Build the neighbour lists from scratch at positions ``pos`` ``(N, 3)``.

    ``wall_pos`` and ``wall_normal`` ``(W, 3)`` are the walls' current points
    and normals (none if omitted). ``reach`` [m] widens the lists beyond the
    skin when one step's travel exceeds it (see :func:`needs_rebuild`).
    ``search`` is the ``"cell"`` backend's pair search, :func:`cell_pairs` or
    a function of its signature that gives the same lists (the engine passes
    its compiled one).
    """
    n = pos.shape[0]
    if wall_pos is None:
        wall_pos = wall_normal = jnp.zeros((0, 3), pos.dtype)
    # Pairs within the skin, or within ``reach`` (one step's travel) if that is
    # larger: the contact law acts from half a step's travel before contact.
    margin = jnp.maximum(cfg.skin, reach)
    if cfg.backend == "cell":
        lo, hi, n_pairs, max_count, occupancy = search(pos, radius, body, cfg, margin)
        cell_overflow = occupancy > cfg.cell_capacity
    else:
        if cfg.backend == "brute":
            occupancy, cell_overflow = jnp.asarray(n, jnp.int32), jnp.asarray(False)
            cand = _candidates_brute(n)
        else:
            from .jaxmd import candidates_jaxmd

            cand, occupancy, cell_overflow = candidates_jaxmd(pos, radius, cfg)
        lists = (jnp.full((cfg.capacity * n,), n, jnp.int32), jnp.zeros((n,), jnp.int32))
        mask = _pair_mask(pos.T, radius, body, cand, cfg, margin)
        lists = _compact_into(lists, cand, mask, cfg.capacity)
        max_count = jnp.max(lists[1], initial=0)
        lo, hi, n_pairs = _flatten_pairs(lists[0].reshape(cfg.capacity, n), cfg.pair_capacity)
    wall_p, wall_w, n_wall = _wall_candidates(pos, radius, wall_pos, wall_normal, cfg, margin)
    overflow = (
        cell_overflow
        | (max_count > cfg.capacity)
        | (n_pairs > cfg.pair_capacity)
        | (n_wall > cfg.wall_capacity)
    )
    return NeighborList(
        lo=lo,
        hi=hi,
        wall_p=wall_p,
        wall_w=wall_w,
        ref_pos=pos,
        ref_wall=wall_pos,
        overflow=overflow,
        n_builds=jnp.asarray(n_builds, jnp.int32) + 1,
        max_count=max_count.astype(jnp.int32),
        max_occupancy=jnp.asarray(occupancy, jnp.int32),
        n_pairs=n_pairs.astype(jnp.int32),
        n_wall_pairs=n_wall,
    )


def _gather_history(hist: ContactHistory, src, ok) -> ContactHistory:
    """``hist[src]`` where ``ok``, else zero (pytree of 1-D leaves)."""
    size = jax.tree.leaves(hist)[0].shape[0]
    safe = jnp.clip(src, 0, max(size - 1, 0))
    return jax.tree.map(lambda h: jnp.where(ok, h[safe], 0).astype(h.dtype), hist)


def remap_history(
    old: NeighborList, new: NeighborList, pairs: ContactHistory, walls: ContactHistory, n_walls: int
):
    """Carry each contact's history from the old lists to the new ones.

    Keyed by the pair: a pair (or particle-wall contact) present in both lists
    keeps its history bit for bit, a new one starts at zero. The lists may
    have different capacities.
    """
    n = new.ref_pos.shape[0]
    # Both pair lists are sorted by ``lo``: the pair (p, j) of the new list, if
    # it was in the old one, is among the first ``max_count`` old entries of p.
    size = old.lo.shape[0]
    per = jnp.zeros((n + 1,), jnp.int32).at[old.lo].add(1)[:n]
    first = (jnp.cumsum(per) - per)[jnp.minimum(new.lo, n - 1)]

    def look(k, src):
        at = jnp.minimum(first + k, max(size - 1, 0))
        hit = (new.lo < n) & (old.lo[at] == new.lo) & (old.hi[at] == new.hi)
        return jnp.where(hit, at, src)

    src = jax.lax.fori_loop(0, old.max_count, look, jnp.full(new.lo.shape, -1, jnp.int32))
    new_pairs = _gather_history(pairs, src, src >= 0)
    if n_walls == 0:
        return new_pairs, _gather_history(walls, jnp.zeros_like(new.wall_p), new.wall_p < 0)
    key_old = jnp.where(old.wall_p < n, old.wall_p * n_walls + old.wall_w, jnp.iinfo(jnp.int32).max)
    key_new = new.wall_p * n_walls + new.wall_w
    at = jnp.searchsorted(key_old, key_new)
    hit = (jnp.take(key_old, jnp.minimum(at, key_old.shape[0] - 1)) == key_new) & (new.wall_p < n)
    return new_pairs, _gather_history(walls, at, hit)


def _each_list(nbrs: NeighborList, cfg: NeighborConfig, to) -> NeighborList:
    """``nbrs`` with each list replaced by ``to(list, capacity of cfg, padding value)``."""
    n = nbrs.ref_pos.shape[0]
    p, q = cfg.pair_capacity, cfg.wall_capacity
    return eqx.tree_at(
        lambda s: (s.lo, s.hi, s.wall_p, s.wall_w),
        nbrs,
        (
            to(nbrs.lo, p, n),
            to(nbrs.hi, p, n),
            to(nbrs.wall_p, q, n),
            to(nbrs.wall_w, q, 0),
        ),
    )


def resize(nbrs: NeighborList, pairs: ContactHistory, walls: ContactHistory, cfg: NeighborConfig):
    """Grow the lists to the capacities of ``cfg`` without losing any entry."""

    def grow(a, size, fill):
        pad = size - a.shape[0]
        if pad < 0:
            raise InputError("resize only grows neighbour capacities")
        widths = [(0, 0)] * a.ndim
        widths[0] = (0, pad)
        return jnp.pad(a, widths, constant_values=fill)

    pairs = jax.tree.map(lambda h: grow(h, cfg.pair_capacity, 0), pairs)
    walls = jax.tree.map(lambda h: grow(h, cfg.wall_capacity, 0), walls)
    return _each_list(nbrs, cfg, grow), pairs, walls


def refits(nbrs: NeighborList, built: NeighborConfig, cfg: NeighborConfig) -> bool:
    """Whether :func:`refit` can carry lists built at ``built`` over to ``cfg``.

    The build must not have overflowed and its counts must fit ``cfg``
    (concrete values), and the search must be the same. jax-md's candidates
    come in an order that depends on its cell capacity, so with that backend
    the cell capacity must not change.
    """
    same_cells = built.backend != "jaxmd" or built.cell_capacity == cfg.cell_capacity
    return (
        built.backend == cfg.backend
        and same_cells
        and not bool(nbrs.overflow)
        and int(nbrs.max_count) <= cfg.capacity
        and int(nbrs.n_pairs) <= cfg.pair_capacity
        and int(nbrs.n_wall_pairs) <= cfg.wall_capacity
        and (cfg.backend == "brute" or int(nbrs.max_occupancy) <= cfg.cell_capacity)
    )


def refit(nbrs: NeighborList, built: NeighborConfig, cfg: NeighborConfig) -> NeighborList:
    """The lists :func:`build` gives at ``cfg``, from lists it gave at ``built``.

    A build keeps its entries at the front of each list in an order that does
    not depend on the capacities (a particle's slots by candidate, pairs by
    particle then slot, wall pairs by particle then wall), so the same build at
    other capacities that hold every entry differs only in its padding: the
    lists are cut or padded to ``cfg`` on the host, bit for bit what a second
    build would give, without compiling one. Requires ``refits(nbrs, built,
    cfg)``; lists that do not fit must be built again.
    """
    if not refits(nbrs, built, cfg):
        raise InputError(f"the lists do not fit {cfg}: build them again at these capacities.")

    def to(a, size, fill):
        a = np.asarray(a)
        if size <= a.shape[0]:
            return jnp.asarray(a[:size])
        pad = np.full((size - a.shape[0],) + a.shape[1:], fill, a.dtype)
        return jnp.asarray(np.concatenate([a, pad]))

    return _each_list(nbrs, cfg, to)


def empty(n: int, cfg: NeighborConfig, n_walls: int, dtype) -> NeighborList:
    """Lists with every entry empty (shapes of ``cfg``), to be filled by :func:`build`."""
    p, q = cfg.pair_capacity, cfg.wall_capacity
    zero = jnp.asarray(0, jnp.int32)
    return NeighborList(
        lo=jnp.full((p,), n, jnp.int32),
        hi=jnp.full((p,), n, jnp.int32),
        wall_p=jnp.full((q,), n, jnp.int32),
        wall_w=jnp.zeros((q,), jnp.int32),
        ref_pos=jnp.zeros((n, 3), dtype),
        ref_wall=jnp.zeros((n_walls, 3), dtype),
        overflow=jnp.asarray(False),
        n_builds=zero,
        max_count=zero,
        max_occupancy=zero,
        n_pairs=zero,
        n_wall_pairs=zero,
    )
