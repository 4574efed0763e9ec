"""Small helpers for vectors stored component-first: shape ``(3, ...)``.

The hot path keeps x, y, z as the leading axis so the particle axis is the
minor (contiguous) one: measured on XLA's CPU backend this layout is ~2.5x
faster than ``(..., 3)``.
"""

from __future__ import annotations

import jax.numpy as jnp


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return jnp.stack(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def norm_sq(a):
    return dot(a, a)


def safe_norm(a):
    """``|a|`` with a finite (zero) gradient at ``a = 0`` (double-``where``)."""
    sq = norm_sq(a)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def safe_div(num, den):
    """``num / den`` where ``den != 0``, else 0, NaN-free in value and gradient."""
    nonzero = den != 0
    return jnp.where(nonzero, num / jnp.where(nonzero, den, 1.0), 0.0)


def project_tangent(v, n):
    """Component of ``v`` perpendicular to the unit vector ``n``."""
    return v - dot(v, n) * n


def rotate_about(v, n, angle):
    """Rotate ``v`` (perpendicular to unit ``n``) about ``n`` by ``angle`` [rad]."""
    return v * jnp.cos(angle) + cross(n, v) * jnp.sin(angle)
