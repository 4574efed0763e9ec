"""The Brazil nut effect (Marohnic et al. 2023, Sect. 4.3, Table 4): cost of a shaken
bed, and the rise-time table by grain shape.

Cost (always): for each of ``--shapes`` a bed of ``--n`` member spheres with an
intruder is poured and settled (``jaxdem run brazil-nut``'s own build, timed
as ``settle_s``), then ``--cycles-timed`` shaking cycles are timed after one
warm-up cycle: us per particle-step, wall time per cycle.

Table (``--table``): the whole scenario for every composition of the paper's
Table 4 at the ``--n``, ``--box``, ``--intruder-radius`` and ``--cycles``
given, ``--realizations`` seeds each; rise times beside the paper's.

    python benchmarks/brazil_nut.py [--shapes sphere,tetrahedron] [--n 1000]
        [--box 0.05] [--intruder-radius 0.0075] [--cycles-timed 1]
        [--table [--cycles 50] [--realizations 1]] [--quick]
"""

from __future__ import annotations

import time

from _common import base_argparser, device_kind, emit

# Table 4 of Marohnic et al. (2023): rise time [cycles] (None: did not rise), grains.
PAPER = {"dumbbell": (18, 2000), "tetrahedron": (13, 1000), "diamond": (28, 1000),
         "rod": (22, 1000), "cube": (None, 500), "sphere": (36, 4000),
         "mixed": (32, 900)}  # fmt: skip


def timed_shaking(shape, n, box, radius, cycles, samples):
    import jax

    from jaxdem.internal import get_scenario

    scenario = get_scenario("brazil-nut")
    st = scenario.settings(n=n, shape=shape, box=box, intruder_radius=radius, samples=samples,
                           cycles=cycles + 1)  # fmt: skip
    t0 = time.perf_counter()
    sim = scenario.build(st)
    jax.block_until_ready(sim.state.pos)
    settle = time.perf_counter() - t0
    per_cycle = st["steps_per_cycle"]
    sim = sim.run(per_cycle, chunk=st["check_steps"], progress=False)  # warm-up (compiles)
    jax.block_until_ready(sim.state.pos)
    builds0 = int(sim.state.nbrs.n_builds)
    t0 = time.perf_counter()
    sim = sim.run(cycles * per_cycle, chunk=st["check_steps"], progress=False)
    jax.block_until_ready(sim.state.pos)
    wall = time.perf_counter() - t0
    steps = cycles * per_cycle
    return {
        "settle_s": round(settle, 1), "settled_after_s": st["settle_s"],
        "n_spheres": int(sim.state.n), "steps_per_cycle": per_cycle, "dt": st["dt"],
        "wall_s_per_cycle": round(wall / cycles, 2),
        "us_per_particle_step": round(1e6 * wall / steps / int(sim.state.n), 4),
        "steps_per_rebuild": round(steps / max(int(sim.state.nbrs.n_builds) - builds0, 1), 1),
    }  # fmt: skip


def table_row(shape, args, seeds):
    import jaxdem as jd

    intruder = "dumbbell" if shape == "mixed" else "sphere"  # the paper's B7
    rise, wall = [], 0.0
    for seed in seeds:
        s = jd.run_scenario("brazil-nut", f"out-brazil-nut-{shape}-{seed}", overwrite=True,
                            n=args.n, shape=shape, intruder=intruder, box=args.box,
                            intruder_radius=args.intruder_radius, cycles=args.cycles,
                            seed=seed, progress=False)  # fmt: skip
        rise.append(s.get("rise_cycles") if s.get("rose") else None)
        wall += s["wall_s"]
    return {"rise_cycles": rise, "intruder": intruder, "wall_s": round(wall, 1)}


def main():
    parser = base_argparser("brazil_nut", __doc__)
    parser.add_argument("--shapes", default="sphere,tetrahedron", help="timed bed shapes")
    parser.add_argument("--n", type=int, default=None, help="member spheres in the bed (1000)")
    parser.add_argument("--box", type=float, default=None, help="base side [m] (0.05)")
    parser.add_argument("--intruder-radius", type=float, default=None, help="[m] (0.0075)")
    parser.add_argument("--cycles-timed", type=int, default=1, help="timed shaking cycles (1)")
    parser.add_argument("--table", action="store_true", help="run the Table 4 compositions")
    parser.add_argument("--cycles", type=int, default=50, help="cycles per table run (50)")
    parser.add_argument("--realizations", type=int, default=1, help="seeds per composition")
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    args.n = args.n or (200 if args.quick else 1000)
    args.box = args.box or (0.03 if args.quick else 0.05)
    args.intruder_radius = args.intruder_radius or (0.006 if args.quick else 0.0075)
    samples = 4 if args.quick else 16
    record = {"bench": "brazil_nut", "device": device_kind(), "dtype": args.dtype,
              "n_spheres": args.n, "box_m": args.box, "intruder_radius_m": args.intruder_radius,
              "cost": {}, "rise_cycles": {}, "members": args.realizations,
              "paper_rise_cycles": {k: v[0] for k, v in PAPER.items()}}  # fmt: skip
    for shape in [s.strip() for s in args.shapes.split(",") if s.strip()]:
        row = timed_shaking(shape, args.n, args.box, args.intruder_radius, args.cycles_timed,
                            samples)  # fmt: skip
        record["cost"][shape] = row
        print(f"{shape:12s} {row['us_per_particle_step']:.3f} us/particle-step, "
              f"{row['wall_s_per_cycle']:.1f} s per cycle ({row['steps_per_cycle']} steps), "
              f"a rebuild every {row['steps_per_rebuild']} steps", flush=True)  # fmt: skip
    record["us_per_particle_step"] = {
        k: v["us_per_particle_step"] for k, v in record["cost"].items()
    }
    record["wall_s"] = {k: v["wall_s_per_cycle"] for k, v in record["cost"].items()}
    if args.table:
        for shape, (paper, grains) in PAPER.items():
            row = table_row(shape, args, range(args.realizations))
            record["rise_cycles"][shape] = row
            got = ", ".join("no rise" if r is None else str(r) for r in row["rise_cycles"])
            want = "no rise" if paper is None else f"{paper}"
            print(f"{shape:12s} rise {got} cycles; paper {want} ({grains} grains)", flush=True)
            record["wall_s"][f"table/{shape}"] = row["wall_s"]
    record["cycles"] = args.cycles if args.table else None
    record["acceleration_ratio"] = round(0.01 * 54.2**2 / 9.8, 3)
    emit(record)


if __name__ == "__main__":
    main()
