"""Ensembles: M realizations of one structure, advanced in one compiled call.

An :class:`Ensemble` holds a :class:`State` and :class:`Params` whose leaves
all carry a leading ensemble axis of size M, and one shared :class:`System`
(so one compilation serves every member). The step is ``jax.vmap``-ed over
the members with a named axis, and the neighbour-list rebuild is decided for
the whole ensemble at once (``System.ensemble_axis``): one ``lax.cond`` on
"any member moved past half its skin", where plain ``vmap`` would turn the
cond into a select that rebuilds every member at every step. Members that
did not need the rebuild keep their lists, so every member follows exactly
the trajectory it would follow alone.

The ensemble axis can be sharded over devices (:meth:`Ensemble.shard`), on
one host or on several after ``jax.distributed.initialize()``.

Two layouts step the members (``advance(layout=...)``): ``"vmap"``, above,
and ``"packed"``: the members end to end on one long particle axis, stepped
as one system whose neighbour search never pairs two members
(:mod:`jaxdem.engine.packing`). On a CPU the packed step is the faster one
(benchmarks/README.md, "Ensembles"), so ``layout=None`` picks it there
whenever the members can be packed (same parameters and clock, no
self-gravity), and ``"vmap"`` otherwise and on other backends. Under
``jax.jit`` the clocks and parameters may be traced and can only be compared
when the step runs: traced clocks are packed on member 0's and checked then
(an error if they differ); traced parameters are packed only with
``layout="packed"`` (checked the same way) or ``shared=``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError, SimulationError
from . import packing
from .capacity import resize_state
from .compiler import jit
from .runner import (
    _check_multiple,
    _every,
    _evolve,
    _unit_segment,
    check_overlaps,
    checked,
    chunk_length,
    drive,
)
from .simulation import Simulation
from .state import State
from .system import Params, System, resolved

__all__ = ["Ensemble", "Sweep", "sweep", "set_param", "get_param", "AXIS"]

AXIS = "ensemble"
_CAPACITIES = ("capacity", "pair_capacity", "wall_capacity", "cell_capacity")


class Ensemble(eqx.Module):
    """M simulations of the same structure (particle count, walls, model).

    Build one with :meth:`stack` (different initial states) or
    :meth:`replicate` (one state, M parameter sets); advance it with
    :meth:`run` (compiled chunks with overflow handling) or :meth:`advance`
    (pure, differentiable). Take members out with :meth:`member`; analysis
    functions map over the axis with :meth:`map`.
    """

    state: State
    params: Params
    system: System

    # -- construction ---------------------------------------------------------
    @classmethod
    def stack(cls, sims: Sequence[Simulation]) -> Ensemble:
        """One ensemble from simulations that differ only in their numbers.

        Their neighbour lists are rebuilt at the largest capacity of any
        member (contact history kept), so the members share one ``System``.
        """
        sims = list(sims)
        if not sims:
            raise InputError("Ensemble.stack needs at least one simulation.")
        first = sims[0]
        if first.system.gravity is not None and first.system.gravity.method == "fast":
            raise InputError(
                "ensembles with Gravity(method='fast') are not supported (each member would "
                "need its own host-built tree plan); use method='direct'."
            )
        base = _without_capacities(first.system)
        for i, s in enumerate(sims[1:], 1):
            if _without_capacities(s.system) != base:
                raise InputError(
                    f"Ensemble.stack: member {i} has a different System than member 0 "
                    f"({_difference(first.system, s.system)}); members must share the contact "
                    "model, neighbour search settings, rotation solver and gravity settings."
                )
        cfg = dataclasses.replace(
            first.system.neighbors,
            **{f: max(getattr(s.system.neighbors, f) for s in sims) for f in _CAPACITIES},
        )
        sims = [s if s.system.neighbors == cfg else s.with_neighbor_config(cfg) for s in sims]
        _check_same_shapes([(s.state, s.params) for s in sims])
        state, params = jax.tree.map(
            lambda *xs: jnp.stack(xs), *[(s.state, s.params) for s in sims]
        )
        system = dataclasses.replace(sims[0].system, ensemble_axis=AXIS)
        return cls(state=state, params=params, system=system)

    @classmethod
    def replicate(cls, sim: Simulation, size: int | None = None, **values) -> Ensemble:
        """``size`` copies of ``sim``, with parameters set per member.

        ``values`` maps parameter names to arrays of length M (see
        :func:`set_param` for the names: ``mu_s``, ``e_n``, ``material.k_n``,
        ``walls.material.mu_s``, ``gravity``, ``dt``...). Example:
        ``Ensemble.replicate(sim, mu_s=np.linspace(0.1, 0.9, 16))``.
        """
        values = {k: v if isinstance(v, jax.Array) else np.asarray(v) for k, v in values.items()}
        for name, v in values.items():
            if jnp.ndim(v) < 1:
                raise InputError(f"Ensemble.replicate: {name} needs one value per member (1-d).")
        sizes = {int(jnp.shape(v)[0]) for v in values.values()}
        if size is not None:
            sizes.add(int(size))
        if len(sizes) != 1:
            raise InputError(
                f"Ensemble.replicate: give size= or per-member values of one common length "
                f"(got lengths {sorted(sizes)})."
            )
        m = sizes.pop()
        if m < 1:
            raise InputError("an ensemble needs at least one member.")
        for name in values:  # unknown names are refused before anything is built
            get_param(sim.params, name)
        ens = cls.stack([sim])
        state, params = jax.tree.map(
            lambda x: jnp.broadcast_to(x, (m,) + x.shape[1:]), (ens.state, ens.params)
        )
        dtype = sim.state.pos.dtype
        for name, v in values.items():
            params = set_param(params, name, jnp.asarray(v, dtype), batched=True)
        return dataclasses.replace(ens, state=state, params=params)

    # -- members and analysis -------------------------------------------------
    @property
    def size(self) -> int:
        return int(self.state.pos.shape[0])

    def member(self, i: int) -> Simulation:
        """Member ``i`` as a plain :class:`Simulation` (e.g. to write or plot it)."""
        state, params = jax.tree.map(lambda x: x[i], (self.state, self.params))
        system = dataclasses.replace(self.system, ensemble_axis=None)
        return Simulation(state=state, params=params, system=system)

    def members(self) -> list[Simulation]:
        return [self.member(i) for i in range(self.size)]

    def map(self, fn: Callable[[Simulation], object]):
        """``fn(member)`` for every member at once (``jax.vmap``), stacked along axis 0.

        ``fn`` receives a :class:`Simulation` with unbatched leaves, e.g.
        ``ens.map(lambda s: s.state.kinetic_energy())`` -> ``(M,)``.
        """
        system = dataclasses.replace(self.system, ensemble_axis=None)
        return jax.vmap(lambda st, p: fn(Simulation(state=st, params=p, system=system)))(
            self.state, self.params
        )

    # -- devices --------------------------------------------------------------
    def shard(self, devices=None) -> Ensemble:
        """The ensemble with its member axis split over ``devices`` (default: all).

        Uses a 1-d ``jax.sharding.Mesh`` with axis ``"ensemble"`` and a
        ``NamedSharding``; the compiled step then runs each device's members
        there and all-reduces only the rebuild decision. After
        ``jax.distributed.initialize()`` ``jax.devices()`` spans every host:
        build the same ensemble on each process and call ``shard()``.
        ``M`` must be a multiple of the number of devices.
        """
        devices = list(jax.devices() if devices is None else devices)
        if self.size % len(devices):
            raise InputError(
                f"cannot split {self.size} members evenly over {len(devices)} devices; use a "
                f"multiple of {len(devices)} members."
            )
        mesh = jax.sharding.Mesh(np.asarray(devices), (AXIS,))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS))

        def put(x):
            host = np.asarray(x)
            return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

        state, params = jax.tree.map(put, (self.state, self.params))
        return dataclasses.replace(self, state=state, params=params)

    # -- advancing ------------------------------------------------------------
    def layout(self, layout: str | None = None, *, shared: Params | None = None) -> str:
        """The layout :meth:`advance` uses for ``layout`` (``None``: the faster one here).

        ``None`` gives ``"packed"`` on a CPU when the members can be packed
        (:func:`jaxdem.engine.packing.why_not_packed`), else ``"vmap"``. Asking
        for ``"packed"`` when they cannot raises :class:`InputError` with the reason.
        ``shared``: the one parameter set of ``advance(shared=...)``, which
        the members need not have in common, so their own are not compared.

        Traced clocks (under ``jax.jit`` or a derivative) do not stop
        packing: the members are stepped on member 0's clock and
        :meth:`advance` raises when the step runs if theirs differ. Traced
        parameters make ``None`` give ``"vmap"`` (members of a sweep differ);
        ``"packed"`` packs them on member 0's, checked the same way.
        """
        if layout not in (None, "vmap", "packed"):
            raise InputError(f"layout must be None, 'vmap' or 'packed', not {layout!r}.")
        if layout == "vmap" or (
            layout is None and (self.size == 1 or jax.default_backend() != "cpu")
        ):
            return "vmap"
        params = self.params if shared is None else None
        asked = layout == "packed"
        reason = packing.why_not_packed(self.state, params, self.system, traced_params=asked)
        if reason is not None and asked:
            raise InputError(f"this ensemble cannot be packed: {reason}; use layout='vmap'.")
        return "vmap" if reason is not None else "packed"

    def advance(
        self,
        n_steps: int,
        *,
        checkpoint=False,
        throw: bool = True,
        layout: str | None = None,
        shared: Params | None = None,
    ) -> Ensemble:
        """``n_steps`` steps of every member in one compiled call, with fixed capacities.

        Pure and differentiable; ``checkpoint`` and ``throw`` as in
        :func:`jaxdem.advance` (an overflow or non-finite state of any member
        raises). ``layout``: ``"vmap"``, ``"packed"`` or ``None`` (see
        :meth:`layout`); every layout gives the same trajectories to round-off.

        ``shared``: one :class:`Params` (no ensemble axis) that every member
        runs under instead of its own, e.g. ``set_param(ens.member(0).params,
        "mu_s", x)`` for a traced ``x``. The members then differ only in their
        states, so they pack even under ``jax.jit`` or a derivative, where
        their own traced parameters could not be compared (common random
        numbers: one set of initial states evaluated at several parameters).
        The returned ensemble keeps its own parameters.
        """
        _check_multiple(n_steps, self.system)
        seg = _unit_segment(n_steps, _every(self.system), checkpoint)
        params = self.params
        if shared is not None:
            _check_shared(shared, params)
            m = self.size
            params = jax.tree.map(lambda x: jnp.broadcast_to(x, (m,) + jnp.shape(x)), shared)
        system = resolved(self.system, params if shared is None else shared)
        if self.layout(layout, shared=shared) == "packed":
            state = packing.require_agreement(self.state, None if shared is not None else params)
            first = shared if shared is not None else jax.tree.map(lambda x: x[0], params)
            state = _packed_evolve(state, first, system, n_steps, seg, throw)
        else:
            state = _ensemble_evolve(self.state, params, system, n_steps, seg, throw)
        return dataclasses.replace(self, state=state)

    def run(
        self,
        n_steps: int,
        *,
        chunk: int | None = None,
        progress: bool = True,
        callback: Callable[[Ensemble], None] | None = None,
        layout: str | None = None,
    ) -> Ensemble:
        """Advance every member ``n_steps`` steps in compiled chunks.

        Between chunks, as :func:`jaxdem.run` does for one simulation: an
        overflow of any member's lists grows the shared capacities and redoes
        the chunk for all; overlaps and non-finite states of any member warn
        or stop (the message names the member); ``callback(ensemble)`` runs
        after every chunk. ``layout`` as in :meth:`advance`.
        """
        n_steps, chunk = chunk_length(n_steps, self.system, chunk)
        warned = False

        def after_chunk(start, ens, n, done):
            nonlocal warned
            ens._check_finite()
            step = int(np.max(ens.state.step_count))
            warned = check_overlaps(ens.state.diagnostics.max_overlap, warned, where=f"step {step}")
            if callback is not None:
                callback(ens)
            return ens

        return drive(
            self, n_steps, chunk,
            advance_chunk=lambda e, n: e.advance(n, throw=False, layout=layout),
            lists=lambda e: jax.tree.map(lambda x: jnp.max(x, axis=0), e.state.nbrs),
            resize=lambda e, cfg: e._with_config(cfg), after_chunk=after_chunk,
            progress=progress,
        )  # fmt: skip

    def _check_finite(self) -> None:
        st = self.state
        finite = np.isfinite(np.asarray(st.pos)).reshape(self.size, -1).all(axis=1)
        if not finite.all():
            bad = np.flatnonzero(~finite).tolist()
            raise SimulationError(
                f"members {bad} became non-finite by step {int(np.max(st.step_count))}; reduce "
                "dt or check their parameters (jaxdem.suggest_parameters)."
            )

    def _with_config(self, cfg) -> Ensemble:
        state = jax.vmap(lambda s: resize_state(s, cfg))(self.state)
        return dataclasses.replace(
            self, state=state, system=dataclasses.replace(self.system, neighbors=cfg)
        )

    def __repr__(self) -> str:
        walls = self.params.walls.point.shape[1]
        return f"Ensemble(M={self.size}, N={self.state.n}, walls={walls})"


@jit(static_argnums=(3, 4, 5))
def _ensemble_evolve(state, params, system, n_steps, segment, throw=True):
    every = _every(system) if segment else None

    def one(s, p):
        s = _evolve(s, p, system, n_steps, every=every, segment=segment)[0]
        return checked(s) if throw else s

    return jax.vmap(one, axis_name=system.ensemble_axis)(state, params)


@jit(static_argnums=(2, 3, 4, 5))
def _packed_evolve(state, params, system, n_steps, segment, throw=True):
    every = _every(system) if segment else None
    packed = packing.pack(state)
    one = packing.packed_system(system, state.pos.shape[0])
    packed = _evolve(packed, params, one, n_steps, every=every, segment=segment)[0]
    state = packing.unpack(packed, state)
    return jax.vmap(checked)(state) if throw else state


# -- parameter paths ----------------------------------------------------------
_MATERIAL_FIELDS = ("k_n", "e_n", "k_t", "e_t", "mu_s", "mu_r", "mu_t", "beta")


def _targets(name: str) -> list[tuple[str, ...]]:
    """Attribute paths into :class:`Params` that a parameter name refers to."""
    if name in _MATERIAL_FIELDS:  # one material everywhere: particles and walls
        return [("material", name), ("walls", "material", name)]
    path = tuple(name.split("."))
    return [path]


def _get(obj, path):
    for attr in path:
        if not hasattr(obj, attr):
            raise InputError(
                f"unknown parameter {'.'.join(path)!r}: use a Material field "
                f"({', '.join(_MATERIAL_FIELDS)}), or a path into Params such as "
                "'material.mu_s', 'walls.material.e_n', 'walls.amplitude', 'gravity' or 'dt'."
            )
        obj = getattr(obj, attr)
    return obj


def get_param(params: Params, name: str):
    """The value of parameter ``name`` (the particles' one for a bare Material field)."""
    return _get(params, _targets(name)[0])


def set_param(params: Params, name: str, value, *, batched: bool = False) -> Params:
    """``params`` with parameter ``name`` set to ``value`` (pure; differentiable).

    A bare :class:`Material` field (``"mu_s"``, ``"e_n"``...) sets the particles'
    material and every wall's; a dotted path (``"material.mu_s"``,
    ``"walls.material.mu_s"``, ``"walls.amplitude"``, ``"gravity"``, ``"dt"``)
    sets that one leaf. ``value`` is broadcast to the leaf's shape; with
    ``batched`` its first axis is the ensemble axis.
    """
    for path in _targets(name):
        old = _get(params, path)
        v = jnp.asarray(value, old.dtype)
        if batched:
            v = v.reshape(v.shape[:1] + (1,) * (old.ndim - 1)) if v.ndim == 1 else v
        v = jnp.broadcast_to(v, old.shape)
        params = eqx.tree_at(lambda p, path=path: _get(p, path), params, v)
    return params


# -- helpers ------------------------------------------------------------------
def _without_capacities(system: System) -> System:
    cfg = dataclasses.replace(system.neighbors, **{f: 0 for f in _CAPACITIES})
    return dataclasses.replace(system, neighbors=cfg, ensemble_axis=None)


def _difference(a: System, b: System) -> str:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "neighbors":
            x, y = _without_capacities(a).neighbors, _without_capacities(b).neighbors
        if x != y:
            return f"{f.name}: {x} vs {y}"
    return "capacities"


def _check_shared(shared, batched) -> None:
    """``shared`` must be one member's parameters: ``batched`` without its ensemble axis."""
    ok = jax.tree.structure(shared) == jax.tree.structure(batched) and all(
        tuple(jnp.shape(a)) == tuple(jnp.shape(b))[1:]
        for a, b in zip(jax.tree.leaves(shared), jax.tree.leaves(batched), strict=True)
    )
    if not ok:
        raise InputError(
            "Ensemble.advance: shared= must be one member's Params (no ensemble axis), e.g. "
            "set_param(ens.member(0).params, 'mu_s', value)."
        )


def _check_same_shapes(trees) -> None:
    ref = jax.tree_util.tree_flatten_with_path(trees[0])
    ref_def = jax.tree.structure(trees[0])
    for i, t in enumerate(trees[1:], 1):
        if jax.tree.structure(t) != ref_def:
            raise InputError(
                f"Ensemble.stack: member {i} is structured differently from member 0 (free "
                "spheres vs aggregates, point masses, or walls differ)."
            )
        for (path, a), b in zip(ref[0], jax.tree.leaves(t), strict=True):
            if np.shape(a) != np.shape(b):
                raise InputError(
                    f"Ensemble.stack: {jax.tree_util.keystr(path)} has shape {np.shape(b)} in "
                    f"member {i} but {np.shape(a)} in member 0; members need the same number "
                    "of particles, bodies and walls."
                )


# -- sweeps -------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Sweep:
    """Outcomes of one simulation per value of a parameter (:func:`sweep`).

    Attributes:
        name: the parameter swept.
        values: ``(M,)`` its values.
        outcomes: the observable per member, stacked along axis 0.
        ensemble: the final :class:`Ensemble`.
    """

    name: str
    values: np.ndarray
    outcomes: object
    ensemble: Ensemble

    def plot(self, ax=None, label: str | None = None, **style):
        """The outcome against the parameter (scalar outcomes), on ``ax`` or a new figure."""
        import matplotlib.pyplot as plt

        y = np.asarray(self.outcomes)
        if y.ndim != 1:
            raise InputError(f"Sweep.plot draws scalar outcomes; these have shape {y.shape[1:]}.")
        if ax is None:
            _, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot(self.values, y, **({"marker": "o"} | style))
        ax.set_xlabel(self.name)
        if label:
            ax.set_ylabel(label)
        return ax


def sweep(
    sim: Simulation,
    name: str,
    values,
    n_steps: int,
    observable: Callable[[Simulation], object],
    *,
    chunk: int | None = None,
    shard: bool = False,
    progress: bool = False,
) -> Sweep:
    """Run ``sim`` once per value of parameter ``name``, all in one ensemble.

    ``observable(member)`` (e.g. ``lambda s: s.state.pos[:, 2].max()``) is
    evaluated on every final member at once (``Ensemble.map``). ``shard``
    splits the members over all devices. Example::

        res = jd.sweep(sim, "mu_s", np.linspace(0.1, 0.9, 8), 20_000, heap_height)
        res.plot()
    """
    values = np.asarray(values, dtype=np.float64)
    ens = Ensemble.replicate(sim, **{name: values})
    if shard:
        ens = ens.shard()
    ens = ens.run(n_steps, chunk=chunk, progress=progress)
    return Sweep(name=name, values=values, outcomes=ens.map(observable), ensemble=ens)
