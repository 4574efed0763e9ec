"""Aggregate shape library (jaxdem.shapes): closed-form inertia, frames, packing."""

import numpy as np
import pytest

from jaxdem import shapes as S

M, R = 1.0, 1.0  # per-member mass and radius for closed forms
ISO = 0.4 * M * R**2  # 2/5 m r^2


def _moments(shape, m=M):
    _, inertia, principal = shape.mass_properties(masses=m)
    return inertia, principal


def _pair_dist(offsets):
    d = np.linalg.norm(offsets[:, None, :] - offsets[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


CLOSED_FORM = {
    "sphere": [ISO] * 3,
    "dumbbell": [2 * ISO, 2 * (ISO + M * R**2), 2 * (ISO + M * R**2)],
    "rod": [4 * ISO] + [4 * ISO + M * 2 * (R**2 + 9 * R**2)] * 2,
    "cube": [8 * (ISO + 2 * M * R**2)] * 3,
    "tetrahedron": [4 * ISO + 2 / 3 * 4 * M * 1.5 * R**2] * 3,
    # Diamond: centres (+-sqrt3 r, 0, 0), (0, +-r, 0); I_xx = 4 iso + m(2 r^2),
    # I_yy = 4 iso + m(2 * 3 r^2), I_zz = I_xx + I_yy - 4 iso (planar figure).
    "diamond": [4 * ISO + 2 * M * R**2, 4 * ISO + 6 * M * R**2, 4 * ISO + 8 * M * R**2],
}


@pytest.mark.parametrize("name", sorted(CLOSED_FORM))
def test_closed_form_inertia(name):
    shape = S.get_shape(name, radius=R)
    inertia, principal = _moments(shape)
    np.testing.assert_allclose(np.diag(inertia), CLOSED_FORM[name], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(principal, CLOSED_FORM[name], rtol=1e-12, atol=1e-12)


def test_dumbbell_axis_is_x():
    np.testing.assert_allclose(S.dumbbell(2.0).offsets, [[-2, 0, 0], [2, 0, 0]], atol=1e-14)


@pytest.fixture(scope="module")
def irregular0():
    return S.irregular(seed=0)


def _all_shapes(irregular0):
    return [S.get_shape(n) for n in CLOSED_FORM] + [irregular0, S.custom(np.eye(3), [1, 2, 3])]


def test_com_and_principal_frame(irregular0):
    for shape in _all_shapes(irregular0):
        m = shape.masses()
        np.testing.assert_allclose(m @ shape.offsets / m.sum(), 0, atol=1e-12)
        _, inertia, principal = shape.mass_properties(density=2.5)
        scale = np.trace(inertia)
        off = inertia - np.diag(np.diag(inertia))
        assert np.max(np.abs(off)) < 1e-10 * scale, shape.name
        assert np.all(np.diff(np.diag(inertia)) >= -1e-10 * scale), shape.name
        np.testing.assert_allclose(np.diag(inertia), principal, rtol=1e-10)


@pytest.mark.parametrize(
    "name, n_touch",
    [("dumbbell", 1), ("diamond", 5), ("tetrahedron", 6), ("rod", 3), ("cube", 12)],
)
def test_touching_members(name, n_touch):
    r = 0.7
    shape = S.get_shape(name, radius=r)
    d = _pair_dist(shape.offsets)
    assert np.min(d) == pytest.approx(2 * r, rel=1e-12)
    assert np.sum(np.isclose(d, 2 * r, rtol=1e-12)) // 2 == n_touch
    np.testing.assert_array_equal(shape.radii, r)


def test_irregular_packing(irregular0):
    s = irregular0
    assert s.n_spheres == 155 and s.name == "irregular"
    assert np.min(_pair_dist(s.offsets)) > 2 * (1 - 1e-3)
    # the aggregate is compact: every member touches (within 5%) at least one other
    assert np.all(np.min(_pair_dist(s.offsets), axis=1) < 2.1)


def test_irregular_inside_hull():
    r, semi = 0.5, np.array([5.0, 4.0, 3.0])
    pts = S._pack_ellipsoid(60, r, semi, np.random.default_rng(3), 1e-3)
    assert pts.shape == (60, 3)
    # every point of every member sphere is inside the hull
    dirs = S.random_quaternions(400, 1)[:, 1:]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    surf = pts[:, None, :] + r * dirs[None]
    assert np.max(np.sum((surf / semi) ** 2, axis=-1)) <= 1 + 1e-12
    assert np.min(_pair_dist(pts)) > 2 * r * (1 - 1e-3)


def test_irregular_reproducible(irregular0):
    np.testing.assert_array_equal(S.irregular(seed=0).offsets, irregular0.offsets)
    other = S.irregular(seed=1)
    assert other.n_spheres == 155
    assert not np.allclose(other.mass_properties()[2], irregular0.mass_properties()[2])
    small = S.irregular(n=20, seed=4, axes=(1, 1, 1), radius=0.1)
    assert small.n_spheres == 20 and np.min(_pair_dist(small.offsets)) > 0.2 * (1 - 1e-3)


def test_custom_recentres_and_rotates():
    ref = S.dumbbell(1.0)
    q = S.random_quaternions(1, 7)[0]
    moved = S.rotate(q, ref.offsets) + np.array([3.0, -2.0, 5.0])
    shape = S.custom(moved, 1.0, name="db")
    assert shape.name == "db"
    np.testing.assert_allclose(shape.mass_properties()[2], ref.mass_properties()[2], rtol=1e-12)
    np.testing.assert_allclose(np.abs(shape.offsets), np.abs(ref.offsets), atol=1e-12)
    # overlapping, unequal members are allowed; heavier member pulls the COM
    lop = S.custom([[0, 0, 0], [1.0, 0, 0]], [1.0, 0.5])
    m = lop.masses()
    np.testing.assert_allclose(m @ lop.offsets, 0, atol=1e-14)
    assert np.linalg.norm(lop.offsets[0]) < np.linalg.norm(lop.offsets[1])


@pytest.mark.parametrize(
    "offsets, radii",
    [
        (np.zeros((0, 3)), np.zeros(0)),
        (np.zeros((2, 2)), [1, 1]),
        (np.zeros((2, 3)), [1, 0]),
        (np.zeros((2, 3)), [1, -1]),
        (np.zeros((2, 3)), [1, 1, 1]),
        ([[0, 0, np.nan]], [1]),
        ([[0, 0, 0]], [np.inf]),
    ],
)
def test_custom_validation(offsets, radii):
    with pytest.raises(ValueError):
        S.custom(offsets, radii)


def test_random_quaternions():
    q = S.random_quaternions(20000, seed=0)
    assert q.shape == (20000, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    for axis in np.eye(3):
        mean = S.rotate(q, axis).mean(axis=0)
        assert np.linalg.norm(mean) < 0.03  # ~ 3 / sqrt(3 n) for uniform rotations
    np.testing.assert_array_equal(q, S.random_quaternions(20000, seed=0))
    assert not np.allclose(q[:10], S.random_quaternions(10, seed=1))


def test_rotate():
    q = S.random_quaternions(50, 2)
    v = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(np.linalg.norm(S.rotate(q, v), axis=1), np.linalg.norm(v, axis=1))
    # 90 degrees about z maps x -> y
    qz = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(S.rotate(qz, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)


def test_place():
    shape = S.rod(0.5)
    q = S.random_quaternions(3, 5)
    pos = np.array([[1.0, 2, 3], [0, 0, 0], [-4, 0, 1]])
    out = shape.place(pos, q)
    assert out.shape == (3, 4, 3)
    np.testing.assert_allclose(out.mean(axis=1), pos, atol=1e-12)
    np.testing.assert_allclose(_pair_dist(out[0]), _pair_dist(shape.offsets), atol=1e-12)
    np.testing.assert_allclose(shape.place(pos[0], q[0]), out[0])


def test_get_shape():
    assert S.get_shape("Cube").n_spheres == 8
    assert set(S.SHAPES) == {"sphere", "dumbbell", "diamond", "tetrahedron", "rod", "cube",
                             "irregular"}  # fmt: skip
    with pytest.raises(ValueError) as exc:
        S.get_shape("blob")
    for name in S.SHAPES:
        assert name in str(exc.value)


@pytest.mark.parametrize("name", ["dumbbell", "tetrahedron", "cube", "diamond"])
def test_scaled_inertia(name):
    shape, size = S.get_shape(name), 2.5
    big = shape.scaled(size)
    np.testing.assert_allclose(big.radii, shape.radii * size)
    m0, i0, _ = shape.mass_properties(density=3.0)
    m1, i1, _ = big.mass_properties(density=3.0)
    assert m1 == pytest.approx(m0 * size**3, rel=1e-12)
    np.testing.assert_allclose(i1, i0 * size**5, rtol=1e-12, atol=1e-12 * np.abs(i1).max())
    with pytest.raises(ValueError):
        shape.scaled(0.0)


def test_frozen():
    shape = S.sphere()
    with pytest.raises(AttributeError):
        shape.name = "x"
    with pytest.raises(ValueError):
        shape.offsets[0, 0] = 1.0


@pytest.mark.parametrize(
    "name,extent",
    [("sphere", 1.0), ("dumbbell", 2.0), ("tetrahedron", 1.0 + np.sqrt(1.5)),
     ("rod", 4.0), ("cube", 1.0 + np.sqrt(3.0))],
)  # fmt: skip
def test_extent_is_the_enclosing_radius(name, extent):
    """Touching unit members: the circumradius of the centres plus one radius."""
    np.testing.assert_allclose(S.get_shape(name, radius=1.0).extent, extent, rtol=1e-12)
