"""Neighbour lists: every backend against an O(N^2) reference, overflow recovery,
unbounded free space, periodic faces, the skin criterion, and contact history
across rebuilds (jaxdem.neighbors.lists, jaxdem.neighbors.jaxmd).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine.integrate import build_neighbors
from jaxdem.neighbors import lists as nb
from jaxdem.physics.contact import ContactHistory

R = 0.01  # sphere radius [m]
RHO = 2700.0  # density [kg/m^3]

_build = jax.jit(nb.build, static_argnums=3)
# as the engine builds them: the cell search by the compiled CPU kernel where it applies
_build_engine = jax.jit(build_neighbors, static_argnums=3)
_remap = jax.jit(nb.remap_history, static_argnums=4)


def _has_jaxmd():
    try:
        import jax_md  # noqa: F401
    except ImportError:
        return False
    return True


# Every jax-md variant runs in the default suite: twice (2026-12-18, after long runs of
# other tests on the same worker) a worker of the slow job crashed with a segfault in a
# jax-md test that passes alone, and the default suite never did; the cause is not found.
JAXMD = pytest.param(
    "jaxmd", marks=pytest.mark.skipif(not _has_jaxmd(), reason="jax-md not installed")
)


# -- reference ---------------------------------------------------------------
def reference_pairs(pos, radius, skin, periodic_box=None, rel_band=1e-5):
    """O(N^2) pair sets in float64: ``(sure, maybe)`` of pairs ``(i, j)``, ``i < j``.

    ``sure`` holds the pairs closer than ``s_i + s_j + skin`` by more than
    ``rel_band`` (relative); ``maybe`` also holds the pairs within the band,
    where float32 rounding may go either way.
    """
    pos = np.asarray(pos, np.float64)
    radius = np.asarray(radius, np.float64)
    d = pos[None, :, :] - pos[:, None, :]
    if periodic_box is not None:
        box = np.asarray(periodic_box, np.float64)
        d = d - box * np.round(d / box)
    dist = np.sqrt(np.sum(d * d, axis=-1))
    reach = radius[:, None] + radius[None, :] + skin
    upper = np.triu(np.ones((len(radius),) * 2, dtype=bool), k=1)
    sure = (dist < reach * (1 - rel_band)) & upper
    maybe = (dist < reach * (1 + rel_band)) & upper
    as_set = lambda m: {(int(i), int(j)) for i, j in zip(*np.nonzero(m), strict=True)}  # noqa: E731
    return as_set(sure), as_set(maybe)


def listed_pairs(nbrs):
    """Pairs ``(i, j)`` of a :class:`NeighborList`; checks the list holds each once,
    ``i < j``, sorted by ``i``, its entries first and its count in ``n_pairs``."""
    n = np.asarray(nbrs.ref_pos).shape[0]
    lo, hi = np.asarray(nbrs.lo), np.asarray(nbrs.hi)
    used = lo < n
    k = int(used.sum())
    assert used[:k].all() and not used[k:].any(), "the list's entries are not at its front"
    assert np.all(np.diff(lo[:k]) >= 0), "the list is not sorted by its lower index"
    from_flat = list(zip(lo[:k].tolist(), hi[:k].tolist(), strict=True))
    assert all(i < j < n for i, j in from_flat)
    assert len(set(from_flat)) == len(from_flat), "a pair is listed twice"
    assert int(nbrs.n_pairs) == len(from_flat)
    return set(from_flat)


def assert_same_pairs(nbrs, pos, radius, skin, periodic_box=None):
    assert not bool(nbrs.overflow)
    got = listed_pairs(nbrs)
    sure, maybe = reference_pairs(pos, radius, skin, periodic_box)
    missing = sure - got
    extra = got - maybe
    assert not missing, f"{len(missing)} neighbours missing, e.g. {sorted(missing)[:5]}"
    assert not extra, f"{len(extra)} spurious neighbours, e.g. {sorted(extra)[:5]}"
    assert len(sure) > len(radius) // 2, "test packing too sparse to be meaningful"


# -- packings -----------------------------------------------------------------
N_PACK = 400
SKIN = 0.2 * R
CELL = 2 * R + SKIN
BOX = (0.16, 0.16, 0.16)
BOX_SKEW = (0.2, 0.13, 0.09)  # non-cubic periodic box: 9 x 5 x 4 cells


def packing(kind, size, seed=0):
    """Random positions (overlaps allowed) and radii; ``kind`` is (radii, layout)."""
    radii, layout = kind
    rng = np.random.default_rng(seed)
    n = N_PACK
    radius = np.full(n, R) if radii == "mono" else rng.uniform(0.4 * R, R, n)
    if layout == "cube":
        pos = rng.uniform(0.0, 0.12, (n, 3))
    elif layout == "column":  # long along z: wraps jax-md's free-space grid several times
        pos = rng.uniform(0.0, 1.0, (n, 3)) * np.array([0.05, 0.05, 3.0])
        pos[: n // 2, 2] = rng.uniform(0.0, 0.12, n // 2)  # and a dense end
    elif layout == "far":  # far from the origin, straddling negative coordinates
        pos = rng.uniform(-0.06, 0.06, (n, 3)) + np.array([-250.0, 40.0, 120.0])
    elif layout.startswith("periodic"):
        box = np.asarray(size)
        pos = rng.uniform(0.0, 1.0, (n, 3)) * box
        if layout == "periodic-images":  # some given as images outside [0, L)
            pos[:40] += box * rng.integers(-2, 3, (40, 3))
    else:
        raise ValueError(layout)
    return pos.astype(np.float32), radius.astype(np.float32)


CASES = [
    (("mono", "cube"), None),
    (("poly", "cube"), None),
    (("poly", "column"), None),
    (("mono", "far"), None),
    (("mono", "periodic"), BOX),
    (("poly", "periodic"), BOX_SKEW),
    # Positions given outside [0, L) (Simulation.create does not wrap them). With L
    # not a multiple of the cell size the cell backend must fold positions, not
    # integer cell coordinates (fails without the _candidates_cell wrap patch).
    (("poly", "periodic-images"), BOX_SKEW),
]


def _config(backend, periodic_box, **kw):
    base = dict(
        capacity=48,
        pair_capacity=16 * N_PACK,
        wall_capacity=1,
        skin=SKIN,
        cell_size=CELL,
        cell_capacity=24,
        table_size=1 << 11,
        periodic_box=periodic_box,
        backend=backend,
    )
    base.update(kw)
    return nb.NeighborConfig(**base)


@pytest.mark.parametrize("backend", ["brute", "cell", JAXMD])
@pytest.mark.parametrize("kind,periodic_box", CASES, ids=lambda c: "-".join(map(str, c or "")))
def test_backend_matches_bruteforce(backend, kind, periodic_box):
    if backend == "brute" and kind[1] in ("column", "far"):
        pytest.skip("brute is position-independent; covered by the other layouts")
    pos, radius = packing(kind, periodic_box)
    cfg = _config(backend, periodic_box)
    nbrs = _build(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK), cfg)
    assert_same_pairs(nbrs, pos, radius, SKIN, periodic_box)
    lo = np.asarray(nbrs.lo)
    counts = np.bincount(lo[lo < N_PACK], minlength=N_PACK)
    assert int(nbrs.max_count) == counts.max()
    if backend == "cell":  # the compiled search: the same lists, far from the origin and
        # with positions given outside the periodic box included
        engine = _build_engine(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK), cfg)
        for a, b in zip(jax.tree.leaves(engine), jax.tree.leaves(nbrs), strict=True):
            np.testing.assert_array_equal(a, b)
    if periodic_box is not None:  # some pairs really are across a face
        x = np.asarray(pos, np.float64)
        direct = {(i, j) for i, j in listed_pairs(nbrs)
                  if np.linalg.norm(x[i] - x[j]) < radius[i] + radius[j] + SKIN}  # fmt: skip
        assert len(direct) < len(listed_pairs(nbrs))


@pytest.mark.parametrize("periodic_box", [None, BOX], ids=["free", "periodic"])
def test_large_particles_last_are_paired_directly(periodic_box):
    """Two intruders (six times the grains' radius) last: cells sized for the grains
    find the same pairs as brute force, including large-large and large-small ones."""
    pos, radius = packing(("poly", "periodic" if periodic_box else "cube"), periodic_box)
    radius = radius.copy()
    radius[-2:] = 6 * R
    assert nb.large_tail(radius) == 2 and nb.large_tail(radius[:-2]) == 0
    cfg = _config("cell", periodic_box, n_large=2, cell_size=2 * R + SKIN)
    assert nb.cell_reach(radius, cfg) == pytest.approx(2 * float(radius[:-2].max()) + SKIN)
    nbrs = _build(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK), cfg)
    assert_same_pairs(nbrs, pos, radius, SKIN, periodic_box)
    big = {(i, j) for i, j in listed_pairs(nbrs) if j >= N_PACK - 2}
    assert len(big) > 20
    # without n_large the same small cells miss the intruders' pairs
    blind = _build(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK),
                   _config("cell", periodic_box, cell_size=2 * R + SKIN))  # fmt: skip
    assert len(listed_pairs(blind)) < len(listed_pairs(nbrs))


def test_cells_sharing_a_hash_key_list_each_pair_once():
    """A hash table of 16 keys for some 200 occupied cells: most particles have
    neighbour cells that share a key, so the same candidates come from two cells;
    each pair is still listed once, and the pairs are brute force's."""
    pos, radius = packing(("poly", "cube"), None)
    cfg = _config("cell", None, table_size=16, cell_capacity=N_PACK, capacity=96)
    nbrs = _build(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK), cfg)
    assert not bool(nbrs.overflow)
    assert_same_pairs(nbrs, pos, radius, SKIN)  # listed_pairs: none twice
    # the repeats took slots before they were dropped: more than the pairs need
    lo = np.asarray(nbrs.lo)
    assert int(nbrs.max_count) > np.bincount(lo[lo < N_PACK], minlength=N_PACK).max()


# the cell search with a large tail covers the plain one too
@pytest.mark.parametrize("backend", ["brute", "cell", JAXMD])
def test_refit_lists_are_the_build_at_the_new_capacities(backend):
    """Cut or padded to other capacities, a build's lists are bit for bit those of a
    build at those capacities (what spares Simulation.create its second compilation);
    lists that do not fit are refused."""
    from jaxdem.engine.capacity import fit

    n_large = 2 if backend == "cell" else 0
    pos, radius = packing(("poly", "cube"), None)
    radius[len(radius) - n_large :] = 4 * R
    walls = jd.box((0.0, 0.0, 0.0), (0.12, 0.12, 0.12), jd.Material(k_n=1.0))
    build = functools.partial(
        _build, jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK),
        wall_pos=walls.position(0.0), wall_normal=walls.normal,
    )  # fmt: skip
    big = _config(backend, None, wall_capacity=N_PACK, n_large=n_large)
    wide = build(cfg=big)
    assert int(wide.n_pairs) > 0 and int(wide.n_wall_pairs) > 0
    small = fit(big, wide)
    if backend == "jaxmd":  # its candidates' order follows its cell capacity
        assert not nb.refits(wide, big, small)
        small = dataclasses.replace(small, cell_capacity=big.cell_capacity)
    assert all(
        getattr(small, k) < getattr(big, k) for k in ("capacity", "pair_capacity", "wall_capacity")
    )
    narrow = build(cfg=small)
    for got, want in ((nb.refit(wide, big, small), narrow), (nb.refit(narrow, small, big), wide)):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    tight = dataclasses.replace(big, pair_capacity=int(wide.n_pairs) - 1)
    assert not nb.refits(wide, big, tight)
    with pytest.raises(jd.InputError, match="build them again"):
        nb.refit(wide, big, tight)


def test_create_lists_an_intruder_directly():
    grid = np.stack(np.meshgrid(*[np.arange(10)] * 2, np.arange(3), indexing="ij"), -1)
    pos = np.vstack([0.003 * grid.reshape(-1, 3), [[0.015, 0.015, 0.03]]])
    radius = np.append(np.full(300, 0.001), 0.01)
    sim = jd.Simulation.create(pos, radius, density=2700.0, material=jd.Material(k_n=1e4), dt=1e-6)
    cfg = sim.system.neighbors
    assert cfg.n_large == 1
    assert cfg.skin == pytest.approx(0.2 * 0.001)
    assert cfg.cell_size < 0.01  # sized for the grains, not the intruder


@pytest.mark.parametrize("backend", ["cell", JAXMD])
def test_same_body_pairs_are_excluded(backend):
    pos, radius = packing(("mono", "cube"), None)
    body = np.arange(N_PACK) // 2  # dimers
    nbrs = _build(jnp.asarray(pos), jnp.asarray(radius), jnp.asarray(body), _config(backend, None))
    got = listed_pairs(nbrs)
    sure, maybe = reference_pairs(pos, radius, SKIN)
    keep = lambda s: {(i, j) for i, j in s if body[i] != body[j]}  # noqa: E731
    assert keep(sure) <= got <= keep(maybe)


@pytest.mark.parametrize("backend", ["cell", JAXMD])
def test_overflow_flags_and_counts(backend):
    pos, radius = packing(("mono", "cube"), None)
    args = (jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK))
    ample = _build(*args, _config(backend, None))
    assert not bool(ample.overflow)
    true_count = int(ample.max_count)
    true_occ = int(ample.max_occupancy)

    few_slots = _build(*args, _config(backend, None, capacity=2))
    assert bool(few_slots.overflow)
    assert int(few_slots.max_count) == true_count  # the true count, for reallocation

    true_pairs = int(ample.n_pairs)
    short_list = _build(*args, _config(backend, None, pair_capacity=true_pairs - 1))
    assert bool(short_list.overflow) and int(short_list.n_pairs) == true_pairs
    exact = _build(*args, _config(backend, None, pair_capacity=true_pairs))
    assert not bool(exact.overflow)

    full_cells = _build(*args, _config(backend, None, cell_capacity=1))
    assert bool(full_cells.overflow)
    assert int(full_cells.max_occupancy) == true_occ > 1


def test_jaxmd_is_not_imported_by_jaxdem():
    import subprocess
    import sys

    code = "import sys, jaxdem as jd; jd.Simulation; jd.box; print('jax_md' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_jaxmd_small_periodic_box_raises():
    pytest.importorskip("jax_md")
    cfg = _config("jaxmd", (0.05, 0.2, 0.2))  # 2 cells along x
    pos, radius = packing(("mono", "periodic"), (0.05, 0.2, 0.2))
    with pytest.raises(ValueError, match="smaller than 3 cells"):
        _build(jnp.asarray(pos), jnp.asarray(radius), jnp.arange(N_PACK), cfg)


# -- simulations ---------------------------------------------------------------
def material(**kw):
    kw.setdefault("k_n", 2e4)
    return jd.Material(**kw)


def assert_close_state(a, b, atol):
    for name in ("pos", "vel", "spin"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        err = np.max(np.abs(x - y))
        assert err <= atol * max(1.0, np.max(np.abs(x))), f"{name} differs by {err:.3g}"


def collapsing_cluster(n_side=3, gap=0.5 * R, speed=0.3):
    """``n_side^3`` spheres on a lattice with gaps, all moving toward the centre.

    The centre sits 2.1 R into a cell of the default size 2.2 R, so once the
    spheres touch, neighbouring lattice planes share cells (occupancy 1 -> 8),
    while the count of higher-index neighbours goes 0 -> 3 and the number of
    pairs 0 -> 54.
    """
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = g * (2 * R + gap)
    pos = pos - pos.mean(axis=0)
    rng = np.random.default_rng(3)
    pos = pos + rng.uniform(-0.05 * R, 0.05 * R, pos.shape)
    vel = -pos / np.max(np.linalg.norm(pos, axis=1)) * speed
    return pos + (5 * 2.2 * R + 2.1 * R), vel


def with_lists(sim, cfg):
    """``sim`` with its lists rebuilt at exactly the capacities of ``cfg`` (no
    headroom or floors, unlike ``Simulation.rebuild_neighbors``), history kept."""
    return sim.with_neighbor_config(cfg)


def _collapse(sim, n_steps=1000, chunk=250):
    return sim.run(n_steps, chunk=chunk, progress=False)


def _assert_same_collapse(tight, ample):
    assert not bool(tight.state.nbrs.overflow) and not bool(ample.state.nbrs.overflow)
    # Mid-collapse: many real contacts, and every one of them was found.
    n_contacts = int(ample.state.diagnostics.n_pair_contacts)
    assert n_contacts >= 10
    assert int(tight.state.diagnostics.n_pair_contacts) == n_contacts
    assert_close_state(tight.state, ample.state, atol=1e-6)


COLLAPSE = dict(
    density=RHO, material=material(k_n=1e5), dt=3e-5, neighbors=jd.NeighborSearch(skin=0.2 * R)
)


def _tight_and_ample(**tight):
    """Run the collapse with the lists first sized by ``tight`` (valid at t = 0,
    too small later), then again with the capacities the driver ended up with
    from the start (same structure: one compilation)."""
    pos, vel = collapsing_cluster()
    sim = jd.Simulation.create(pos, R, velocities=vel, **COLLAPSE)
    cfg0 = dataclasses.replace(sim.system.neighbors, **tight)
    run = _collapse(with_lists(sim, cfg0))
    grown = run.system.neighbors
    ample = _collapse(with_lists(sim, grown))
    assert ample.system.neighbors == grown  # it never overflowed
    return cfg0, run, ample


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_overflow_recovery_slots():
    """2 slots per particle at the start (no neighbours yet), 3 needed
    mid-collapse: the driver grows the slots, redoes the chunk, and the run
    equals one that had enough slots from the start."""
    cfg0, tight, ample = _tight_and_ample(capacity=2)
    assert tight.system.neighbors.capacity > cfg0.capacity, "no overflow happened"
    _assert_same_collapse(tight, ample)


@pytest.mark.slow
def test_overflow_recovery_slots_pairs_and_cells():
    """Also a pair list of 8 and 1 particle per cell (occupancy reaches 8)."""
    cfg0, tight, ample = _tight_and_ample(capacity=2, pair_capacity=8, cell_capacity=1)
    grown = tight.system.neighbors
    assert grown.capacity > 2 and grown.pair_capacity > 8 and grown.cell_capacity > 1
    _assert_same_collapse(tight, ample)


HEAD_ON_SPEED = 0.2


def _free_space_sim(backend, offset_pair, offset_all):
    """A cluster of 8 resting spheres and a pair colliding head-on at ``offset_pair``."""
    g = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    cluster = g * 3 * R
    pair = np.array([[-1.5 * R, 0, 0], [1.5 * R, 0, 0]]) + np.asarray(offset_pair)
    pos = np.concatenate([cluster, pair]) + np.asarray(offset_all)
    vel = np.zeros_like(pos)
    vel[-2, 0], vel[-1, 0] = HEAD_ON_SPEED, -HEAD_ON_SPEED
    return jd.Simulation.create(
        pos,
        R,
        density=RHO,
        velocities=vel,
        material=material(e_n=0.5, mu_s=0.0),
        dt=2e-5,
        neighbors=jd.NeighborSearch(skin=0.2 * R, capacity=8, backend=backend),
    )


@pytest.mark.parametrize("backend", ["cell", JAXMD])
@pytest.mark.parametrize(
    "offset_pair,offset_all",
    [((100.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((0.0, 0.5, 0.0), (-80.0, 35.0, 120.0))],
    ids=["pair-100m-away", "all-translated"],
)
def test_collision_far_outside_initial_region(backend, offset_pair, offset_all):
    sim = _free_space_sim(backend, offset_pair, offset_all)
    # 1 R gap closed at 0.4 m/s -> contact after 0.025 s; tau ~ 1.6 ms.
    sim = sim.run(2000, chunk=500, progress=False)
    v = np.asarray(sim.state.vel)
    # The velocities reversed (e_n = 0.5). Loose tolerance: at 100 m a float32
    # position step (4e-6 m) is below the coordinate's ulp (7.6e-6 m), so the
    # dynamics is coarse there, but the contact was found.
    ratio = HEAD_ON_SPEED * 0.5
    np.testing.assert_allclose(v[-2:, 0], [-ratio, ratio], rtol=0.25)
    assert abs(v[-2, 0] + v[-1, 0]) < 1e-6 * HEAD_ON_SPEED  # momentum
    assert np.all(v[:8] == 0), "the resting cluster was disturbed"
    assert not bool(sim.state.nbrs.overflow)


@pytest.mark.parametrize("backend", ["cell", JAXMD])
def test_periodic_contact_across_face(backend):
    box = (0.1, 0.1, 0.1)
    pos = np.array([[0.1 - 1.2 * R, 0.05, 0.05], [1.2 * R, 0.05, 0.05]])  # 0.4 R gap via the face
    vel = np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    sim = jd.Simulation.create(
        pos,
        R,
        density=RHO,
        velocities=vel,
        material=material(e_n=1.0, mu_s=0.0),
        dt=2e-5,
        periodic_box=box,
        neighbors=jd.NeighborSearch(capacity=4, backend=backend),
    )
    sim = sim.run(1500, chunk=500, progress=False)  # contact at 0.02 s, over by ~0.022 s
    v = np.asarray(sim.state.vel)
    # Equal masses, e_n = 1: the velocities are exchanged through the face.
    np.testing.assert_allclose(v[:, 0], [0.0, 0.2], atol=2e-3)
    x = np.asarray(sim.state.pos)
    assert np.all((x >= 0) & (x < 0.1)), "positions are not wrapped into the box"


def predicted_builds(disp, skin, reach=None):
    """Builds the skin rule makes for a displacement history ``disp`` (one per step).

    The rule: rebuild when a particle moved more than ``(skin - reach) / 2`` since
    the last build, ``reach`` being one step's travel (per step; default 0).
    """
    reach = np.zeros_like(disp) if reach is None else reach
    ref, count = 0.0, 0
    for x, r in zip(disp, reach, strict=True):
        if abs(x - ref) > 0.5 * (skin - r):
            ref, count = x, count + 1
    return count


def test_rebuilds_follow_skin_criterion():
    """Free fall from rest: x_n = g dt^2 n^2 / 2 exactly (KDK with constant force).

    Same structure as the sliding-pair runs below (3 spheres, 1 floor, skin
    0.5 R), so it shares their compilation; the floor is far below.
    """
    g, dt, skin, n_steps = 9.81, 1e-4, 0.5 * R, 2000
    pos = np.array([[0.0, 0.0, 0.0], [4 * R, 0.0, 0.0], [0.0, 4 * R, 0.0]])
    sim = _floor_sim(pos, np.zeros((3, 3)), skin=skin, floor=-1.0, dt=dt, g=g)
    builds0 = int(sim.state.nbrs.n_builds)
    sim = sim.run(n_steps, chunk=SLIDE_CHUNK, progress=False)
    n = np.arange(1, n_steps + 1)
    disp = 0.5 * g * dt**2 * n**2
    reach = g * dt * (n - 1) * dt  # speed at the start of step n, times dt
    expected = predicted_builds(disp, skin, reach)
    assert expected > 3
    got = int(sim.state.nbrs.n_builds) - builds0
    assert got == expected
    # ... about total displacement / (skin / 2): each rebuild overshoots the
    # threshold by at most one step's displacement (and the threshold shrinks by
    # half a step's travel).
    step_max = disp[-1] - disp[-2]
    assert disp[-1] / (0.5 * skin + step_max) <= expected <= disp[-1] / (0.5 * (skin - step_max))
    np.testing.assert_allclose(np.asarray(sim.state.pos[:, 2]), -disp[-1], rtol=1e-4)
    # At rest (gravity off): never rebuilt.
    rest = _floor_sim(pos, np.zeros((3, 3)), skin=skin, floor=-1.0, dt=dt, g=0.0)
    b1 = int(rest.state.nbrs.n_builds)
    rest = rest.run(SLIDE_CHUNK, chunk=SLIDE_CHUNK, progress=False)
    assert int(rest.state.nbrs.n_builds) == b1


# -- contact history across rebuilds ---------------------------------------------
def _floor_sim(pos, vel, *, skin, floor=0.0, dt=2e-5, g=9.81):
    mat = material(k_n=2e4, e_n=0.5, mu_s=0.3)
    sim = jd.Simulation.create(
        pos,
        R,
        density=RHO,
        velocities=vel,
        material=mat,
        walls=jd.plane((0, 0, floor), (0, 0, 1), mat),
        gravity=(0, 0, -g),
        dt=dt,
        neighbors=jd.NeighborSearch(skin=skin),
    )
    # Fixed capacities (ample here), so runs of the same skin share one compilation.
    fixed = dataclasses.replace(
        sim.system.neighbors, capacity=8, pair_capacity=64, wall_capacity=16
    )
    return with_lists(sim, fixed)


def _sliding_pair(skin):
    """Sphere B (index 2) sits on sphere A (index 1, resting on a floor)
    off-centre and slides off: a sustained frictional pair contact with a
    loaded tangential spring. Bystander 0 rests on the floor 0.3 R from A: it is
    A's neighbour with a large skin but not with a tiny one, so the (A, B)
    pair sits at a different place in the pair list in the two runs."""
    off = 0.35 * R
    lift = math.sqrt((2 * R - 2e-5) ** 2 - off**2)
    pos = np.array([[0.0, -2.3 * R, R], [0.0, 0.0, R], [off, 0.0, R + lift]])
    vel = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.05, 0.0]])
    return _floor_sim(pos, vel, skin=skin)


A, B = 1, 2
SLIDE_CHUNK = 500


@functools.cache
def _sliding_runs():
    trajs = {}
    for name, skin in (("big", 0.5 * R), ("tiny", 1e-9)):
        sim = _sliding_pair(skin)
        states = []
        for _ in range(3):
            sim = sim.run(SLIDE_CHUNK, chunk=SLIDE_CHUNK, progress=False)
            states.append(sim)
        trajs[name] = states
    return trajs


def _slot(sim, i, j):
    """Index of the pair (i, j), i < j, in the flat pair list."""
    lo, hi = np.asarray(sim.state.nbrs.lo), np.asarray(sim.state.nbrs.hi)
    slot = np.nonzero((lo == i) & (hi == j))[0]
    assert len(slot) == 1, f"pair ({i}, {j}) not listed once"
    return int(slot[0])


def _pair_history(sim, i, j):
    """History of the pair (i, j) (leaves as numpy scalars)."""
    k = _slot(sim, i, j)
    return jax.tree.map(lambda h: np.asarray(h)[k], sim.state.contacts.pairs)


def _slip(hist):
    return np.array([hist.slip.x, hist.slip.y, hist.slip.z])


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_history_survives_rebuilds_tiny_vs_large_skin():
    trajs = _sliding_runs()
    big, tiny = trajs["big"], trajs["tiny"]
    # tiny skin: rebuilt (and history remapped) at almost every step
    assert int(tiny[-1].state.nbrs.n_builds) - int(big[-1].state.nbrs.n_builds) > 1000
    for a, b in zip(big, tiny, strict=True):
        assert int(a.state.diagnostics.n_pair_contacts) == 1  # A-B still touching
        assert (_slot(a, A, B), _slot(b, A, B)) == (1, 0)  # bystander listed only in `big`
        slip_a = _slip(_pair_history(a, A, B))
        slip_b = _slip(_pair_history(b, A, B))
        assert np.linalg.norm(slip_a) > 1e-7, "tangential spring not loaded"
        np.testing.assert_allclose(slip_b, slip_a, rtol=1e-5, atol=1e-12)
        assert_close_state(a.state, b.state, atol=1e-7)


@pytest.mark.slow  # 25 s; the default suite must stay under 10 min cold
def test_history_survives_explicit_rebuild_and_matters():
    """Rebuild mid-contact under the tiny-skin config (the pair moves in the
    list): the history moves bit for bit and the motion continues as if
    nothing happened."""
    trajs = _sliding_runs()
    mid, end = trajs["big"][0], trajs["big"][1]
    before = _pair_history(mid, A, B)
    # the public rebuild (re-sized lists) keeps it too
    resized = mid.rebuild_neighbors()
    for x, y in zip(
        jax.tree.leaves(before), jax.tree.leaves(_pair_history(resized, A, B)), strict=True
    ):
        np.testing.assert_array_equal(x, y)
    switched = with_lists(mid, trajs["tiny"][0].system.neighbors)
    assert (_slot(mid, A, B), _slot(switched, A, B)) == (1, 0)
    after = _pair_history(switched, A, B)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(x, y)
    cont = switched.run(SLIDE_CHUNK, chunk=SLIDE_CHUNK, progress=False)
    assert_close_state(cont.state, end.state, atol=1e-7)
    # Control: wiping the history changes the motion (measured: 4e-4 m/s,
    # 0.18 rad/s after 500 steps), so the checks above have teeth.
    pairs = jax.tree.map(jnp.zeros_like, mid.state.contacts.pairs)
    wiped = dataclasses.replace(
        mid.state, contacts=dataclasses.replace(mid.state.contacts, pairs=pairs)
    )
    wiped = dataclasses.replace(mid, state=wiped)
    wiped = wiped.run(SLIDE_CHUNK, chunk=SLIDE_CHUNK, progress=False)
    err = np.max(np.abs(np.asarray(wiped.state.vel) - np.asarray(end.state.vel)))
    assert err > 1e-4


# -- remap_history -------------------------------------------------------------------
def _keyed(nbrs, hist, n_walls):
    """{(lo, hi): leaves} for pairs and {(p, w): leaves} for wall contacts."""
    pairs_h, walls_h = hist
    n = nbrs.ref_pos.shape[0]
    lo, hi = np.asarray(nbrs.lo), np.asarray(nbrs.hi)
    leaves = [np.asarray(x) for x in jax.tree.leaves(pairs_h)]
    pairs = {(int(a), int(b)): tuple(x[k] for x in leaves)
             for k, (a, b) in enumerate(zip(lo, hi, strict=True)) if a < n}  # fmt: skip
    wp, ww = np.asarray(nbrs.wall_p), np.asarray(nbrs.wall_w)
    leaves = [np.asarray(x) for x in jax.tree.leaves(walls_h)]
    walls = {(int(a), int(b)): tuple(x[k] for x in leaves)
             for k, (a, b) in enumerate(zip(wp, ww, strict=True)) if a < n}  # fmt: skip
    return pairs, walls


def _random_history(like, rng):
    return jax.tree.map(lambda h: jnp.asarray(rng.normal(size=h.shape), h.dtype), like)


def test_remap_history_follows_pairs_and_wall_contacts():
    """Old lists at x0, new ones at x1 (some pairs gone, some new, the rest moved
    within the lists) with larger capacities: every surviving pair and
    particle-wall contact keeps its history bit for bit, new ones start at zero."""
    rng = np.random.default_rng(0)
    pos0, radius = packing(("poly", "cube"), None)
    pos1 = pos0 + rng.normal(0.0, 0.15 * R, pos0.shape).astype(np.float32)
    walls = jd.plane((0, 0, 0.02), (0, 0, 1), jd.Material(k_n=1.0)) + jd.plane(
        (0, 0.1, 0), (0, -1, 0), jd.Material(k_n=1.0)
    )
    w_pos, w_n = walls.position(0.0), walls.normal
    body = jnp.arange(N_PACK)
    cfg0 = _config("cell", None, wall_capacity=N_PACK)
    cfg1 = dataclasses.replace(
        cfg0, capacity=64, pair_capacity=20 * N_PACK, wall_capacity=2 * N_PACK
    )
    old = _build(jnp.asarray(pos0), jnp.asarray(radius), body, cfg0, w_pos, w_n)
    new = _build(jnp.asarray(pos1), jnp.asarray(radius), body, cfg1, w_pos, w_n)
    assert not bool(old.overflow) and not bool(new.overflow)
    pairs0 = _random_history(ContactHistory.zeros((cfg0.pair_capacity,), jnp.float32), rng)
    walls0 = _random_history(ContactHistory.zeros((cfg0.wall_capacity,), jnp.float32), rng)
    pairs1, walls1 = _remap(old, new, pairs0, walls0, walls.count)
    assert jax.tree.leaves(pairs1)[0].shape == (cfg1.pair_capacity,)
    assert jax.tree.leaves(walls1)[0].shape == (cfg1.wall_capacity,)

    before = _keyed(old, (pairs0, walls0), walls.count)
    after = _keyed(new, (pairs1, walls1), walls.count)
    for kind, b, a in zip(("pair", "wall"), before, after, strict=True):
        kept, fresh = set(a) & set(b), set(a) - set(b)
        assert min(len(kept), len(fresh), len(set(b) - set(a))) >= 3, kind
        for key in kept:
            assert a[key] == b[key], (kind, key)
        for key in fresh:
            assert all(v == 0 for v in a[key]), (kind, key)
    # and positions in the lists did change for surviving pairs
    moved = [k for k in set(after[0]) & set(before[0])
             if _index_of(new, k) != _index_of(old, k)]  # fmt: skip
    assert len(moved) > 10


def _index_of(nbrs, pair):
    lo, hi = np.asarray(nbrs.lo), np.asarray(nbrs.hi)
    return int(np.nonzero((lo == pair[0]) & (hi == pair[1]))[0][0])


def test_grow_when_the_overflow_was_at_an_earlier_rebuild_of_the_chunk():
    """Overflow flagged but the last rebuild's counts fit: every list grows (no endless redo)."""
    import dataclasses

    import jax.numpy as jnp

    from jaxdem.engine.capacity import grow

    sim = jd.Simulation.create(
        np.array([[0.0, 0, 0], [3.0, 0, 0]]), 1.0, masses=1.0, material=jd.Material(k_n=1.0),
        dt=1e-3,
    )  # fmt: skip
    cfg = sim.system.neighbors
    nbrs = dataclasses.replace(sim.state.nbrs, overflow=jnp.asarray(True))
    bigger = grow(cfg, nbrs)
    assert bigger.capacity > cfg.capacity and bigger.pair_capacity > cfg.pair_capacity
    assert bigger.wall_capacity > cfg.wall_capacity and bigger.cell_capacity > cfg.cell_capacity
    assert grow(cfg, sim.state.nbrs) == cfg  # no overflow: nothing changes


def test_an_overflowing_pair_list_grows_by_a_quarter_not_twice():
    """A pair list a few entries too short grows 1.25x (every entry costs a contact law
    evaluation each step); one far too short grows to its count times 1.1 plus 64."""
    import dataclasses

    from jaxdem.engine.capacity import grow

    g = np.arange(7) * 0.95  # spacing inside the reach 2 r + skin = 0.99: 3 pairs a sphere
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    sim = jd.Simulation.create(pos, 0.45, masses=1.0, material=jd.Material(k_n=1.0), dt=1e-3)
    nbrs = sim.state.nbrs
    count = int(nbrs.n_pairs)
    for short, expect in ((count - 5, int(np.ceil((count - 5) * 1.25))),
                          (count // 4, int(np.ceil(count * 1.1)) + 64)):  # fmt: skip
        cfg = dataclasses.replace(sim.system.neighbors, pair_capacity=short)
        over = dataclasses.replace(nbrs, overflow=np.asarray(True))
        bigger = grow(cfg, over)
        assert bigger.pair_capacity == expect > count
        assert bigger.capacity == cfg.capacity and bigger.wall_capacity == cfg.wall_capacity


def test_spatial_order_is_row_major_over_cells_with_bodies_whole():
    """``spatial_order``: a permutation; cells in row-major order (x fastest); each
    body's members together in their given order; bad input refused up front."""
    rng = np.random.default_rng(0)
    n_bodies, k = 200, 4
    centres = rng.uniform(0.0, 1.0, (n_bodies, 3))
    pos = np.repeat(centres, k, axis=0) + rng.normal(0.0, 1e-3, (n_bodies * k, 3))
    body = np.repeat(rng.permutation(n_bodies), k)  # ids not in order of the arrays
    order = jd.spatial_order(pos, body, cell_size=0.25)
    assert sorted(order.tolist()) == list(range(n_bodies * k))
    runs = body[order].reshape(n_bodies, k)
    assert np.all(runs == runs[:, :1])  # every body's members consecutive
    assert np.all(np.diff(order.reshape(n_bodies, k), axis=1) > 0)  # in their given order
    cell = np.floor((centres - centres.min(0)) / 0.25).astype(int)
    first = order.reshape(n_bodies, k)[:, 0] // k
    key = (cell[first, 2] * 4 + cell[first, 1]) * 4 + cell[first, 0]
    assert np.all(np.diff(key) >= 0)
    spheres = jd.spatial_order(pos)  # free spheres, the default cell size
    assert sorted(spheres.tolist()) == list(range(n_bodies * k))
    with pytest.raises(jd.InputError, match=r"\(N, 3\)"):
        jd.spatial_order(pos[:, :2])
    with pytest.raises(jd.InputError, match="body_ids"):
        jd.spatial_order(pos, body[:-1])
    with pytest.raises(jd.InputError, match="cell_size"):
        jd.spatial_order(pos, cell_size=0.0)
