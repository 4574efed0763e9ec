"""Float-pair positions (jaxdem.physics.floatpair): exact under jit, and contacts resolved in
float32 far from the origin as in float64."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.physics import floatpair as fp

S, RHO, K_N, G_MOON = 0.0025, 2700.0, 2.827e5, 1.62


def test_two_sum_is_error_free_under_jit():
    """s + e == a + b exactly (checked in float64 on float32 inputs), compiled: XLA
    must not reassociate the compensated sums."""
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, 10_000).astype(np.float32) * 0.1
    b = (rng.uniform(-1, 1, 10_000) * 10.0 ** rng.uniform(-12, -2, 10_000)).astype(np.float32)
    s, e = jax.jit(fp.two_sum)(jnp.asarray(a), jnp.asarray(b))
    exact = a.astype(np.float64) + b.astype(np.float64)
    np.testing.assert_array_equal(np.asarray(s, np.float64) + np.asarray(e, np.float64), exact)
    hi, lo = jax.jit(fp.add)(jnp.asarray(a), jnp.zeros_like(jnp.asarray(a)), jnp.asarray(b))
    assert np.all(np.abs(np.asarray(lo)) <= np.spacing(np.abs(np.asarray(hi))) / 2)


def test_tiny_drifts_accumulate_in_float32():
    """10^4 drifts of 1e-10 m at x = 0.1 m move a float32 particle by 1e-6 m (a single
    float32 would not move at all: 1e-10 is below half its spacing, 3.7e-9)."""

    @jax.jit
    def drift(hi, lo):
        def body(c, _):
            return fp.add(*c, jnp.float32(1e-10)), None

        return jax.lax.scan(body, (hi, lo), None, length=10_000)[0]

    hi, lo = drift(jnp.float32(0.1), jnp.float32(0.0))
    moved = float(hi) + float(lo) - float(np.float32(0.1))
    assert abs(moved - 1e-6) < 1e-12, moved


def test_two_square_is_error_free_under_jit():
    rng = np.random.default_rng(1)
    a = (rng.uniform(-1, 1, 10_000) * 10.0 ** rng.uniform(-4, 0, 10_000)).astype(np.float32)
    p, e = jax.jit(fp.two_square)(jnp.asarray(a))
    exact = a.astype(np.float64) ** 2
    np.testing.assert_array_equal(np.asarray(p, np.float64) + np.asarray(e, np.float64), exact)


def test_overlap_is_rounded_at_its_own_scale():
    """Float32 overlaps of touching pairs (1e-12..1e-7 m between 2.5 mm spheres, centres
    anywhere in a 0.1 m box, including next to the origin where neighbouring
    coordinates differ by more than a factor of two) equal float64's to float32
    round-off of the overlap itself (and 1e-14 m), and every sign agrees: the plain
    ``s - |x_j - x_i|`` in float32 is off by up to half an ulp of the distance,
    2.3e-10 m."""
    from jaxdem.physics.vec import V3

    rng = np.random.default_rng(2)
    n = 20_000
    r = 0.0025 * (1 + 0.2 * rng.uniform(-1, 1, (n, 2)))
    xi = rng.uniform(0, 0.1, (n, 3))
    xi[: n // 4] = rng.uniform(0.002, 0.004, (n // 4, 3))  # next to the origin
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    target = rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-12, -7, n)
    xj = xi + direction * (r.sum(1) - target)[:, None]
    hi = [x.astype(np.float32) for x in (xi, xj)]
    lo = [(x - h.astype(np.float64)).astype(np.float32) for x, h in zip((xi, xj), hi, strict=True)]
    r_hi = r.astype(np.float32)
    r_lo = (r - r_hi.astype(np.float64)).astype(np.float32)
    # the float64 reference of exactly the positions and radii float32 holds
    pos64 = [h.astype(np.float64) + l.astype(np.float64) for h, l in zip(hi, lo, strict=True)]
    s64 = r_hi.astype(np.float64).sum(1) + r_lo.astype(np.float64).sum(1)
    ref = s64 - np.linalg.norm(pos64[1] - pos64[0], axis=1)

    @jax.jit
    def gap(hi_i, hi_j, lo_i, lo_j, r_hi, r_lo):
        rho_hi, err = fp.two_sum(hi_j, -hi_i)
        s, s_err = fp.two_sum(r_hi[:, 0], r_hi[:, 1])
        v3 = lambda a: V3.from_array(a, axis=1)  # noqa: E731
        return fp.gap(v3(rho_hi), v3(err + (lo_j - lo_i)), s, s_err + r_lo[:, 0] + r_lo[:, 1])

    ov, d = gap(*(jnp.asarray(a) for a in (hi[0], hi[1], lo[0], lo[1], r_hi, r_lo)))
    ov = np.asarray(ov, np.float64)
    assert np.all(np.sign(ov) == np.sign(ref))
    # the floor, 1e-14 m, is the float pair's own resolution (eps^2 ~ 1.4e-14 relative)
    assert np.all(np.abs(ov - ref) <= 4e-7 * np.abs(ref) + 1e-14)
    np.testing.assert_allclose(np.asarray(d, np.float64), s64 - ref, rtol=1e-7)
    plain = (r_hi.sum(1) - np.linalg.norm(hi[1] - hi[0], axis=1)).astype(np.float64)
    assert np.mean(np.sign(plain) != np.sign(ref)) > 0.1  # what the old overlap did


def _column(dtype, offset):
    """A column of 8 spheres resting under lunar gravity on a floor, ``offset`` from the
    origin; lightest contact overlap m g / k_n = 1e-9 m at the top."""
    mat = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5)
    m = 4 / 3 * np.pi * RHO * S**3
    n = 8
    # stacked at their static equilibrium: contact k carries (n - k) weights
    load = (n - np.arange(n)) * m * G_MOON / K_N
    z = S - load[0] + np.concatenate([[0.0], np.cumsum(2 * S - load[1:])])
    pos = np.stack([np.zeros(n), np.zeros(n), z], axis=1) + np.asarray(offset)
    floor = jd.plane(np.asarray(offset), (0, 0, 1), mat)
    return jd.Simulation.create(
        pos, S, density=RHO, material=mat, walls=floor, gravity=(0, 0, -G_MOON),
        dt=2.5e-6, dtype=dtype, neighbors=jd.NeighborSearch(backend="brute"),
    )  # fmt: skip


# the column far from the origin is the hard case (coarsest float32 grid); the two
# near it run in the slow job
@pytest.mark.parametrize(
    "offset",
    [
        pytest.param((0.0, 0.0, 0.0), marks=pytest.mark.slow),
        pytest.param((0.1, 0.1, 0.1), marks=pytest.mark.slow),
        (3.0, -2.0, 5.0),
    ],
)
def test_resting_column_keeps_every_contact_in_float32(offset):
    """All 7 pair contacts and the floor contact stay closed over 2000 steps, and the
    contact forces equal float64's to float32 round-off of the overlap (relative
    error of the lightest force, 1e-9 m overlap, below 0.5 where a single-float
    position at 0.1 m would lose it entirely)."""
    prev = jax.config.read("jax_enable_x64")
    results = {}
    try:
        for dtype in ("float32", "float64"):
            jax.config.update("jax_enable_x64", dtype == "float64")
            sim = _column(dtype, offset).run(2000, progress=False)
            st = sim.state
            results[dtype] = (
                int(st.diagnostics.n_pair_contacts),
                int(st.diagnostics.n_wall_contacts),
                np.asarray(st.acc, np.float64)[:, 2],
            )
    finally:
        jax.config.update("jax_enable_x64", prev)
    (n32, w32, a32), (n64, w64, a64) = results["float32"], results["float64"]
    assert (n32, w32) == (n64, w64) == (7, 1)
    # At rest every acceleration is ~0. Each sphere has two contacts; the overlap
    # x = s_i + s_j - |d| is rounded in float32 at the scale of 2 s (a few units in
    # the last place of |d|, 4.7e-10 m), so the contact force per mass agrees with
    # float64 to 2 contacts x 3 ulp x k_n / m (1.4 g here). A single-float position
    # at 0.1 m is rounded to 7.5e-9 m: 16 times that, more than the overlaps.
    m = 4 / 3 * np.pi * RHO * S**3
    bound = 2 * 3 * np.spacing(np.float32(2 * S)) * K_N / m
    assert np.max(np.abs(a32 - a64)) < bound, (a32, a64, bound)


def test_time_is_a_float_pair_and_does_not_drift():
    """float32 ``t += dt`` alone is 0.8% short after 10^6 steps of 2.5 us (each sum
    rounds at the resolution of t); carried as a float pair the time after 10^5
    steps equals 10^5 dt to float32 round-off of t itself, while the plain sum is
    already 1e-4 off."""
    dt = np.float32(2.5e-6)
    sim = jd.Simulation.create(
        [[0.0, 0.0, 0.0]], 0.01, density=1000.0, material=jd.Material(k_n=1e3), dt=float(dt),
        dtype=np.float32,
    )  # fmt: skip
    n = 100_000
    st = jd.advance(sim, n).state
    exact = n * float(dt)
    got = float(st.time) + float(st.time_lo)
    assert abs(got - exact) <= 1e-7 * exact, (got, exact)
    assert abs(float(st.time) - exact) <= np.spacing(np.float32(exact))
    plain = np.float32(0.0)
    for _ in range(n):
        plain = np.float32(plain + dt)
    assert abs(float(plain) - exact) > 1e-4 * exact  # what the pair avoids
