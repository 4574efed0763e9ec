"""calibrate(): bounds transforms, Gauss-Newton uncertainty, and the demonstration cases."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd


@pytest.mark.parametrize("bound", [jd.Interval(0.0, 1.0), jd.Positive(0.1, 2.0), jd.Unbounded(3.0)])
def test_transforms_round_trip(x64, bound):
    for p in (0.2, 0.5, 0.9):
        np.testing.assert_allclose(float(bound.forward(bound.inverse(p))), p, rtol=1e-12)


def test_linear_least_squares_fit_and_covariance_match_closed_form(x64):
    """For a linear model the fit and s^2 (A^T A)^-1 are exact."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 40)
    a = np.stack([np.ones_like(t), t], axis=1)
    y = a @ np.array([0.5, 2.0]) + 0.01 * rng.normal(size=t.size)
    fit = jd.calibrate(
        lambda p: p["c"] + p["k"] * jnp.asarray(t), y, {"c": 0.1, "k": 1.0},
        bounds={"k": (0.0, None)}, sigma=None, max_iter=100,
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


def test_bad_input_is_refused_before_any_simulation():
    with pytest.raises(ValueError, match="outside its bounds"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 1.2}, bounds={"e_n": (0.0, 1.0)})
    with pytest.raises(ValueError, match="not in initial"):
        jd.calibrate(lambda p: p["e_n"], [0.5], {"e_n": 0.5}, bounds={"mu_s": (0.0, None)})
    with pytest.raises(ValueError, match="hi > lo"):
        jd.Interval(1.0, 0.0)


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
