"""calibrate(): bounds transforms, Gauss-Newton uncertainty, and the demonstration cases."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxdem as jd


@pytest.mark.parametrize("bound", [jd.Interval(0.0, 1.0), jd.Positive(0.1, 2.0), jd.Unbounded(3.0)])
def test_transforms_round_trip(x64, bound):
    for p in (0.2, 0.5, 0.9):
        np.testing.assert_allclose(float(bound.forward(bound.inverse(p))), p, rtol=1e-12)


@pytest.mark.parametrize("method", ["optax", "gauss-newton"])
def test_linear_least_squares_fit_and_covariance_match_closed_form(x64, method):
    """For a linear model the fit and s^2 (A^T A)^-1 are exact, by either method."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 40)
    a = np.stack([np.ones_like(t), t], axis=1)
    y = a @ np.array([0.5, 2.0]) + 0.01 * rng.normal(size=t.size)
    fit = jd.calibrate(
        lambda p: p["c"] + p["k"] * jnp.asarray(t), y, {"c": 0.1, "k": 1.0},
        bounds={"k": (0.0, None)}, sigma=None, max_iter=100, method=method,
    )  # fmt: skip
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    np.testing.assert_allclose([fit.params["c"], fit.params["k"]], coef, rtol=1e-6)
    resid = y - a @ coef
    scale = np.sqrt(np.mean(y**2))  # default sigma: the RMS of the data
    s2 = (resid @ resid / scale**2) / (t.size - 2)
    cov = s2 * np.linalg.inv(a.T @ a / scale**2)
    np.testing.assert_allclose(fit.covariance, cov, rtol=1e-4)
    assert fit.converged and fit.loss_history[0] > fit.loss_history[-1]
    assert fit.param_history.shape[1] == 2
    if method == "gauss-newton":  # linear in c, softplus in k's unconstrained variable
        assert fit.iterations <= 8, fit


def test_bad_input_is_refused_before_any_simulation():
    with pytest.raises(ValueError, match="outside its bounds"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 1.2}, bounds={"e_n": (0.0, 1.0)})
    with pytest.raises(ValueError, match="not in initial"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 0.5}, bounds={"mu_s": (0.0, None)})
    with pytest.raises(ValueError, match="hi > lo"):
        jd.Interval(1.0, 0.0)
    with pytest.raises(ValueError, match="method must be"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 0.4}, method="newton")
    with pytest.raises(ValueError, match="takes no optimizer"):
        jd.calibrate(
            lambda p: p["e_n"], [0.5], {"e_n": 0.4}, method="gauss-newton", optimizer=optax.sgd(1.0)
        )
    with pytest.raises(ValueError, match="std_tol"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 0.4}, std_tol=0.3)
    bad_cases = [({"members": 1}, "members"), ({"draws": 1}, "draws"), ({"seed": -1}, "seed")]
    for bad, match in bad_cases:
        with pytest.raises(ValueError, match=match):
            jd.repose_case(**bad)  # before any column is built or run


def _staircase_ensemble(p):
    """Means over 400 "realizations", each a staircase in ``a`` (random step
    positions): the pathwise derivative is zero almost everywhere, the mean
    ~ 3 a + b^2 is smooth on scales above the steps."""
    shifts = jnp.asarray(np.random.default_rng(1).uniform(0.0, 1.0, 400))
    steps = jnp.floor(20.0 * p["a"][:, None] + shifts) / 20.0  # (K, 400)
    mean = jnp.mean(steps, axis=1)
    return jnp.stack([3.0 * mean + p["b"] ** 2, mean - p["b"]], axis=1)


def test_finite_difference_model_derivatives_are_central_differences(x64):
    model = jd.finite_difference_model(_staircase_ensemble, rel_step=0.1)
    p = {"a": jnp.asarray(0.5), "b": jnp.asarray(2.0)}
    h = {"a": 0.05, "b": 0.2}
    fd = {}
    for k in p:
        up, down = dict(p), dict(p)
        up[k], down[k] = p[k] + h[k], p[k] - h[k]
        fd[k] = (model(up) - model(down)) / (2 * h[k])
    np.testing.assert_allclose(fd["b"], [4.0, -1.0], rtol=1e-12)  # b^2: exact
    for k in p:
        tangent = {j: jnp.asarray(float(j == k)) for j in p}
        np.testing.assert_allclose(jax.jvp(model, (p,), (tangent,))[1], fd[k], rtol=1e-12)
        grad = jax.grad(lambda q, k=k: model(q)[0])(p)[k]  # reverse mode transposes it
        np.testing.assert_allclose(grad, fd[k][0], rtol=1e-12)
    pathwise = jax.grad(lambda q: _staircase_ensemble({"a": q[None], "b": p["b"][None]})[0, 0])
    assert float(pathwise(p["a"])) == 0.0  # why the wrapper exists
    with pytest.raises(ValueError, match="rel_step"):
        jd.finite_difference_model(_staircase_ensemble, rel_step=0.0)


def test_calibrate_fits_a_staircase_mean_through_finite_differences(x64):
    model = jd.finite_difference_model(_staircase_ensemble, rel_step=0.1)
    truth = {"a": 0.4, "b": 1.5}
    measured = model({k: jnp.asarray(v) for k, v in truth.items()})
    fit = jd.calibrate(model, measured, {"a": 0.52, "b": 1.05}, bounds={"a": (0.0, None)})
    assert max(fit.relative_error(truth).values()) < 0.02, fit


def test_gauss_newton_stops_inside_the_noise_after_few_evaluations(x64):
    """A noisy staircase mean: Gauss-Newton with std_tol stops once its next step is a
    fraction of a standard deviation, in a few evaluations, within 2 sigma of the truth;
    without std_tol it goes on chasing the noise."""
    model = jd.finite_difference_model(_staircase_ensemble, rel_step=0.1)
    truth = {"a": 0.4, "b": 1.5}
    measured = np.asarray(model({k: jnp.asarray(v) for k, v in truth.items()}))
    sigma = np.full(2, 0.01)
    noisy = measured + np.array([0.004, -0.006])
    kw = dict(bounds={"a": (0.0, None)}, sigma=sigma, method="gauss-newton")
    fit = jd.calibrate(model, noisy, {"a": 0.52, "b": 1.05}, std_tol=0.3, **kw)
    assert fit.converged and fit.iterations <= 4, fit
    for k, v in truth.items():
        assert abs(fit.params[k] - v) <= 2 * fit.std[k], fit
    np.testing.assert_allclose(fit.residuals, (model(fit.params) - noisy) / sigma, rtol=1e-9)
    chasing = jd.calibrate(model, noisy, {"a": 0.52, "b": 1.05}, max_iter=12, **kw)
    assert chasing.iterations > fit.iterations


def test_gauss_newton_with_the_first_jacobian_evaluates_values_only_after_the_start(x64):
    """jacobian='first' (a chord method): the start costs 2 n + 1 parameter sets, every
    later iteration one, and the fit still ends within 2 sigma of the truth."""
    sizes = []

    def batched(p):
        jax.debug.callback(lambda a: sizes.append(a.shape[0]), p["a"])
        return _staircase_ensemble(p)

    model = jd.finite_difference_model(batched, rel_step=0.1)
    truth = {"a": 0.4, "b": 1.5}
    measured = np.asarray(_staircase_ensemble({k: jnp.asarray([v]) for k, v in truth.items()})[0])
    sigma = np.full(2, 0.01)
    noisy = measured + np.array([0.004, -0.006])
    fit = jd.calibrate(
        model, noisy, {"a": 0.52, "b": 1.05}, bounds={"a": (0.0, None)}, sigma=sigma,
        method="gauss-newton", std_tol=0.3, jacobian="first",
    )  # fmt: skip
    assert fit.converged and fit.iterations <= 12, fit
    assert sizes == [5] + [1] * fit.iterations, sizes
    for k, v in truth.items():
        assert abs(fit.params[k] - v) <= 2 * fit.std[k], fit
    with pytest.raises(ValueError, match="jacobian must be"):
        jd.calibrate(model, noisy, {"a": 0.5, "b": 1.0}, method="gauss-newton", jacobian="last")
    with pytest.raises(ValueError, match="needs method='gauss-newton'"):
        jd.calibrate(model, noisy, {"a": 0.5, "b": 1.0}, jacobian="first")


def _noisy_staircase(seed):
    """``model(p, draw)``: the staircase mean over 400 realizations drawn afresh per draw."""
    calls = []

    def batched(p, shifts):
        jax.debug.callback(lambda a: calls.append(a.shape[0]), p["a"])
        steps = jnp.floor(20.0 * p["a"][:, None] + shifts) / 20.0
        mean = jnp.mean(steps, axis=1)  # expectation exactly a; noise ~ 0.025 / sqrt(400)
        return jnp.stack([3.0 * mean + p["b"] ** 2, mean - p["b"]], axis=1)

    fd = jd.finite_difference_model(batched, rel_step=0.1)
    settle = jax.jit(fd)

    def model(p, draw=0):
        shifts = jnp.asarray(np.random.default_rng([seed, draw]).uniform(0.0, 1.0, 400))
        return fd(p, shifts) if draw == 0 else settle(p, shifts)

    return model, calls


def test_pooled_fit_averages_independent_draws_and_its_std_is_their_scatter(x64):
    """method='pooled' on a model whose draws are independent noise: the start runs
    draw 0 at 2 n + 1 sets, then draws 1..K one set each; over 12 fits the
    estimates scatter as their reported std says, which is well below one draw's
    noise, and each fit lies within 3 std of the truth."""
    truth = {"a": 0.41, "b": 1.5}  # 20 a = 8.2: a step 0.2 away, so draws differ
    measured = np.array([3 * 0.41 + 1.5**2, 0.41 - 1.5])  # the model's expectation
    sigma = np.full(2, 1e-5)  # a near-exact measurement: the model's noise dominates
    fits, single = [], []
    for seed in range(12):
        model, calls = _noisy_staircase(seed)
        fit = jd.calibrate(
            model, measured, {"a": 0.52, "b": 1.05}, bounds={"a": (0.0, None)}, sigma=sigma,
            method="pooled", max_iter=10,
        )  # fmt: skip
        assert calls == [5] + [1] * 10, calls
        assert fit.iterations == 10 and fit.param_history.shape == (11, 2)
        for k, v in truth.items():
            assert abs(fit.params[k] - v) <= 3 * fit.std[k], fit
        fits.append(fit)
        # One draw's own root (a chord step from the truth) for comparison.
        single.append(model({k: jnp.asarray(v) for k, v in truth.items()}, 99)[1] + 1.5)
    a = np.array([f.params["a"] for f in fits])
    std = np.mean([f.std["a"] for f in fits])
    assert 0.5 < np.std(a, ddof=1) / std < 2.0, (np.std(a, ddof=1), std)
    assert std < 0.6 * np.std(single, ddof=1), (std, np.std(single, ddof=1))


def test_pooled_fit_refuses_what_it_cannot_use():
    model, _ = _noisy_staircase(0)
    kw = dict(method="pooled", max_iter=4)
    for bad, match in [
        (dict(), "needs sigma"),
        (dict(sigma=0.01, std_tol=1.0), "takes no std_tol"),
        (dict(sigma=0.01, jacobian="first"), "takes no std_tol or jacobian"),
        (dict(sigma=0.01, max_iter=1), "max_iter >= 2"),
        (dict(sigma=0.01, optimizer=optax.sgd(1.0)), "takes no optimizer"),
    ]:
        with pytest.raises(ValueError, match=match):
            jd.calibrate(model, [2.0, -1.0], {"a": 0.5, "b": 1.0}, **{**kw, **bad})


@pytest.mark.parametrize("sigma, accepted", [(0.5, True), (0.2, False)])
def test_gauss_newton_accepts_a_worse_step_only_inside_the_noise(x64, sigma, accepted):
    """With std_tol and sigma, a step whose loss rose is kept if its RMS residual is
    at most one sigma (a coin toss on a noisy model), refused beyond; without std_tol
    any rise is refused."""

    def model(p):  # slope 1 and a jump of 0.5 the derivative does not see
        return jnp.reshape(p["a"] + 0.5 * jax.lax.stop_gradient(p["a"] > 0.95), (1,))

    kw = dict(sigma=sigma, method="gauss-newton", max_iter=1)
    # From a = 0.8 the Gauss-Newton step lands on a = 1.0, past the jump: r rises from
    # -0.2 / sigma to 0.5 / sigma.
    fit = jd.calibrate(model, [1.0], {"a": 0.8}, std_tol=0.05, **kw)
    assert len(fit.param_history) == (2 if accepted else 1), fit.param_history
    if accepted:
        np.testing.assert_allclose(fit.param_history[1, 0], 1.0, rtol=1e-9)
        assert fit.loss_history[1] > fit.loss_history[0]
    plain = jd.calibrate(model, [1.0], {"a": 0.8}, **kw)
    assert len(plain.param_history) == 1, plain.param_history


def test_reverse_only_models_fall_back_to_reverse_mode(x64):
    """mode='auto' picks forward mode for a few parameters unless the model
    refuses jvp (a custom_vjp, like diffrax's adjoint in aggregate rotation)."""

    @jax.custom_vjp
    def square(x):
        return x**2

    square.defvjp(lambda x: (x**2, x), lambda x, g: (2 * x * g,))
    t = jnp.linspace(0.0, 1.0, 10)
    fit = jd.calibrate(lambda p: square(p["k"]) * t, 4.0 * t, {"k": 1.5}, sigma=0.1)
    np.testing.assert_allclose(fit.params["k"], 2.0, rtol=1e-6)
    np.testing.assert_allclose(fit.std["k"], 0.1 / np.sqrt(np.sum((2 * 2.0 * t) ** 2)), rtol=1e-5)
    with pytest.raises(TypeError, match="forward-mode"):
        jd.calibrate(lambda p: square(p["k"]) * t, 4.0 * t, {"k": 1.5}, mode="forward")


@pytest.mark.slow
def test_case_c_repose_model_runs_and_differences(x64):
    """A tiny repose case (2 columns of 2 tetrahedra each side): measurements
    and sigma of the right shape, a finite model and derivative."""
    case = jd.repose_case(members=2, grid=(1, 1, 2), steps=300)
    assert case.measured.shape == (2,) and np.all(case.sigma > 0)
    value, slope = jax.jvp(case.model, (case.start,), ({"mu_s": jnp.asarray(1.0)},))
    assert value.shape == (2,) and np.all(np.isfinite(value)) and np.all(np.isfinite(slope))
    np.testing.assert_allclose(value, case.model(case.start), rtol=1e-9)
    other = case.model(case.start, 1)  # a fresh draw of columns: other heaps
    assert np.all(np.isfinite(other)) and not np.allclose(other, value, rtol=1e-6)
    np.testing.assert_allclose(case.model(case.start, 1), other, rtol=1e-12)
    fit = case.calibrate(max_iter=2)
    assert fit.iterations == 2 and np.isfinite(fit.std["mu_s"]) and fit.std["mu_s"] > 0


@pytest.mark.slow  # about a minute each on a cold compilation cache: the slow CI job
def test_case_a_rebound_heights_recover_restitution():
    case = jd.rebound_case(e_n=0.7, bounces=3)
    fit = jd.calibrate(case.model, case.measured, case.start, bounds=case.bounds)
    assert abs(case.start["e_n"] - 0.7) / 0.7 >= 0.3 - 1e-9
    assert fit.relative_error(case.truth)["e_n"] <= 0.02, fit
    assert fit.std["e_n"] < 0.02 and np.isfinite(fit.std["e_n"])


@pytest.mark.slow
def test_case_b_runout_recovers_static_and_rolling_friction():
    case = jd.runout_case(mu_s=0.3, mu_r=0.2, duration=0.6, samples=60)
    fit = jd.calibrate(case.model, case.measured, case.start, bounds=case.bounds)
    errors = fit.relative_error(case.truth)
    assert max(errors.values()) <= 0.02, fit
