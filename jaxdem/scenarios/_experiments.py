"""The rubble-pile experiments over many realizations in one :class:`jaxdem.Ensemble`.

``experiment_ensemble("spin-up" | "tidal", piles)`` runs the scenario's
experiment (its ``prepare``, ``track``, ``finished`` and ``report``) on
several progenitors at once: every member advances in the same compiled,
vmapped chunks of the scenario's check interval, the largest remnant of each
member is analysed after every chunk, and the run ends when every member has
finished (or at the step limit). :func:`progenitors` makes realizations that
stack: equal time step and gravity kick interval, different random clouds.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._errors import InputError
from ._base import get_scenario
from ._driver import _entry

__all__ = ["progenitors", "experiment_ensemble", "mean_and_stderr"]


def progenitors(n: int, shape: str, realizations: int, *, dtype=None, progress=False):
    """``realizations`` settled piles of ``n`` member spheres of ``shape`` (seeds 0, 1,
    ...), all with the time step and kick interval of the first, at rest."""
    from .collapse import make_progenitor

    if realizations < 1:
        raise InputError(f"realizations must be >= 1, got {realizations}.")
    first, info = make_progenitor(n, shape, 0, dtype=dtype, progress=progress)
    common = {"dt": info["collapse"]["dt"], "every": info["collapse"]["every"]}
    piles = [first]
    for seed in range(1, realizations):
        piles.append(make_progenitor(n, shape, seed, dtype=dtype, progress=progress, **common)[0])
    return piles


def experiment_ensemble(name: str, piles, *, progress: bool = False, **options) -> dict:
    """Run experiment ``name`` on every pile of ``piles`` as one ensemble.

    ``options``: the scenario's settings (``rate``, ``threshold``, ``q``...).
    Returns ``reports`` (the scenario's report per member), ``tracks``,
    ``settings`` per member, ``wall_s`` of the ensemble run and
    ``us_per_particle_step`` (wall time over member steps and spheres).
    """
    from ..engine.ensemble import Ensemble
    from .spin_up import record_pile

    scenario = get_scenario(name)
    members, settings = [], []
    for pile in piles:
        st = scenario.settings(pile="<memory>", **options)
        scenario.validate(st)
        sim = scenario.prepare(pile, record_pile(pile, st), st)
        members.append(sim)
        settings.append(st)
    check = settings[0]["check_steps"]
    total = max(int(st["steps"]) for st in settings)
    total = check * math.ceil(total / check)
    ens = Ensemble.stack(members)
    tracks = [[_entry(scenario, m, st)] for m, st in zip(members, settings, strict=True)]
    done = [False] * len(members)
    t0 = time.perf_counter()
    step = 0
    while step < total and not all(done):
        ens = ens.run(check, chunk=check, progress=False)
        step += check
        for i, st in enumerate(settings):
            if not done[i]:
                tracks[i].append(_entry(scenario, ens.member(i), st))
                done[i] = scenario.finished(tracks[i], st)
        if progress:
            print(f"  step {step}/{total}: {sum(done)}/{len(done)} finished", flush=True)
    wall = time.perf_counter() - t0
    n = int(members[0].state.n)
    return {
        "reports": [scenario.report(t, st) for t, st in zip(tracks, settings, strict=True)],
        "tracks": tracks,
        "settings": settings,
        "wall_s": wall,
        "steps": step,
        "us_per_particle_step": 1e6 * wall / max(step, 1) / n / len(members),
    }


def mean_and_stderr(values) -> tuple[float, float]:
    """Mean and standard error of the mean (``nan`` error for one value)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    if x.size == 0:
        return math.nan, math.nan
    err = float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else math.nan
    return float(x.mean()), err
