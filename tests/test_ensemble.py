"""Ensembles: members equal single runs, one rebuild decision, shared reallocation, sharding."""

import dataclasses
import functools
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.004
MAT = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.4)


def _lattice_sim(seed, dtype=None, gravity=(0.0, 0.0, -9.81), n=48):
    """A loose jittered lattice above the floor of a box: falls into a pile."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = 0.02 + 0.012 * g + rng.uniform(-1e-3, 1e-3, g.shape)
    walls = jd.box((0, 0, 0), (0.1, 0.1, 0.4), MAT)
    return jd.Simulation.create(
        pos, R, density=2500.0, material=MAT, walls=walls, gravity=gravity, dt=2e-5, dtype=dtype
    )


def _shaken_aggregates(seed, dtype=np.float64):
    """Dumbbells and free spheres with rolling and twisting friction on a shaken floor."""
    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.4, mu_r=0.05, mu_t=0.05)
    rng = np.random.default_rng(seed)
    ij = np.stack(np.meshgrid(np.arange(4), np.arange(4), indexing="ij"), -1).reshape(-1, 2)
    left = np.column_stack([0.01 + 0.02 * ij[:, 0], 0.01 + 0.012 * ij[:, 1], np.full(16, 0.0045)])
    pairs = np.stack([left, left + [2 * R, 0, 0]], axis=1).reshape(-1, 3)  # 16 dumbbells
    free = np.concatenate([left + [0.005, 0.0, dz] for dz in (0.0095, 0.019)])  # 32 spheres
    pos = np.concatenate([pairs, free]) + rng.uniform(-5e-4, 5e-4, (64, 3))
    body = np.concatenate([np.repeat(np.arange(16), 2), 16 + np.arange(32)])
    walls = jd.box((0, 0, 0), (0.09, 0.055, 0.4), mat)
    floor = np.asarray(walls.normal)[:, 2] > 0.5
    walls = dataclasses.replace(
        walls,
        amplitude=np.where(floor[:, None], [0.0, 0.0, 1e-3], 0.0),
        omega=np.where(floor, 60.0, 0.0),
    )
    return jd.Simulation.create(
        pos, R, density=2500.0, velocities=rng.normal(0, 0.05, pos.shape), material=mat,
        walls=walls, gravity=(0, 0, -9.81), dt=2e-5, body_ids=body, dtype=dtype,
    )  # fmt: skip


def _assert_pack_then_unpack_gives_back(state):
    """Lists, contact history and per-body arrays survive packing member for member."""
    from jaxdem.engine import packing

    back = jax.jit(lambda s: packing.unpack(packing.pack(s), s))(state)  # one compilation
    same = ("lo", "hi", "wall_p", "wall_w", "ref_pos", "n_pairs", "n_wall_pairs")
    for name in same:
        np.testing.assert_array_equal(getattr(back.nbrs, name), getattr(state.nbrs, name))
    for a, b in zip(jax.tree.leaves(back.contacts), jax.tree.leaves(state.contacts), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(back.bodies), jax.tree.leaves(state.bodies), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.body, state.body)
    assert int(np.sum(np.asarray(state.nbrs.n_pairs))) > 0


def test_packed_layout_steps_each_member_as_the_vmap_layout_does(x64):
    """Aggregates, a moving wall, rolling and twisting friction: the members packed on
    one particle axis follow the same trajectories, contacts and diagnostics; and
    packing then unpacking an ensemble in contact gives it back bit for bit (one test,
    so the two share their compilations)."""
    # seeds whose lists get the same capacities: the three creations share their compilations
    ens = jd.Ensemble.stack([_shaken_aggregates(s) for s in (1, 4, 6)])
    assert ens.layout() == ("packed" if jax.default_backend() == "cpu" else "vmap")
    ens = ens.advance(1000, layout="vmap")  # into contact
    a = ens.advance(1000, layout="vmap")
    b = ens.advance(1000, layout="packed")
    _assert_pack_then_unpack_gives_back(b.state)
    sa, sb = a.state, b.state
    assert int(np.min(sa.diagnostics.n_pair_contacts)) >= 3  # contacts at work
    assert int(np.min(sa.diagnostics.n_wall_contacts)) >= 3
    np.testing.assert_allclose(sb.pos, sa.pos, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sb.vel, sa.vel, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sb.bodies.w_body, sa.bodies.w_body, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sb.body, sa.body)
    for name in ("n_pair_contacts", "n_wall_contacts", "max_overlap"):
        np.testing.assert_allclose(
            getattr(sb.diagnostics, name), getattr(sa.diagnostics, name), rtol=1e-12
        )
    # The contact history travels with its pair: same pairs, same springs, member by member.
    for i in range(3):
        ma, mb = a.member(i).state, b.member(i).state
        key = lambda st: st.nbrs.lo.astype(np.int64) * 10**6 + st.nbrs.hi  # noqa: E731
        common, ia, ib = np.intersect1d(key(ma), key(mb), return_indices=True)
        common = common < (ma.pos.shape[0] * 10**6)
        slip_a, slip_b = (np.asarray(m.contacts.pairs.slip.x) for m in (ma, mb))
        np.testing.assert_allclose(slip_b[ib[common]], slip_a[ia[common]], rtol=0, atol=1e-15)
        assert np.any(slip_a[ia[common]] != 0)
        assert int(mb.nbrs.n_wall_pairs) == int(np.sum(np.asarray(mb.nbrs.wall_p) < 64))


@pytest.mark.slow  # a minute on a cold compilation cache
def test_packed_layout_reports_overflow_and_run_grows_the_lists(x64):
    """An overflow in a packed run is reported on the members (the packed lists are
    shared, so on all of them); Ensemble.run grows the lists and redoes the chunk."""
    high = _lattice_sim(0, np.float64)
    high = high.__class__(high.state.with_positions(high.state.pos + 0.2), high.params,
                          high.system)  # fmt: skip
    low = _lattice_sim(1, np.float64)
    tight = dataclasses.replace(low.system.neighbors, capacity=2, pair_capacity=4)
    ens = jd.Ensemble.stack([s.with_neighbor_config(tight) for s in (high, low)])
    out = ens.advance(6000, layout="packed", throw=False)
    assert bool(out.state.nbrs.overflow[1])
    with pytest.raises(Exception, match="overflowed"):
        ens.advance(6000, layout="packed")
    grown = ens.run(6000, chunk=2000, progress=False, layout="packed")
    assert not bool(np.any(grown.state.nbrs.overflow))
    assert int(grown.member(1).state.nbrs.n_pairs) > 4
    alone = jd.advance(low.with_neighbor_config(grown.system.neighbors), 6000)
    np.testing.assert_allclose(grown.member(1).state.pos, alone.state.pos, rtol=0, atol=1e-13)


@pytest.mark.slow  # two reverse-mode compilations: minutes on a cold cache
def test_gradient_through_the_packed_layout_equals_the_vmap_one(x64):
    """Packing and unpacking are gathers: derivatives with respect to the members'
    states flow through them as through the vmap layout."""
    ens = jd.Ensemble.stack([_lattice_sim(s, np.float64, n=16) for s in range(2)])

    def height(vel, layout):
        state = dataclasses.replace(ens.state, vel=vel)
        out = dataclasses.replace(ens, state=state).advance(600, layout=layout)
        return jnp.sum(out.state.pos[..., 2] * jnp.arange(1.0, 17.0))

    vel = ens.state.vel + 0.05
    g_packed = jax.grad(height)(vel, "packed")
    g_vmap = jax.grad(height)(vel, "vmap")
    assert float(jnp.max(jnp.abs(g_vmap))) > 0
    np.testing.assert_allclose(g_packed, g_vmap, rtol=1e-10, atol=1e-14)


@pytest.mark.slow  # 28 s of compilation; packing is tested above on three members
def test_one_member_steps_packed_as_with_vmap(x64):
    """``layout="packed"`` with one member (a plain system, scalar tallies) works and
    agrees with the vmap layout (eight spheres dropped on a floor, in contact)."""
    g = (np.arange(2) * 0.0025)[:, None]
    pos = np.concatenate([np.hstack([g * [1, 0], np.full((2, 1), z)]) for z in (0.00101, 0.00302)])
    pos = np.concatenate([pos, pos + [0, 0.0025, 0]])  # two layers 10 um apart, 10 um up
    mat = jd.Material(k_n=2e3, e_n=0.1, mu_s=0.5)
    sim = jd.Simulation.create(
        pos, 0.001, density=2500.0, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
        gravity=(0, 0, -9.81), dt=3e-6, velocities=np.tile([0.0, 0.0, -0.05], (8, 1)),
        model=jd.ContactModel(rolling=False, twisting=False),  # stated, not decided from params
    )  # fmt: skip
    ens = jd.Ensemble.stack([sim]).advance(100, layout="vmap")
    a, b = ens.advance(100, layout="vmap"), ens.advance(100, layout="packed")  # in contact
    np.testing.assert_allclose(b.state.pos, a.state.pos, rtol=0, atol=1e-14)
    assert b.state.diagnostics.n_wall_contacts.shape == (1,)
    assert int(a.state.diagnostics.n_wall_contacts[0]) == 4
    assert int(a.state.diagnostics.n_pair_contacts[0]) >= 1
    for name in ("n_pair_contacts", "n_wall_contacts", "max_overlap"):
        np.testing.assert_array_equal(
            getattr(b.state.diagnostics, name), getattr(a.state.diagnostics, name)
        )


@pytest.mark.slow  # a packed and a vmap compilation, 14 s: the slow CI job
def test_shared_traced_parameters_pack_the_members_and_match_their_own(x64):
    """``advance(shared=)`` with a traced ``mu_s`` (under jit) runs the members packed
    and gives what their own parameters set to that value give (spheres sliding onto
    a floor: the friction shows)."""
    g = (np.arange(2) * 0.0025)[:, None]
    pos = np.hstack([g * [1, 0], np.full((2, 1), 0.00101)])
    mat = jd.Material(k_n=2e3, e_n=0.1, mu_s=0.5)
    sims = [
        jd.Simulation.create(
            pos + [0, 0.003 * k, 0],
            0.001,
            density=2500.0,
            material=mat,
            walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
            gravity=(0, 0, -9.81),
            dt=3e-6,
            velocities=np.tile([0.05 * (k + 1), 0.0, -0.05], (2, 1)),
            model=jd.ContactModel(rolling=False, twisting=False),
        )  # fmt: skip
        for k in range(2)
    ]
    ens = jd.Ensemble.stack(sims)
    one = ens.member(0).params

    @jax.jit
    def slide(mu):
        shared = jd.set_param(one, "mu_s", mu)
        assert ens.layout(shared=shared) == ens.layout()  # packed on a CPU
        return ens.advance(200, shared=shared).state.vel

    own = jd.set_param(ens.params, "mu_s", jnp.full(2, 0.2), batched=True)
    ref = dataclasses.replace(ens, params=own).advance(200, layout="vmap").state.vel
    np.testing.assert_allclose(slide(0.2), ref, rtol=0, atol=1e-13)
    assert float(jnp.max(jnp.abs(slide(0.6) - ref))) > 1e-4  # mu_s acts
    with pytest.raises(jd.InputError, match="one member's Params"):
        ens.advance(4, shared=ens.params)


def test_traced_clocks_pack_and_traced_parameters_pack_when_asked_checked_as_they_run(x64):
    """Under ``jax.jit`` the members' clocks (and, with the whole ensemble an
    argument, their parameters) are traced. Traced clocks pack, on member 0's, and
    ``advance`` raises as it runs when they differ (members on a shaken floor, where
    the clock moves the wall). Traced parameters step with vmap by default (each
    member keeps its own ``e_n``), and ``layout="packed"`` packs them, checked the
    same way. Every packed result equals the vmap layout's."""
    a, b = (_shaken_aggregates(s) for s in (1, 4))
    agree = jd.Ensemble.stack([a, b])
    own_clock = jd.Ensemble.stack([a, jd.advance(b, 300)]).state
    e_n = jd.set_param(agree.params, "e_n", jnp.array([0.5, 0.2]), batched=True)
    own_e_n = dataclasses.replace(agree, params=e_n)
    cpu = jax.default_backend() == "cpu"

    @jax.jit
    def from_state(state):  # the clocks traced, the parameters not
        ens = dataclasses.replace(agree, state=state)
        assert ens.layout() == ("packed" if cpu else "vmap")
        return ens.advance(400).state.pos

    @functools.partial(jax.jit, static_argnames="layout")
    def whole(ens, layout=None):  # the parameters traced too
        assert ens.layout(layout) == (layout or "vmap")
        return ens.advance(400, layout=layout).state.pos

    ref = agree.advance(400, layout="vmap").state
    assert int(np.min(ref.diagnostics.n_wall_contacts)) >= 1  # the floor acts
    np.testing.assert_allclose(from_state(agree.state), ref.pos, rtol=0, atol=1e-14)
    np.testing.assert_allclose(whole(agree, "packed"), ref.pos, rtol=0, atol=1e-14)
    own = own_e_n.advance(400, layout="vmap").state.pos
    assert float(np.max(np.abs(own - ref.pos))) > 1e-6  # e_n acts
    np.testing.assert_allclose(whole(own_e_n), own, rtol=0, atol=1e-14)
    with pytest.raises(Exception, match="clocks or parameters differ"):
        jax.block_until_ready(whole(own_e_n, "packed"))
    if cpu:  # elsewhere the default layout is vmap, which runs each member on its clock
        with pytest.raises(Exception, match="clocks or parameters differ"):
            jax.block_until_ready(from_state(own_clock))


def test_layout_names_why_an_ensemble_cannot_be_packed():
    sim = _lattice_sim(0, n=8)
    ens = jd.Ensemble.replicate(sim, e_n=[0.3, 0.6])
    assert ens.layout() == "vmap"
    with pytest.raises(jd.InputError, match="parameters or clocks differ"):
        ens.advance(4, layout="packed")
    with pytest.raises(jd.InputError, match="layout must be"):
        ens.advance(4, layout="packd")


def _primitives(jaxpr, out):
    for eqn in jaxpr.eqns:
        out.append(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _primitives(sub, out)
    return out


def test_rebuild_is_one_cond_for_the_ensemble_not_a_select():
    sims = [_lattice_sim(s) for s in range(2)]
    ens = jd.Ensemble.stack(sims)
    from jaxdem.engine.ensemble import _ensemble_evolve

    jaxpr = jax.make_jaxpr(lambda s, p: _ensemble_evolve(s, p, ens.system, 4, 0))(
        ens.state, ens.params
    )
    names = _primitives(jaxpr.jaxpr, [])
    assert "cond" in names and "psum" in names

    # Plain vmap of the single-run step turns the rebuild cond into a select
    # (the conds left are the contact law's fusion stages, ``_fusion.stage``).
    single = jd.Ensemble.stack(sims).member(0).system
    from jaxdem.engine.runner import _evolve

    plain = jax.make_jaxpr(jax.vmap(lambda s, p: _evolve(s, p, single, 4)[0]))(
        ens.state, ens.params
    )
    assert _primitives(plain.jaxpr, []).count("cond") < names.count("cond")


@pytest.mark.slow  # about a minute on a cold compilation cache
def test_overflow_in_one_member_grows_all_and_redoes_the_chunk(x64):
    # Member 0 floats (no gravity); member 1 falls into a pile and overflows the pair list.
    floating = _lattice_sim(0, np.float64, gravity=(0.0, 0.0, 0.0))
    falling = _lattice_sim(0, np.float64)
    tight = jd.NeighborConfig(**{
        **{f: getattr(floating.system.neighbors, f) for f in ("skin", "cell_size", "table_size",
                                                               "backend", "periodic_box")},
        "capacity": 2, "pair_capacity": 4, "wall_capacity": 64, "cell_capacity": 6,
    })  # fmt: skip
    sims = [s.with_neighbor_config(tight) for s in (floating, falling)]
    ens = jd.Ensemble.stack(sims).run(6000, chunk=2000, progress=False)
    cfg = ens.system.neighbors
    assert cfg.pair_capacity > tight.pair_capacity
    assert not bool(np.any(ens.state.nbrs.overflow))
    assert int(ens.member(1).state.nbrs.n_pairs) > 4 >= int(ens.member(0).state.nbrs.n_pairs)
    alone = jd.advance(falling.with_neighbor_config(cfg), 6000)
    np.testing.assert_allclose(ens.member(1).state.pos, alone.state.pos, atol=1e-10)
    np.testing.assert_allclose(ens.member(0).state.pos, floating.state.pos, atol=1e-12)


def test_replicate_sets_parameters_per_member_and_checks_lengths():
    sim = _lattice_sim(0)
    mu = np.array([0.1, 0.5, 0.9])
    ens = jd.Ensemble.replicate(sim, mu_s=mu)
    assert ens.size == 3
    np.testing.assert_allclose(ens.params.material.mu_s, mu, rtol=1e-6)
    np.testing.assert_allclose(ens.params.walls.material.mu_s, np.repeat(mu[:, None], 5, 1),
                               rtol=1e-6)  # fmt: skip
    ens = jd.Ensemble.replicate(sim, **{"walls.material.e_n": [0.2, 0.3]})
    np.testing.assert_allclose(ens.params.material.e_n, [0.5, 0.5])
    with pytest.raises(ValueError, match="common length"):
        jd.Ensemble.replicate(sim, mu_s=[0.1, 0.2], e_n=[0.3, 0.4, 0.5])
    with pytest.raises(ValueError, match="unknown parameter 'material.mu_x'"):
        jd.Ensemble.replicate(sim, **{"material.mu_x": [0.1]})


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_stack_rejects_members_of_different_structure():
    a = _lattice_sim(0)
    with pytest.raises(ValueError, match="same number of particles"):
        jd.Ensemble.stack([a, _lattice_sim(1, n=40)])
    b = jd.Simulation.create(
        np.asarray(a.state.pos), R, density=2500.0, material=MAT, walls=a.params.walls,
        dt=2e-5, model=jd.ContactModel(rolling=True),
    )  # fmt: skip
    with pytest.raises(ValueError, match="different System"):
        jd.Ensemble.stack([a, b])
    with pytest.raises(ValueError, match="evenly"):
        jd.Ensemble.stack([a] * 3).shard(jax.devices() * 2)


@pytest.mark.slow  # about a minute on a cold compilation cache
def test_grad_of_ensemble_equals_per_member_grads(x64):
    """The gradient through an Ensemble (one vmapped program, one-cond rebuild) equals
    each member's own gradient. (jax.vmap of jax.grad commuting with jax.grad of
    jax.vmap is JAX's property, not jaxdem's: not compiled again here.)"""
    sim = _lattice_sim(0, np.float64, n=16)
    e_n = jnp.array([0.3, 0.6, 0.9])

    def member_outcome(e):
        s = sim.__class__(sim.state, jd.set_param(sim.params, "e_n", e), sim.system)
        return jnp.sum(jd.advance(s, 4000).state.pos[:, 2])

    def ensemble_outcome(es):
        ens = jd.Ensemble.replicate(sim, e_n=es)
        return jnp.sum(ens.advance(4000).state.pos[..., 2], axis=1)

    batched = jax.grad(lambda es: jnp.sum(ensemble_outcome(es)))(e_n)
    member_grad = jax.jit(jax.grad(member_outcome))  # one compilation for the three
    one_by_one = np.array([float(member_grad(e)) for e in e_n])
    assert np.all(one_by_one != 0)
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-10)


SHARDED = textwrap.dedent(
    """
    import json, sys
    import numpy as np, jax
    sys.path.insert(0, {tests!r})
    from test_ensemble import _lattice_sim
    import jaxdem as jd
    assert len(jax.devices()) == 4, jax.devices()
    ens = jd.Ensemble.stack([_lattice_sim(s) for s in range(8)])
    plain = ens.run(1200, progress=False)
    sharded = ens.shard().run(1200, progress=False)
    spec = sharded.state.pos.sharding
    out = dict(
        devices=len(spec.device_set),
        pos=float(np.max(np.abs(np.asarray(plain.state.pos) - np.asarray(sharded.state.pos)))),
        vel=float(np.max(np.abs(np.asarray(plain.state.vel) - np.asarray(sharded.state.vel)))),
        builds=np.asarray(plain.state.nbrs.n_builds).tolist(),
        builds_sharded=np.asarray(sharded.state.nbrs.n_builds).tolist(),
    )
    print(json.dumps(out))
    """
)


@pytest.mark.slow  # a fresh process compiles everything again
def test_sharded_ensemble_on_four_host_devices_equals_unsharded(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")  # fmt: skip
    script = SHARDED.format(tests=str(Path(__file__).parent))
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    import json

    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    assert out["builds"] == out["builds_sharded"]
    assert out["pos"] <= 1e-7 and out["vel"] <= 1e-5, out


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_sweep_returns_one_outcome_per_value_and_plots(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    sim = _lattice_sim(0, n=16)
    res = jd.sweep(sim, "e_n", [0.2, 0.6], 4000, lambda s: s.state.kinetic_energy())
    assert res.outcomes.shape == (2,)
    assert float(res.outcomes[0]) < float(res.outcomes[1])  # more damping, less energy left
    res.plot(label="KE [J]").figure.savefig(tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_per_member_tally_of_a_packed_list_matches_a_float_segment_max(x64):
    """The packed tally takes the largest overlap ratio as an integer max of the float's
    bits: same value as a float max per member, 0 for a member without contacts, and a
    NaN still shows."""
    from jaxdem.engine.forces import _tally

    rng = np.random.default_rng(1)
    n, groups, p = 400, 4, 900
    owner = np.sort(rng.integers(0, 300, p))  # members 0-2 own entries, member 3 none
    owner[-50:] = n  # empty entries (no overlap; in block 3 once clipped to n - 1)
    ratio = rng.uniform(-0.2, 0.05, p)
    ratio[-50:] = 0.0
    touching = ratio > 0
    count, worst = _tally(jnp.asarray(touching), jnp.asarray(ratio), jnp.asarray(owner), n, groups)
    block = np.minimum(owner, n - 1) // (n // groups)
    for g in range(groups):
        mine = (block == g) & touching
        assert int(count[g]) == int(np.sum(mine))
        assert float(worst[g]) == (float(np.max(ratio[mine])) if mine.any() else 0.0)
    assert float(worst[3]) == 0.0 and not np.signbit(float(worst[3]))
    ratio[5] = -np.nan  # the sign bit set, as x86 produces it
    touching[5] = True
    _, worst = _tally(jnp.asarray(touching), jnp.asarray(ratio), jnp.asarray(owner), n, groups)
    assert np.isnan(float(worst[block[5]]))
