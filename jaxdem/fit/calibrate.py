"""Fitting parameters to measurements by gradient descent (optax), with uncertainties.

:func:`calibrate` minimises the least-squares misfit

    L(p) = 1/2 sum_i ((model(p)_i - measured_i) / sigma_i)^2

over named parameters ``p``, each kept inside its bounds by a smooth
bijection from an unconstrained variable (:class:`Interval`,
:class:`Positive`). The optimiser is any ``optax`` transformation (default:
L-BFGS with a zoom line search); the gradient is ``jax.grad`` through the
whole simulation. At the optimum the Gauss-Newton approximation of the
Hessian, ``H = J^T J`` with ``J = d residuals / d p``, gives the covariance
``s^2 H^-1`` (``s^2 = 2 L / (m - n)`` when ``sigma`` is not given, else 1).

Where the pathwise derivative of an outcome means nothing (a settled heap:
its final shape is a staircase in ``mu_s``, flat where every contact sticks
and jumping where one slips, and chaotic across realizations),
:func:`finite_difference_model` gives a model of ensemble means whose
derivative is a central difference over a finite step instead, and where
each evaluation of such a mean is a fresh random draw, ``method="pooled"``
averages the roots the draws point to (see :func:`calibrate`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import InputError
from ..engine.compiler import jit

__all__ = [
    "calibrate",
    "Calibration",
    "Interval",
    "Positive",
    "Unbounded",
    "finite_difference_model",
]

FORWARD_MAX = 8  # mode="auto" takes forward-mode gradients up to this many parameters


@dataclasses.dataclass(frozen=True)
class Interval:
    """``lo < p < hi`` (the ends only in the limit): ``p = lo + (hi - lo) sigmoid(u)``."""

    lo: float
    hi: float

    def __post_init__(self):
        if not self.hi > self.lo:
            raise InputError(f"Interval needs hi > lo, got ({self.lo}, {self.hi}).")

    def forward(self, u):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(u)

    def inverse(self, p):
        s = (p - self.lo) / (self.hi - self.lo)
        return jnp.log(s) - jnp.log1p(-s)

    def contains(self, p) -> bool:
        return self.lo < p < self.hi


@dataclasses.dataclass(frozen=True)
class Positive:
    """``p > lo`` (default 0): ``p = lo + scale softplus(u)``, ``scale`` sets the unit step."""

    lo: float = 0.0
    scale: float = 1.0

    def forward(self, u):
        return self.lo + self.scale * jax.nn.softplus(u)

    def inverse(self, p):
        y = (p - self.lo) / self.scale
        return y + jnp.log(-jnp.expm1(-y))  # softplus^-1, stable for large y

    def contains(self, p) -> bool:
        return p > self.lo


@dataclasses.dataclass(frozen=True)
class Unbounded:
    """No bound: ``p = scale u``."""

    scale: float = 1.0

    def forward(self, u):
        return self.scale * u

    def inverse(self, p):
        return p / self.scale

    def contains(self, p) -> bool:
        return math.isfinite(p)


def _transform(bound, start: float):
    """The transform of a bound; tuples and ``None`` get the scale of ``start``.

    Scaling by the starting value makes a unit step of every unconstrained
    variable a relative change of its parameter of order one, so parameters
    of very different sizes are equally well conditioned for the optimiser.
    """
    if bound is None:
        return Unbounded(scale=abs(start) or 1.0)
    if isinstance(bound, Interval | Positive | Unbounded):
        return bound
    if isinstance(bound, tuple) and len(bound) == 2:
        lo, hi = bound
        if hi is None or hi == math.inf:
            return Positive(lo=float(lo), scale=abs(start - float(lo)) or 1.0)
        return Interval(float(lo), float(hi))
    raise InputError(
        f"bound {bound!r}: give (lo, hi), (lo, None), jaxdem.Interval, jaxdem.Positive or None."
    )


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate`.

    Attributes:
        params: fitted values by name.
        std: one-sigma uncertainties from the Gauss-Newton covariance.
        covariance: ``(n, n)`` in the order of ``names``.
        names: parameter names.
        loss_history: loss at every iteration (the start first).
        param_history: ``(iterations + 1, n)`` parameters along the way.
        residuals: ``(model - measured) / sigma`` at the optimum.
        iterations: optimiser steps taken.
        converged: whether the tolerance was met before ``max_iter``.
        wall_s: wall time [s].
    """

    params: dict
    std: dict
    covariance: np.ndarray
    names: tuple
    loss_history: np.ndarray
    param_history: np.ndarray
    residuals: np.ndarray
    iterations: int
    converged: bool
    wall_s: float

    def relative_error(self, truth: Mapping[str, float]) -> dict:
        """``|fitted - truth| / |truth|`` by name."""
        return {k: abs(self.params[k] - float(v)) / abs(float(v)) for k, v in truth.items()}

    def plot(self, ax=None):
        """The loss history (log scale) on ``ax`` (a new figure by default)."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(5, 3.5))
        ax.semilogy(self.loss_history, "o-")
        ax.set_xlabel("iteration")
        ax.set_ylabel("loss")
        return ax

    def __repr__(self) -> str:
        rows = [f"  {k:>12s} = {self.params[k]:.6g} +/- {self.std[k]:.2g}" for k in self.names]
        state = "converged" if self.converged else "not converged"
        return (
            f"Calibration({state} in {self.iterations} iterations, loss "
            f"{self.loss_history[-1]:.3g}, {self.wall_s:.1f} s)\n" + "\n".join(rows)
        )


def calibrate(
    model: Callable[[dict], jax.Array],
    measured,
    initial: Mapping[str, float],
    *,
    bounds: Mapping | None = None,
    sigma=None,
    optimizer: optax.GradientTransformation | None = None,
    max_iter: int = 50,
    rtol: float = 1e-7,
    gtol: float = 1e-9,
    atol: float | None = None,
    callback: Callable[[int, dict, float], None] | None = None,
    mode: str = "auto",
    method: str = "optax",
    std_tol: float | None = None,
    jacobian: str = "each",
) -> Calibration:
    """Fit the parameters of ``model`` to ``measured`` by least squares.

    Args:
        model: ``model(params) -> prediction`` with ``params`` a dict of
            scalars (the names of ``initial``) and a prediction of the shape
            of ``measured``; it must be differentiable (build it from
            :func:`jaxdem.advance` / :func:`jaxdem.trajectory` and
            :func:`jaxdem.set_param`).
        measured: the measurements.
        initial: starting values by name (must lie inside the bounds).
        bounds: per name, ``(lo, hi)``, ``(lo, None)``, an :class:`Interval`,
            :class:`Positive` or ``None`` (unbounded); by default unbounded.
        sigma: measurement uncertainty (scalar or like ``measured``); default
            the RMS of ``measured``, i.e. relative residuals.
        optimizer: an ``optax`` transformation; default ``optax.lbfgs()``.
            Transformations that need the value (line searches) get it.
        max_iter: most optimiser steps.
        rtol: stop when the loss changes by less than ``rtol`` (relative)
            and the parameters by less than ``rtol`` (relative) in a step.
        gtol: stop when the gradient norm (unconstrained) is below ``gtol``.
        atol: stop when the RMS residual (in units of ``sigma``) is below
            ``atol``: the model matches the data; default ``100 eps`` of the
            dtype (1.2e-5 in float32), below which rounding decides the loss.
        callback: ``callback(iteration, params, loss)`` after every step.
        mode: how the gradient is taken: ``"forward"`` (one forward-mode
            pass with one tangent per parameter, memory independent of the
            trajectory length), ``"reverse"`` (``jax.grad``; use
            ``checkpoint=`` in the model for long runs) or ``"auto"``
            (forward for up to 8 parameters, unless the model has a
            reverse-only piece such as the adaptive rotation solvers of
            aggregates, ``rotation="tsit5"``).
        method: ``"optax"`` (default: ``optimizer`` steps on the loss),
            ``"pooled"`` (a stochastic model, below) or
            ``"gauss-newton"``: damped Gauss-Newton (Levenberg-Marquardt)
            steps ``(J^T J + lambda diag(J^T J)) du = -J^T r`` from the
            Jacobian of the residuals, one model evaluation with its
            Jacobian per iteration and no line search. For a few parameters
            of a nearly linear, expensive or noisy model (a
            :func:`finite_difference_model` of ensemble means) it needs far
            fewer model evaluations; the covariance comes from the last
            Jacobian, without another evaluation.
        std_tol: ``"gauss-newton"`` only: stop when every parameter's next
            step (damped, after refused trials) is below ``std_tol``
            standard deviations (the step is inside
            the noise, so further evaluations cannot improve the fit);
            ``None``: not used. With ``sigma`` given it also makes the
            acceptance test noise-aware: a step whose loss rose but stays
            inside the noise (RMS residual <= 1 sigma) is accepted, since
            on a noisy model the order of two such losses is chance and a
            refused step costs an evaluation.
        jacobian: ``"gauss-newton"`` only: ``"each"`` (default) evaluates the
            Jacobian at every iteration; ``"first"`` keeps the start's (a
            chord method), so every later iteration evaluates the residuals
            only. For a model whose Jacobian costs several evaluations (a
            :func:`finite_difference_model` of n parameters costs 2 n + 1)
            and whose slope changes little over the fit; the covariance
            then comes from the start's Jacobian.

    ``method="pooled"``: for a model whose every evaluation is a noisy draw,
    e.g. a mean over an ensemble of random initial states, the model is
    called ``model(params, draw)`` with ``draw`` a Python int, each draw an
    independent realization of its randomness (the same draw giving the same
    result). The start evaluates draw 0 and its Jacobian ``J``; iteration
    ``k = 1 .. max_iter`` evaluates draw ``k`` (values only, outside
    ``jax.jit``, so the model may build each draw's random inputs on the
    host; jit its heavy part with those inputs as arguments) at the current
    estimate ``u_k`` and takes the root the start's slope points to,
    ``v_k = u_k - J^+ r_k``. The estimate is the mean of ``v_1 .. v_k``
    (stochastic approximation with averaging, Polyak and Juditsky 1992,
    SIAM J. Control Optim. 30(4), 838) and the next ``u``: the model's noise
    falls as ``1 / k`` in variance, where a Gauss-Newton or chord iteration
    keeps that of its last evaluation. ``sigma`` is required and is the
    measurement's standard error alone; the covariance is ``(J^T J)^-1``
    (the measurement's share) plus the sample covariance of the ``v_k``
    over ``k`` (the model's share, estimated from the draws), so
    ``max_iter >= 2``. The draw-0 start is left out of the mean (it is far
    from the root, where the start's slope may be off). The fit always
    runs ``max_iter`` draws; ``converged`` says whether the last draw moved
    the estimate by less than one standard deviation.
    """
    t0 = time.perf_counter()
    names = tuple(initial)
    if not names:
        raise InputError("calibrate: give at least one parameter in initial.")
    bounds = dict(bounds or {})
    unknown = set(bounds) - set(names)
    if unknown:
        raise InputError(f"calibrate: bounds for {sorted(unknown)} which are not in initial.")
    transforms = [_transform(bounds.get(k), float(initial[k])) for k in names]
    for k, tr in zip(names, transforms, strict=True):
        if not tr.contains(float(initial[k])):
            raise InputError(f"calibrate: initial {k} = {initial[k]} lies outside its bounds {tr}.")
    if mode not in ("auto", "forward", "reverse"):
        raise InputError(f"calibrate: mode must be 'auto', 'forward' or 'reverse', got {mode!r}.")
    if method not in ("optax", "gauss-newton", "pooled"):
        raise InputError(
            f"calibrate: method must be 'optax', 'gauss-newton' or 'pooled', got {method!r}."
        )
    if method != "optax" and optimizer is not None:
        raise InputError(f"calibrate: method={method!r} takes no optimizer; drop one of them.")
    if method == "pooled" and (sigma is None or std_tol is not None or jacobian != "each"):
        raise InputError(
            "calibrate: method='pooled' needs sigma (the measurement's standard error) and takes "
            "no std_tol or jacobian (it keeps the start's Jacobian and runs max_iter draws)."
        )
    if method == "pooled" and not (isinstance(max_iter, int) and max_iter >= 2):
        raise InputError(
            f"calibrate: method='pooled' needs max_iter >= 2 draws (the spread of the draws "
            f"gives the model's share of the uncertainty), got {max_iter!r}."
        )
    if jacobian not in ("each", "first"):
        raise InputError(f"calibrate: jacobian must be 'each' or 'first', got {jacobian!r}.")
    if jacobian != "each" and method != "gauss-newton":
        raise InputError(f"calibrate: jacobian={jacobian!r} needs method='gauss-newton'.")
    if std_tol is not None and not (method == "gauss-newton" and float(std_tol) > 0):
        raise InputError(
            f"calibrate: std_tol (got {std_tol!r}) must be > 0 and needs method='gauss-newton'."
        )
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
        raise InputError(f"calibrate: max_iter must be a positive integer, got {max_iter!r}.")
    measured_np = np.asarray(measured, float)
    if measured_np.size == 0 or not np.all(np.isfinite(measured_np)):
        raise InputError(
            "calibrate: measured contains NaN or inf (or is empty); give finite measurements."
        )
    if sigma is not None and not (
        np.all(np.isfinite(np.asarray(sigma, float))) and np.all(np.asarray(sigma, float) > 0)
    ):
        raise InputError(f"calibrate: sigma must be > 0 and finite, got {sigma!r}.")
    measured = jnp.asarray(measured)
    sigma_given = sigma is not None
    if sigma is None:
        sigma = jnp.sqrt(jnp.mean(measured**2))
        if not float(sigma) > 0:
            sigma = jnp.asarray(1.0, measured.dtype)
    sigma = jnp.broadcast_to(jnp.asarray(sigma, measured.dtype), measured.shape)
    dtype = measured.dtype

    def physical(u):
        return {
            k: tr.forward(u[i]) for i, (k, tr) in enumerate(zip(names, transforms, strict=True))
        }

    def residuals_of(p: dict, draw: int | None = None):
        pred = jnp.asarray(model(p) if draw is None else model(p, draw))
        if pred.shape != measured.shape:
            raise InputError(
                f"calibrate: model returned shape {pred.shape}, measured has {measured.shape}."
            )
        return (pred - measured) / sigma

    def residuals_u(u, draw: int | None = 0 if method == "pooled" else None):
        return residuals_of(physical(u), draw).ravel()

    def plain_loss(u):
        r = residuals_u(u)
        return 0.5 * jnp.sum(r**2)

    pairs = zip(names, transforms, strict=True)
    u = jnp.asarray([tr.inverse(float(initial[k])) for k, tr in pairs], dtype)
    forward = mode == "forward" or (
        mode == "auto" and len(names) <= FORWARD_MAX and _supports_forward(residuals_u, u)
    )

    atol = 100 * float(jnp.finfo(dtype).eps) if atol is None else float(atol)
    m = int(measured.size)
    stop = _Stop(m, atol, rtol, gtol, std_tol, int(max_iter))

    def as_floats(u):
        return {k: float(v) for k, v in physical(u).items()}

    if method in ("pooled", "gauss-newton"):
        if method == "pooled":
            u, r, cov_u, losses, history, it, converged = _pooled(
                residuals_u, u, forward, stop, as_floats, callback
            )
        else:
            u, r, jac, losses, history, it, converged = _gauss_newton(
                residuals_u, u, forward, stop, sigma_given, as_floats, callback,
                jacobian == "first",
            )  # fmt: skip
            cov_u = _covariance(jac, losses[-1], sigma_given)  # from the last Jacobian in u
        # Covariance in p: C_p = D C_u D, D = dp/du.
        d = np.asarray(jax.jacfwd(lambda v: jnp.stack(list(physical(v).values())))(u), np.float64)
        cov = d @ cov_u @ d.T
        p_opt = physical(u)
        r = r.reshape(measured.shape)
    else:
        u, losses, history, it, converged = _optax_loop(
            residuals_u, plain_loss, u, forward, optimizer, stop, as_floats, callback
        )
        p_opt = physical(u)
        r = residuals_of(p_opt)
        losses.append(float(0.5 * jnp.sum(r**2)))
        cov = _gauss_newton_covariance(
            residuals_of, p_opt, names, losses[-1], r.size, sigma_given=sigma_given,
            forward=forward,
        )  # fmt: skip
    std = {k: float(np.sqrt(max(cov[i, i], 0.0))) for i, k in enumerate(names)}
    return Calibration(
        params={k: float(v) for k, v in p_opt.items()},
        std=std,
        covariance=cov,
        names=names,
        loss_history=np.asarray(losses),
        param_history=np.asarray([[h[k] for k in names] for h in history]),
        residuals=np.asarray(r),
        iterations=it,
        converged=converged,
        wall_s=time.perf_counter() - t0,
    )


@dataclasses.dataclass(frozen=True)
class _Stop:
    """The stopping tests of :func:`calibrate` (see its arguments)."""

    m: int
    atol: float
    rtol: float
    gtol: float
    std_tol: float | None
    max_iter: int

    def fits(self, loss: float) -> bool:
        return bool(np.sqrt(2.0 * loss / self.m) <= self.atol)

    def small(self, step, u) -> bool:
        return bool(np.all(np.abs(step) <= self.rtol * np.maximum(np.abs(u), 1.0)))


def _non_finite(it: int, where: dict):
    return FloatingPointError(
        f"calibrate: the loss or parameters became non-finite at iteration {it} (from "
        f"{where}); check the model at these values or tighten the bounds."
    )


def _optax_loop(residuals_u, plain_loss, u, forward, optimizer, stop, as_floats, callback):
    """``optimizer`` steps on the loss; returns ``(u, losses, history, iterations, converged)``."""
    if forward:
        # dL/du = J^T r with the Jacobian J from one batched forward-mode pass
        # (n tangents): for a few parameters this is cheaper to run and to compile
        # than reverse mode, and needs no memory for the trajectory.
        loss = jax.custom_vjp(plain_loss)

        def loss_fwd(u):
            r, jac = _value_and_jacfwd(residuals_u, u)
            return 0.5 * jnp.sum(r**2), jac.T @ r

        loss.defvjp(loss_fwd, lambda grad, ct: (ct * grad,))
    else:
        loss = plain_loss

    opt = optimizer if optimizer is not None else optax.lbfgs()
    opt_state = opt.init(u)
    value_and_grad = optax.value_and_grad_from_state(loss)

    def iterate(u, opt_state):
        value, grad = value_and_grad(u, state=opt_state)
        updates, opt_state = opt.update(grad, opt_state, u, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(u, updates), opt_state, value, grad

    # Give the initial state the types of an updated one (optax starts some leaves
    # weakly typed), so the first step's compilation serves all the others.
    shapes = jax.eval_shape(iterate, u, opt_state)[1]
    opt_state = jax.tree.map(lambda x, s: jnp.asarray(x, s.dtype), opt_state, shapes)
    iterate = jit(iterate)

    losses, history = [], [as_floats(u)]
    converged = False
    it = 0
    for it in range(1, stop.max_iter + 1):
        u_new, opt_state, value, grad = iterate(u, opt_state)
        value = float(value)
        if not np.isfinite(value) or not np.all(np.isfinite(np.asarray(u_new))):
            raise _non_finite(it, history[-1])
        losses.append(value)
        step = np.asarray(u_new) - np.asarray(u)
        u = u_new
        history.append(as_floats(u))
        if callback is not None:
            callback(it, history[-1], value)
        flat = len(losses) > 1 and abs(losses[-2] - losses[-1]) <= stop.rtol * max(
            losses[-2], 1e-300
        )
        small = stop.small(step, np.asarray(u))
        if stop.fits(value) or float(jnp.linalg.norm(grad)) <= stop.gtol or (small and flat):
            converged = True
            break
    return u, losses, history, it, converged


def _value_and_jacfwd(f, x):
    """``f(x)`` and its Jacobian ``(m, n)`` from ``n`` batched JVPs."""
    push = functools.partial(jax.jvp, f, (x,))
    basis = jnp.eye(x.size, dtype=x.dtype)
    y, jac = jax.vmap(lambda t: push((t,)), out_axes=(None, 1))(basis)
    return y, jac


def _value_and_jacobian(f, forward: bool):
    """``v -> (f(v), df/dv)`` compiled, in forward mode (:func:`_value_and_jacfwd`) or reverse."""
    if forward:
        return jit(lambda v: _value_and_jacfwd(f, v))
    return jit(lambda v: (f(v), jax.jacrev(f)(v)))


def _supports_forward(f, x) -> bool:
    """Whether ``f`` can be differentiated in forward mode (traced, not run).

    Reverse-only pieces (a ``jax.custom_vjp``, e.g. diffrax's adjoint in the
    adaptive rotation solvers ``"tsit5"``/``"dopri5"``) refuse ``jax.jvp``.
    """
    try:
        jax.eval_shape(lambda x: _value_and_jacfwd(f, x), x)
    except TypeError:  # JAX refuses jvp of a custom_vjp with a TypeError
        return False  # (any other TypeError surfaces again in reverse mode)
    return True


def _gauss_newton(residuals_u, u, forward, stop, sigma_given, as_floats, callback, chord=False):
    """Damped Gauss-Newton (Levenberg-Marquardt) in ``u``.

    One model evaluation (residuals and Jacobian; residuals only after the
    start if ``chord``) per iteration. A step that raises the loss is refused
    and retried with more damping (``lambda`` times 10), unless the noise
    test of ``std_tol`` accepts it; an accepted one lowers the damping
    (divided by 10, to zero below 1e-6). Returns ``(u, r, J, losses, history,
    iterations, converged)`` at the last accepted point.
    """
    evaluate = _value_and_jacobian(residuals_u, forward)
    values = jit(residuals_u)
    # Inside the noise: with sigma given, residuals of pure noise have RMS 1.
    noise_loss = 0.5 * stop.m if (sigma_given and stop.std_tol is not None) else -np.inf

    def at(v, it, jac=None):
        if jac is None:
            r, jac = (np.asarray(x, np.float64) for x in evaluate(v))
        else:
            r = np.asarray(values(v), np.float64)
        loss = 0.5 * float(r @ r)
        if not (np.isfinite(loss) and np.all(np.isfinite(jac))):
            raise _non_finite(it, as_floats(v))
        return r, jac, loss

    r, jac, loss = at(u, 0)
    losses, history = [loss], [as_floats(u)]
    lam, converged, it = 0.0, False, 0
    while it < stop.max_iter:
        h, g = jac.T @ jac, jac.T @ r
        if stop.fits(loss) or float(np.linalg.norm(g)) <= stop.gtol:
            converged = True
            break
        du = -np.linalg.pinv(h + lam * np.diag(np.diag(h))) @ g
        u_np = np.asarray(u, np.float64)
        if stop.std_tol is not None:
            # The damped step: after refused trials, a step that has shrunk inside
            # the noise ends the fit (no trial that small can be told apart).
            std_u = np.sqrt(np.maximum(np.diag(_covariance(jac, loss, sigma_given)), 0.0))
            inside = np.all(np.abs(du) <= stop.std_tol * std_u)
        else:
            inside = False
        if inside or stop.small(du, u_np):
            converged = True
            break
        it += 1
        trial = jnp.asarray(u_np + du, u.dtype)
        r_new, jac_new, loss_new = at(trial, it, jac if chord else None)
        if loss_new > max(loss, noise_loss):
            lam = max(10.0 * lam, 1e-3)
            continue
        u, r, jac, loss = trial, r_new, jac_new, loss_new
        lam = lam / 10.0 if lam > 1e-6 else 0.0
        losses.append(loss)
        history.append(as_floats(u))
        if callback is not None:
            callback(it, history[-1], loss)
    return u, r, jac, losses, history, it, converged


def _pooled(residuals_u, u, forward, stop, as_floats, callback):
    """Stochastic approximation with averaging (``method="pooled"`` of :func:`calibrate`).

    Returns ``(u, r, C_u, losses, history, iterations, converged)``: the mean
    ``u`` of the draws' roots, the pooled residuals there, its covariance, and
    per draw the pooled loss and estimate.
    """
    evaluate = _value_and_jacobian(functools.partial(residuals_u, draw=0), forward)
    r0, jac = (np.asarray(x, np.float64) for x in evaluate(u))
    if not np.all(np.isfinite(r0)) or not np.all(np.isfinite(jac)):
        raise _non_finite(0, as_floats(u))
    dtype = u.dtype
    pinv = np.linalg.pinv(jac)
    u0 = np.asarray(u, np.float64)
    losses, history = [0.5 * float(r0 @ r0)], [as_floats(u)]
    point = u0 - pinv @ r0
    points, values, roots = [], [], []
    est, r_hat, step = u0, r0, np.zeros_like(u0)
    for k in range(1, stop.max_iter + 1):
        r_k = np.asarray(residuals_u(jnp.asarray(point, dtype), draw=k), np.float64)
        if not np.all(np.isfinite(r_k)):
            raise _non_finite(k, as_floats(jnp.asarray(point, dtype)))
        points.append(point)
        values.append(r_k)
        roots.append(point - pinv @ r_k)
        new = np.mean(roots, axis=0)
        step, est = new - est, new
        # The pooled model at the estimate: each draw's residuals carried there
        # along the start's slope, averaged.
        r_hat = np.mean([r + jac @ (est - p) for r, p in zip(values, points, strict=True)], axis=0)
        losses.append(0.5 * float(r_hat @ r_hat))
        history.append(as_floats(jnp.asarray(est, dtype)))
        if callback is not None:
            callback(k, history[-1], losses[-1])
        point = est
    cov = np.linalg.pinv(jac.T @ jac) + np.cov(np.asarray(roots).T, ddof=1).reshape(
        (u0.size, u0.size)
    ) / len(roots)
    converged = bool(np.all(np.abs(step) <= np.sqrt(np.maximum(np.diag(cov), 0.0))))
    return jnp.asarray(est, dtype), r_hat, cov, losses, history, stop.max_iter, converged


def _covariance(jac, loss: float, sigma_given: bool) -> np.ndarray:
    """``s^2 (J^T J)^-1`` (pseudo-inverse if singular), ``s^2 = 2 L / (m - n)`` without sigma."""
    jac = np.asarray(jac, np.float64)
    m, n = jac.shape
    s2 = 2.0 * loss / (m - n) if (not sigma_given and m > n) else 1.0
    return s2 * np.linalg.pinv(jac.T @ jac)


def _gauss_newton_covariance(residuals_of, p_opt, names, loss, m, *, sigma_given, forward=True):
    """``s^2 (J^T J)^-1`` with ``J = d r / d p`` at the optimum (pseudo-inverse if singular)."""
    vec = jnp.stack([p_opt[k] for k in names])

    def r_of(v):
        return residuals_of({k: v[i] for i, k in enumerate(names)}).ravel()

    jacobian = (lambda v: _value_and_jacfwd(r_of, v)[1]) if forward else jax.jacrev(r_of)
    return _covariance(jit(jacobian)(vec), loss, sigma_given)


def finite_difference_model(batched_model: Callable[[dict], jax.Array], rel_step: float = 0.1):
    """A model whose derivative is a central difference of ``batched_model``.

    For outcomes whose pathwise derivative is useless: means over an ensemble
    of chaotic or stick-slip realizations (see :func:`jaxdem.repose_case`).
    Each realization's outcome is a staircase in the parameters, so its
    ``jax.grad`` is zero or huge; the ensemble mean is smooth only on scales
    larger than its steps, and a difference over a finite step sees that.

    Args:
        batched_model: ``batched_model(params, *inputs) -> (K, ...)`` for
            ``params`` a dict of ``(K,)`` arrays: K parameter sets evaluated
            in one call (e.g. one :class:`jaxdem.Ensemble` of K x members).
            ``inputs`` (none by default) are passed through unchanged and not
            differentiated: the random initial states of one draw, so that
            one compilation serves every draw of a stochastic model.
        rel_step: the step of parameter ``p_i`` is ``rel_step * |p_i|``
            (``rel_step`` where ``p_i = 0``).

    Returns:
        ``model(params, *inputs) -> (...)`` for a dict of scalars. Its JVP
        (in ``params``) evaluates
        ``batched_model`` once at ``2 n + 1`` parameter sets (``p`` and
        ``p +- h_i e_i`` for the n parameters) and returns
        ``sum_i t_i (f(p + h_i e_i) - f(p - h_i e_i)) / (2 h_i)``; reverse
        mode transposes that linear map. Works with :func:`jaxdem.calibrate`
        in either mode.
    """
    if not rel_step > 0:
        raise InputError(f"finite_difference_model: rel_step must be > 0, got {rel_step!r}.")

    def one(p: dict, *inputs):
        batch = {k: jnp.reshape(v, (1,)) for k, v in p.items()}
        return batched_model(batch, *inputs)[0]

    model = jax.custom_jvp(one)

    @model.defjvp
    def _jvp(primals, tangents):
        (p, *inputs), (t, *_) = primals, tangents
        names = list(p)
        n = len(names)
        vec = jnp.stack([jnp.asarray(p[k]) for k in names])
        h = rel_step * jnp.where(vec == 0, 1.0, jnp.abs(vec))
        shifts = jnp.concatenate([jnp.zeros((1, n), vec.dtype), jnp.diag(h), -jnp.diag(h)])
        points = vec[None, :] + shifts  # (2n + 1, n): p, p + h_i e_i, p - h_i e_i
        out = batched_model({k: points[:, i] for i, k in enumerate(names)}, *inputs)
        slopes = (out[1 : n + 1] - out[n + 1 :]) / h.reshape((n,) + (1,) * (out.ndim - 1))
        tan = jnp.stack([jnp.asarray(t[k], vec.dtype) for k in names])
        return out[0], jnp.tensordot(tan, slopes, axes=1) / 2

    return model
