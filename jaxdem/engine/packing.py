"""Packing an ensemble into one system: M members laid end to end on one particle axis.

On XLA's CPU backend a ``vmap``-ed step of M small members runs the batched
gathers and scatters of the pair loop slowly, and the step of one
1000-sphere member is too small to keep two cores busy; one system of M N
particles does both (measured in benchmarks/README.md, "Ensembles").
:func:`pack` lays the members' particles and bodies end to end, with
:attr:`~jaxdem.neighbors.lists.NeighborConfig.groups` = M so that no pair
ever joins two members, and :func:`unpack` splits the result back. The step
is then the single-system step: each member follows the trajectory it
follows alone, to round-off (its contact sums are added in another order,
and all members rebuild their lists together, with the same contacts).

Packing needs members that differ only in their states: the same parameters,
the same time, no self-gravity or point masses (which would couple the
members), no spin-up or tidal frame (defined on the whole system), and the
``"cell"`` or ``"brute"`` search without large particles.
:func:`why_not_packed` names what stands in the way. Under ``jax.jit`` or a
derivative the clocks and parameters may be traced, and then their equality
is known only when the step runs: traced clocks (which agree in any
ensemble advanced together) and, on request, traced parameters are packed
on member 0's values and checked at run time (:func:`require_agreement`),
so a member is never run under another's clock or parameters.

The list layouts of :mod:`jaxdem.neighbors.lists` make both directions
gathers: a member's pair entries are its valid slots in particle order, so
the packed list is the members' lists back to back, and the particle-wall
list, sorted by particle, likewise.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..neighbors.lists import NeighborList, group_of
from .state import Contacts, State
from .system import System

__all__ = ["why_not_packed", "require_agreement", "packed_system", "pack", "unpack"]

# Leaves of State that are one value for the whole system, not per particle.
_SHARED = ("time", "time_lo", "step_count")
# Fields of State that pack and unpack treat on their own (or that packing excludes).
_OWN = _SHARED + ("nbrs", "contacts", "diagnostics", "bodies", "body", "points", "gravity_plan")


def _per_particle(state: State) -> list[str]:
    """The per-particle fields of ``state`` (``(N, ...)`` leaves), set ones only."""
    return [
        f.name
        for f in dataclasses.fields(State)
        if f.name not in _OWN and getattr(state, f.name) is not None
    ]


def _compared(state: State, params) -> list:
    """The leaves that must agree across members: the parameters and the clocks."""
    leaves = jax.tree.leaves(params) + [getattr(state, f) for f in _SHARED]
    return [x for x in leaves if x is not None]


def why_not_packed(state: State, params, system: System, *, traced_params=False) -> str | None:
    """Why the ensemble ``(state, params)`` (leading axis M) cannot be packed, or ``None``.

    Concrete parameters and clocks are compared here; traced clocks are left
    to :func:`require_agreement` at run time, and so are traced parameters if
    ``traced_params`` (``layout="packed"`` asked for), else they are a reason.
    The particles' arrays may be traced (differentiated). ``params=None``:
    the members will run under one shared parameter set, nothing to compare.
    """
    cfg = system.neighbors
    if system.gravity is not None or state.points is not None:
        return "self-gravity and point masses act between members once packed"
    if system.spin_up or system.tidal:
        return "the spin-up and the tidal frame are defined on the whole system"
    if cfg.backend not in ("cell", "brute") or cfg.n_large:
        return f"the {cfg.backend!r} search with {cfg.n_large} large particles does not pack"
    if not traced_params and any(_traced(x) for x in jax.tree.leaves(params)):
        return (
            "the members' parameters are traced, so they cannot be compared before the run "
            "(pass shared=params, or layout='packed' to have them checked as the step runs)"
        )
    compared = _compared(state, params)
    concrete = [x for x in jax.tree.leaves(state) + compared if not _traced(x)]
    if len({d for x in concrete if hasattr(x, "devices") for d in x.devices()}) > 1:
        return "the ensemble is sharded over several devices"
    for x in compared:
        if not _traced(x) and not np.all(np.asarray(x) == np.asarray(x)[:1]):
            return "the members' parameters or clocks differ"
    return None


def _traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


DIFFER_MESSAGE = (
    "Ensemble.advance: the members' clocks or parameters differ, so they cannot be stepped "
    "packed on member 0's; pass layout='vmap' (or advance the members to a common time)."
)


def require_agreement(state: State, params) -> State:
    """``state``, raising at run time unless every member has member 0's clocks and ``params``.

    Only the traced leaves are checked (concrete ones were compared by
    :func:`why_not_packed`); ``equinox.error_if``, so under ``jit`` and
    derivatives too, whatever ``throw`` says: no result is right otherwise.
    """
    traced = [x for x in _compared(state, params) if _traced(x)]
    if not traced:
        return state
    agree = jnp.all(jnp.stack([jnp.all(x == x[:1]) for x in traced]))  # a NaN never agrees
    return eqx.error_if(state, ~agree, DIFFER_MESSAGE)


def packed_system(system: System, m: int) -> System:
    """The system of ``m`` members packed: lists ``m`` times longer, ``groups = m``."""
    cfg = system.neighbors
    table = cfg.table_size * (1 << max(m - 1, 0).bit_length())
    cfg = dataclasses.replace(
        cfg,
        groups=m,
        pair_capacity=m * cfg.pair_capacity,
        wall_capacity=m * cfg.wall_capacity,
        table_size=min(table, 1 << 24),
    )
    return dataclasses.replace(system, neighbors=cfg, ensemble_axis=None)


def _flat(x):
    return x.reshape((-1,) + x.shape[2:])


def _member_offsets(m: int, per_member: int):
    return (jnp.arange(m, dtype=jnp.int32) * per_member)[:, None]


def _back_to_back(rows, counts, size: int, fill):
    """``(size, ...)``: the first ``counts[i]`` entries of each row of ``rows`` ``(M, C, ...)``."""
    m, c = rows.shape[:2]
    ends = jnp.cumsum(counts)
    slot = jnp.arange(size)
    owner = jnp.searchsorted(ends, slot, side="right")
    safe = jnp.minimum(owner, m - 1)
    j = jnp.clip(slot - (ends - counts)[safe], 0, max(c - 1, 0))
    ok = (owner < m).reshape((size,) + (1,) * (rows.ndim - 2))
    return jnp.where(ok, rows[safe, j], fill).astype(rows.dtype)


def _split(flat, counts, c: int, fill):
    """``(M, c, ...)``: row ``i`` is ``flat[start_i : start_i + counts[i]]``, padded with ``fill``.

    ``start_i`` is the sum of the counts before row ``i``.
    """
    starts = jnp.cumsum(counts) - counts
    j = jnp.arange(c)
    src = jnp.clip(starts[:, None] + j[None, :], 0, max(flat.shape[0] - 1, 0))
    ok = (j[None, :] < counts[:, None]).reshape(counts.shape + (c,) + (1,) * (flat.ndim - 1))
    return jnp.where(ok, flat[src], fill).astype(flat.dtype)


def pack(state: State) -> State:
    """One state of ``M N`` particles from an ensemble state (leading axis ``M``)."""
    m, n = state.pos.shape[:2]
    nb = state.nbrs
    nbodies = n if state.bodies is None else state.bodies.com.shape[1]
    total = m * n
    off = _member_offsets(m, n)
    n_pair = jnp.sum(nb.lo < n, axis=1)
    n_wall = jnp.sum(nb.wall_p < n, axis=1)
    p_cap, q_cap = m * nb.lo.shape[1], m * nb.wall_p.shape[1]
    pairs = lambda a, fill: _back_to_back(a, n_pair, p_cap, fill)  # noqa: E731
    walls = lambda a, fill: _back_to_back(a, n_wall, q_cap, fill)  # noqa: E731
    # All members share the walls; if their lists were built at different wall
    # positions, no one reference is right for all: rebuild at the first step.
    same_walls = jnp.all(nb.ref_wall == nb.ref_wall[:1])
    lists = NeighborList(
        lo=pairs(jnp.where(nb.lo < n, nb.lo + off, total), total),
        hi=pairs(jnp.where(nb.hi < n, nb.hi + off, total), total),
        wall_p=walls(jnp.where(nb.wall_p < n, nb.wall_p + off, total), total),
        wall_w=walls(nb.wall_w, 0),
        ref_pos=jnp.where(same_walls, _flat(nb.ref_pos), jnp.inf),
        ref_wall=nb.ref_wall[0],
        overflow=jnp.any(nb.overflow),
        n_builds=jnp.zeros((), jnp.int32),
        max_count=jnp.max(nb.max_count),
        max_occupancy=jnp.max(nb.max_occupancy),
        n_pairs=jnp.sum(n_pair).astype(jnp.int32),
        n_wall_pairs=jnp.sum(n_wall).astype(jnp.int32),
    )
    contacts = Contacts(
        pairs=jax.tree.map(lambda h: pairs(h, 0), state.contacts.pairs),
        walls=jax.tree.map(lambda h: walls(h, 0), state.contacts.walls),
    )
    per_particle = {name: _flat(getattr(state, name)) for name in _per_particle(state)}
    shared = {f: None if getattr(state, f) is None else getattr(state, f)[0] for f in _SHARED}
    bodies = None if state.bodies is None else jax.tree.map(_flat, state.bodies)
    # One member packs into a plain system (groups = 1): its tallies are scalars.
    diagnostics = jax.tree.map(lambda d: d[0], state.diagnostics) if m == 1 else state.diagnostics
    return dataclasses.replace(
        state, **per_particle, **shared, bodies=bodies,
        body=_flat(state.body + _member_offsets(m, nbodies)),
        nbrs=lists, contacts=contacts, diagnostics=diagnostics,
    )  # fmt: skip


def unpack(packed: State, like: State) -> State:
    """The ensemble state (leading axis ``M``) of ``packed``; ``like`` is the state packed."""
    m, n = like.pos.shape[:2]
    nb, old = packed.nbrs, like.nbrs
    p_cap, q_cap = old.lo.shape[1], old.wall_p.shape[1]
    nbodies = n if like.bodies is None else like.bodies.com.shape[1]
    total = m * n
    off = _member_offsets(m, n)
    # Both lists are sorted by particle, so each member's entries are one run.
    pair_owner = group_of(jnp.minimum(nb.lo, total - 1), total, m)
    n_pair = jax.ops.segment_sum((nb.lo < total).astype(jnp.int32), pair_owner, m)
    wall_owner = group_of(jnp.minimum(nb.wall_p, total - 1), total, m)
    n_wall = jax.ops.segment_sum((nb.wall_p < total).astype(jnp.int32), wall_owner, m)
    kept_p, kept_w = jnp.minimum(n_pair, p_cap), jnp.minimum(n_wall, q_cap)
    lo, hi = (_split(a, kept_p, p_cap, total) for a in (nb.lo, nb.hi))
    wall_p = _split(nb.wall_p, kept_w, q_cap, total)
    lists = NeighborList(
        lo=jnp.where(lo < total, lo - off, n),
        hi=jnp.where(hi < total, hi - off, n),
        wall_p=jnp.where(wall_p < total, wall_p - off, n),
        wall_w=_split(nb.wall_w, kept_w, q_cap, 0),
        ref_pos=nb.ref_pos.reshape(m, n, 3),
        ref_wall=jnp.broadcast_to(nb.ref_wall, old.ref_wall.shape),
        overflow=nb.overflow | (n_pair > p_cap) | (n_wall > q_cap),
        n_builds=old.n_builds + nb.n_builds,
        max_count=jnp.broadcast_to(nb.max_count, (m,)),
        max_occupancy=jnp.broadcast_to(nb.max_occupancy, (m,)),
        n_pairs=n_pair.astype(jnp.int32),
        n_wall_pairs=n_wall.astype(jnp.int32),
    )
    contacts = Contacts(
        pairs=jax.tree.map(lambda h: _split(h, kept_p, p_cap, 0), packed.contacts.pairs),
        walls=jax.tree.map(lambda h: _split(h, kept_w, q_cap, 0), packed.contacts.walls),
    )

    def rows(x, like_x):
        return None if x is None else x.reshape(like_x.shape)

    per_particle = {
        name: rows(getattr(packed, name), getattr(like, name)) for name in _per_particle(like)
    }
    shared = {
        f: None if getattr(packed, f) is None else jnp.broadcast_to(getattr(packed, f), (m,))
        for f in _SHARED
    }
    bodies = None if like.bodies is None else jax.tree.map(rows, packed.bodies, like.bodies)
    shape_as = lambda d, x: d.reshape(x.shape)  # noqa: E731 (one member: scalars to (1,))
    diagnostics = jax.tree.map(shape_as, packed.diagnostics, like.diagnostics)
    return dataclasses.replace(
        like, **per_particle, **shared, bodies=bodies,
        body=packed.body.reshape(m, n) - _member_offsets(m, nbodies),
        nbrs=lists, contacts=contacts, diagnostics=diagnostics,
    )  # fmt: skip
