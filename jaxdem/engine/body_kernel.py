"""The member broadcasts, body sums and rotation of rigid aggregates as compiled CPU kernels.

Every step of a run with aggregates broadcasts the bodies' motion to their
member spheres (``physics.bodies.member_motion``), sums the members'
forces and torques into their bodies (``physics.bodies.body_sums``) and turns
the bodies over the step (``physics.rigid.rotate_bodies``, the ``"splitting"``
solver). On XLA's CPU backend the first two are a dozen gathers, crosses and a
scatter over the members, each its own loop, and the rotation five stages of
small fusions; with the contact kernel they were most of an aggregate step
(benchmarks/README.md, "Aggregates through the kernel", "The rotation in the
kernel's library"). The same library as the contact kernel (``pair_kernel.cc``)
holds one pass over the members, or the bodies, for each. As for the contacts
(``engine/pair_kernel.py``), the JAX functions stay the reference
(``tests/test_pair_kernel.py`` and ``tests/test_rigid.py`` compare the two), the
law on other backends and where the kernel was not built, and the derivative
(:func:`jaxdem.engine._ffi.with_reference_jvp`).
``JAXDEM_PAIR_KERNEL=0`` switches these off with the contact kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..physics import bodies as _bodies
from ..physics import rigid as _rigid
from . import _ffi
from . import pair_kernel as _kernel

__all__ = ["member_motion", "body_sums", "rotate_bodies"]

_MOVE, _SUMS, _TURN = "jaxdem_member_motion", "jaxdem_body_sums", "jaxdem_free_rotation"


def _registered() -> bool:
    return _kernel.enabled() and _ffi.register(
        "_pair_kernel",
        (("JaxdemMemberMotion", _MOVE), ("JaxdemBodySums", _SUMS), ("JaxdemFreeRotation", _TURN)),
    )


def member_motion(offsets, body, com, com_lo, vel, quat, spin_space):
    """``physics.bodies.member_motion``, by the kernel where it applies.

    Returns ``((pos, pos_lo), vel, spin, arm)``, each ``(N, 3)``.
    """
    operands = (offsets, body, com, com_lo, vel, quat, spin_space)
    if not (_registered() and _ffi.one_float_dtype(com, com_lo, vel, spin_space, quat, offsets)):
        return _bodies.member_motion(*operands)

    def reference(*operands):
        (pos, pos_lo), v, w, arm = _bodies.member_motion(*operands)
        return pos, pos_lo, v, w, arm

    def kernel(offsets, body, com, com_lo, vel, quat, spin):
        row = jax.ShapeDtypeStruct(offsets.shape, offsets.dtype)
        return jax.ffi.ffi_call(_MOVE, (row,) * 5, vmap_method="broadcast_all")(
            com, com_lo, vel, spin, quat, offsets, body.astype(jnp.int32)
        )

    pos, pos_lo, v, w, arm = _ffi.with_reference_jvp(kernel, reference, *operands)
    return (pos, pos_lo), v, w, arm


def body_sums(force, torque, arm, body, n_bodies: int):
    """``physics.bodies.body_sums``, by the kernel where it applies (not inside
    ``naive_member_search``, whose scan it is timed against)."""
    usable = _registered() and _ffi.one_float_dtype(force, torque, arm)
    if not usable or _bodies._NAIVE_MEMBER_SEARCH:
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


def rotate_bodies(q, w_body, torque_space, inertia, dt, solver):
    """``physics.rigid.rotate_bodies``, by the kernel for the torque-free
    ``"splitting"`` solver (one pass over the bodies, where XLA ran each of the
    five turns as its own fusions)."""
    if not (
        solver.method == "splitting"
        and torque_space is None
        and _registered()
        and _ffi.one_float_dtype(q, w_body, inertia)
    ):
        return _rigid.rotate_bodies(q, w_body, torque_space, inertia, dt, solver)

    def kernel(q, w_body, inertia, dt):
        shapes = tuple(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (q, w_body))
        return tuple(
            jax.ffi.ffi_call(_TURN, shapes, vmap_method="broadcast_all")(q, w_body, inertia, dt)
        )

    def reference(q, w_body, inertia, dt):
        return _rigid.rotate_bodies(q, w_body, None, inertia, dt, solver)

    return _ffi.with_reference_jvp(kernel, reference, q, w_body, inertia, jnp.asarray(dt, q.dtype))
