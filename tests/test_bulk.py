"""Bulk shape of a pile (jaxdem.scenarios.bulk): largest remnant by friends of friends,
equivalent ellipsoid, spin and critical period, against closed forms."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

import jaxdem as jd
from jaxdem.scenarios.bulk import ellipsoid_axes, friends_of_friends

S = 1.0  # sphere radius [m]; lattice spacing 2 S (touching spheres)


def _lattice(a, b, c, spacing=2.0 * S):
    """Centres of a simple cubic lattice inside the ellipsoid (a, b, c) less one radius."""
    k = int(max(a, b, c) / spacing) + 1
    g = np.arange(-k, k + 1) * spacing
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    keep = (p[:, 0] / (a - S)) ** 2 + (p[:, 1] / (b - S)) ** 2 + (p[:, 2] / (c - S)) ** 2 <= 1
    return p[keep]


def _state(pos, vel=None, spin=None, radius=S, mass=1.0, body=None, bodies=None):
    n = len(pos)
    zero = np.zeros((n, 3))
    return types.SimpleNamespace(
        pos=np.asarray(pos, np.float64), pos_lo=None,
        vel=zero if vel is None else vel, spin=zero if spin is None else spin,
        radius=np.full(n, radius), mass=np.full(n, mass),
        body=np.arange(n) if body is None else body, bodies=bodies,
    )  # fmt: skip


def test_ellipsoid_axes_invert_the_uniform_ellipsoid():
    a, b, c, m = 3.0, 2.0, 0.5, 7.0
    moments = m / 5 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(ellipsoid_axes(moments, m), [a, b, c], rtol=1e-14)


@pytest.mark.parametrize("axes", [(12.0, 12.0, 12.0), (24.0, 16.0, 12.0)])
def test_lattice_ball_and_ellipsoid_give_their_axes(axes):
    """A simple cubic lattice (spacing 2 radii) of centres within one radius of an
    ellipsoid's surface gives its semi-axes to the lattice's resolution: within
    0.65 spacings (observed: 0.75-1.03 radii short, the lattice's ragged surface
    lying inside the ellipsoid), and the bulk density is the lattice's packing
    fraction pi / 6 of the solid density within 2% (observed 0.8% and 0.7%)."""
    pos = _lattice(*axes)
    rho_solid = 1.0 / (4.0 / 3.0 * math.pi * S**3)
    shape = jd.bulk_shape(_state(pos))
    assert shape.n_spheres == len(pos) and shape.mass_fraction == 1.0
    assert np.all(np.abs(shape.axes - np.asarray(axes)) < 0.65 * 2 * S), shape.axes
    assert np.all(np.diff(shape.axes) <= 0)
    assert abs(shape.bulk_density / (math.pi / 6 * rho_solid) - 1) < 0.02
    assert np.all(np.abs(shape.com) < 1e-9)
    assert math.isinf(shape.period)
    # the long axis is x, the short one z
    assert abs(shape.directions[0, 0]) == pytest.approx(1.0) or axes[0] == axes[2]


def test_rigid_rotation_gives_its_period(x64):
    """Members moving rigidly at omega give the period 2 pi / |omega| to round-off,
    whatever the axis, and the critical period from the bulk density."""
    pos = _lattice(10.0, 8.0, 6.0) + np.array([100.0, -50.0, 3.0])
    omega = np.array([0.3, -0.2, 0.5]) * 1e-3
    com = pos.mean(0)
    vel = np.cross(omega, pos - com) + np.array([1.0, 2.0, 3.0])
    spin = np.broadcast_to(omega, pos.shape)
    shape = jd.bulk_shape(_state(pos, vel, spin), G=1e-3)
    np.testing.assert_allclose(shape.spin, omega, rtol=1e-12)
    assert abs(shape.period / (2 * math.pi / np.linalg.norm(omega)) - 1) < 1e-12
    np.testing.assert_allclose(shape.velocity, [1.0, 2.0, 3.0], rtol=1e-12)
    assert shape.critical_period == pytest.approx(
        math.sqrt(3 * math.pi / (1e-3 * shape.bulk_density))
    )


def test_friends_of_friends_separates_two_clumps():
    big, small = _lattice(8.0, 8.0, 8.0), _lattice(5.0, 5.0, 5.0)
    far = np.concatenate([big, small + [30.0, 0, 0]])
    labels = friends_of_friends(far, S, 0.1)
    assert len(np.unique(labels)) == 2
    shape = jd.bulk_shape(_state(far))
    assert shape.n_spheres == len(big)
    assert shape.mass_fraction == pytest.approx(len(big) / len(far))
    # within the gap of each other: one group
    touching = np.concatenate([big, small + [big[:, 0].max() + small[:, 0].max() + 2.05, 0, 0]])
    assert len(np.unique(friends_of_friends(touching, S, 0.1))) == 1
    # a shed grain just beyond the gap is not part of the remnant
    shed = np.concatenate([big, [[big[:, 0].max() + 2.2, 0, 0]]])
    assert jd.bulk_shape(_state(shed), gap=0.1).n_spheres == len(big)


def test_aggregate_members_always_belong_together():
    """Members of one body count once as a body, with their mass, even when a
    member's surface is beyond the gap (members are linked by their body)."""
    pos = np.array([[0, 0, 0], [2, 0, 0], [10, 0, 0], [12.5, 0, 0], [30, 0, 0]], float)
    body = np.array([0, 0, 1, 1, 2])
    shape = jd.bulk_shape(_state(pos, body=body, bodies=object()))
    assert (shape.n_spheres, shape.n_bodies) == (2, 1)
    labels = friends_of_friends(pos, S, 0.1, body)
    assert labels[2] == labels[3] and labels[0] == labels[1] and labels[0] != labels[2]


def test_bulk_shape_of_a_simulation_with_aggregates():
    """On a real aggregate State: the remnant of a settled dumbbell pair touching
    end to end is both bodies, with all four members' mass."""
    pos = np.array([[0, 0, 0], [0.02, 0, 0], [0.04, 0, 0], [0.06, 0, 0]])
    sim = jd.Simulation.create(
        pos, 0.01, density=2000.0, body_ids=[0, 0, 1, 1], material=jd.Material(k_n=1e3), dt=1e-4
    )
    shape = jd.bulk_shape(sim)
    assert (shape.n_spheres, shape.n_bodies) == (4, 2)
    assert shape.mass == pytest.approx(4 * 2000.0 * 4 / 3 * math.pi * 1e-6, rel=1e-5)
    np.testing.assert_allclose(shape.com, [0.03, 0, 0], atol=1e-8)


def test_bulk_shape_refuses_bad_input():
    with pytest.raises(jd.InputError, match="gap"):
        jd.bulk_shape(_state(_lattice(5, 5, 5)), gap=-1.0)
    with pytest.raises(jd.InputError, match="one state"):
        jd.bulk_shape(_state(np.zeros((2, 4, 3))))
