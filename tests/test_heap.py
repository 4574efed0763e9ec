"""Freed host memory handed back between large computations (``jaxdem/engine/heap.py``)."""

import platform

import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine import heap


class _Sized:
    """A leaf that reports ``nbytes`` without holding the memory."""

    def __init__(self, nbytes):
        self.nbytes = nbytes


def test_trims_only_when_the_arrays_are_large(monkeypatch):
    calls = []
    monkeypatch.setattr(heap, "_malloc_trim", lambda: calls.append)
    heap.release_freed({"a": np.zeros(10), "b": _Sized(heap.LARGE // 2 - 100)})
    assert calls == []
    heap.release_freed({"a": np.zeros(10), "b": _Sized(heap.LARGE - 280), "c": [_Sized(200)]})
    heap.release_freed(_Sized(heap.LARGE))
    assert calls == [0, 0]


def test_large_blocks_are_mapped_from_the_first_large_system_on(monkeypatch):
    """The mmap threshold is fixed once, when the arrays are first large, never before."""

    class _Libc:
        calls = []

        def mallopt(self, param, value):
            self.calls.append((param, value))
            return 1

    monkeypatch.setattr(heap, "_libc", lambda: _Libc())
    monkeypatch.setattr(heap, "_malloc_trim", lambda: None)
    heap._map_large_blocks.cache_clear()
    try:
        heap.release_freed(_Sized(heap.LARGE // 2))
        assert _Libc.calls == []
        heap.release_freed(_Sized(heap.LARGE))
        heap.release_freed(_Sized(2 * heap.LARGE))
        assert _Libc.calls == [(-3, heap.MMAP_BLOCK)]  # M_MMAP_THRESHOLD, once
    finally:
        heap._map_large_blocks.cache_clear()


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_glibc_takes_the_mmap_threshold():
    heap._map_large_blocks.cache_clear()
    assert heap._map_large_blocks() is True
    kept = jnp.arange(1000.0) * 2.0
    big = np.ones(2**21)  # 16 MB, mapped for itself
    assert float(big.sum()) == 2**21 and float(kept[-1]) == 1998.0


def test_without_the_c_librarys_trim_it_does_nothing(monkeypatch):
    monkeypatch.setattr(heap, "_malloc_trim", lambda: None)
    heap.release_freed(_Sized(10 * heap.LARGE))  # no error, nothing to call


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_glibc_trim_is_found_and_leaves_live_arrays_alone():
    assert heap._malloc_trim() is not None
    kept = jnp.arange(1000.0) * 2.0
    freed = [np.ones(2**20) for _ in range(8)]  # 64 MB to free
    del freed
    heap.release_freed(_Sized(heap.LARGE))
    np.testing.assert_array_equal(np.asarray(kept), np.arange(1000.0) * 2.0)


def test_run_asks_for_a_trim_before_every_chunk(monkeypatch):
    """The driver hands each chunk's start to ``release_freed`` (which decides by size)."""
    from jaxdem.engine import runner

    seen = []
    monkeypatch.setattr(runner, "release_freed", lambda x: seen.append(int(x.state.step_count)))
    sim = jd.Simulation.create(
        np.array([[0.0, 0.0, 0.0], [0.003, 0.0, 0.0]]), 0.001, density=2500.0,
        material=jd.Material(k_n=1e3, e_n=0.5), dt=1e-5,
    )  # fmt: skip
    sim.run(30, chunk=10, progress=False)
    assert seen == [0, 10, 20]
