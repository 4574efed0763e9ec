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
steps takes seconds to minutes. Elsewhere (another C library, another
system) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

import jax

__all__ = ["release_freed", "LARGE"]

LARGE = 64 * 2**20
"""Bytes of arrays from which a trim is worth its cost (about 2.3e5 spheres)."""


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc: nothing to trim
        return None


def release_freed(tree) -> None:
    """Return freed heap pages to the system if ``tree``'s arrays take ``LARGE`` bytes or more.

    ``tree`` is what is about to be computed on (a :class:`Simulation`, an
    :class:`Ensemble`, a state): its size says whether the blocks freed
    before it are worth handing back. Results are never affected.
    """
    size = sum(getattr(leaf, "nbytes", 0) for leaf in jax.tree.leaves(tree))
    trim = _malloc_trim() if size >= LARGE else None
    if trim is not None:
        trim(0)
