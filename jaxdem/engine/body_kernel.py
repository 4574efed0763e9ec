"""The member broadcasts and body sums of rigid aggregates as compiled CPU kernels.

Every step of a run with aggregates broadcasts the bodies' motion to their
member spheres (``physics.bodies.member_motion``) and sums the members'
forces and torques into their bodies (``physics.bodies.body_sums``).
On XLA's CPU backend each is a dozen gathers, crosses and a scatter over the
members, each its own loop; with the contact kernel they were most of an
aggregate step (benchmarks/README.md, "Aggregates through the kernel"). The
same library as the contact kernel (``pair_kernel.cc``) holds one pass over the
members for each. As for the contacts (``engine/pair_kernel.py``), the JAX
functions stay the reference (``tests/test_pair_kernel.py`` compares the two),
the law on other backends and where the kernel was not built, and the
derivative (:func:`jaxdem.engine._ffi.with_reference_jvp`).
``JAXDEM_PAIR_KERNEL=0`` switches these off with the contact kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..physics import bodies as _bodies
from . import _ffi
from . import pair_kernel as _kernel

__all__ = ["member_motion", "body_sums"]

_MOVE, _SUMS = "jaxdem_member_motion", "jaxdem_body_sums"


def _registered() -> bool:
    return _kernel.enabled() and _ffi.register(
        "_pair_kernel", (("JaxdemMemberMotion", _MOVE), ("JaxdemBodySums", _SUMS))
    )


def _usable(*arrays) -> bool:
    dtype = arrays[0].dtype
    return dtype in (jnp.float32, jnp.float64) and all(a.dtype == dtype for a in arrays)


def member_motion(bodies, body, com, vel, quat, spin_space, com_lo=None):
    """``physics.bodies.member_motion``, by the kernel where it applies.

    Returns ``((pos, pos_lo), vel, spin, arm)``, each ``(N, 3)``.
    """
    com_lo = bodies.com_lo if com_lo is None else com_lo
    operands = (com, com_lo, vel, spin_space, quat, bodies.offsets)
    if not (_registered() and com_lo is not None and _usable(*operands)):
        return _bodies.member_motion(bodies, body, com, vel, quat, spin_space, com_lo)

    def reference(com, com_lo, vel, spin, quat, offsets, body):
        b = _bodies.Bodies(com, vel, quat, None, None, None, None, None, offsets, com_lo)
        (pos, pos_lo), v, w, arm = _bodies.member_motion(b, body, com, vel, quat, spin, com_lo)
        return pos, pos_lo, v, w, arm

    def kernel(com, com_lo, vel, spin, quat, offsets, body):
        row = jax.ShapeDtypeStruct(offsets.shape, offsets.dtype)
        return jax.ffi.ffi_call(_MOVE, (row,) * 5, vmap_method="broadcast_all")(
            com, com_lo, vel, spin, quat, offsets, body.astype(jnp.int32)
        )

    pos, pos_lo, v, w, arm = _ffi.with_reference_jvp(kernel, reference, *operands, body)
    return (pos, pos_lo), v, w, arm


def body_sums(force, torque, arm, body, n_bodies: int):
    """``physics.bodies.body_sums``, by the kernel where it applies (not inside
    ``naive_member_search``, whose scan it is timed against)."""
    if not (_registered() and _usable(force, torque, arm)) or _bodies._NAIVE_MEMBER_SEARCH:
        return _bodies.body_sums(force, torque, arm, body, n_bodies)

    def kernel(force, torque, arm, body):
        out = jax.ShapeDtypeStruct((n_bodies, 3), force.dtype)
        return tuple(
            jax.ffi.ffi_call(_SUMS, (out, out), vmap_method="broadcast_all")(
                force, torque, arm, body.astype(jnp.int32)
            )
        )

    def reference(force, torque, arm, body):
        return _bodies.body_sums(force, torque, arm, body, n_bodies)

    return _ffi.with_reference_jvp(kernel, reference, force, torque, arm, body)
