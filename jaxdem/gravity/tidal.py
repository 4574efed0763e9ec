"""Tidal encounters in the pile's free-falling frame (Marohnic et al. 2023, Sect. 4.2).

A pile 10^5 times smaller than its distance from the planet cannot be
integrated in the planet's frame in float32: coordinates near 10^7 m are
rounded to about 1 m, far coarser than contact overlaps. The grains are
therefore integrated relative to a point ``R(t)`` that falls freely on the
pile's orbit, a Kepler hyperbola about the planet (mass ``M``) computed in
closed form (:func:`hyperbolic_orbit`, no integration error). In that frame a
grain at ``x`` feels the planet's field at ``R + x`` minus the frame's own
acceleration at ``R``:

    a_tid(x) = -G M [ (R + x) / |R + x|^3 - R / |R|^3 ].

Formed as written, the difference cancels catastrophically (``|x| / |R|`` ~
1e-5 leaves two float32 digits). :func:`tidal_acceleration` rewrites it
without cancellation,

    a_tid = -G M [ x / r^3 + R (|R|^3 - r^3) / (r^3 |R|^3) ],
    |R|^3 - r^3 = (|R| - r)(|R|^2 + |R| r + r^2),
    |R| - r = -(2 R.x + |x|^2) / (|R| + r),     r = |R + x|,

so it is accurate to the working precision at any ``|x| / |R|``. To first
order it is the tidal tensor ``G M / R^3 (3 R^ R^ - 1) x``: a dumbbell of
length ``d`` along ``R`` is stretched by ``2 G M d / R^3``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

__all__ = ["hyperbolic_orbit", "tidal_acceleration", "orbit_elements"]

_KEPLER_ITERATIONS = 40


def orbit_elements(GM, q, v_inf):
    """Semi-major axis magnitude ``|a| = GM / v_inf^2`` and eccentricity
    ``e = 1 + q v_inf^2 / GM`` of the hyperbola with pericentre ``q``."""
    a = GM / v_inf**2
    return a, 1.0 + q / a


def hyperbolic_orbit(GM, q, v_inf, t) -> tuple[Array, Array]:
    """Position and velocity ``(3,)`` on a hyperbolic Kepler orbit, ``t`` [s] after
    pericentre (negative before), in the orbital plane: pericentre on ``+x``,
    motion towards ``+y`` at pericentre.

    Solves ``e sinh H - H = n t`` (``n = sqrt(GM / |a|^3)``) by Newton's method
    from ``H = asinh(n t / e)`` (a fixed number of iterations, so it is
    differentiable and jit-friendly); then ``x = |a| (e - cosh H)``,
    ``y = |a| sqrt(e^2 - 1) sinh H``.
    """
    a, e = orbit_elements(GM, q, v_inf)
    n = jnp.sqrt(GM / a**3)
    mean = n * t
    h = jnp.arcsinh(mean / e)
    for _ in range(_KEPLER_ITERATIONS):
        h = h - (e * jnp.sinh(h) - h - mean) / (e * jnp.cosh(h) - 1.0)
    b = a * jnp.sqrt(e * e - 1.0)
    rate = n / (e * jnp.cosh(h) - 1.0)
    zero = jnp.zeros_like(h)
    pos = jnp.stack([a * (e - jnp.cosh(h)), b * jnp.sinh(h), zero])
    vel = jnp.stack([-a * jnp.sinh(h) * rate, b * jnp.cosh(h) * rate, zero])
    return pos, vel


def tidal_acceleration(x: Array, R: Array, GM) -> Array:
    """``(N, 3)`` tidal accelerations at offsets ``x`` ``(N, 3)`` from the frame's
    point ``R`` ``(3,)`` (planet at the origin), without cancellation."""
    big = jnp.sqrt(jnp.sum(R * R))
    rvec = R + x
    r = jnp.sqrt(jnp.sum(rvec * rvec, axis=-1))
    dr = -(2.0 * (x @ R) + jnp.sum(x * x, axis=-1)) / (big + r)  # |R| - r
    cubes = dr * (big * big + big * r + r * r)  # |R|^3 - r^3
    r3 = r**3
    # (cubes / r^3) / |R|^3 in that order: r^3 |R|^3 ~ 1e41 would overflow float32.
    return -GM * (x / r3[:, None] + R * ((cubes / r3) / big**3)[:, None])
