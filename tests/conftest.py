"""Shared fixtures and helpers for the jaxdem test suite.

- ``dtype``: runs a test once in float32 and once in float64, the float64
  twin in the slow job (``-m slow``; the default suite must stay under ten
  minutes on two cores with a cold compilation cache, and CI runs both,
  ``.ci/run``). It switches
  ``jax_enable_x64`` for the duration of the test (restored afterwards, even
  when the test fails), so every array the test builds, including
  :class:`jaxdem.Material` leaves, has the requested precision. Pass it on as
  ``Simulation.create(..., dtype=dtype)``.
- ``x64``: the same switch, float64 only (finite-difference gradient checks).
- :func:`tree_allclose`: ``allclose`` over two pytrees of the same structure.
- :func:`rollout`: one compiled ``lax.scan`` over :func:`jaxdem.step` that
  records chosen state fields at every step, for event detection in numpy.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

import jaxdem as jd
from jaxdem._cli import enable_compilation_cache

# JAX's persistent compilation cache: a rerun of the suite skips most compiles.
enable_compilation_cache()


def free_compiled_programs() -> None:
    """Drop every compiled program: jaxdem's cache of compiled chunks and JAX's caches.

    XLA:CPU maps each compiled kernel into memory on its own (code, constants,
    data: about 670 mappings for one chunk of the step), and Linux allows a
    process 65,530 mappings (``vm.max_map_count``). A test worker that keeps
    every program it compiled runs out after about a hundred chunks, and the
    next mmap inside XLA segfaults (seen in the slow job, inside compilation,
    cache writes and execution alike). Freeing them returns the mappings.
    """
    import gc

    from jaxdem.engine import runner as _runner

    _runner._SPECIALIZED.clear()
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_after_each_module():
    yield
    free_compiled_programs()


@pytest.fixture(autouse=True)
def _free_compiled_after_each_slow_test(request):
    """Slow tests compile large programs that later tests do not reuse."""
    yield
    if request.node.get_closest_marker("slow") is not None:
        free_compiled_programs()


def _set_x64(enabled: bool):
    previous = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", enabled)
    return previous


@pytest.fixture(params=["float32", pytest.param("float64", marks=pytest.mark.slow)])
def dtype(request):
    """The float dtype of the test; x64 is enabled exactly for float64."""
    previous = _set_x64(request.param == "float64")
    try:
        yield np.dtype(request.param)
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.fixture
def x64():
    """Enable float64 for one test (restored afterwards); yields ``np.float64``."""
    previous = _set_x64(True)
    try:
        yield np.dtype("float64")
    finally:
        jax.config.update("jax_enable_x64", previous)


def tree_allclose(a, b, *, rtol=1e-7, atol=0.0, equal_nan=False) -> bool:
    """True when two pytrees have the same structure and all leaves are close.

    Leaves are compared with ``numpy.allclose`` after conversion to arrays;
    shapes must match exactly (no broadcasting) and non-float leaves must be
    equal.
    """
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    if tree_a != tree_b:
        return False
    for x, y in zip(leaves_a, leaves_b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            return False
        if np.issubdtype(x.dtype, np.inexact) or np.issubdtype(y.dtype, np.inexact):
            if not np.allclose(x, y, rtol=rtol, atol=atol, equal_nan=equal_nan):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _rollout(state, params, system, n_steps: int, fields: tuple[str, ...]):
    def body(s, _):
        s = jd.step(s, params, system)
        return s, tuple(getattr(s, f) for f in fields)

    return jax.lax.scan(body, state, None, length=n_steps)


CHUNK = 1000  # steps per compiled scan in :func:`rollout`
FIELDS = ("pos", "vel", "spin", "acc", "ang_acc", "time")


def rollout(sim: jd.Simulation, n_steps: int, fields=FIELDS, chunk=CHUNK):
    """Run ``n_steps`` steps; return ``(sim, {field: array (n_steps, ...)})``.

    Row ``i`` of each record is the state *after* step ``i + 1``. The steps run
    as compiled scans of ``chunk`` steps (plus one for a remainder), and only
    parameters are traced: simulations that differ in values (material, dt,
    gravity, positions, step count) but not in structure share one
    compilation. No overflow handling: the caller checks
    ``sim.state.nbrs.overflow`` if the neighbour list can fill up.
    """
    fields = tuple(fields)
    n_steps = int(n_steps)
    chunk = min(int(chunk), n_steps)
    sizes = [chunk] * (n_steps // chunk) + ([n_steps % chunk] if n_steps % chunk else [])
    state, parts = sim.state, []
    for size in sizes:
        state, rec = _rollout(state, sim.params, sim.system, size, fields)
        parts.append([np.asarray(r) for r in rec])
    out = {f: np.concatenate([p[i] for p in parts]) for i, f in enumerate(fields)}
    return jd.Simulation(state=state, params=sim.params, system=sim.system), out


def zero_crossing(t, y):
    """Time of the first sign change of ``y`` from > 0 to <= 0 (linear interpolation).

    Raises ``AssertionError`` if ``y`` never crosses zero.
    """
    t = np.asarray(t, np.float64)
    y = np.asarray(y, np.float64)
    below = np.nonzero((y[:-1] > 0) & (y[1:] <= 0))[0]
    assert below.size, "no zero crossing in the recorded interval"
    i = below[0]
    return t[i] + (t[i + 1] - t[i]) * y[i] / (y[i] - y[i + 1])
