"""Bulk shape of a rubble pile: its largest remnant and the equivalent ellipsoid.

The analysis of Marohnic et al. (2023, Sects. 4.1-4.2) on one state, in
float64 NumPy on the host:

1. **Largest remnant.** Friends of friends: two spheres are linked when their
   surfaces are within ``gap`` (``|x_i - x_j| <= s_i + s_j + gap``), and the
   members of one rigid aggregate are always linked. The largest connected
   group by mass is the remnant, so shed grains are not counted.
2. **Equivalent ellipsoid.** The uniform ellipsoid of the remnant's mass ``M``
   and inertia tensor (members as solid spheres, about the remnant's centre of
   mass). Its principal moments ``I_1 <= I_2 <= I_3`` give the semi-axes
   ``a^2 = 5 (I_2 + I_3 - I_1) / (2 M)`` (and cyclically), ``a >= b >= c``;
   the bulk radius is ``R = (a b c)^(1/3)`` and the bulk density
   ``M / (4/3 pi a b c)``.
3. **Spin.** ``omega = I^-1 L`` with ``L`` the remnant's angular momentum
   about its centre of mass (orbital terms of the members plus their own
   spins); the period is ``2 pi / |omega|``, and the nominal critical period
   of a fluid body of the bulk density ``P_crit = sqrt(3 pi / (G rho_bulk))``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._errors import InputError
from ..gravity.field import G_SI
from ..physics.bodies import mass_properties

__all__ = ["BulkShape", "bulk_shape", "friends_of_friends", "ellipsoid_axes"]


DEFAULT_GAP = 0.1  # in units of the mean sphere radius


def friends_of_friends(pos, radius, gap: float, body=None) -> np.ndarray:
    """Group labels ``(N,)``, ``0 .. K-1``, of spheres linked by surfaces within ``gap``.

    ``body`` ``(N,)`` (optional) links the members of each rigid aggregate.
    Uses a k-d tree (``scipy.spatial.cKDTree``): ``O(N log N)``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pos = np.asarray(pos, np.float64)
    radius = np.broadcast_to(np.asarray(radius, np.float64), (pos.shape[0],))
    n = pos.shape[0]
    pairs = cKDTree(pos).query_pairs(2.0 * float(radius.max()) + gap, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        close = np.linalg.norm(pos[i] - pos[j], axis=1) <= radius[i] + radius[j] + gap
        i, j = i[close], j[close]
    else:
        i = j = np.zeros(0, np.int64)
    if body is not None:
        body = np.asarray(body)
        first = np.unique(body, return_index=True)[1][body]  # each member -> its body's first
        i, j = np.concatenate([i, np.arange(n)]), np.concatenate([j, first])
    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def ellipsoid_axes(moments, mass: float) -> np.ndarray:
    """Semi-axes ``(a, b, c)``, descending, of the uniform ellipsoid with principal
    moments ``moments`` (ascending) and ``mass``."""
    i1, i2, i3 = np.sort(np.asarray(moments, np.float64))
    sq = 2.5 / mass * np.array([i2 + i3 - i1, i1 + i3 - i2, i1 + i2 - i3])
    return np.sqrt(np.maximum(sq, 0.0))


@dataclasses.dataclass(frozen=True)
class BulkShape:
    """The largest remnant of a pile and its equivalent ellipsoid (SI units).

    Attributes:
        members: indices ``(K,)`` of the remnant's spheres.
        n_spheres, n_bodies: spheres and rigid bodies (an aggregate counts once).
        mass: ``M`` [kg]; ``mass_fraction``: of the whole system.
        com, velocity: centre of mass and its velocity ``(3,)``.
        inertia: tensor ``(3, 3)`` about the centre of mass [kg m^2].
        axes: semi-axes ``(a, b, c)``, ``a >= b >= c`` [m]; ``directions``:
            ``(3, 3)``, column ``k`` the direction of axis ``k`` (the axis of
            largest moment is column 2).
        bulk_radius: ``(a b c)^(1/3)`` [m]; ``bulk_density``: ``M / (4/3 pi abc)``.
        spin: ``omega = I^-1 L`` ``(3,)`` [rad/s]; ``period``: ``2 pi / |omega|``
            [s] (``inf`` at rest); ``critical_period``: ``sqrt(3 pi / (G rho))``.
        angular_momentum: ``L`` about the centre of mass ``(3,)`` [kg m^2/s].
    """

    members: np.ndarray
    n_spheres: int
    n_bodies: int
    mass: float
    mass_fraction: float
    com: np.ndarray
    velocity: np.ndarray
    inertia: np.ndarray
    axes: np.ndarray
    directions: np.ndarray
    bulk_radius: float
    bulk_density: float
    spin: np.ndarray
    angular_momentum: np.ndarray
    period: float
    critical_period: float

    @property
    def spin_ratio(self) -> float:
        """``P / P_crit``: below 1 the pile spins faster than the nominal fluid limit."""
        return self.period / self.critical_period

    def summary(self) -> dict:
        """JSON-ready headline numbers."""
        a, b, c = (float(x) for x in self.axes)
        return {
            "n_spheres": self.n_spheres,
            "n_bodies": self.n_bodies,
            "mass_kg": self.mass,
            "mass_fraction": self.mass_fraction,
            "axes_m": [a, b, c],
            "bulk_radius_m": self.bulk_radius,
            "bulk_density_kg_m3": self.bulk_density,
            "period_s": self.period,
            "critical_period_s": self.critical_period,
        }


def _host(state):
    """Float64 NumPy arrays of a State (or of a Simulation's state)."""
    state = getattr(state, "state", state)
    pos = np.asarray(state.pos, np.float64)
    if getattr(state, "pos_lo", None) is not None:
        pos = pos + np.asarray(state.pos_lo, np.float64)
    if pos.ndim != 2:
        raise InputError(
            f"bulk_shape takes one state, got positions of shape {pos.shape}; "
            "for an ensemble, analyse each member (e.g. jd.Ensemble.member(i))."
        )
    body = None if state.bodies is None else np.asarray(state.body)
    return (
        pos,
        np.asarray(state.vel, np.float64),
        np.asarray(state.spin, np.float64),
        np.asarray(state.radius, np.float64),
        np.asarray(state.mass, np.float64),
        body,
    )


def bulk_shape(state, *, gap: float | None = None, G: float = G_SI) -> BulkShape:
    """Largest remnant, equivalent ellipsoid and spin of a pile (module docstring).

    Args:
        state: a :class:`jaxdem.State` or :class:`jaxdem.Simulation` (one
            realization; spheres or aggregates).
        gap: linking distance between sphere surfaces [m] (default: 0.1 mean
            sphere radii, so touching spheres and those parted by round-off
            belong together while a shed grain does not).
        G: gravitational constant (SI by default), for the critical period.
    """
    pos, vel, spin, radius, mass, body = _host(state)
    if pos.shape[0] == 0:
        raise InputError("bulk_shape: the state has no particles.")
    gap = DEFAULT_GAP * float(np.mean(radius)) if gap is None else float(gap)
    if not (math.isfinite(gap) and gap >= 0):
        raise InputError(f"bulk_shape: gap must be a finite length >= 0 [m], got {gap}.")
    labels = friends_of_friends(pos, radius, gap, body)
    group_mass = np.bincount(labels, mass)
    members = np.flatnonzero(labels == int(np.argmax(group_mass)))
    x, v, w, s, m = pos[members], vel[members], spin[members], radius[members], mass[members]
    mass_b, com_b, inertia_b = mass_properties(x, m, s, np.zeros(len(m), np.int64))
    total, com, inertia = float(mass_b[0]), com_b[0], inertia_b[0]
    v_com = m @ v / total
    d = x - com
    own = 0.4 * m * s**2
    ang = np.sum(m[:, None] * np.cross(d, v - v_com) + own[:, None] * w, axis=0)
    moments, vecs = np.linalg.eigh(inertia)
    axes = ellipsoid_axes(moments, total)
    volume = 4.0 / 3.0 * math.pi * float(np.prod(axes))
    rho = total / volume if volume > 0 else math.inf
    omega = np.linalg.solve(inertia, ang)
    rate = float(np.linalg.norm(omega))
    return BulkShape(
        members=members,
        n_spheres=len(members),
        n_bodies=len(members) if body is None else len(np.unique(body[members])),
        mass=total,
        mass_fraction=total / float(mass.sum()),
        com=com,
        velocity=v_com,
        inertia=inertia,
        axes=axes,
        directions=vecs,
        bulk_radius=float(np.prod(axes)) ** (1.0 / 3.0),
        bulk_density=rho,
        spin=omega,
        angular_momentum=ang,
        period=2.0 * math.pi / rate if rate > 0 else math.inf,
        critical_period=math.sqrt(3.0 * math.pi / (G * rho)),
    )
