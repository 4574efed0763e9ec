"""The driver's guards: overlap warnings and errors, bad input, snapshots and resume."""

import dataclasses
import warnings

import jax
import numpy as np
import pytest

import jaxdem as jd

R, RHO = 0.0025, 2700.0


def _head_on(k_n, speed, **kw):
    mat = jd.Material(k_n=k_n, e_n=0.9, mu_s=0.0)
    pos = [[0.0, 0.0, 0.0], [2 * R + 1e-5, 0.0, 0.0]]
    vel = [[speed, 0.0, 0.0], [-speed, 0.0, 0.0]]
    return jd.Simulation.create(pos, R, density=RHO, velocities=vel, material=mat, **kw)


def test_overlap_above_3_percent_warns_once():
    # undamped peak overlap v sqrt(mu/k): about 8% of the radius here.
    sim = _head_on(k_n=2.0e3, speed=0.5, dt=2e-5)
    with pytest.warns(jd.OverlapWarning, match="3%"):
        sim.run(2000, chunk=100, progress=False)


def test_overlap_above_half_the_radius_stops_with_a_clear_error():
    sim = _head_on(k_n=20.0, speed=0.5, dt=1e-4)
    with pytest.raises(jd.OverlapError, match="50%"):
        sim.run(4000, chunk=100, progress=False)


def test_moderate_overlaps_are_silent():
    sim = _head_on(k_n=2.827e5, speed=0.5, dt=2e-7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim.run(2000, progress=False)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(positions=np.zeros((3, 2))), "shape"),
        (dict(radii=-1.0), "radius"),
        (dict(velocities=np.zeros((2, 3))), "velocities"),
        (dict(dt=0.0), "dt"),
        (dict(density=None), r"masses= \(kg\) or density="),
        (dict(positions=[[np.nan, 0, 0], [1, 0, 0], [2, 0, 0]]), "NaN"),
    ],
)
def test_bad_input_is_named(kwargs, message):
    args = dict(
        positions=np.arange(9.0).reshape(3, 3),
        radii=R,
        density=RHO,
        material=jd.Material(k_n=1e4),
        dt=1e-5,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        jd.Simulation.create(args.pop("positions"), args.pop("radii"), **args)


@pytest.mark.parametrize("field, value", [("e_n", 1.5), ("e_n", 0.0), ("mu_s", -0.1), ("k_n", 0.0)])
def test_bad_material_is_named(field, value):
    with pytest.raises(ValueError, match=field):
        jd.Material(**{"k_n": 1e4, field: value})


def test_run_arguments_are_checked():
    sim = _head_on(k_n=2.827e5, speed=0.1, dt=1e-6)
    with pytest.raises(ValueError, match="multiple of chunk"):
        sim.run(100, chunk=30, save_every=50, progress=False)
    with pytest.raises(ValueError, match="n_steps"):
        sim.run(-1, progress=False)


def test_output_and_resume_continue_bit_for_bit(tmp_path):
    mat = jd.Material(k_n=2.827e5, e_n=0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1)
    rng = np.random.default_rng(1)
    pos = rng.uniform(0.01, 0.04, (40, 3))
    pos[:, 2] = 0.006 + 0.006 * np.arange(40)  # no initial overlaps
    sim = jd.Simulation.create(
        pos,
        R,
        density=RHO,
        material=mat,
        walls=jd.box((0, 0, 0), (0.05, 0.05, 1), mat),
        gravity=(0, 0, -9.81),
        dt=2e-6,
    )
    full = sim.run(600, save_every=200, writer=jd.Output(tmp_path / "a"), progress=False)
    sim.run(400, save_every=200, writer=jd.Output(tmp_path / "b"), progress=False)
    resumed, _ = jd.resume(tmp_path / "b")
    assert int(resumed.state.step_count) == 400
    writer = jd.Output(tmp_path / "b", resume=True)
    resumed = resumed.run(200, save_every=200, writer=writer, progress=False)
    for a, b in zip(np.asarray(full.state.pos), np.asarray(resumed.state.pos), strict=True):
        assert np.array_equal(a, b)
    np.testing.assert_array_equal(
        np.asarray(full.state.contacts.pairs.slip.x),
        np.asarray(resumed.state.contacts.pairs.slip.x),
    )
    assert (tmp_path / "b" / "particles.pvd").read_text().count(
        "<DataSet"
    ) == 3  # steps 200, 400, 600


def test_callback_after_every_chunk_without_save_every():
    sim = jd.Simulation.create(
        [[0.0, 0, 1.0]], 0.1, masses=1.0, material=jd.Material(k_n=1e3), dt=1e-3,
        gravity=(0, 0, -1.0),
    )  # fmt: skip
    seen = []
    sim.run(500, chunk=100, progress=False, callback=lambda s: seen.append(int(s.state.step_count)))
    assert seen == [100, 200, 300, 400, 500]


def _touching_lattice(model=None, **material):
    """48 spheres pressed together in a box, moving: contacts with slip from the first step."""
    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.5, **material)
    grid = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)[:48]
    spacing = 2 * R * (1 - 5e-3)  # overlaps of 1% of a radius, held by the side walls
    pos = R * (1 - 5e-3) + grid * spacing
    vel = np.random.default_rng(2).normal(0.0, 0.01, pos.shape)
    side = 2 * R * (1 - 5e-3) + 3 * spacing
    walls = jd.box((0, 0, 0), (side, side, 1.0), mat)
    return jd.Simulation.create(
        pos, R, density=RHO, velocities=vel, material=mat, walls=walls, gravity=(0, 0, -9.81),
        dt=2e-6, model=model,
    )  # fmt: skip


def _with_all_springs(sim):
    """``sim`` whose history also holds zero rolling and twisting springs (all seven)."""
    from jaxdem.engine.state import Contacts
    from jaxdem.physics.contact import ContactHistory

    def full(h):
        return ContactHistory.zeros(h.slip.x.shape, h.slip.x.dtype)._replace(slip=h.slip)

    c = sim.state.contacts
    state = dataclasses.replace(sim.state, contacts=Contacts(full(c.pairs), full(c.walls)))
    return dataclasses.replace(sim, state=state)


def _same(a, b):
    assert jax.tree.structure(a.state) == jax.tree.structure(b.state)
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
        np.testing.assert_array_equal(x, y)


def test_the_history_holds_the_springs_of_the_terms_in_use(tmp_path):
    """With rolling and twisting switched off the contact history is the tangential
    spring alone (three arrays per list entry, not seven), and the run is the one
    all seven would give, bit for bit. Where a term follows its parameter (the
    default) the springs are held, since a traced parameter turns it on; a term
    switched on later starts its springs at zero; snapshots keep what the run
    holds. Without self-gravity there is no field acceleration either."""
    default = _touching_lattice()
    assert default.state.contacts.pairs.roll is not None
    assert default.state.contacts.walls.twist is not None
    sim = _touching_lattice(jd.ContactModel(rolling=False, twisting=False))
    for h in (sim.state.contacts.pairs, sim.state.contacts.walls):
        assert h.roll is None and h.twist is None
    assert _touching_lattice(jd.ContactModel(twisting=False)).state.contacts.pairs.roll is not None
    a = sim.run(300, progress=False)
    assert int(a.state.diagnostics.n_pair_contacts) > 20
    assert float(np.abs(np.asarray(a.state.contacts.pairs.slip.x)).max()) > 0
    assert a.state.contacts.pairs.roll is None
    for other in (_with_all_springs(sim), default):  # mu_r = mu_t = 0: the same run
        b = other.run(300, progress=False)
        for x, y in ((a.state.pos, b.state.pos), (a.state.vel, b.state.vel),
                     (a.state.contacts.pairs.slip.x, b.state.contacts.pairs.slip.x),
                     (a.state.contacts.walls.slip.z, b.state.contacts.walls.slip.z)):  # fmt: skip
            np.testing.assert_array_equal(x, y)

    # the system replaced by one with rolling friction: the springs start at zero
    on = dataclasses.replace(a.system, model=jd.ContactModel(twisting=False))
    rolling = dataclasses.replace(a, params=jd.set_param(a.params, "mu_r", 0.1), system=on)
    c = rolling.run(200, progress=False)
    assert c.state.contacts.pairs.roll is not None and c.state.contacts.pairs.twist is None
    assert float(np.abs(np.asarray(c.state.contacts.pairs.roll.x)).max()) > 0
    d = _with_all_springs(rolling).run(200, progress=False)
    for x, y in ((c.state.pos, d.state.pos), (c.state.spin, d.state.spin),
                 (c.state.contacts.pairs.roll.y, d.state.contacts.pairs.roll.y)):  # fmt: skip
        np.testing.assert_array_equal(x, y)

    for one in (a, c, default):
        back, _ = jd.load_simulation(jd.save_simulation(tmp_path / "s.h5", one))
        _same(back, one)

    # the field acceleration is held only with self-gravity or point masses
    assert default.state.field_acc is None
    attracting = dataclasses.replace(a, system=dataclasses.replace(a.system, gravity=jd.Gravity()))
    g = attracting.run(10, progress=False)
    assert g.state.field_acc is not None and float(np.abs(np.asarray(g.state.field_acc)).max()) > 0
