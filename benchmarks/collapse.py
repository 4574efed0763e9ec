"""Collapse benchmark: a self-gravitating cloud of mixed aggregates (Marohnic et al. 2023, 3.3).

Builds the ``collapse`` scenario (50 m member spheres, mixed aggregates of
dumbbells, diamonds, tetrahedra, rods and cubes; 20,000 member spheres by
default) at a solid fraction where contacts are already at work, and times
the step as ``Simulation.run`` executes it: contacts every step, direct
self-gravity every ``k`` steps as an impulse (``Gravity.auto``). Reports
``ms_per_step`` (field kicks amortised) and the split of the step into
gravity, contacts, aggregate operations and integration. pkdgrav's run of
the same collapse (Marohnic et al. 2023, Sect. 3.3 and Fig. 4) took 640 ms
per step on one CPU core after its optimisation (6.4e3 s for 1e4 steps); the
goal here is a tenth of that on 2 cores.

    python benchmarks/collapse.py [--quick] [--n 20000] [--shape mixed] [--every K]
"""

from __future__ import annotations

import dataclasses
import time

from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb
from box_fill import _timed, aggregate_ms


def build(n: int, shape: str, fraction: float, every, dtype):
    from jaxdem.internal import Collapse

    scenario = Collapse()
    settings = scenario.settings(n=n, shape=shape, fraction=fraction, every=every)
    settings["dtype"] = dtype
    return scenario.build(settings), settings


def main():
    parser = base_argparser("collapse", __doc__)
    parser.add_argument("--n", type=int, default=None, help="member spheres (20000; quick 4000)")
    parser.add_argument("--shape", default="mixed", help="grain shape (mixed)")
    parser.add_argument("--fraction", type=float, default=0.25, help="cloud solid fraction (0.25)")
    parser.add_argument("--every", type=int, default=None, help="steps per gravity kick (auto)")
    parser.add_argument("--kicks", type=int, default=None, help="timed kick intervals (3)")
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    n = args.n or (4000 if args.quick else 20000)
    repeats = 1 if args.quick else min(args.repeats, 3)

    import jax

    import jaxdem as jd
    from jaxdem.internal import compiled_chunk, contact_forces, gravity_field

    t0 = time.perf_counter()
    sim, settings = build(n, args.shape, args.fraction, args.every, dtype)
    setup_s = time.perf_counter() - t0
    k = sim.system.gravity.every
    steps = k * (args.kicks or (1 if args.quick else 3))

    def run_path(s, m):
        return dataclasses.replace(s, state=compiled_chunk(s, m)(s.state))

    t0 = time.perf_counter()
    sim = run_path(sim, steps)  # compiles, and lets the first contacts form
    jax.block_until_ready(sim.state.pos)
    compile_s = time.perf_counter() - t0
    step_wall, step_cpu = _timed(lambda: run_path(sim, steps).state.pos, repeats)
    st, pa, sy = sim.state, sim.params, sim.system

    grav = jd.jit(lambda s: gravity_field(s, pa, sy))
    jax.block_until_ready(grav(st))
    g_wall, _ = _timed(lambda: grav(st), repeats)

    n_inner = 10

    @jd.jit
    def contacts_only(state):
        def body(s, _):
            pos = s.pos + 1e-9  # moves, so nothing is hoisted out of the loop
            f, t, con, _ = contact_forces(
                dataclasses.replace(s, pos=pos), pa, sy, s.vel, s.spin, s.time
            )
            return dataclasses.replace(s, pos=pos, vel=f, spin=t, contacts=con), None

        return jax.lax.scan(body, state, None, length=n_inner)[0].vel

    jax.block_until_ready(contacts_only(st))
    c_wall, _ = _timed(lambda: contacts_only(st), repeats)
    ms_step = 1e3 * step_wall / steps
    ms_grav = 1e3 * g_wall / k
    ms_contacts = 1e3 * c_wall / n_inner
    ms_agg = aggregate_ms(sim, repeats, float(pa.dt)) if st.bodies is not None else 0.0
    record = {
        "bench": "collapse",
        "device": device_kind(),
        "dtype": args.dtype,
        "shape": args.shape,
        "n_spheres": st.n,
        "n_grains": st.n if st.bodies is None else st.bodies.count,
        "fraction": args.fraction,
        "gravity_method": sy.gravity.method,
        "gravity_every": k,
        "dt_s": float(pa.dt),
        "steps": steps,
        "setup_s": round(setup_s, 2),
        "compile_s": round(compile_s, 2),
        "ms_per_step": round(ms_step, 3),
        "cpu_ms_per_step": round(1e3 * step_cpu / steps, 3),
        "ms_per_gravity_eval": round(1e3 * g_wall, 2),
        "gravity_pairs_per_s": round(st.n**2 / g_wall, 1),
        "n_contacts": int(st.diagnostics.n_pair_contacts),
        "n_near_pairs": int(st.nbrs.n_pairs),
        "share_gravity": round(min(ms_grav / ms_step, 1.0), 3),
        "share_contacts": round(min(ms_contacts / ms_step, 1.0), 3),
        "share_aggregates": round(min(ms_agg / ms_step, 1.0), 3),
        "share_integration": round(max(1.0 - (ms_grav + ms_contacts + ms_agg) / ms_step, 0.0), 3),
        "seed_ms_per_step": 640.0,
        "goal_ms_per_step": 64.0,
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    emit(record)


if __name__ == "__main__":
    main()
