"""3-vectors as three separate arrays, for the hot path.

A :class:`V3` holds ``x, y, z`` as separate arrays of any (equal) shape, so
every operation of the contact law is elementwise on ``(K, N)`` arrays with
the particle axis minor. Measured on XLA's CPU backend this layout fuses into
a few large loops, while ``(3, K, N)`` stacks split into many small fusions
joined by concatenates and ``(K, N, 3)`` is slower still.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.tree_util.register_pytree_node_class
class V3:
    """A 3-vector field with components ``x``, ``y``, ``z`` (arrays of one shape)."""

    __slots__ = ("x", "y", "z")

    def __init__(self, x, y, z):
        self.x, self.y, self.z = x, y, z

    def tree_flatten(self):
        return (self.x, self.y, self.z), None

    @classmethod
    def tree_unflatten(cls, _, children):
        return cls(*children)

    @classmethod
    def from_array(cls, a, axis=0):
        """Split a stacked array along ``axis`` (of length 3)."""
        a = jnp.moveaxis(jnp.asarray(a), axis, 0)
        return cls(a[0], a[1], a[2])

    @classmethod
    def zeros(cls, shape, dtype):
        z = jnp.zeros(shape, dtype)
        return cls(z, z, z)

    def stack(self, axis=0):
        """The stacked array, components along ``axis``."""
        return jnp.stack([self.x, self.y, self.z], axis=axis)

    def __add__(self, o):
        return V3(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o):
        return V3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __neg__(self):
        return V3(-self.x, -self.y, -self.z)

    def __mul__(self, s):
        return V3(self.x * s, self.y * s, self.z * s)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return V3(self.x / s, self.y / s, self.z / s)

    def map(self, f):
        return V3(f(self.x), f(self.y), f(self.z))

    def __repr__(self):
        return f"V3(shape={jnp.shape(self.x)})"


def dot(a: V3, b: V3):
    return a.x * b.x + a.y * b.y + a.z * b.z


def cross(a: V3, b: V3) -> V3:
    return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def norm_sq(a: V3):
    return dot(a, a)


def safe_sqrt(x):
    """``sqrt(x)`` for ``x >= 0``, with a zero (not infinite) derivative at 0 (double-``where``).

    Finite in forward and reverse mode alike: plain ``sqrt`` gives
    ``0.5 / sqrt(0) * 0 = NaN`` when a zero tangent passes through it.
    """
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(a: V3):
    """``|a|`` with a finite (zero) gradient at ``a = 0`` (double-``where``)."""
    return safe_sqrt(norm_sq(a))


def safe_div(num, den):
    """``num / den`` where ``den != 0``, else 0, NaN-free in value and gradient."""
    nonzero = den != 0
    return jnp.where(nonzero, num / jnp.where(nonzero, den, 1.0), 0.0)


def where(cond, a: V3, b: V3) -> V3:
    return V3(jnp.where(cond, a.x, b.x), jnp.where(cond, a.y, b.y), jnp.where(cond, a.z, b.z))


def project_tangent(v: V3, n: V3) -> V3:
    """Component of ``v`` perpendicular to the unit vector ``n``."""
    return v - n * dot(v, n)


def total(a: V3, axis) -> V3:
    return a.map(lambda c: jnp.sum(c, axis=axis))
