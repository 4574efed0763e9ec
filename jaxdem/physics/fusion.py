"""Fusion boundaries for the step: values computed once and read from memory.

XLA fuses elementwise graphs into loops, and on the CPU backend a producer
shared by several consumers is *duplicated* into each consumer's loop. In a
contact law whose stages feed ~20 outputs that means the whole law is
re-evaluated per output. ``jax.lax.optimization_barrier`` does not stop
this: XLA:CPU (jaxlib 0.10.2) removes the barriers and fuses across them
(measured on the compiled HLO of the box-fill step: 153 Mflop per contact
evaluation with barriers, 32 Mflop with stages; ``benchmarks/README.md``).

:func:`stage` puts the values behind a ``lax.cond`` instead: fusion never
crosses a conditional, so the stage's outputs are materialised once. The
predicate is always true (``(bits | 1) != 0`` of one element), so the other
branch is never taken and the values pass through unchanged; it only has to
be something XLA cannot prove constant, or the conditional (and the
boundary) would be folded away. Under ``vmap`` a plain cond would get a
batched predicate and turn into a select, which fuses again: the batching
rule (``jax.custom_batching.custom_vmap``) reads the predicate from the
whole batch instead, so ensembles keep the boundary. Derivatives are the
identity (``jax.custom_jvp``), and the tangents go behind the same kind of
boundary, its predicate taken from the primal (one for the whole batch
under ``vmap``) so that the conditional is linear and transposes: forward
and reverse mode are staged like the step itself. Values of fewer than
:data:`MIN_ELEMENTS` elements (single-particle set-ups) are passed through
without a boundary: there the conditional costs more than it saves. Their
tangents keep it at every size: the derivative graphs duplicate far more
than the primal (a reverse pass through 500 steps of 16 spheres in a box,
whose wall list has 64 entries: 6.4 s without, 0.18 s with;
``benchmarks/README.md``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["stage"]


_INT = {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}


def _always_true(tree):
    leaf = jnp.ravel(jax.tree.leaves(tree)[0])[0]
    if jnp.issubdtype(leaf.dtype, jnp.floating):
        leaf = lax.bitcast_convert_type(leaf, _INT[leaf.dtype.itemsize])
    return (leaf.astype(jnp.int32) | 1) != 0


# Below this many elements in the largest value a primal stage costs more than the
# recomputation it saves (tangents are staged at every size, ``_stage_tangent``): a
# conditional costs ~2 us to dispatch, and the step has nine. Measured with
# ``Simulation.run`` on jittered lattices of spheres in a box
# (2026-12-18, us per step, staged / not staged): 1 sphere (pair capacity 64)
# 105 / 34; 30 spheres (capacity 104) 90 / 112; 100 (300) 173 / 263; 300 (900)
# 370 / 465. Decided from static shapes, so it costs nothing at run time.
MIN_ELEMENTS = 100


def _cond(tree):
    if max(jnp.size(x) for x in jax.tree.leaves(tree)) < MIN_ELEMENTS:
        return tree  # too small to be worth a boundary
    zeros = lambda t: jax.tree.map(jnp.zeros_like, t)  # noqa: E731 (never taken)
    return lax.cond(_always_true(tree), lambda t: t, zeros, tree)


@jax.custom_batching.custom_vmap
def _boundary(tree):
    return _cond(tree)


@_boundary.def_vmap
def _boundary_batched(axis_size, in_batched, tree):
    return _cond(tree), in_batched[0]


@jax.custom_jvp
def stage(tree):
    """``tree`` unchanged, computed once: a boundary XLA's fusion does not cross."""
    return _boundary(tree)


@jax.custom_batching.custom_vmap
def _batch_true(x):
    return _always_true(x)


@_batch_true.def_vmap
def _batch_true_batched(axis_size, in_batched, x):
    # one predicate for the whole batch, so the tangent's conditional stays a conditional
    return _always_true(x), False


def _stage_tangent(primal, tangent):
    """``tangent`` behind the same boundary, so the derivative passes are staged too.

    The predicate comes from the primal: the conditional is then linear in the
    tangent and transposes for reverse mode. Without it the tangent and
    cotangent graphs of a contact law fuse across the stages and recompute the
    law per output, as the primal would (``benchmarks/README.md``, gradient).
    Integer leaves (``float0`` tangents) pass through.
    """
    leaves, treedef = jax.tree.flatten(tangent)
    floats = [i for i, x in enumerate(leaves) if jnp.issubdtype(x.dtype, jnp.inexact)]
    sub = [leaves[i] for i in floats]
    if not sub:
        return tangent
    # constant zeros, not zeros_like(t): the never-taken branch must be linear in t
    zeros = lambda t: [jnp.zeros(x.shape, x.dtype) for x in t]  # noqa: E731
    sub = lax.cond(_batch_true(lax.stop_gradient(primal)), lambda t: t, zeros, sub)
    for i, x in zip(floats, sub, strict=True):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


@stage.defjvp
def _stage_jvp(primals, tangents):
    return stage(primals[0]), _stage_tangent(primals[0], tangents[0])
