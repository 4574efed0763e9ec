"""Box-filling benchmark: the peers' settled 6400-sphere state (Marohnic et al. 2023, 3.3).

Starts from ``peers/boxfill/liggghts/states/a_spheres_s2.dump`` (the state
LIGGGHTS and Yade were timed on), with the parameters of
``shared/docs/benchmarks.md``: open box 10 cm x 10 cm, r = 0.25 cm,
rho = 2700 kg/m^3, lunar gravity, k_n = 2.827e5 N/m, k_t = 2/7 k_n,
e_n = 0.5, mu_s = 0.5, dt = 2.5e-6 s, skin 0.5 mm.

Reports the JSON contract with ``us_per_particle_step`` (wall), the same in
process CPU time, ``n_contacts``, ``compile_s`` and the share of step time in
neighbour search, contact forces and integration. ``--vs-liggghts`` runs the
peer on the same state in the same run (wall time against wall time,
LIGGGHTS on one process).

    python benchmarks/box_fill.py [--quick] [--steps 2000] [--vs-liggghts]
        [--shape spheres|dumbbells|tetrahedra|cubes] [--reduction segment|naive]
        [--rotation splitting|rk4|tsit5|dopri5] [--order cells|given]
"""

from __future__ import annotations

import dataclasses
import statistics
import time

from _common import (
    apply_dtype,
    base_argparser,
    boxfill_state_path,
    device_kind,
    emit,
    liggghts_or_absent,
    peak_rss_mb,
    read_liggghts_dump,
)

R, RHO, G, KN, DT, SKIN = 0.0025, 2700.0, 1.62, 2.827e5, 2.5e-6, 0.0005


SHAPES = {"spheres": ("a_spheres", 1), "dumbbells": ("b_dumbbells", 2),
          "tetrahedra": ("d_tetra", 4), "cubes": ("c_cubes", 8)}  # fmt: skip


def build_sim(
    case: str, dtype, spheres_per_body: int = 1, rotation: str = "splitting", order: str = "cells"
):
    """The peers' settled state of ``case``; ``order="cells"`` puts the particles in
    :func:`jaxdem.spatial_order` (bodies whole), ``"given"`` keeps the dump's order."""
    import numpy as np

    import jaxdem as jd

    state = read_liggghts_dump(boxfill_state_path(case))
    mat = jd.Material(k_n=KN, e_n=0.5, mu_s=0.5)
    pos, vel = state["positions"], state["velocities"]
    n = pos.shape[0]
    bodies = None if spheres_per_body == 1 else np.arange(n) // spheres_per_body
    if order == "cells":
        perm = jd.spatial_order(pos, bodies, cell_size=2 * R + SKIN)
        pos, vel = pos[perm], vel[perm]
        bodies = None if bodies is None else bodies[perm]
    sim = jd.Simulation.create(
        pos,
        R,
        density=RHO,
        velocities=vel,
        material=mat,
        walls=jd.box((0.0, 0.0, 0.0), (0.1, 0.1, 1.0), mat),
        gravity=(0.0, 0.0, -G),
        dt=DT,
        neighbors=jd.NeighborSearch(skin=SKIN),
        body_ids=bodies,
        rotation=rotation,
        dtype=dtype,
    )
    return sim


def reduction(naive: bool):
    """The context the body sums are traced in: segment sums, or the naive member search."""
    import contextlib

    from jaxdem.internal import naive_member_search

    return naive_member_search() if naive else contextlib.nullcontext()


def aggregate_ms(sim, repeats: int, dt: float = DT) -> float:
    """Time per step of the aggregate operations alone: body sums, rotation, member motion."""
    import dataclasses

    import jax

    import jaxdem as jd
    from jaxdem.internal import body_sums, member_motion, rotate_bodies

    st, sy = sim.state, sim.system
    b = st.bodies
    n_inner = 50

    @jd.jit
    def ops(bodies):
        def body(bb, _):
            torque = None if sy.rotation.method == "splitting" else bb.torque
            q, w = rotate_bodies(bb.quat, bb.w_body, torque, bb.inertia, dt, sy.rotation)
            pos, vel, spin, arm = member_motion(
                bb.offsets, st.body, bb.com, bb.com_lo, bb.vel, q, bb.spin()
            )
            pos = pos[0] if isinstance(pos, tuple) else pos  # float pair (pos, pos_lo)
            f, t = body_sums(pos, spin, arm, st.body, bb.count)
            # every result feeds the next iteration, so nothing is dead or hoisted
            bb = dataclasses.replace(
                bb, com=bb.com + 1e-12 * f, quat=q, w_body=w + 1e-12 * t, vel=bb.vel + 1e-12 * f
            )
            return bb, None

        return jax.lax.scan(body, bodies, None, length=n_inner)[0]

    jax.block_until_ready(ops(b))
    wall, _ = _timed(lambda: ops(b), repeats)
    return 1e3 * wall / n_inner


def _timed(fn, repeats):
    import jax

    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def measure(sim, steps: int, warm: int, repeats: int) -> dict:
    import jax

    import jaxdem as jd
    from jaxdem import advance
    from jaxdem.internal import accelerations, build_neighbors, compiled_chunk, remap_history

    def run_path(s, k):  # what Simulation.run executes: parameters folded in
        return dataclasses.replace(s, state=compiled_chunk(s, k)(s.state))

    t0 = time.perf_counter()
    sim = run_path(sim, warm)
    jax.block_until_ready(sim.state.pos)
    compile_s = time.perf_counter() - t0  # includes the warm-up steps themselves
    builds0 = int(sim.state.nbrs.n_builds)
    out = run_path(sim, steps)
    jax.block_until_ready(out.state.pos)
    if bool(out.state.nbrs.overflow):
        raise RuntimeError("neighbour overflow during the timed run: rerun with more capacity")
    builds = int(out.state.nbrs.n_builds) - builds0
    step_wall, step_cpu = _timed(lambda: run_path(sim, steps).state.pos, repeats)
    jax.block_until_ready(advance(sim, steps).state.pos)
    traced_wall, _ = _timed(lambda: advance(sim, steps).state.pos, repeats)

    st, pa, sy = sim.state, sim.params, sim.system
    n_inner = max(steps // 10, 10)

    @jd.jit
    def forces_only(state):
        def body(s, _):
            pos = s.pos + 1e-12  # moves, so nothing is hoisted out of the loop
            a, w, con, diag = accelerations(
                dataclasses.replace(s, pos=pos), pa, sy, s.vel, s.spin, s.time
            )
            return dataclasses.replace(s, pos=pos, vel=a, spin=w, contacts=con), None

        return jax.lax.scan(body, state, None, length=n_inner)[0].vel

    @jd.jit
    def rebuild(state):
        fresh = build_neighbors(
            state.pos,
            state.radius,
            state.body,
            sy.neighbors,
            pa.walls.position(state.time),
            pa.walls.normal,
        )
        return remap_history(
            state.nbrs, fresh, state.contacts.pairs, state.contacts.walls, pa.walls.count
        )

    jax.block_until_ready(forces_only(st))
    f_wall, _ = _timed(lambda: forces_only(st), repeats)
    jax.block_until_ready(rebuild(st))
    b_wall, _ = _timed(lambda: rebuild(st), repeats)
    ms_step = 1e3 * step_wall / steps
    ms_forces = 1e3 * f_wall / n_inner
    ms_neigh = 1e3 * b_wall * builds / steps
    n = st.n
    return {
        "compile_s": round(compile_s, 3),
        "steps": steps,
        "ms_per_step": round(ms_step, 4),
        "us_per_particle_step": round(1e6 * step_wall / steps / n, 4),
        "cpu_us_per_particle_step": round(1e6 * step_cpu / steps / n, 4),
        "traced_params_us_per_particle_step": round(1e6 * traced_wall / steps / n, 4),
        "particle_steps_per_s": round(steps * n / step_wall, 1),
        "n_spheres": n,
        "n_bodies": n,
        "n_contacts": int(out.state.diagnostics.n_pair_contacts),
        "n_wall_contacts": int(out.state.diagnostics.n_wall_contacts),
        "n_near_pairs": int(out.state.nbrs.n_pairs),
        "neighbor_builds": builds,
        "ms_per_rebuild": round(1e3 * b_wall, 3),
        "share_contacts": round(min(ms_forces / ms_step, 1.0), 3),
        "share_neighbors": round(min(ms_neigh / ms_step, 1.0), 3),
        "share_integration": round(max(1.0 - (ms_forces + ms_neigh) / ms_step, 0.0), 3),
    }


def main():
    parser = base_argparser("box_fill", __doc__)
    parser.add_argument("--steps", type=int, default=None, help="timed steps (2000; quick 200)")
    parser.add_argument("--warm", type=int, default=200, help="warm-up steps")
    parser.add_argument("--vs-liggghts", action="store_true", help="time LIGGGHTS in the same run")
    parser.add_argument(
        "--shape", choices=sorted(SHAPES), default="spheres",
        help="free spheres or the peers' aggregates (6400 member spheres)",
    )  # fmt: skip
    parser.add_argument(
        "--reduction", choices=("segment", "naive"), default="segment",
        help="per-aggregate sums: segment sums or the naive member search",
    )  # fmt: skip
    parser.add_argument(
        "--rotation", choices=("splitting", "rk4", "tsit5", "dopri5"), default="splitting",
        help="rotation solver of the aggregates (fixed-step splitting or rk4, adaptive "
        "tsit5/dopri5)",
    )  # fmt: skip
    parser.add_argument(
        "--order", choices=("cells", "given"), default="cells",
        help="particle order: row-major over cells (jaxdem.spatial_order; LIGGGHTS sorts "
        "its atoms so too) or the dump's",
    )  # fmt: skip
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    steps = args.steps or (200 if args.quick else 2000)
    repeats = 3 if args.quick else args.repeats
    case, per_body = SHAPES[args.shape]
    sim = build_sim(case, dtype, per_body, rotation=args.rotation, order=args.order)
    naive = args.reduction == "naive"
    record = {
        "bench": "box_fill",
        "case": args.shape,
        "state": "s2",
        "dtype": args.dtype,
        "reduction": args.reduction,
        "rotation": args.rotation if per_body > 1 else None,
        "order": args.order,
        "device": device_kind(),
    }
    with reduction(naive):
        record.update(measure(sim, steps, args.warm, repeats))
    if per_body > 1:
        record["n_bodies"] = sim.state.bodies.count
        with reduction(naive):
            ms_agg = aggregate_ms(sim, repeats)
        record["aggregate_ms_per_step"] = round(ms_agg, 4)
        record["aggregate_fraction"] = round(ms_agg / record["ms_per_step"], 4)
        spheres = measure(
            build_sim("a_spheres", dtype, order=args.order), steps, args.warm, repeats
        )
        record["spheres_us_per_particle_step"] = spheres["us_per_particle_step"]
        record["ratio_to_spheres"] = round(
            record["us_per_particle_step"] / spheres["us_per_particle_step"], 3
        )
        with reduction(not naive):
            alt = measure(sim, max(steps // 4, 50), 50, 1)
        naive_ms = record["ms_per_step"] if naive else alt["ms_per_step"]
        seg_ms = alt["ms_per_step"] if naive else record["ms_per_step"]
        record["naive_over_segment"] = round(naive_ms / seg_ms, 3)
    if args.vs_liggghts:
        peer = liggghts_or_absent(case, steps=max(steps, 1000), warm=args.warm)
        if isinstance(peer, dict):
            record["liggghts_us_per_particle_step"] = peer["us_per_particle_step"]
            record["liggghts_cpu_us_per_particle_step"] = peer["us_cpu"]
            record["liggghts_contacts"] = peer["contacts"]
            record["ratio_to_liggghts"] = round(
                record["us_per_particle_step"] / peer["us_per_particle_step"], 3
            )
        else:
            record["liggghts"] = peer
    record["peak_rss_mb"] = round(peak_rss_mb(), 1)
    emit(record)


if __name__ == "__main__":
    main()
