"""The pair contact forces as a compiled CPU kernel (``pair_kernel.cc``) behind ``jax.ffi``.

On XLA's CPU backend the contact law, written as elementwise arrays over the
pair list (``forces.pair_forces``), runs as a dozen fused loops whose stages
are written to memory and read back, then scattered into per-particle sums.
``pair_kernel.cc`` evaluates the same arithmetic pair by pair and accumulates
as it goes. It is used in the forward pass on the CPU when it was built; the
JAX law remains:

- the reference: ``tests/test_pair_kernel.py`` checks the two agree to
  round-off, in float32 and float64, for every contact model;
- the law on every other backend, and wherever the kernel was not built (a
  machine without a C++ compiler: ``pip install .`` then installs without it,
  see ``setup.py``);
- the derivative: :func:`pair_forces` is a ``jax.custom_jvp`` whose tangent
  rule is ``jax.jvp`` of the JAX law in the inputs that move (symbolic zeros
  elsewhere), taken at the kernel's primal: forward and reverse mode follow
  the trajectory of the forward run, and a checkpointed gradient's forward
  sweep runs the kernel alone.

Set ``JAXDEM_PAIR_KERNEL=0`` before the first step is traced to use the JAX
law everywhere (:func:`enabled` reads it at trace time). Under ``vmap`` one
call evaluates every member (``vmap_method="broadcast_all"``), the members
shared between two threads, each member's sums as in a call of its own.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
import importlib.metadata
import os
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

__all__ = ["built", "enabled", "usable", "pair_forces"]

_TARGET = "jaxdem_pair_forces"


@functools.cache
def _library() -> str | None:
    """Path of the built kernel, or None when it was not built.

    Next to this file (an installed or editable copy), else in the installed
    distribution: ``python -m pytest`` in a checkout imports the checkout's
    sources, while ``pip install .`` put the kernel it built beside the
    installed copy.
    """
    places = [Path(__file__).parent]
    # every copy on the path: a checkout's own build metadata comes first
    for dist in importlib.metadata.distributions(name="jaxdem"):
        places.append(Path(str(dist.locate_file("jaxdem/engine"))))
    for place in places:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = place / f"_pair_kernel{suffix}"
            if path.exists():
                return str(path)
    return None


@functools.cache
def built() -> bool:
    """Whether the kernel was built at install time and registered with XLA."""
    path = _library()
    if path is None or not hasattr(jax, "ffi"):
        return False
    try:
        lib = ctypes.CDLL(path)
        capsule = jax.ffi.pycapsule(lib.JaxdemPairForces)
        jax.ffi.register_ffi_target(_TARGET, capsule, platform="cpu")
    except (OSError, AttributeError, RuntimeError, ValueError) as err:
        warnings.warn(
            f"jaxdem: the CPU pair kernel at {path} could not be loaded ({err}); the JAX "
            "contact law is used. Reinstall jaxdem (pip install .) against this jaxlib.",
            stacklevel=2,
        )
        return False
    return True


def enabled() -> bool:
    """Built, not switched off (``JAXDEM_PAIR_KERNEL=0``), and the default backend the CPU."""
    if os.environ.get("JAXDEM_PAIR_KERNEL", "1").strip().lower() in ("0", "off", "false", "no"):
        return False
    return built() and jax.default_backend() == "cpu"


def usable(mat, particles) -> bool:
    """Whether the kernel covers this call: :func:`enabled`, float32/64, scalar parameters."""
    dtype = particles.radius.dtype
    return (
        enabled()
        and dtype in (jnp.float32, jnp.float64)
        and particles.radius.ndim == 1
        and all(jnp.ndim(leaf) == 0 for leaf in jax.tree.leaves(mat))
    )


def _call(model, cfg, mat, dt, particles, lo, hi, hist):
    """One ``ffi_call``: the same results as ``forces.pair_forces`` (see there)."""
    dtype = particles.radius.dtype
    n, p = particles.radius.shape[0], lo.shape[0]
    rows = lambda v: v.stack(axis=1)  # noqa: E731  (N, 3) rows, as the state holds them
    scalars = jnp.stack(
        [
            jnp.asarray(x, dtype)
            for x in (
                mat.k_n,
                mat.e_n,
                mat.k_t,
                mat.e_t,
                mat.mu_s,
                mat.mu_r,
                mat.mu_t,
                mat.beta,
                dt,
            )
        ]  # fmt: skip
    )
    operands = (
        rows(particles.pos), rows(particles.pos_lo), rows(particles.vel), rows(particles.spin),
        particles.radius, particles.radius_lo, particles.mass,
        lo.astype(jnp.int32), hi.astype(jnp.int32),
        hist.slip.x, hist.slip.y, hist.slip.z, hist.roll.x, hist.roll.y, hist.roll.z, hist.twist,
        scalars,
    )  # fmt: skip
    groups = cfg.groups
    tally = (groups,) if groups > 1 else ()
    shapes = (
        [jax.ShapeDtypeStruct((n,), dtype)] * 6
        + [jax.ShapeDtypeStruct((p,), dtype)] * 7
        + [jax.ShapeDtypeStruct(tally, jnp.int32), jax.ShapeDtypeStruct(tally, dtype)]
    )
    box = (0.0, 0.0, 0.0) if cfg.periodic_box is None else tuple(cfg.periodic_box)
    out = jax.ffi.ffi_call(_TARGET, shapes, vmap_method="broadcast_all")(
        *operands,
        friction=np.int32(0 if model.friction == "cundall" else 1),
        onset=np.int32(0 if model.onset == "resolved" else 1),
        rolling=bool(model.rolling),
        twisting=bool(model.twisting),
        clip_attractive=bool(model.clip_attractive),
        groups=np.int64(groups),
        periodic=cfg.periodic_box is not None,
        box_x=np.float64(box[0]),
        box_y=np.float64(box[1]),
        box_z=np.float64(box[2]),
    )
    V3 = type(particles.pos)
    force, torque = V3(*out[0:3]), V3(*out[3:6])
    new_hist = type(hist)(V3(*out[6:9]), V3(*out[9:12]), out[12])
    return force, torque, new_hist, out[13], out[14]


def pair_forces(reference, model, cfg, mat, dt, particles, nbrs, hist):
    """``reference(mat, dt, particles, nbrs, hist)`` evaluated by the kernel.

    ``reference`` is the JAX law with ``model`` and ``cfg`` bound
    (``forces.pair_forces``); it gives the derivatives.
    """

    @jax.custom_jvp
    def kernel(mat, dt, particles, nbrs, hist):
        return _call(model, cfg, mat, dt, particles, nbrs.lo, nbrs.hi, hist)

    def _jvp(primals, tangents):
        # Only the inputs that move are differentiated: instantiated zeros for
        # radius, mass, the low parts, the indices and the constant parameters
        # would each carry a tangent through the law and, in reverse mode, a
        # transpose (with them the gradient of benchmarks/gradient.py was 1.2x
        # slower than the JAX law's, 2.5x in forward mode).
        leaves, treedef = jax.tree.flatten(primals)
        dleaves = jax.tree.leaves(tangents, is_leaf=lambda t: isinstance(t, SymbolicZero))
        moving = [i for i, t in enumerate(dleaves) if not isinstance(t, SymbolicZero)]

        def law(*values):
            full = list(leaves)
            for i, v in zip(moving, values, strict=True):
                full[i] = v
            return reference(*jax.tree.unflatten(treedef, full))

        _, dout = jax.jvp(law, [leaves[i] for i in moving], [dleaves[i] for i in moving])
        # The primal is the kernel's: the law's own sums are then dead code, and
        # a checkpointed gradient's forward sweep runs the kernel alone.
        return kernel(*primals), dout

    kernel.defjvp(_jvp, symbolic_zeros=True)
    return kernel(mat, dt, particles, nbrs, hist)
