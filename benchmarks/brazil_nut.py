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
        [--table [--cycles 50] [--realizations 1]] [--vs-liggghts] [--quick]

``--vs-liggghts``: the same settled sphere bed (jaxdem's, intruder included) is
shaken by LIGGGHTS (``peers/shaken_bed/in.shaken``: a meshed open box under
``fix move/mesh wiggle``, Hooke contacts with tangential history and rolling
friction ``cdt``, no twisting friction) for the same steps at the same time
step and skin, on one core; its us per particle-step and the ratio of ours to
it are reported under ``liggghts``. Spheres only (LIGGGHTS' multisphere bed
would need its own templates); ``"absent"`` where ``liggghts`` is not installed.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from _common import base_argparser, device_kind, emit

# Table 4 of Marohnic et al. (2023): rise time [cycles] (None: did not rise), grains.
PAPER = {"dumbbell": (18, 2000), "tetrahedron": (13, 1000), "diamond": (28, 1000),
         "rod": (22, 1000), "cube": (None, 500), "sphere": (36, 4000),
         "mixed": (32, 900)}  # fmt: skip


def timed_shaking(shape, n, box, radius, cycles, samples, vs_liggghts=False):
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
    peer = None
    if vs_liggghts and shape == "sphere":
        peer = liggghts_shaken(sim, st, steps, box)
    return {
        "settle_s": round(settle, 1), "settled_after_s": st["settle_s"],
        "n_spheres": int(sim.state.n), "steps_per_cycle": per_cycle, "dt": st["dt"],
        "wall_s_per_cycle": round(wall / cycles, 2),
        "us_per_particle_step": round(1e6 * wall / steps / int(sim.state.n), 4),
        "steps_per_rebuild": round(steps / max(int(sim.state.nbrs.n_builds) - builds0, 1), 1),
        **({} if peer is None else {"liggghts": peer}),
    }  # fmt: skip


PEER = Path(__file__).resolve().parent / "peers" / "shaken_bed"


def _box_stl(box, height):
    """ASCII STL of an open-topped box: the floor z = 0 and four sides up to ``height``."""
    b, h = box, height
    quads = [
        [(0, 0, 0), (b, 0, 0), (b, b, 0), (0, b, 0)],
        [(0, 0, 0), (0, b, 0), (0, b, h), (0, 0, h)],
        [(b, 0, 0), (b, 0, h), (b, b, h), (b, b, 0)],
        [(0, 0, 0), (0, 0, h), (b, 0, h), (b, 0, 0)],
        [(0, b, 0), (b, b, 0), (b, b, h), (0, b, h)],
    ]
    lines = ["solid box"]
    for q in quads:
        for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3])):
            lines += ["facet normal 0 0 0", "outer loop"]
            lines += [f"vertex {x:.9g} {y:.9g} {z:.9g}" for x, y, z in tri]
            lines += ["endloop", "endfacet"]
    return "\n".join([*lines, "endsolid box", ""])


def liggghts_shaken(sim, settings, steps, box):
    """Time LIGGGHTS on ``sim``'s settled sphere bed for ``steps`` shaken steps (one core).

    Returns ``"absent"`` without ``liggghts`` on PATH, else ``dict(n_spheres, steps,
    wall_s, us_per_particle_step, cpu_s, us_cpu, contact model)``; raises
    ``RuntimeError`` with the log's tail if LIGGGHTS fails.
    """
    import numpy as np

    from jaxdem.internal import BRAZIL_NUT_GRAVEL as GRAVEL

    if shutil.which("liggghts") is None:
        return "absent"
    st = sim.state
    pos = np.asarray(st.pos, np.float64) + np.asarray(st.pos_lo, np.float64)
    radius = np.asarray(st.radius, np.float64)
    mass = np.asarray(st.mass, np.float64)
    density = float(np.median(mass / (4.0 / 3.0 * math.pi * radius**3)))
    k_n = float(settings["k_n"])
    m_grain = float(np.median(mass))
    log_e = math.log(GRAVEL["e_n"])
    zeta = -log_e / math.sqrt(math.pi**2 + log_e**2)
    top = float(pos[:, 2].max()) + 0.05
    margin = 2.0 * float(radius.max())
    lo, hi = -margin, box + margin
    zlo = -settings["amplitude"] - margin
    atoms = "\n".join(
        f"{i + 1} 1 {2 * r:.9g} {density:.9g} {x:.12g} {y:.12g} {z:.12g}"
        for i, (r, (x, y, z)) in enumerate(zip(radius, pos, strict=True))
    )
    data = (
        f"jaxdem settled bed\n\n{pos.shape[0]} atoms\n2 atom types\n\n"
        f"{lo} {hi} xlo xhi\n{lo} {hi} ylo yhi\n{zlo} {top + 0.05} zlo zhi\n\nAtoms\n\n{atoms}\n"
    )
    var = {
        "kn": k_n, "kt": 2.0 / 7.0 * k_n, "gamman": 2 * zeta * math.sqrt(k_n / (0.5 * m_grain)),
        "mu": GRAVEL["mu_s"], "mur": GRAVEL["mu_r"], "dt": float(settings["dt"]),
        "amp": settings["amplitude"],
        "period": 2.0 * math.pi / settings["omega"],
        "skin": float(sim.system.neighbors.skin), "nsteps": int(steps),
    }  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="jaxdem_shaken_") as tmp:
        tmp = Path(tmp)
        shutil.copy(PEER / "in.shaken", tmp / "in.shaken")
        shutil.copy(PEER.parent / "boxfill" / "liggghts" / "cpustamp.sh", tmp / "cpustamp.sh")
        (tmp / "cpustamp.sh").chmod(0o755)
        (tmp / "bed.data").write_text(data)
        (tmp / "box.stl").write_text(_box_stl(box, top))
        cmd = ["liggghts", "-in", "in.shaken", "-log", "none"]
        for k, v in var.items():
            cmd += ["-var", k, repr(v) if isinstance(v, float) else str(v)]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
    out = proc.stdout
    pattern = r"Loop time of (\S+) on \d+ procs for (\d+) steps with (\d+) atoms"
    loop = [m for m in re.finditer(pattern, out) if int(m[2]) == steps]
    cpu = [float(m[1]) for m in re.finditer(r"CPUSTAMP \S+ (\S+)", out)]
    if proc.returncode != 0 or not loop or len(cpu) != 2:
        raise RuntimeError(
            f"LIGGGHTS failed (rc={proc.returncode}):\n{out[-3000:]}\n{proc.stderr[-2000:]}"
        )
    wall, n_left = float(loop[-1][1]), int(loop[-1][3])
    n = pos.shape[0]
    return {
        "n_spheres": n, "atoms_at_end": n_left, "steps": steps, "wall_s": round(wall, 3),
        "us_per_particle_step": round(1e6 * wall / steps / n, 4),
        "cpu_s": round(cpu[1] - cpu[0], 2),
        "us_cpu": round(1e6 * (cpu[1] - cpu[0]) / steps / n, 4),
        "model": "hooke/stiffness, tangential history, rolling_friction cdt (no twisting)",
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
    parser.add_argument(
        "--vs-liggghts", action="store_true", help="time LIGGGHTS on the sphere bed"
    )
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
                            samples, args.vs_liggghts)  # fmt: skip
        record["cost"][shape] = row
        if isinstance(row.get("liggghts"), dict):
            peer = row["liggghts"]
            row["ratio_to_liggghts"] = round(
                row["us_per_particle_step"] / peer["us_per_particle_step"], 3
            )
            ratio = row["ratio_to_liggghts"]
            print(f"{'LIGGGHTS':12s} {peer['us_per_particle_step']:.3f} us/particle-step "
                  f"(one core; ours / LIGGGHTS = {ratio})", flush=True)  # fmt: skip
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
