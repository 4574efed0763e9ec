"""How the step is compiled: ``jax.jit`` with the XLA options jaxdem runs under.

XLA:CPU's copy insertion, by default, adds a copy wherever a buffer crosses
into or out of a conditional or a loop body unless it can prove the copy
unneeded from the whole module's aliasing. The step has many conditionals
(every fusion stage of :mod:`jaxdem.physics.fusion`, the rebuild decision),
and ``xla_cpu_copy_insertion_use_region_analysis`` lets it prove more of
those copies away region by region. The option changes no arithmetic (the
results are bit for bit the same; ``tests/test_compiler.py``). Measured on
this project's 2-core CPU (benchmarks/README.md, "XLA options"): the settled
6400-sphere box fill 7-9% faster, the 64-sphere forward run and its gradient
15-20% faster.

:func:`jit` is ``jax.jit`` with these options, decided lazily: on the first
call the options are tried on a trivial function, and a jaxlib that does not
know them compiles without them (the names are XLA's, not a stable API).
Nothing is compiled at import, so ``jax.distributed.initialize()`` and
``XLA_FLAGS`` can still be set after ``import jaxdem``. Use :func:`jit` for
your own compiled functions around jaxdem (a loss and its gradient): an
inner ``jax.jit`` is inlined into the outer one and compiled with the outer
one's options (JAX takes them on a top-level ``jit`` only).
"""

from __future__ import annotations

import functools

import jax

__all__ = ["OPTIONS", "jit", "options"]

OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}


@functools.cache
def options() -> dict:
    """:data:`OPTIONS` if this jaxlib accepts them, else ``{}`` (tried once)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=OPTIONS).lower(1.0).compile()
    except Exception:  # an unknown option name: compile without it
        return {}
    return dict(OPTIONS)


try:
    from jax._src.core import trace_state_clean
except ImportError:  # the private name moved: assume traced (plain jax.jit, always safe)
    trace_state_clean = None


def _tracing() -> bool:
    """Whether a transformation (an outer ``jit``, ``grad``, ``vmap``) is tracing us."""
    return trace_state_clean is None or not trace_state_clean()


class _Jit:
    """``jax.jit(fun, **kwargs)`` with :func:`options`, built at its first use.

    JAX accepts compiler options only on a top-level ``jit``: called while
    another transformation traces (a user's ``jax.jit`` or ``jax.grad``
    around ``jd.advance``), the function runs as a plain ``jax.jit`` and the
    outer ``jit`` decides the options.
    """

    def __init__(self, fun, kwargs):
        self._fun, self._kwargs = fun, kwargs
        self._jitted = self._plain = None
        functools.update_wrapper(self, fun)

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fun, compiler_options=options(), **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if _tracing():
            if self._plain is None:
                self._plain = jax.jit(self._fun, **self._kwargs)
            return self._plain(*args, **kwargs)
        return self._get()(*args, **kwargs)

    def __getattr__(self, name):  # lower, trace, eval_shape, clear_cache, ...
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun=None, /, **kwargs):
    """``jax.jit`` with jaxdem's XLA options (:data:`OPTIONS`, where jaxlib accepts them).

    Same arguments as ``jax.jit`` (``static_argnums``, ``donate_argnums``,
    ...), also as a decorator with arguments: ``@jit(static_argnums=2)``.
    """
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _Jit(fun, kwargs)
