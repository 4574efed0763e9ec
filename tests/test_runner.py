"""The driver's guards: overlap warnings and errors, bad input, snapshots and resume."""

import warnings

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
