"""Freed host memory handed back to the operating system between large computations.

XLA:CPU and NumPy allocate through the C library's ``malloc``. glibc keeps
freed blocks in its arenas for reuse, and its threshold for serving a block
by ``mmap`` (returned to the system when freed) rises to the size of the
largest block freed, up to 32 MB; so the 4-40 MB buffers of a state of 10^6
spheres soon come from the arenas, and what a creation or a chunk frees
stays resident. Measured at 10^6 spheres in a periodic box
(``benchmarks/scaling.py``'s set-up): 900 MB resident after creation,
700 MB after ``malloc_trim(0)``; 1620 MB after the first 200-step chunk and
700 MB after the trim that follows, so that the next chunk peaked at 1480 MB
instead of 2020 MB. A trim of a 2 GB heap takes about 60 ms, so it is done
only when the arrays in play are large (:data:`LARGE`), where a chunk of
steps takes seconds to minutes.

The first time they are (or are about to be, :func:`expect`), the threshold
is also fixed at :data:`MMAP_BLOCK`
(``mallopt(M_MMAP_THRESHOLD)``, which stops it rising): from then on every
block of 1 MB or more is mapped for itself and handed back when freed, so
what the process holds follows what is alive. At 10^6 spheres three chunks
of a run then peaked at 939, 962 and 942 MB, against 929, 1020 and 1020 MB
with the trim alone (918 MB each with the threshold set at the process's
start; ``benchmarks/README.md``, "History for the terms in use"); the price
is that such blocks are faulted in afresh when allocated.
Elsewhere (another C library, another system) both do nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

import jax

__all__ = ["release_freed", "expect", "LARGE", "MMAP_BLOCK"]

LARGE = 64 * 2**20
"""Bytes of arrays from which a trim is worth its cost (about 2.3e5 spheres)."""

MMAP_BLOCK = 2**20
"""Blocks of this many bytes or more are mapped for themselves once a system is large."""

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


@functools.cache
def _libc():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


@functools.cache
def _malloc_trim():
    return getattr(_libc(), "malloc_trim", None)  # not glibc: nothing to trim


@functools.cache
def _map_large_blocks() -> bool:
    """Fix glibc's mmap threshold at :data:`MMAP_BLOCK`, once; False where there is none."""
    mallopt = getattr(_libc(), "mallopt", None)
    return bool(mallopt is not None and mallopt(_M_MMAP_THRESHOLD, MMAP_BLOCK))


def expect(nbytes: int) -> None:
    """Arrays of ``nbytes`` are about to be made: map large blocks from now on if that is large.

    Called where a large system is created, before its first array, so that its
    creation's blocks do not settle in the heap's arenas either.
    """
    if nbytes >= LARGE:
        _map_large_blocks()


def release_freed(tree) -> None:
    """Return freed heap pages to the system if ``tree``'s arrays take ``LARGE`` bytes or more.

    ``tree`` is what is about to be computed on (a :class:`Simulation`, an
    :class:`Ensemble`, a state): its size says whether the blocks freed
    before it are worth handing back. Results are never affected.
    """
    size = sum(getattr(leaf, "nbytes", 0) for leaf in jax.tree.leaves(tree))
    expect(size)
    trim = _malloc_trim() if size >= LARGE else None
    if trim is not None:
        trim(0)
