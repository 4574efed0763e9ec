"""jaxdem's XLA options (``jaxdem/engine/compiler.py``): applied, harmless, optional."""

import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine import compiler


def _settled_pile():
    rng = np.random.default_rng(3)
    g = np.arange(4) * 0.00201  # 10 um gaps
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + 0.002
    pos = pos + rng.uniform(-2e-5, 2e-5, pos.shape)
    mat = jd.Material(k_n=2e3, mu_s=0.5, mu_r=0.1)
    return jd.Simulation.create(
        pos, 0.001, density=2500.0, material=mat,
        walls=jd.box((0, 0, 0), (0.0145, 0.0145, 0.05), mat), gravity=(0, 0, -9.81), dt=3e-6,
        velocities=rng.normal(0, 0.02, pos.shape),
        model=jd.ContactModel(rolling=True, twisting=False),  # stated, not decided from params
    )  # fmt: skip


def test_the_options_reach_the_compiled_step_and_change_no_bit(monkeypatch):
    """The step compiled with and without the options: fewer copies in the compiled
    program, and the same bits after 200 steps of a pile in contact (copy insertion
    changes no arithmetic). With the JAX contact law, whose stages are the conditionals
    the option is for (the CPU pair kernel has none: 186 copies against 190)."""
    import re

    import jax

    monkeypatch.setenv("JAXDEM_PAIR_KERNEL", "0")
    assert compiler.options() == compiler.OPTIONS  # this jaxlib knows them
    sim = _settled_pile()
    fn = lambda s: jd.advance(s, 200).state  # noqa: E731
    compiled = [f.lower(sim).compile() for f in (jd.jit(fn), jax.jit(fn))]
    copies = [len(re.findall(r"= \S+ copy\(", c.as_text())) for c in compiled]
    assert copies[0] < 0.9 * copies[1], copies
    a, b = (c(sim) for c in compiled)
    assert int(np.sum(np.asarray(a.diagnostics.n_pair_contacts))) > 0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_an_unknown_option_is_dropped_not_fatal(monkeypatch):
    monkeypatch.setattr(compiler, "OPTIONS", {"xla_cpu_no_such_option": True})
    compiler.options.cache_clear()
    try:
        assert compiler.options() == {}
        assert float(compiler.jit(lambda x: 2 * x)(1.5)) == 3.0
    finally:
        monkeypatch.undo()
        compiler.options.cache_clear()


def test_jit_keeps_the_wrapped_function_and_jax_jit_arguments():
    @jd.jit(static_argnums=1)
    def power(x, k):
        """x to the k."""
        return x**k

    assert power.__doc__ == "x to the k." and power.__name__ == "power"
    assert float(power(2.0, 3)) == 8.0
    with pytest.raises(AttributeError):
        power.__no_such_dunder__  # noqa: B018
