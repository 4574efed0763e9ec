"""Float pairs: a value carried as ``hi + lo`` in one float dtype (error-free sums).

Positions are carried this way (``State.pos`` + ``State.pos_lo``): a float32
coordinate near 0.1 m is rounded to 7e-9 m, coarser than the overlaps of
lightly loaded contacts (``m g / k_n`` ~ 1e-9 m under lunar gravity), and a
drift ``x += dt v`` of 1e-10 m per step would be lost entirely. With the pair,
positions keep about twice the dtype's digits, and the displacement of two
particles ``(hi_j - hi_i) + (lo_j - lo_i)`` is exact in its first term for
neighbours (Sterbenz's lemma) and rounded only once, at the scale of the
separation.

Error-free transformations after Knuth (TAOCP vol. 2, Sect. 4.2.2, Thm. B)
and Dekker (1971, Numer. Math. 18:224). XLA keeps them exact: it does not
reassociate floating-point sums unless fast-math is enabled (it is off by
default on the CPU; tests/test_floatpair.py checks it under jit).
"""

from __future__ import annotations

__all__ = ["two_sum", "fast_two_sum", "add", "difference"]


def two_sum(a, b):
    """``(s, e)`` with ``s = fl(a + b)`` and ``s + e = a + b`` exactly (any magnitudes)."""
    s = a + b
    b_virtual = s - a
    return s, (a - (s - b_virtual)) + (b - b_virtual)


def fast_two_sum(a, b):
    """``(s, e)`` with ``s + e = a + b`` exactly, for ``|a| >= |b|``."""
    s = a + b
    return s, b - (s - a)


def add(hi, lo, delta):
    """``(hi, lo) + delta`` as a renormalised pair (``|lo| <= ulp(hi) / 2``)."""
    s, e = two_sum(hi, delta)
    return fast_two_sum(s, lo + e)


def difference(hi_a, lo_a, hi_b, lo_b):
    """``(hi_a + lo_a) - (hi_b + lo_b)`` rounded once at the scale of the result."""
    return (hi_a - hi_b) + (lo_a - lo_b)
