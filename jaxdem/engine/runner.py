"""The driver: many steps in compiled ``lax.scan`` chunks, with reallocation,
overlap checks, snapshots and a progress bar between chunks.
"""

from __future__ import annotations

import collections
import dataclasses
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError, NonFiniteError, OverlapError, OverlapWarning
from .capacity import grow, resize_state
from .compiler import jit
from .faults import describe_nonfinite, first_nonfinite_step
from .heap import release_freed
from .integrate import carried, impulse_step
from .system import resolved

if TYPE_CHECKING:
    from .simulation import Simulation

__all__ = ["run", "advance", "trajectory", "drive", "chunk_length", "check_overlaps"]

OVERLAP_WARN = 0.03
OVERLAP_FATAL = 0.5


def _every(system) -> int:
    """Steps per scanned unit: ``Gravity.every`` (impulse time stepping), else 1."""
    return 1 if system.gravity is None else system.gravity.every


def _check_multiple(n_steps: int, system, what: str = "n_steps") -> None:
    k = _every(system)
    if n_steps % k:
        raise InputError(
            f"{what} ({n_steps}) must be a multiple of Gravity(every={k}): the field kicks "
            f"every {k} steps."
        )


def _scan(state, params, system, n_steps: int):
    return _evolve(state, params, system, n_steps)[0]


def _evolve(state, params, system, n_steps: int, *, every=None, observe=None, segment=0):
    """``n_steps`` steps; ``observe(state)`` after every ``every`` steps; checkpointed.

    The steps are scanned in records of ``every`` steps (the observation is
    taken at the end of each). With ``segment > 0`` records are grouped into
    segments of ``segment`` records under ``jax.checkpoint``: reverse mode then
    keeps only the state at segment starts and recomputes one segment at a
    time, so memory is O(records / segment + segment x every) states instead
    of O(steps).
    """
    k = _every(system)
    every = n_steps if every is None else every
    units = every // k
    state = carried(state, system)  # the scan carries one structure

    def unit(s, _):
        return impulse_step(s, params, system), None

    def record(s, _):
        s = jax.lax.scan(unit, s, None, length=units)[0] if units > 1 else unit(s, None)[0]
        return s, (None if observe is None else observe(s))

    n_records = n_steps // every if every else 0
    if not segment or segment >= n_records:
        return jax.lax.scan(record, state, None, length=n_records)

    @jax.checkpoint
    def seg(s, _):
        return jax.lax.scan(record, s, None, length=segment)

    n_seg, rest = divmod(n_records, segment)
    state, obs = jax.lax.scan(seg, state, None, length=n_seg)
    obs = jax.tree.map(lambda a: a.reshape((n_seg * segment,) + a.shape[2:]), obs)
    if rest:
        state, tail = jax.lax.scan(record, state, None, length=rest)
        obs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), obs, tail)
    return state, obs


def _segment(n_records: int, checkpoint) -> int:
    """Records per checkpointed segment: ``sqrt(records)`` for ``True``, 0 for off."""
    if checkpoint is False or checkpoint is None:
        return 0
    if checkpoint is True:
        return max(1, int(round(n_records**0.5)))
    if int(checkpoint) < 1:
        raise InputError(f"checkpoint must be True/False or a positive count, got {checkpoint}.")
    return int(checkpoint)


def _unit_segment(n_steps: int, k: int, checkpoint) -> int:
    """Units of ``k`` steps per segment for ``advance``'s ``checkpoint`` (bool or steps)."""
    per_segment = checkpoint if isinstance(checkpoint, bool) else -(-int(checkpoint) // k)
    return _segment(n_steps // k, per_segment)


OVERFLOW_MESSAGE = (
    "a neighbour list overflowed during the run, so contacts were dropped and the result "
    "is wrong. Size the lists first (Simulation.run grows them by itself; or "
    "sim.rebuild_neighbors(headroom=2)), or pass throw=False and check "
    "state.nbrs.overflow yourself."
)
NONFINITE_MESSAGE = (
    "the state became NaN or infinite during the run. Simulation.run names the step, "
    "particles and force; the usual causes are a dt above the stability limit or a "
    "parameter set to NaN. Pass throw=False to get the state anyway."
)


def checked(state):
    """``state``, raising at run time if its lists overflowed or it is not finite.

    ``equinox.error_if`` under ``jit``, ``vmap`` and ``grad`` (any member of a
    batch). It costs one reduction over the final positions and velocities and a
    host check after the compiled call; derivatives are unchanged.
    """
    state = eqx.error_if(state, state.nbrs.overflow, OVERFLOW_MESSAGE)
    finite = jnp.all(jnp.isfinite(state.pos)) & jnp.all(jnp.isfinite(state.vel))
    return eqx.error_if(state, ~finite, NONFINITE_MESSAGE)


@jit(static_argnames=("n_steps", "every", "observe", "segment", "throw"))
def _evolve_jit(state, params, system, n_steps, every=None, observe=None, segment=0, throw=True):
    state, obs = _evolve(
        state, params, system, n_steps, every=every, observe=observe, segment=segment
    )
    return (checked(state) if throw else state), obs


_SPECIALIZED: collections.OrderedDict = collections.OrderedDict()
_SPECIALIZED_MAX = 32


def _params_key(params):
    leaves, treedef = jax.tree.flatten(params)
    arrays = [np.asarray(leaf) for leaf in leaves]
    return treedef, tuple((a.dtype.str, a.shape, a.tobytes()) for a in arrays)


def _specialized(sim: Simulation, n_steps: int):
    """A compiled chunk with the run's parameters baked in as constants.

    XLA folds the constant material, wall and gravity numbers into the step;
    measured on the settled 6400-sphere box this makes the step ~2.5x faster
    than with traced parameters. Compiled chunks are cached by the parameters'
    values (an LRU of 32), so repeated ``run`` calls with the same parameters
    compile once and new values compile anew, never reusing a stale result.
    :func:`advance` keeps the parameters traced, for ``grad``, ``vmap`` and
    sweeps.
    """
    sim = dataclasses.replace(sim, system=resolved(sim.system, sim.params))
    key = (sim.system, n_steps, _params_key(sim.params))
    fn = _SPECIALIZED.get(key)
    if fn is None:
        params, system = sim.params, sim.system

        def chunk(state):
            return _scan(state, params, system, n_steps)

        fn = _SPECIALIZED[key] = jit(chunk)
        while len(_SPECIALIZED) > _SPECIALIZED_MAX:
            _SPECIALIZED.popitem(last=False)
    else:
        _SPECIALIZED.move_to_end(key)
    return fn


def advance(sim: Simulation, n_steps: int, *, checkpoint=False, throw: bool = True) -> Simulation:
    """``n_steps`` steps in one compiled scan, with fixed neighbour capacities.

    Pure and differentiable (``jax.grad``, ``jax.vmap``). With
    ``Gravity(every=k)``, ``n_steps`` must be a multiple of ``k``.

    ``checkpoint`` bounds the memory of reverse-mode gradients: ``True``
    splits the run into about ``sqrt(n)`` segments of ``sqrt(n)`` steps under
    ``jax.checkpoint`` (memory grows as ``sqrt(n_steps)``, one extra forward
    pass of time); an integer gives the steps per segment. It does not change
    the result.

    ``throw`` (default ``True``, as diffrax's ``diffeqsolve``): raise a
    runtime error (``equinox.error_if``) if a neighbour list overflowed, which
    would have dropped contacts, or if the state is no longer finite. The check
    costs one reduction over the final state; ``throw=False`` skips it, and the
    caller reads ``state.nbrs.overflow``. Unlike :func:`run`, ``advance`` does
    not grow the lists: size them first (``sim.rebuild_neighbors(headroom=...)``).
    """
    _check_multiple(n_steps, sim.system)
    k = _every(sim.system)
    seg = _unit_segment(n_steps, k, checkpoint)
    every = k if seg else None
    system = resolved(sim.system, sim.params)
    state = _evolve_jit(
        sim.state, sim.params, system, n_steps, every=every, segment=seg, throw=throw
    )[0]
    return dataclasses.replace(sim, state=state)


def trajectory(
    sim: Simulation, n_steps: int, observe, *, every: int = 1, checkpoint=False, throw=True
):
    """``n_steps`` steps, returning ``(sim, observations)``; pure and differentiable.

    ``observe(state)`` (any pytree of arrays) is taken after every ``every``
    steps and stacked along a new leading axis (``n_steps // every``
    entries). Pass a named function, not a new lambda each call: it is part
    of the compiled program's key. ``checkpoint`` and ``throw`` as in
    :func:`advance` (``throw`` checks the final state).
    """
    if every < 1 or n_steps % every:
        raise InputError(f"n_steps ({n_steps}) must be a positive multiple of every ({every}).")
    _check_multiple(every, sim.system, "every")
    seg = _segment(n_steps // every, checkpoint)
    system = resolved(sim.system, sim.params)
    state, obs = _evolve_jit(
        sim.state, sim.params, system, n_steps, every=every, observe=observe, segment=seg,
        throw=throw,
    )  # fmt: skip
    return dataclasses.replace(sim, state=state), obs


def chunk_length(n_steps: int, system, chunk: int | None, save_every: int | None = None):
    """``n_steps`` and the chunk length of a run, checked (both ints)."""
    n_steps = int(n_steps)
    if n_steps < 0:
        raise InputError(f"n_steps must be >= 0, got {n_steps}.")
    if save_every is not None and save_every <= 0:
        raise InputError(f"save_every must be a positive number of steps, got {save_every}.")
    k = _every(system)
    _check_multiple(n_steps, system)
    chunk = int(chunk or save_every or min(max(n_steps, 1), k * max(1000 // k, 1)))
    if save_every is not None and save_every % chunk:
        raise InputError(f"save_every ({save_every}) must be a multiple of chunk ({chunk}).")
    _check_multiple(chunk, system, "chunk")
    return n_steps, chunk


def drive(
    x,
    n_steps: int,
    chunk: int,
    *,
    advance_chunk,
    lists,
    resize,
    after_chunk,
    prepare=None,
    progress=True,
):
    """The chunk loop of :func:`run` and :meth:`jaxdem.Ensemble.run`.

    ``x`` is a :class:`Simulation` or an :class:`Ensemble`. Per chunk of at most
    ``chunk`` steps: ``advance_chunk(start, n)`` runs it from ``start`` (``x``
    with its overlap diagnostic reset, then ``prepare``-d); while ``lists(new)`` (the neighbour
    state, reduced over members) reports an overflow, the capacities grow
    (``resize(start, cfg)``) and the chunk is redone from ``start``, so no contact is ever dropped;
    then ``x = after_chunk(start, new, n, done)`` checks and records it (it
    raises to stop). A progress bar follows the steps.
    """
    bar = _progress(n_steps, progress)
    done = 0
    try:
        while done < n_steps:
            n = min(chunk, n_steps - done)
            start = _reset_overlap(x) if prepare is None else prepare(_reset_overlap(x))
            release_freed(start)  # the last chunk's input and temporaries (``heap.py``)
            new = advance_chunk(start, n)
            while bool((nbrs := lists(new)).overflow):
                start = resize(start, grow(start.system.neighbors, nbrs))
                new = advance_chunk(start, n)
            done += n
            x = after_chunk(start, new, n, done)
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    return x


def check_overlaps(ratio, warned: bool, *, where: str) -> bool:
    """Stop (:class:`OverlapError`) above 50% of the smaller radius, warn once
    (:class:`OverlapWarning`) above 3%; ``ratio`` per member (or one value),
    ``where`` names the run in the message. Returns whether it has warned."""
    ratio = np.atleast_1d(np.asarray(ratio))
    worst = int(np.argmax(ratio))
    who = f"member {worst}: " if ratio.size > 1 else ""
    if ratio[worst] > OVERLAP_FATAL:
        raise OverlapError(
            f"{who}overlap reached {100 * ratio[worst]:.1f}% of the smaller radius by {where} "
            "(limit 50%): the springs are far too soft for these speeds. Increase k_n or "
            "reduce the speeds (jaxdem.suggest_parameters proposes k_n and dt)."
        )
    if ratio[worst] > OVERLAP_WARN and not warned:
        warnings.warn(
            f"{who}overlaps up to {100 * ratio[worst]:.1f}% of the smaller radius (above 3%); "
            "consider a stiffer k_n (jaxdem.suggest_parameters).",
            OverlapWarning,
            stacklevel=5,  # check_overlaps, after_chunk, drive, run: the caller of run
        )
        return True
    return warned


def run(
    sim: Simulation,
    n_steps: int,
    *,
    chunk: int | None = None,
    save_every: int | None = None,
    writer=None,
    progress: bool = True,
    callback: Callable[[Simulation], None] | None = None,
) -> Simulation:
    """Advance ``sim`` by ``n_steps`` steps.

    Steps run in compiled chunks of ``chunk`` steps (default: ``save_every``,
    or up to 1000). Between chunks the driver

    - checks the neighbour list: on overflow it grows the capacities and
      redoes the chunk from its start, so no contact is ever dropped;
    - checks overlaps: warns (:class:`OverlapWarning`) above 3% of the
      smaller radius, stops with :class:`OverlapError` above 50%;
    - stops with :class:`SimulationError` if the state is no longer finite;
    - every ``save_every`` steps hands the simulation to ``writer`` (an
      :class:`jaxdem.Output`) and calls ``callback(sim)``; without
      ``save_every``, calls ``callback(sim)`` after every chunk (and
      ``writer`` at the end);
    - updates a progress bar.
    """
    n_steps, chunk = chunk_length(n_steps, sim.system, chunk, save_every)
    warned = False

    def advance_chunk(start, n):
        return dataclasses.replace(start, state=_specialized(start, n)(start.state))

    def after_chunk(start, sim, n, done):
        nonlocal warned
        if not _finite(sim.state):
            raise _nonfinite_error(start, n, writer)
        step = int(sim.state.step_count)
        warned = check_overlaps(sim.state.diagnostics.max_overlap, warned, where=f"step {step}")
        at_save = save_every is not None and step % save_every == 0
        if writer is not None and (at_save or (save_every is None and done == n_steps)):
            writer.write(sim)
            # A resume starts here without the tree's plan: rebuild it now too.
            sim = sim.with_gravity_plan(rebuild=True)
        if callback is not None and (at_save or save_every is None or done == n_steps):
            callback(sim)
        return sim

    return drive(
        sim, n_steps, chunk, advance_chunk=advance_chunk, lists=lambda s: s.state.nbrs,
        resize=_with_config, after_chunk=after_chunk, prepare=lambda s: s.with_gravity_plan(),
        progress=progress,
    )  # fmt: skip


def _finite(state) -> bool:
    return all(bool(np.isfinite(np.asarray(a)).all()) for a in (state.pos, state.vel, state.spin))


def _nonfinite_error(start: Simulation, n_steps: int, writer) -> NonFiniteError:
    """The error for a chunk that ended non-finite, naming its first bad step.

    The chunk is replayed from ``start`` one step at a time to find it; the error
    carries the last finite simulation as ``error.simulation``.
    """
    good, bad = first_nonfinite_step(start, n_steps // _every(start.system))
    if bad is None:  # did not reproduce step by step (XLA fused the chunk differently)
        detail = f"the state became non-finite between steps {int(start.state.step_count)} " \
                 f"and {int(start.state.step_count) + n_steps}"  # fmt: skip
    else:
        detail = describe_nonfinite(good, bad)
    latest = writer.latest() if writer is not None and hasattr(writer, "latest") else None
    kept = f" The last snapshot written, {latest}, is from before it." if latest else ""
    err = NonFiniteError(
        f"{detail}. Reduce dt or check the parameters (jaxdem.check_parameters, "
        f"jaxdem.suggest_parameters).{kept} The last finite state is error.simulation."
    )
    err.simulation = good
    return err


def _reset_overlap(sim: Simulation) -> Simulation:
    st = sim.state
    diag = dataclasses.replace(
        st.diagnostics, max_overlap=jnp.zeros_like(st.diagnostics.max_overlap)
    )
    return dataclasses.replace(sim, state=dataclasses.replace(st, diagnostics=diag))


def _with_config(sim: Simulation, cfg) -> Simulation:
    system = dataclasses.replace(sim.system, neighbors=cfg)
    return dataclasses.replace(sim, state=resize_state(sim.state, cfg), system=system)


def _progress(total: int, enabled: bool):
    if not enabled or total == 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="step", smoothing=0.1, mininterval=0.5)
