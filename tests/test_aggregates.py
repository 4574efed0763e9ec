"""Bonded aggregates moved as rigid bodies (float64 where a law is checked)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import shapes

R, RHO = 0.0025, 2700.0


def _spheres_in_a_box(body_ids, dtype):
    mat = jd.Material(k_n=2.827e5, e_n=0.5, mu_s=0.4, mu_r=0.05, mu_t=0.05)
    rng = np.random.default_rng(3)
    pos = np.column_stack(
        [0.004 + 0.006 * (np.arange(12) % 3), 0.004 + 0.006 * (np.arange(12) // 3 % 2),
         0.00249 + 0.00502 * (np.arange(12) // 6)]
    )  # fmt: skip
    vel = rng.normal(0, 0.2, (12, 3))
    spin = rng.normal(0, 20.0, (12, 3))
    return jd.Simulation.create(
        pos, R, density=RHO, velocities=vel, spins=spin, material=mat,
        walls=jd.box((0, 0, 0), (0.02, 0.015, 1.0), mat), gravity=(0, 0, -9.81),
        dt=2e-6, body_ids=body_ids, dtype=dtype,
    )  # fmt: skip


@pytest.mark.slow  # 3000 float64 steps of two programs: over a minute on a cold cache
def test_one_sphere_aggregates_move_like_free_spheres(x64):
    seen = []

    def count(s):
        seen.append(int(s.state.diagnostics.n_pair_contacts + s.state.diagnostics.n_wall_contacts))

    free = _spheres_in_a_box(None, jnp.float64).run(
        3000, save_every=100, progress=False, callback=count
    )
    agg = _spheres_in_a_box(np.arange(12), jnp.float64)
    assert agg.state.bodies is not None
    agg = agg.run(3000, chunk=100, progress=False)
    assert sum(seen) > 0, "the spheres touched each other and the walls"
    np.testing.assert_allclose(agg.state.pos, free.state.pos, rtol=0, atol=1e-12)
    np.testing.assert_allclose(agg.state.vel, free.state.vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(agg.state.spin, free.state.spin, rtol=0, atol=1e-6)


def _two_dumbbells(offset=0.002):
    mat = jd.Material(k_n=2.827e5, e_n=0.5, mu_s=0.5, mu_r=0.1, mu_t=0.1)
    d = shapes.dumbbell(R)
    q = shapes.random_quaternions(2, seed=1)
    pos = np.concatenate([d.place(np.zeros(3), q[0]), d.place(np.array([0.0105, offset, 0]), q[1])])
    vel = np.array([[0.5, 0, 0]] * 2 + [[-0.5, 0, 0]] * 2)
    spin = np.array([[0, 0, 30.0]] * 2 + [[10.0, 0, 0]] * 2)
    return jd.Simulation.create(
        pos, R, density=RHO, velocities=vel, spins=spin, material=mat, dt=5e-7,
        body_ids=[0, 0, 1, 1], dtype=jnp.float64,
    )  # fmt: skip


def test_colliding_aggregates_conserve_momentum_and_angular_momentum(x64):
    sim = _two_dumbbells()
    p0, l0 = np.asarray(sim.state.momentum()), np.asarray(sim.state.angular_momentum())
    touched = []
    sim = sim.run(
        20_000, chunk=1000, progress=False,
        callback=lambda s: touched.append(int(s.state.diagnostics.n_pair_contacts)),
    )  # fmt: skip
    v = np.asarray(sim.state.bodies.vel)
    assert v[0, 0] < 0.4, "the bodies collided"
    scale_p = float(np.sum(np.asarray(sim.state.mass)) * 0.5)
    assert np.abs(np.asarray(sim.state.momentum()) - p0).max() / scale_p < 1e-10
    assert np.abs(np.asarray(sim.state.angular_momentum()) - l0).max() / np.abs(l0).max() < 1e-10


def test_body_mass_is_used_by_the_dashpot(x64):
    sim = _two_dumbbells()
    m = np.asarray(sim.state.mass)
    np.testing.assert_allclose(np.asarray(sim.state.contact_mass), 2 * m)
    np.testing.assert_allclose(np.asarray(sim.state.bodies.mass), [2 * m[0], 2 * m[0]])


def test_uniform_gravity_exerts_no_torque_on_an_aggregate(x64):
    mat = jd.Material(k_n=2.827e5)
    tet = shapes.tetrahedron(R)
    pos = tet.place(np.zeros(3), shapes.random_quaternions(1, seed=4)[0])
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=mat, gravity=(0, 0, -9.81), dt=1e-5,
        body_ids=[0, 0, 0, 0], dtype=jnp.float64,
    )  # fmt: skip
    sim = sim.run(1000, progress=False)
    np.testing.assert_allclose(np.asarray(sim.state.bodies.torque), 0.0, atol=1e-18)
    np.testing.assert_allclose(np.asarray(sim.state.bodies.w_body), 0.0, atol=1e-12)
    np.testing.assert_allclose(float(sim.state.bodies.vel[0, 2]), -9.81 * 1e-2, rtol=1e-12)


def test_inertia_of_members_matches_the_shape_library(x64):
    cube = shapes.cube(R)
    pos = cube.place(np.array([0.1, 0.2, 0.3]), shapes.random_quaternions(1, seed=2)[0])
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=jd.Material(k_n=1e5), dt=1e-5, body_ids=np.zeros(8, int),
        dtype=jnp.float64,
    )  # fmt: skip
    _, _, moments = cube.mass_properties(density=RHO)
    np.testing.assert_allclose(np.asarray(sim.state.bodies.inertia[0]), moments, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(sim.state.bodies.com[0]), [0.1, 0.2, 0.3], atol=1e-15)


def test_aggregate_snapshot_resumes(tmp_path, x64):
    sim = _two_dumbbells()
    full = sim.run(400, save_every=200, writer=jd.Output(tmp_path / "a"), progress=False)
    resumed, _ = jd.resume(tmp_path / "a")
    np.testing.assert_array_equal(
        np.asarray(resumed.state.bodies.quat), np.asarray(full.state.bodies.quat)
    )
    a = resumed.run(200, progress=False, chunk=200)
    b = full.run(200, progress=False, chunk=200)
    np.testing.assert_array_equal(np.asarray(a.state.pos), np.asarray(b.state.pos))


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_mixed_spheres_and_aggregates_run_under_jit_and_vmap():
    mat = jd.Material(k_n=2.827e5, e_n=0.5, mu_s=0.5)
    rod = shapes.rod(R).place(np.array([0.0, 0.0, 0.02]), shapes.random_quaternions(1, seed=5)[0])
    pos = np.concatenate([rod, [[0.0, 0.0, 0.005], [0.02, 0.0, 0.005]]])
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
        gravity=(0, 0, -9.81), dt=2e-6, body_ids=[0, 0, 0, 0, 1, 2],
    )  # fmt: skip

    def final_height(g):
        params = sim.params.__class__(
            sim.params.material, sim.params.walls, jnp.array([0, 0, -g]), sim.params.dt
        )
        return jd.advance(sim.__class__(sim.state, params, sim.system), 500).state.bodies.com[0, 2]

    heights = jax.jit(jax.vmap(final_height))(jnp.array([1.62, 9.81]))
    assert heights.shape == (2,) and float(heights[0]) > float(heights[1])


def test_naive_and_segment_reductions_agree(x64):
    """The benchmark's member search (an internal hook, not in System) gives the same run."""
    from jaxdem.physics.bodies import naive_member_search

    sim = _two_dumbbells()
    a = sim.run(4000, progress=False)

    def hlo():
        return jax.jit(jd.step, static_argnums=2).lower(sim.state, sim.params, sim.system).as_text()

    with naive_member_search():
        b = sim.run(4000, progress=False)
        naive_text = hlo()
    assert naive_text != hlo()  # the hook changed the traced step, and is undone
    np.testing.assert_allclose(np.asarray(a.state.pos), np.asarray(b.state.pos), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        np.asarray(a.state.bodies.w_body), np.asarray(b.state.bodies.w_body), rtol=1e-12, atol=1e-12
    )


@pytest.mark.slow  # a minute on a cold compilation cache (the rotation solver: tests/test_rigid.py)
def test_forward_and_reverse_mode_through_aggregates_agree(x64):
    """jax.jvp through a simulation with bodies (it raised with the adaptive rotation
    solver, whose diffrax adjoint is reverse-only) equals jax.grad (observed 2e-10)
    and central differences (h = 1e-5: 2.5e-5; smaller steps meet round-off): a
    dumbbell tumbling onto a floor, d(height)/d(e_n)."""
    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.5)
    q = shapes.random_quaternions(1, seed=2)[0]
    pos = shapes.dumbbell(R).place(np.array([0.0, 0.0, 3 * R]), q)
    sim = jd.Simulation.create(
        pos, R, density=RHO, material=mat, walls=jd.plane((0, 0, 0), (0, 0, 1), mat),
        gravity=(0, 0, -9.81), dt=1e-5, body_ids=[0, 0], velocities=[[0, 0, -0.3]] * 2,
    )  # fmt: skip

    def height(e):
        p = jd.set_param(sim.params, "e_n", e)
        out = jd.advance(jd.Simulation(sim.state, p, sim.system), 1500).state
        return out.bodies.com[0, 2] + 0.1 * out.bodies.w_body[0, 0]

    forward = float(jax.jvp(height, (0.5,), (1.0,))[1])
    reverse = float(jax.grad(height)(0.5))
    h = 1e-5
    central = (float(height(0.5 + h)) - float(height(0.5 - h))) / (2 * h)
    assert forward != 0
    assert abs(forward - reverse) < 1e-9 * abs(forward)
    assert abs(forward - central) < 1e-4 * abs(forward), (forward, central)
