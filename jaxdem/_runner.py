"""The driver: many steps in compiled ``lax.scan`` chunks, with reallocation,
overlap checks, snapshots and a progress bar between chunks.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import OverlapError, OverlapWarning, SimulationError
from ._integrate import impulse_step
from ._simulation import Simulation, grow, resize_state

__all__ = ["run", "advance"]

OVERLAP_WARN = 0.03
OVERLAP_FATAL = 0.5


def _every(system) -> int:
    """Steps per scanned unit: ``Gravity.every`` (impulse time stepping), else 1."""
    return 1 if system.gravity is None else system.gravity.every


def _check_multiple(n_steps: int, system, what: str = "n_steps") -> None:
    k = _every(system)
    if n_steps % k:
        raise ValueError(
            f"{what} ({n_steps}) must be a multiple of Gravity(every={k}): the field kicks "
            f"every {k} steps."
        )


def _scan(state, params, system, n_steps: int):
    def body(s, _):
        return impulse_step(s, params, system), None

    return jax.lax.scan(body, state, None, length=n_steps // _every(system))[0]


@functools.partial(jax.jit, static_argnums=3)
def _advance(state, params, system, n_steps: int):
    return _scan(state, params, system, n_steps)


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
    key = (sim.system, n_steps, _params_key(sim.params))
    fn = _SPECIALIZED.get(key)
    if fn is None:
        params, system = sim.params, sim.system

        def chunk(state):
            return _scan(state, params, system, n_steps)

        fn = _SPECIALIZED[key] = jax.jit(chunk)
        while len(_SPECIALIZED) > _SPECIALIZED_MAX:
            _SPECIALIZED.popitem(last=False)
    else:
        _SPECIALIZED.move_to_end(key)
    return fn


def advance(sim: Simulation, n_steps: int) -> Simulation:
    """``n_steps`` steps in one compiled scan, *without* overflow handling.

    Pure and differentiable; the caller must check ``state.nbrs.overflow``.
    With ``Gravity(every=k)``, ``n_steps`` must be a multiple of ``k``.
    """
    _check_multiple(n_steps, sim.system)
    return dataclasses.replace(sim, state=_advance(sim.state, sim.params, sim.system, n_steps))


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
    n_steps = int(n_steps)
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}.")
    if save_every is not None and save_every <= 0:
        raise ValueError(f"save_every must be a positive number of steps, got {save_every}.")
    k = _every(sim.system)
    _check_multiple(n_steps, sim.system)
    chunk = int(chunk or save_every or min(max(n_steps, 1), k * max(1000 // k, 1)))
    if save_every is not None and save_every % chunk:
        raise ValueError(f"save_every ({save_every}) must be a multiple of chunk ({chunk}).")
    _check_multiple(chunk, sim.system, "chunk")
    bar = _progress(n_steps, progress)
    warned = False
    done = 0
    try:
        while done < n_steps:
            k = min(chunk, n_steps - done)
            start = _reset_overlap(sim).with_gravity_plan()
            while True:
                new = dataclasses.replace(start, state=_specialized(start, k)(start.state))
                if not bool(new.state.nbrs.overflow):
                    break
                cfg = grow(new.system.neighbors, new.state.nbrs)
                start = _with_config(start, cfg)
            sim = new
            done += k
            ratio = float(sim.state.diagnostics.max_overlap)
            if not np.isfinite(np.asarray(sim.state.pos)).all():
                raise SimulationError(
                    f"the state became non-finite by step {int(sim.state.step_count)}; "
                    "reduce dt or check the parameters (jaxdem.suggest_parameters)."
                )
            if ratio > OVERLAP_FATAL:
                raise OverlapError(
                    f"overlap reached {100 * ratio:.1f}% of the smaller radius by step "
                    f"{int(sim.state.step_count)} (limit 50%): the springs are far too soft "
                    "for these speeds. Increase k_n or reduce the speeds "
                    "(jaxdem.suggest_parameters proposes k_n and dt)."
                )
            if ratio > OVERLAP_WARN and not warned:
                warned = True
                warnings.warn(
                    f"overlaps up to {100 * ratio:.1f}% of the smaller radius (above 3%); "
                    "consider a stiffer k_n (jaxdem.suggest_parameters).",
                    OverlapWarning,
                    stacklevel=2,
                )
            if bar is not None:
                bar.update(k)
            at_save = save_every is not None and int(sim.state.step_count) % save_every == 0
            if at_save or done == n_steps:
                if writer is not None and (at_save or save_every is None):
                    writer.write(sim)
            if callback is not None and (at_save or save_every is None or done == n_steps):
                callback(sim)
    finally:
        if bar is not None:
            bar.close()
    return sim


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
