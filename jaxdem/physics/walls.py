"""Walls: infinite planes, boxes made of planes, and prescribed wall motion.

A wall is a half-space boundary: particles live on the side its unit
``normal`` points to. It moves rigidly with a prescribed sinusoidal
displacement ``amplitude * sin(omega t + phase)`` (zero amplitude: fixed).
Walls use the same contact law as particle pairs, with the wall taken as a
neighbour of infinite mass and radius (docs/model.md) and their own
:class:`~jaxdem.Material`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._errors import InputError
from .material import Material

__all__ = ["Walls", "plane", "box", "no_walls"]


def _as_float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class Walls(eqx.Module):
    """A set of ``W`` planar walls (all leaves have leading axis ``W``).

    Attributes:
        point: ``(W, 3)`` a point on each plane at ``t = 0`` [m].
        normal: ``(W, 3)`` unit normals pointing into the particles' side.
        amplitude: ``(W, 3)`` displacement amplitude of the oscillation [m].
        omega: ``(W,)`` angular frequency [rad/s].
        phase: ``(W,)`` phase [rad].
        material: :class:`Material` with ``(W,)`` leaves (wall-particle law).
    """

    point: Array = eqx.field(converter=_as_float)
    normal: Array = eqx.field(converter=_as_float)
    amplitude: Array = eqx.field(converter=_as_float)
    omega: Array = eqx.field(converter=_as_float)
    phase: Array = eqx.field(converter=_as_float)
    material: Material

    @property
    def count(self) -> int:
        return self.point.shape[0]

    def position(self, t) -> Array:
        """``(W, 3)`` reference point of each wall at time ``t``."""
        return self.point + self.amplitude * jnp.sin(self.omega * t + self.phase)[:, None]

    def velocity(self, t) -> Array:
        """``(W, 3)`` velocity of each wall at time ``t`` [m/s]."""
        return self.amplitude * (self.omega * jnp.cos(self.omega * t + self.phase))[:, None]

    def oscillating(self, amplitude, omega, phase=0.0) -> Walls:
        """The same walls, all shaken together by ``amplitude sin(omega t + phase)``.

        ``amplitude`` is a 3-vector [m] (e.g. ``(0, 0, 0.01)`` for vertical shaking).
        """
        amp = np.asarray(amplitude, float)
        if amp.shape != (3,) or not np.all(np.isfinite(amp)):
            raise InputError(
                f"oscillating: amplitude must be a finite 3-vector [m], got {amplitude!r}."
            )
        for name, value in (("omega", omega), ("phase", phase)):
            if not (np.ndim(value) == 0 and np.isfinite(float(value))):
                raise InputError(f"oscillating: {name} must be a finite number, got {value!r}.")
        if float(omega) < 0:
            raise InputError(f"oscillating: omega must be >= 0 [rad/s], got {omega}.")
        w = self.count
        amp = jnp.broadcast_to(_as_float(amplitude), (w, 3))
        return eqx.tree_at(
            lambda s: (s.amplitude, s.omega, s.phase),
            self,
            (amp, jnp.full((w,), omega, amp.dtype), jnp.full((w,), phase, amp.dtype)),
        )

    def __add__(self, other: Walls) -> Walls:
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), self, other)


def _stack_material(material: Material, w: int) -> Material:
    return jax.tree.map(
        lambda x: jnp.broadcast_to(x, (w,) + jnp.shape(x)[1:]) if jnp.ndim(x) == 0 else x, material
    )


def plane(point, normal, material: Material) -> Walls:
    """One infinite plane through ``point`` with ``normal`` facing the particles."""
    n = np.asarray(normal, dtype=float)
    p = np.asarray(point, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(f"plane: point must be a finite 3-vector [m], got {point!r}.")
    if n.shape != (3,) or not np.all(np.isfinite(n)):
        raise InputError(f"plane: normal must be a finite 3-vector, got {normal!r}.")
    norm = np.linalg.norm(n)
    if not norm > 0:
        raise InputError(f"plane: normal {normal} has zero length; give a nonzero 3-vector.")
    if not isinstance(material, Material):
        raise InputError(
            f"plane: material must be a jaxdem.Material, got {type(material).__name__}."
        )
    return Walls(
        point=p[None],
        normal=(n / norm)[None],
        amplitude=jnp.zeros((1, 3)),
        omega=jnp.zeros((1,)),
        phase=jnp.zeros((1,)),
        material=_stack_material(material, 1),
    )


def box(lo, hi, material: Material, *, open_top: bool = True) -> Walls:
    """Axis-aligned box ``lo <= x <= hi`` made of 5 (open top) or 6 planes.

    The top (``z = hi[2]``) is left out when ``open_top`` is true, so ``hi[2]``
    only matters for a closed box.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise InputError(f"box: need 3-vectors with hi > lo componentwise, got lo={lo}, hi={hi}.")
    walls = [
        plane(lo, (0, 0, 1), material),  # floor first
        plane(lo, (1, 0, 0), material),
        plane(hi, (-1, 0, 0), material),
        plane(lo, (0, 1, 0), material),
        plane(hi, (0, -1, 0), material),
    ]
    if not open_top:
        walls.append(plane(hi, (0, 0, -1), material))
    out = walls[0]
    for w in walls[1:]:
        out = out + w
    return out


def no_walls(material: Material | None = None) -> Walls:
    """An empty wall set (free space)."""
    material = material if material is not None else Material(k_n=1.0)
    return Walls(
        point=jnp.zeros((0, 3)),
        normal=jnp.zeros((0, 3)),
        amplitude=jnp.zeros((0, 3)),
        omega=jnp.zeros((0,)),
        phase=jnp.zeros((0,)),
        material=jax.tree.map(lambda x: jnp.zeros((0,), jnp.asarray(x).dtype), material),
    )
