"""What the compiled CPU kernels share: finding and registering them, and their derivatives.

A kernel (``pair_kernel.cc``) is a shared library built by
``pip install .`` (``setup.py``) and registered with XLA through ``jax.ffi``.
Each evaluates the same arithmetic as a JAX function, its *reference*, which
stays the law everywhere the kernel does not run (other backends, machines
without a compiler, ``JAXDEM_PAIR_KERNEL=0``) and is what is differentiated
(:func:`with_reference_jvp`).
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
from jax.custom_derivatives import SymbolicZero

__all__ = ["library", "one_float_dtype", "register", "switched_off", "with_reference_jvp"]


@functools.cache
def library(stem: str) -> str | None:
    """Path of the built library ``stem`` (``_pair_kernel``), or None when it was not built.

    Next to this file (an installed or editable copy), else in the installed
    distribution: ``python -m pytest`` in a checkout imports the checkout's
    sources, while ``pip install .`` put the library it built beside the
    installed copy.
    """
    places = [Path(__file__).parent]
    # every copy on the path: a checkout's own build metadata comes first
    for dist in importlib.metadata.distributions(name="jaxdem"):
        places.append(Path(str(dist.locate_file("jaxdem/engine"))))
    for place in places:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = place / f"{stem}{suffix}"
            if path.exists():
                return str(path)
    return None


@functools.cache
def register(stem: str, targets: tuple[tuple[str, str], ...]) -> bool:
    """Load ``stem`` and register its handlers ``(symbol, target name)``; False if it cannot.

    A library that is missing is silent (an install without a compiler); one
    that is present but does not load (built against another jaxlib) warns.
    """
    path = library(stem)
    if path is None or not hasattr(jax, "ffi"):
        return False
    try:
        lib = ctypes.CDLL(path)
        for symbol, target in targets:
            capsule = jax.ffi.pycapsule(getattr(lib, symbol))
            jax.ffi.register_ffi_target(target, capsule, platform="cpu")
    except (OSError, AttributeError, RuntimeError, ValueError) as err:
        warnings.warn(
            f"jaxdem: the CPU kernel at {path} could not be loaded ({err}); its JAX "
            "reference is used. Reinstall jaxdem (pip install .) against this jaxlib.",
            stacklevel=3,
        )
        return False
    return True


def one_float_dtype(*arrays) -> bool:
    """Whether ``arrays`` share one dtype the kernels are built for (float32 or float64)."""
    dtype = arrays[0].dtype
    return dtype in (jnp.float32, jnp.float64) and all(a.dtype == dtype for a in arrays)


def switched_off(variable: str) -> bool:
    """Whether the environment variable ``variable`` says 0/off/false/no (read when traced)."""
    return os.environ.get(variable, "1").strip().lower() in ("0", "off", "false", "no")


def with_reference_jvp(kernel, reference, *args):
    """``kernel(*args)``, differentiated as ``reference(*args)``.

    A ``jax.custom_jvp`` whose tangent rule is ``jax.jvp`` of the reference in
    the inputs that move (symbolic zeros elsewhere: instantiated zeros for
    radii, masses, indices and constant parameters would each carry a tangent
    through the reference and, in reverse mode, a transpose), taken at the
    kernel's primal. The reference's own outputs are then dead code, so a
    checkpointed gradient's forward sweep runs the kernel alone, and both
    modes follow the trajectory of the forward run.
    """

    @jax.custom_jvp
    def fn(*args):
        return kernel(*args)

    def jvp(primals, tangents):
        leaves, treedef = jax.tree.flatten(primals)
        dleaves = jax.tree.leaves(tangents, is_leaf=lambda t: isinstance(t, SymbolicZero))
        moving = [i for i, t in enumerate(dleaves) if not isinstance(t, SymbolicZero)]

        def ref(*values):
            full = list(leaves)
            for i, v in zip(moving, values, strict=True):
                full[i] = v
            return reference(*jax.tree.unflatten(treedef, full))

        _, dout = jax.jvp(ref, [leaves[i] for i in moving], [dleaves[i] for i in moving])
        return fn(*primals), dout

    fn.defjvp(jvp, symbolic_zeros=True)
    return fn(*args)
