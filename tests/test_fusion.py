"""``_fusion.stage``: an identity under every transformation, and a real fusion boundary."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.physics.fusion import MIN_ELEMENTS, stage

N = MIN_ELEMENTS + 1  # the smallest size that gets a boundary


def _law(x, y):
    a = stage(jnp.sin(x) * jnp.cos(y) + jnp.exp(x * y))
    return a * 2.0, a + 1.0, a - 3.0, a * y


def _law_jvp(x, t):
    return jax.jvp(lambda u: _law(u, x), (x,), (t,))


def _law_vjp(x, c):
    return jax.vjp(lambda u: _law(u, x), x)[1](c)


def _conds(f, *args):
    """The number of conditionals in the jaxpr of ``f(*args)``."""
    return str(jax.make_jaxpr(f)(*args)).count("cond[")


def test_stage_is_the_identity_under_jit_grad_jvp_vmap(dtype):
    x = jnp.linspace(-1.0, 1.0, N, dtype=dtype)
    tree = {"a": x, "b": (x * 2, jnp.arange(N))}
    out = jax.jit(stage)(tree)
    for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(got, want)
    # zero, negative zero and NaN as the element the predicate reads
    for first in (0.0, -0.0, np.nan):
        y = x.at[0].set(first)
        np.testing.assert_array_equal(jax.jit(stage)(y), y)
    f = lambda v: jnp.sum(stage(jnp.sin(v) * v) ** 2)  # noqa: E731
    g = lambda v: jnp.sum((jnp.sin(v) * v) ** 2)  # noqa: E731
    np.testing.assert_allclose(jax.grad(f)(x), jax.grad(g)(x), rtol=1e-6)
    t = jnp.ones_like(x)
    np.testing.assert_allclose(jax.jvp(f, (x,), (t,))[1], jax.jvp(g, (x,), (t,))[1], rtol=1e-6)
    batch = jnp.stack([x, -x, x * 0.5])
    np.testing.assert_allclose(jax.vmap(f)(batch), jax.vmap(g)(batch), rtol=1e-6)


def test_stage_keeps_a_shared_producer_out_of_its_consumers():
    """The compiled program evaluates the staged ``sin`` once, not once per consumer."""
    x = jnp.ones(1000)
    text = jax.jit(_law).lower(x, x).compile().as_text()
    assert text.count(" sine(") == 1, text
    batched = jnp.ones((4, 1000))  # an ensemble keeps the boundary
    text = jax.jit(jax.vmap(_law)).lower(batched, batched).compile().as_text()
    assert text.count(" sine(") == 1, text


def test_derivatives_are_staged_too():
    """The tangent (forward mode) and cotangent (reverse mode) go behind a conditional.

    Without it the derivative graph of a contact law fuses across the stages,
    as the primal would (benchmarks/README.md: the gradient through 10^4 steps
    took 4.47 s before, 2.93 s after).
    """
    x = jnp.ones(N)
    assert _conds(_law_jvp, x, x) == 2  # the primal's and the tangent's
    assert _conds(_law_vjp, x, (x,) * 4) == 3  # primal, linearised tangent, its transpose
    batch = jnp.ones((3, N))
    assert _conds(jax.vmap(_law_jvp), batch, batch) == 2
    assert _conds(jax.vmap(_law_vjp), batch, (batch,) * 4) == 3


def test_small_values_pass_without_a_boundary():
    """Below MIN_ELEMENTS the conditional would cost more than the fusion it prevents."""
    small = jnp.ones(MIN_ELEMENTS - 1)
    text = jax.jit(_law).lower(small, small).compile().as_text()
    assert "conditional" not in text, text
    np.testing.assert_array_equal(jax.jit(stage)(small), small)
    text = jax.jit(_law).lower(jnp.ones(N), jnp.ones(N)).compile().as_text()
    assert "conditional" in text, text
    # an ensemble of small members is one large value: it keeps the boundary
    batched = jnp.ones((2, MIN_ELEMENTS - 1))
    text = jax.jit(jax.vmap(_law)).lower(batched, batched).compile().as_text()
    assert "conditional" in text, text


def test_small_values_keep_the_boundary_of_their_derivatives():
    """Derivative graphs of a small law duplicate far more than its primal: the tangent
    and its transpose keep their conditional below MIN_ELEMENTS (a gradient through
    16 spheres in a box ran 35x faster with it, benchmarks/README.md)."""
    x = jnp.ones(MIN_ELEMENTS - 1)
    assert _conds(_law_jvp, x, x) == 1  # the tangent's only
    assert _conds(_law_vjp, x, (x,) * 4) == 2  # linearised tangent and its transpose


def test_stage_composes_with_vmap_and_both_derivative_modes():
    def f(v, staged=True):
        a = jnp.sin(v) * v
        a = stage(a) if staged else a
        return jnp.sum(jnp.stack([a * 2.0, a * a, jnp.exp(a)]) ** 2)

    v = jnp.linspace(-1.0, 1.0, N)
    batch = jnp.stack([v, 2.0 * v, -v])
    plain = lambda w: f(w, staged=False)  # noqa: E731
    for transform in (
        jax.grad,
        jax.hessian,
        lambda h: jax.vmap(jax.grad(h)),
        lambda h: jax.grad(lambda w: jnp.sum(jax.vmap(h)(w))),
        lambda h: jax.jacfwd(jax.vmap(h)),
    ):
        arg = v if transform in (jax.grad, jax.hessian) else batch
        np.testing.assert_allclose(transform(f)(arg), transform(plain)(arg), rtol=1e-5)
