"""Contact-law parameters (a differentiable pytree) and the damping rule.

Every physical number is an array leaf, so a :class:`Material` can be
differentiated, vmapped over and calibrated. Which *model* is used (friction
rule, rolling on/off) is static structure and lives in
:class:`jaxdem.ContactModel`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError

__all__ = ["Material", "damping_coefficient", "damping_factor", "contact_duration"]


def _leaf(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class Material(eqx.Module):
    """Soft-sphere spring-dashpot-slider parameters (docs/model.md).

    Attributes (SI units; scalars, or arrays of shape ``(W,)`` for walls):
        k_n: normal spring constant [N/m].
        e_n: normal coefficient of restitution, in (0, 1].
        k_t: tangential spring constant [N/m]; default ``2/7 k_n``.
        e_t: tangential restitution in (0, 1] (1 means no tangential damping).
        mu_s: static (Coulomb) friction coefficient.
        mu_r: rolling friction coefficient (0 disables rolling resistance).
        mu_t: twisting friction coefficient (0 disables twisting resistance).
        beta: shape parameter of the rolling/twisting spring model
            (Zhang et al. 2017, Icarus 294:98), default 0.5.
    """

    k_n: Array = eqx.field(converter=_leaf)
    e_n: Array = eqx.field(converter=_leaf)
    k_t: Array = eqx.field(converter=_leaf)
    e_t: Array = eqx.field(converter=_leaf)
    mu_s: Array = eqx.field(converter=_leaf)
    mu_r: Array = eqx.field(converter=_leaf)
    mu_t: Array = eqx.field(converter=_leaf)
    beta: Array = eqx.field(converter=_leaf)

    def __init__(
        self,
        k_n,
        e_n=0.5,
        *,
        k_t=None,
        e_t=1.0,
        mu_s=0.5,
        mu_r=0.0,
        mu_t=0.0,
        beta=0.5,
    ):
        self.k_n = k_n
        self.e_n = e_n
        if k_t is None:  # NumPy unless k_n is traced: a bad k_n is refused before any compile
            k_t = (2.0 / 7.0) * (k_n if isinstance(k_n, jax.Array) else np.asarray(k_n, float))
        self.k_t = k_t
        self.e_t = e_t
        self.mu_s = mu_s
        self.mu_r = mu_r
        self.mu_t = mu_t
        self.beta = beta

    def __check_init__(self):
        # Only concrete values can be checked; traced values pass through.
        for name in ("k_n", "k_t"):
            _check(getattr(self, name), lambda v: v > 0, f"{name} must be finite and > 0 [N/m]")
        for name in ("e_n", "e_t"):
            _check(
                getattr(self, name),
                lambda v: (v > 0) & (v <= 1),
                f"{name} must lie in (0, 1]; use e=1 for no damping",
            )
        for name in ("mu_s", "mu_r", "mu_t", "beta"):
            _check(getattr(self, name), lambda v: v >= 0, f"{name} must be finite and >= 0")


def _check(value, predicate, message):
    if isinstance(value, jax.core.Tracer):  # traced under jit/vmap/grad: cannot check
        return
    v = np.asarray(value)  # NumPy: checking compiles nothing
    if not (np.all(np.isfinite(v)) and np.all(predicate(v))):
        raise InputError(f"Material: {message} (got {value}).")


def damping_factor(e):
    """``-2 ln(e) / sqrt(pi^2 + ln(e)^2)``: ``C = factor * sqrt(k mu)``.

    Safe at ``e = 1`` (returns exactly 0 with a finite gradient).
    """
    log_e = jnp.log(e)
    return -2.0 * log_e / jnp.sqrt(math.pi**2 + log_e**2)


def damping_coefficient(k, e, reduced_mass):
    """Dashpot coefficient giving restitution ``e`` for a linear spring ``k``.

    ``C = -2 ln(e) sqrt(k mu / (pi^2 + ln(e)^2))`` (Schwartz et al. 2012, Eq. 3),
    in kg/s, for a pair of reduced mass ``mu`` [kg].
    """
    return damping_factor(e) * jnp.sqrt(k * reduced_mass)


def contact_duration(k, e, reduced_mass):
    """Duration ``tau = pi / sqrt(k/mu - (C/(2 mu))^2)`` [s] of a binary collision."""
    c = damping_coefficient(k, e, reduced_mass)
    return math.pi / jnp.sqrt(k / reduced_mass - (c / (2.0 * reduced_mass)) ** 2)
