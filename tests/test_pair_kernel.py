"""The compiled CPU pair kernel (jaxdem/engine/pair_kernel.py) against the JAX law.

The kernel must give the JAX law's forces, torques, history and tally to
round-off for every contact model, dtype, periodic box and packed ensemble;
its derivatives are the JAX law's exactly; under ``vmap`` it runs per member;
and a step with it follows the JAX law's trajectory.
"""

import shutil
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine import forces, pair_kernel
from jaxdem.neighbors.lists import NeighborConfig
from jaxdem.physics.contact import ContactHistory, ContactModel
from jaxdem.physics.material import Material
from jaxdem.physics.vec import V3

needs_kernel = pytest.mark.skipif(
    not pair_kernel.built(), reason="the CPU pair kernel was not built (no C++ compiler)"
)


@pytest.fixture(autouse=True)
def _kernel_on(monkeypatch):
    monkeypatch.delenv("JAXDEM_PAIR_KERNEL", raising=False)  # as installed, whatever the shell says


def test_built_wherever_a_compiler_is():
    """``pip install .`` builds the kernel on a machine with a C++ compiler: a silent
    failure would skip every test below and leave the JAX law in its place."""
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler on this machine")
    assert pair_kernel.built(), "the CPU pair kernel was not built: see pip install's log"


# round-off of one law evaluation, relative to each output's largest entry
TOL = {"float32": 2e-5, "float64": 1e-12}

MODELS = [
    ContactModel(rolling=False, twisting=False),
    ContactModel(rolling=True, twisting=True),
    ContactModel(rolling=True, twisting=False, onset="step"),
    ContactModel(friction="reset", rolling=False, twisting=True, clip_attractive=True),
]


class _Lists(NamedTuple):  # what the pair forces read of a NeighborList
    lo: jax.Array
    hi: jax.Array


def _case(dtype, n=3000, box=0.1, seed=0, shuffled=False):
    """Jittered spheres in contact, their pair list (lo-major, as built) and a history.

    ``shuffled``: the particles in random order, not the lattice's (a list whose
    pairs join any two parts of it)."""
    rng = np.random.default_rng(seed)
    side = int(round(n ** (1 / 3))) + 1
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    radius = rng.uniform(0.95, 1.05, n) * box / side / 2
    pos = (grid + 0.5) * (box / side) + rng.normal(0, 0.04 * box / side, (n, 3))
    if shuffled:
        perm = rng.permutation(n)
        pos, radius = pos[perm], radius[perm]
    d = pos[:, None] - pos[None]
    d -= box * np.round(d / box)  # periodic neighbours too, for the periodic case
    dist = np.linalg.norm(d, axis=-1)
    lo, hi = np.nonzero(np.triu(dist < 1.1 * (radius[:, None] + radius[None]), 1))
    pad = 100  # empty entries at the end, as in a list with spare capacity
    lo = np.concatenate([lo, np.full(pad, n)]).astype(np.int32)
    hi = np.concatenate([hi, np.full(pad, n)]).astype(np.int32)
    p = lo.shape[0]
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    col = lambda x: V3(*a(x.T))  # noqa: E731
    particles = forces.Particles(
        col(pos),
        col(rng.normal(0, 1e-9, (n, 3))),
        col(rng.normal(0, 0.05, (n, 3))),
        col(rng.normal(0, 20.0, (n, 3))),
        a(radius),
        a(rng.uniform(1e-4, 2e-4, n)),
        a(rng.normal(0, 1e-11, n)),
    )
    hist = ContactHistory(
        col(rng.normal(0, 2e-6, (p, 3))),
        col(rng.normal(0, 2e-2, (p, 3))),
        a(rng.normal(0, 2e-2, p)),
    )
    mat = jax.tree.map(a, Material(1e3, 0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1, e_t=0.8))
    return particles, _Lists(jnp.asarray(lo), jnp.asarray(hi)), hist, mat, a(2e-4)


def _config(p, groups=1, periodic_box=None):
    return NeighborConfig(
        cell_size=0.01, capacity=16, pair_capacity=p, wall_capacity=8, skin=1e-3,
        groups=groups, periodic_box=periodic_box,
    )  # fmt: skip


def _assert_close(ref, got, tol):
    leaves_r, tree_r = jax.tree.flatten(ref)
    leaves_g, tree_g = jax.tree.flatten(got)
    assert tree_r == tree_g
    for r, g in zip(leaves_r, leaves_g, strict=True):
        r, g = np.asarray(r), np.asarray(g)
        assert r.shape == g.shape and r.dtype == g.dtype
        scale = max(float(np.max(np.abs(r), initial=0.0)), 1e-300)
        np.testing.assert_allclose(g, r, rtol=0, atol=tol * scale)


@needs_kernel
@pytest.mark.parametrize(
    "model", MODELS, ids=lambda m: f"{m.friction}-{m.rolling}-{m.twisting}-{m.onset}"
)
@pytest.mark.parametrize("layout", ["plain", "periodic", "groups"])
def test_kernel_matches_the_jax_law(dtype, model, layout, shuffled=False):
    """The kernel against the law; ``shuffled`` (particles out of spatial order):
    most of the first half's sums go to rows of the second half's."""
    dtype = str(jnp.dtype(dtype))
    particles, nbrs, hist, mat, dt = _case(dtype, shuffled=shuffled)
    n, p = particles.radius.shape[0], nbrs.lo.shape[0]
    extra = {"periodic": {"periodic_box": (0.1,) * 3}, "groups": {"groups": 3}}
    cfg = _config(p, **extra.get(layout, {}))
    ref = forces.pair_forces_law(model, cfg, mat, dt, particles, nbrs, hist)
    got = jax.jit(lambda *a: pair_kernel._call(model, cfg, *a))(
        mat, dt, particles, nbrs.lo, nbrs.hi, hist
    )
    assert int(jnp.sum(nbrs.lo < n)) > 4096  # enough for the kernel's two halves
    assert int(jnp.sum(ref[3])) > 2000  # touching pairs
    assert got[3].shape == ((3,) if layout == "groups" else ())
    np.testing.assert_array_equal(got[3], ref[3])  # the touching pairs, exactly
    _assert_close(ref, got, TOL[dtype])
    # the same inputs give the same bits (the halves' sums do not depend on threads)
    again = pair_kernel._call(model, cfg, mat, dt, particles, nbrs.lo, nbrs.hi, hist)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)


def _springs(hist, rolling, twisting):
    """``hist`` holding the rolling and twisting springs only where asked for."""
    return hist._replace(
        roll=hist.roll if rolling else None, twist=hist.twist if twisting else None
    )


@needs_kernel
@pytest.mark.parametrize(
    "model", MODELS, ids=lambda m: f"{m.friction}-{m.rolling}-{m.twisting}-{m.onset}"
)
def test_history_of_the_terms_in_use(model):
    """A history without the springs of the terms that are off (what a simulation
    holds): the kernel gives the law's results, with the springs it was given and
    no others, and the same forces and slips as with all seven columns. A history
    that lacks the springs of a term that is on starts them at zero, in both."""
    particles, nbrs, hist, mat, dt = _case("float32", n=600)
    cfg = _config(nbrs.lo.shape[0])
    fitted = _springs(hist, model.rolling, model.twisting)
    ref = forces.pair_forces_law(model, cfg, mat, dt, particles, nbrs, fitted)
    got = jax.jit(lambda *a: pair_kernel._call(model, cfg, *a))(
        mat, dt, particles, nbrs.lo, nbrs.hi, fitted
    )
    assert (got[2].roll is None) == (not model.rolling)
    assert (got[2].twist is None) == (not model.twisting)
    _assert_close(ref, got, TOL["float32"])
    full = pair_kernel._call(model, cfg, mat, dt, particles, nbrs.lo, nbrs.hi, hist)
    for a, b in zip(jax.tree.leaves((got[:2], got[2].slip, got[3:])),
                    jax.tree.leaves((full[:2], full[2].slip, full[3:])), strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)  # the absent springs changed nothing
    bare = _springs(hist, False, False)
    zeros = ContactHistory.zeros(hist.slip.x.shape, hist.slip.x.dtype)._replace(slip=hist.slip)
    for law in (forces.pair_forces_law, forces.pair_forces):
        started = law(model, cfg, mat, dt, particles, nbrs, bare)
        _assert_close(law(model, cfg, mat, dt, particles, nbrs, _springs(zeros, model.rolling,
                                                                          model.twisting)),
                      started, 0.0)  # fmt: skip


@needs_kernel
@pytest.mark.parametrize("model", MODELS[:2], ids=["off", "on"])
def test_wall_history_of_the_terms_in_use(model):
    walls, particles, nbrs, hist, dt = _wall_case("float32", n=400)
    fitted = _springs(hist, model.rolling, model.twisting)
    args = (model, walls, jnp.float32(0.01), dt, particles, nbrs, fitted, 1)
    ref = forces._wall_forces_law(*args)
    got = forces.wall_forces(*args)
    assert (got[2].roll is None) == (not model.rolling)
    _assert_close(ref, got, TOL["float32"])


@needs_kernel
def test_small_lists_and_empty_lists():
    """Below the threaded size one pass; a list with no pair gives zeros."""
    particles, nbrs, hist, mat, dt = _case("float32", n=64)
    model, cfg = MODELS[1], _config(nbrs.lo.shape[0])
    ref = forces.pair_forces_law(model, cfg, mat, dt, particles, nbrs, hist)
    _assert_close(
        ref,
        pair_kernel._call(model, cfg, mat, dt, particles, nbrs.lo, nbrs.hi, hist),
        TOL["float32"],
    )
    empty = jnp.full_like(nbrs.lo, 64)
    out = pair_kernel._call(model, cfg, mat, dt, particles, empty, empty, hist)
    for leaf in jax.tree.leaves(out):
        np.testing.assert_array_equal(leaf, 0)


@needs_kernel
def test_derivatives_are_the_jax_laws():
    """Forward and reverse mode through the dispatching pair forces are the JAX law's.

    The derivative is the law's, taken at the kernel's primal (the one the
    forward run follows), so the two agree to the round-off of the primal.
    """
    particles, nbrs, hist, mat, dt = _case("float32", n=400)
    model, cfg = MODELS[1], _config(nbrs.lo.shape[0])
    assert pair_kernel.usable(mat, particles)

    def energy(fn, k_n, vel):
        m = Material(k_n, 0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1, e_t=0.8)
        f, t, h, _, _ = fn(model, cfg, m, dt, particles._replace(vel=vel), nbrs, hist)
        return jnp.sum(f[:, 0] ** 2 + f[:, 1] * t[:, 2]) + jnp.sum(h.slip.x)

    args = (jnp.float32(1e3), particles.vel)
    g_kernel = jax.grad(lambda *a: energy(forces.pair_forces, *a), argnums=(0, 1))(*args)
    g_law = jax.grad(lambda *a: energy(forces.pair_forces_law, *a), argnums=(0, 1))(*args)
    _assert_close(g_law, g_kernel, TOL["float32"])
    tangent = (jnp.float32(1.0), jax.tree.map(jnp.ones_like, particles.vel))
    _, t_kernel = jax.jvp(lambda *a: energy(forces.pair_forces, *a), args, tangent)
    _, t_law = jax.jvp(lambda *a: energy(forces.pair_forces_law, *a), args, tangent)
    _assert_close(t_law, t_kernel, TOL["float32"])


@needs_kernel
def test_vmap_evaluates_each_member():
    particles, nbrs, hist, mat, dt = _case("float32", n=400)
    model, cfg = MODELS[0], _config(nbrs.lo.shape[0])
    scales = jnp.asarray([0.5, 1.0, 2.0], jnp.float32)

    def one(scale):
        p = particles._replace(vel=particles.vel * scale)
        return forces.pair_forces(model, cfg, mat, dt, p, nbrs, hist)

    batched = jax.jit(jax.vmap(one))(scales)
    for i, s in enumerate(scales):
        single = one(s)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_array_equal(a[i], b)


@needs_kernel
def test_switched_off_and_on(monkeypatch):
    particles, _, _, mat, _ = _case("float32", n=8)
    assert pair_kernel.usable(mat, particles)
    monkeypatch.setenv("JAXDEM_PAIR_KERNEL", "0")
    assert not pair_kernel.enabled() and not pair_kernel.usable(mat, particles)
    monkeypatch.setenv("JAXDEM_PAIR_KERNEL", "1")
    wall_material = jax.tree.map(lambda x: jnp.full((2,), x), mat)  # per-wall arrays: the JAX law
    assert not pair_kernel.usable(wall_material, particles)


def _pile(dtype, body_ids=None):
    rng = np.random.default_rng(3)
    n = 600
    side = 9
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = (grid + 0.5) * 0.00505 + rng.uniform(-2e-5, 2e-5, (n, 3)) + np.array([0.0, 0.0, 0.001])
    mat = jd.Material(k_n=2e3, e_n=0.5, mu_s=0.5, mu_r=0.05, mu_t=0.05)
    return jd.Simulation.create(
        pos, 0.0025, density=2500.0, velocities=rng.normal(0, 0.05, (n, 3)), material=mat,
        walls=jd.box((0.0, 0.0, 0.0), (0.047, 0.047, 0.2), mat), gravity=(0.0, 0.0, -9.81),
        dt=2e-5, body_ids=body_ids, dtype=dtype,
    )  # fmt: skip


@needs_kernel
@pytest.mark.parametrize("grains", ["spheres", "pairs"])
def test_a_run_follows_the_jax_law(dtype, grains, monkeypatch):
    """A pile settling in a box, with the kernels and with the JAX law: 300 steps of
    spheres, 100 of rigid pairs of them (the member and body-sum kernels; the pile
    of pairs amplifies round-off faster: 2.5e-3 of the largest speed after 300
    steps with the pair kernel alone). A contact at zero overlap may be counted on
    one side and not the other (the rotation kernel's sines are not XLA's bits)."""
    dtype = str(jnp.dtype(dtype))
    sim = _pile(dtype, None if grains == "spheres" else np.arange(600) // 2)
    runs = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("JAXDEM_PAIR_KERNEL", flag)
        jax.clear_caches()  # the switch is read when the step is traced
        runs[flag] = sim.run(300 if grains == "spheres" else 100).state
    a, b = runs["1"], runs["0"]
    counts = int(a.diagnostics.n_pair_contacts), int(b.diagnostics.n_pair_contacts)
    assert abs(counts[0] - counts[1]) <= 1 and min(counts) > 50
    scale = float(jnp.max(jnp.abs(b.vel)))
    tol = {"float32": 1e-3, "float64": 1e-9}[dtype]
    np.testing.assert_allclose(a.vel, b.vel, rtol=0, atol=tol * scale)
    np.testing.assert_allclose(a.pos, b.pos, rtol=0, atol=tol * 0.0025)


class _WallLists(NamedTuple):  # what the wall forces read of a NeighborList
    wall_p: jax.Array
    wall_w: jax.Array


def _wall_case(dtype, n=3000, box=0.1, reach=0.002, wall_major=False):
    """The spheres of :func:`_case` in a closed box that oscillates up and down, every
    sphere listed with every wall it is near (some through it), empty entries last;
    particle by particle, or wall by wall (``wall_major``)."""
    particles, _, _, mat, dt = _case(dtype, n=n, box=box)
    pos = np.asarray(particles.pos.stack(axis=1), np.float64)
    r = np.asarray(particles.radius, np.float64)
    lo, hi = np.full(3, 0.004), np.full(3, box - 0.004)  # walls just inside the outer layer
    walls = jd.box(lo, hi, Material(2e3, 0.6, mu_s=0.3, mu_r=0.05, mu_t=0.2, e_t=0.7),
                   open_top=False)  # fmt: skip
    walls = walls.oscillating((0.0, 0.0, 2e-4), 60.0, 0.3)  # the sides slide along them
    walls = jax.tree.map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(
        jnp.asarray(x).dtype, jnp.floating) else x, walls)  # fmt: skip
    dist = (pos @ np.asarray(walls.normal, np.float64).T) - np.sum(
        np.asarray(walls.point) * np.asarray(walls.normal), axis=1
    )
    near = dist < r[:, None] + reach
    w, p = np.nonzero(near.T) if wall_major else np.nonzero(near)[::-1]
    pad = 70
    wall_p = np.concatenate([p, np.full(pad, n)]).astype(np.int32)
    wall_w = np.concatenate([w, np.zeros(pad)]).astype(np.int32)
    q = wall_p.shape[0]
    rng = np.random.default_rng(4)
    col = lambda x: V3(*jnp.asarray(x.T, dtype))  # noqa: E731
    hist = ContactHistory(
        col(rng.normal(0, 2e-6, (q, 3))),
        col(rng.normal(0, 2e-2, (q, 3))),
        jnp.asarray(rng.normal(0, 2e-2, q), dtype),
    )
    return walls, particles, _WallLists(jnp.asarray(wall_p), jnp.asarray(wall_w)), hist, dt


@needs_kernel
@pytest.mark.parametrize(
    "model", MODELS, ids=lambda m: f"{m.friction}-{m.rolling}-{m.twisting}-{m.onset}"
)
@pytest.mark.parametrize("groups", [1, 3])
def test_wall_kernel_matches_the_jax_law(dtype, model, groups, wall_major=False):
    """The kernel against the law; ``wall_major`` (a list wall by wall): most of
    the first half's sums go to rows of the second half's."""
    dtype = str(jnp.dtype(dtype))
    # listed far from the walls too: enough entries for the kernel's two halves
    walls, particles, nbrs, hist, dt = _wall_case(dtype, reach=0.02, wall_major=wall_major)
    assert int(jnp.sum(nbrs.wall_p < particles.radius.shape[0])) > 4096
    time = jnp.asarray(0.013, dtype)
    assert pair_kernel.walls_usable(walls, particles)
    law = forces._wall_forces_law
    ref = law(model, walls, time, dt, particles, nbrs, hist, groups)
    got = jax.jit(forces.wall_forces, static_argnums=(0, 7))(
        model, walls, time, dt, particles, nbrs, hist, groups
    )
    assert int(jnp.sum(ref[3])) > 200  # touching sphere-wall pairs
    assert float(jnp.min(ref[0])) < 0  # pushed from every side
    np.testing.assert_array_equal(got[3], ref[3])
    _assert_close(ref, got, TOL[dtype])


@needs_kernel
@pytest.mark.parametrize("lists", ["pairs", "walls"])
def test_sums_deferred_between_the_halves(dtype, lists):
    """Lists whose first half adds into most of the second half's rows (particles
    out of spatial order; a wall list wall by wall): the kernel gives the law's
    sums (the pair kernel the same bits every call)."""
    if lists == "pairs":
        test_kernel_matches_the_jax_law(dtype, MODELS[1], "periodic", shuffled=True)
    else:
        test_wall_kernel_matches_the_jax_law(dtype, MODELS[1], 1, wall_major=True)


@needs_kernel
def test_wall_derivatives_are_the_jax_laws():
    walls, particles, nbrs, hist, dt = _wall_case("float32", n=400)
    model = MODELS[1]

    def energy(fn, k_n, vel):
        w = walls.__class__(**{**vars(walls), "material": walls.material.__class__(
            **{**vars(walls.material), "k_n": walls.material.k_n * k_n})})  # fmt: skip
        f, t, h, _, _ = fn(model, w, 0.01, dt, particles._replace(vel=vel), nbrs, hist)
        return jnp.sum(f[:, 2] ** 2 + f[:, 0] * t[:, 1]) + jnp.sum(h.slip.y)

    args = (jnp.float32(1.0), particles.vel)
    grads = [jax.grad(lambda *a, fn=fn: energy(fn, *a), argnums=(0, 1))(*args)
             for fn in (forces._wall_forces_law, forces.wall_forces)]  # fmt: skip
    _assert_close(grads[0], grads[1], TOL["float32"])
    tangent = (jnp.float32(1.0), jax.tree.map(jnp.ones_like, particles.vel))
    jvps = [jax.jvp(lambda *a, fn=fn: energy(fn, *a), args, tangent)[1]
            for fn in (forces._wall_forces_law, forces.wall_forces)]  # fmt: skip
    _assert_close(jvps[0], jvps[1], TOL["float32"])


@needs_kernel
def test_wall_kernel_under_vmap():
    walls, particles, nbrs, hist, dt = _wall_case("float32", n=400)
    model = MODELS[0]
    times = jnp.asarray([0.0, 0.004, 0.011], jnp.float32)
    one = lambda t: forces.wall_forces(model, walls, t, dt, particles, nbrs, hist)  # noqa: E731
    batched = jax.jit(jax.vmap(one))(times)
    for i, t in enumerate(times):
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(jax.jit(one)(t)), strict=True):
            np.testing.assert_array_equal(a[i], b)


@needs_kernel
@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("n", [50, 20000])  # one thread; two halves
def test_largest_motion_is_the_skin_tests(dtype, periodic, n):
    """The skin test's two maxima from the kernel are the JAX law's, with the
    minimum image across the box, under vmap, and NaN when a value is NaN."""
    from jaxdem.neighbors import lists

    rng = np.random.default_rng(3)
    box = (0.1, 0.07, 0.05)
    cfg = _config(16, **({"periodic_box": box} if periodic else {}))
    ref = jnp.asarray(rng.uniform(0.0, 0.05, (n, 3)), dtype)
    # some particles moved across the box's faces: a whole box length apart as given
    step = rng.normal(0.0, 1e-3, (n, 3)) + np.where(rng.random((n, 1)) < 0.1, box, 0.0)
    pos = ref + jnp.asarray(step, dtype)
    vel = jnp.asarray(rng.normal(0.0, 0.3, (n, 3)), dtype)
    want = lists.largest_motion(pos, ref, vel, cfg)
    got = jax.jit(pair_kernel.largest_motion, static_argnums=3)(pos, ref, vel, cfg)
    for w, g in zip(want, got, strict=True):
        assert g.dtype == w.dtype and g.shape == ()
        np.testing.assert_allclose(g, w, rtol=4 * float(jnp.finfo(dtype).eps))
    if periodic:  # the image, not the raw difference
        assert float(got[0]) < 0.01**2 < float(jnp.max(jnp.sum((pos - ref) ** 2, axis=1)))
    stack = lambda a: jnp.stack([a, 2 * a])  # noqa: E731
    both = jax.vmap(pair_kernel.largest_motion, (0, 0, 0, None))(
        stack(pos), stack(ref), stack(vel), cfg
    )
    for k in range(2):
        np.testing.assert_allclose(both[1][k], lists.largest_motion(
            stack(pos)[k], stack(ref)[k], stack(vel)[k], cfg)[1], rtol=1e-6)  # fmt: skip
    nan = jnp.asarray(jnp.nan, dtype)
    moved, _ = pair_kernel.largest_motion(pos.at[n // 2 + 1, 1].set(nan), ref, vel, cfg)
    _, speed = pair_kernel.largest_motion(pos, ref, vel.at[n - 1, 2].set(nan), cfg)
    assert np.isnan(float(moved)) and np.isnan(float(speed))


# (periodic, groups, n_large, capacity, cell_capacity, pair list per particle, n)
_SEARCHES = {
    "periodic": (True, 1, 0, 12, 16, 6, 3000),
    "free, hash keys shared": (False, 1, 0, 12, 16, 6, 3000),
    "free, three groups": (False, 3, 0, 12, 16, 6, 3000),
    "periodic, two groups": (True, 2, 0, 12, 16, 6, 3000),
    "large particles last": (False, 1, 3, 12, 16, 6, 2000),
    "slots overflow": (False, 1, 0, 2, 16, 6, 3000),
    "cells overflow": (True, 1, 0, 12, 2, 6, 3000),
    "pair list overflows": (True, 1, 0, 12, 16, 0.2, 3000),
    "two halves": (True, 1, 0, 12, 16, 6, 20000),
    "one particle": (False, 1, 0, 12, 16, 6, 1),
}


@needs_kernel
@pytest.mark.parametrize("case", list(_SEARCHES))
def test_cell_search_is_the_jax_search(dtype, case):
    """The compiled cell search gives the JAX search's lists entry for entry, and
    its counts (pairs, slots, occupancy), overflowing ones included: in a periodic
    box, in free space where a 4096-key table makes neighbour cells share keys,
    for packed groups, with large particles tested directly, with every capacity
    too small, with the particles in two halves on two threads, and under vmap."""
    from jaxdem.neighbors import lists

    periodic, groups, n_large, cap, cell_cap, per, n = _SEARCHES[case]
    rng = np.random.default_rng(7)
    side = (n / 0.3) ** (1 / 3) * 1.6e-3
    pos = rng.uniform(0.0, side, (n, 3))
    radius = np.full(n, 1e-3)
    radius[n - n_large :] = 5e-3
    body = np.arange(n)
    body[1:10:2] = body[0:9:2]  # some pairs of one body
    cfg = NeighborConfig(
        capacity=cap, pair_capacity=max(int(per * n), 1), wall_capacity=8, skin=2e-4,
        cell_size=max(2.2e-3, side / 40), cell_capacity=cell_cap, table_size=1 << 12,
        periodic_box=(side,) * 3 if periodic else None, n_large=n_large, groups=groups,
    )  # fmt: skip
    args = (jnp.asarray(pos, dtype), jnp.asarray(radius, dtype), jnp.asarray(body, jnp.int32))
    margin = jnp.asarray(3e-5, dtype)
    want = jax.jit(lists.cell_pairs, static_argnums=3)(*args, cfg, margin)
    got = jax.jit(pair_kernel.cell_pairs, static_argnums=3)(*args, cfg, margin)
    for w, g in zip(want, got, strict=True):
        assert g.dtype == jnp.int32 and g.shape == w.shape
        np.testing.assert_array_equal(g, w)
    n_pairs, most, occupancy = (int(a) for a in want[2:])
    overflows = (n_pairs > cfg.pair_capacity, most > cap, occupancy > cell_cap)
    assert any(overflows) == ("overflow" in case)
    assert n == 1 or n_pairs > 0
    if case == "periodic":  # under vmap: each member its own search
        margins = jnp.asarray([0.0, 3e-5, 2e-4], dtype)
        search = lambda f: jax.vmap(lambda m: f(*args, cfg, m))(margins)  # noqa: E731
        for w, g in zip(search(lists.cell_pairs), search(pair_kernel.cell_pairs), strict=True):
            np.testing.assert_array_equal(g, w)


def _bodies_case(dtype, n_bodies=300, n=2400, seed=5):
    """Bodies in random poses and members with random body ids (not sorted)."""
    from jaxdem.physics.bodies import Bodies

    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n_bodies, 4))
    as_ = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    bodies = Bodies(
        com=as_(rng.uniform(0.0, 0.1, (n_bodies, 3))),
        com_lo=as_(rng.normal(0.0, 1e-10, (n_bodies, 3))),
        vel=as_(rng.normal(0.0, 0.1, (n_bodies, 3))),
        quat=as_(q / np.linalg.norm(q, axis=1, keepdims=True)),
        w_body=as_(np.zeros((n_bodies, 3))), mass=as_(np.ones(n_bodies)),
        inertia=as_(np.ones((n_bodies, 3))), force=as_(np.zeros((n_bodies, 3))),
        torque=as_(np.zeros((n_bodies, 3))), offsets=as_(rng.normal(0.0, 2e-3, (n, 3))),
    )  # fmt: skip
    body = jnp.asarray(rng.integers(0, n_bodies, n), jnp.int32)
    spin = as_(rng.normal(0.0, 5.0, (n_bodies, 3)))
    force, torque = as_(rng.normal(size=(n, 3))), as_(rng.normal(0.0, 1e-3, (n, 3)))
    return bodies, body, spin, force, torque


@needs_kernel
@pytest.mark.parametrize("n", [2400, 20000])  # one thread; two halves
def test_body_kernels_match_the_jax_functions(dtype, n):
    """The member broadcasts and body sums of ``engine/body_kernel.py`` against
    ``physics.bodies``: values to round-off, under vmap per member, derivatives the
    JAX functions'; the same bits again (the halves' sums do not depend on threads)."""
    from jaxdem.engine import body_kernel
    from jaxdem.physics import bodies as law

    dtype = str(jnp.dtype(dtype))
    b, body, spin, force, torque = _bodies_case(dtype, n_bodies=n // 8, n=n)
    tol = TOL[dtype]

    def move(fn, com, quat):
        return fn(b.offsets, body, com, b.com_lo, b.vel, quat, spin)

    got = jax.jit(lambda c, q: move(body_kernel.member_motion, c, q))(b.com, b.quat)
    want = move(law.member_motion, b.com, b.quat)
    wide = lambda a: np.asarray(a, np.float64)  # noqa: E731
    pair = lambda p: wide(p[0]) + wide(p[1])  # noqa: E731  # a float pair's value
    np.testing.assert_allclose(pair(got[0]), pair(want[0]), rtol=0, atol=tol * 0.1)
    for g, w in zip(got[1:], want[1:], strict=True):
        assert g.shape == w.shape == (body.shape[0], 3) and g.dtype == w.dtype
        np.testing.assert_allclose(g, w, rtol=0, atol=tol * float(jnp.max(jnp.abs(w))))
    # the pair is the centre (with its low part, below float32's ulp) plus the arm
    arm = got[3]
    centre = wide(b.com)[body] + wide(b.com_lo)[body]
    np.testing.assert_allclose(pair(got[0]) - wide(arm), centre, rtol=0, atol=1e-14)
    sums = jax.jit(lambda f, t: body_kernel.body_sums(f, t, arm, body, b.count))(force, torque)
    for g, w in zip(sums, law.body_sums(force, torque, arm, body, b.count), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=tol * float(jnp.max(jnp.abs(w))))
    again = body_kernel.body_sums(force, torque, arm, body, b.count)
    for g, a in zip(sums, again, strict=True):
        np.testing.assert_array_equal(g, a)

    def outcome(mod, com, quat, f):
        (p, p_lo), v, w, a = move(mod.member_motion, com, quat)
        f_b, t_b = mod.body_sums(f, torque, a, body, b.count)
        return jnp.sum(p * v) + jnp.sum(w * a) + jnp.sum(f_b * t_b) + jnp.sum(p_lo)

    args = (b.com, b.quat, force)
    g_kernel = jax.grad(lambda *a: outcome(body_kernel, *a), argnums=(0, 1, 2))(*args)
    g_law = jax.grad(lambda *a: outcome(law, *a), argnums=(0, 1, 2))(*args)
    _assert_close(g_law, g_kernel, tol)
    tangent = tuple(jnp.ones_like(a) for a in args)
    _, t_kernel = jax.jvp(lambda *a: outcome(body_kernel, *a), args, tangent)
    _, t_law = jax.jvp(lambda *a: outcome(law, *a), args, tangent)
    _assert_close(t_law, t_kernel, tol)
    # vmap: one call over the members of a batch, each as in a call of its own
    scales = jnp.asarray([0.5, 2.0], dtype)
    batched = jax.vmap(lambda s: outcome(body_kernel, b.com * s, b.quat, force * s))(scales)
    for i, s in enumerate(scales):
        np.testing.assert_allclose(
            batched[i], outcome(body_kernel, b.com * s, b.quat, force * s), rtol=tol
        )


@needs_kernel
def test_rotation_kernel_matches_the_splitting_solver(dtype):
    """``body_kernel.rotate_bodies`` against ``physics.rigid.rotate_bodies``
    ("splitting"): turns of up to a third of a radian a step to round-off, a turn
    about one axis exactly ``(cos, sin)`` of half its angle at any size (past the
    range reduction too), derivatives the solver's, and per member under vmap."""
    from jaxdem.engine import body_kernel
    from jaxdem.physics import rigid

    dtype = str(jnp.dtype(dtype))
    eps = float(jnp.finfo(dtype).eps)
    rng = np.random.default_rng(5)
    n = 333  # not a multiple of the kernel's blocks
    q = rng.normal(size=(n, 4))
    q = jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), dtype)
    inertia = jnp.asarray(rng.uniform(0.1, 2.0, (n, 3)), dtype)
    solver, dt = rigid.RotationSolver(), 0.01
    kernel = jax.jit(lambda q, w, i, h: body_kernel.rotate_bodies(q, w, None, i, h, solver))
    assert "jaxdem_free_rotation" in str(jax.make_jaxpr(kernel)(q, q[:, 1:], inertia, 0.01))
    for scale in (1e-3, 1.0, 30.0):  # turns of about 1e-5, 1e-2 and 0.3 rad
        w = jnp.asarray(rng.normal(0.0, scale, (n, 3)), dtype)
        got = kernel(q, w, inertia, dt)
        want = rigid.rotate_bodies(q, w, None, inertia, dt, solver)
        for g, r in zip(got, want, strict=True):
            assert g.shape == r.shape and g.dtype == r.dtype
            size = np.max(np.abs(np.asarray(r)), axis=1, keepdims=True)
            assert np.max(np.abs(np.asarray(g) - np.asarray(r)) / size) < 64 * eps
    # one axis: q = (cos, sin) of half the angle, whatever its size
    angle = np.array([0.3, 2.0, -3.5, 7.0, 100.0, -2.5e3, 1e5, 3e7])
    w = np.zeros((angle.size, 3))
    w[:, 0] = angle
    one = jnp.asarray(np.tile([1.0, 0.0, 0.0, 0.0], (angle.size, 1)), dtype)
    q1, w1 = kernel(one, jnp.asarray(w, dtype), jnp.ones((angle.size, 3), dtype), 1.0)
    half = np.asarray(jnp.asarray(angle, dtype), np.float64) / 2
    np.testing.assert_allclose(q1[:, 0], np.cos(half), rtol=0, atol=1e3 * eps)
    np.testing.assert_allclose(q1[:, 1], np.sin(half), rtol=0, atol=1e3 * eps)
    np.testing.assert_array_equal(w1, jnp.asarray(w, dtype))

    w = jnp.asarray(rng.normal(0.0, 10.0, (n, 3)), dtype)
    weights = jnp.asarray(rng.normal(size=(n, 7)), dtype)

    def outcome(fn, q, w, h):
        q2, w2 = fn(q, w, None, inertia, h, solver)
        return jnp.sum(weights * jnp.concatenate([q2, w2], axis=1))

    args = (q, w, jnp.asarray(dt, dtype))
    g_kernel = jax.grad(lambda *a: outcome(body_kernel.rotate_bodies, *a), (0, 1, 2))(*args)
    g_law = jax.grad(lambda *a: outcome(rigid.rotate_bodies, *a), (0, 1, 2))(*args)
    _assert_close(g_law, g_kernel, TOL[dtype])
    tangent = tuple(jnp.ones_like(a) for a in args)
    _, t_kernel = jax.jvp(lambda *a: outcome(body_kernel.rotate_bodies, *a), args, tangent)
    _, t_law = jax.jvp(lambda *a: outcome(rigid.rotate_bodies, *a), args, tangent)
    _assert_close(t_law, t_kernel, TOL[dtype])
    steps = jnp.asarray([0.005, 0.02], dtype)
    batched = jax.vmap(lambda h: kernel(q, w, inertia, h))(steps)
    for i, h in enumerate(steps):
        for b, s in zip(batched, kernel(q, w, inertia, h), strict=True):
            np.testing.assert_array_equal(b[i], s)
