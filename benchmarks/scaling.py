"""Scaling: a periodic box of N spheres at 10^4, 10^5 and 10^6 (issue: performance, item 3).

A cubic lattice of ``n^3`` spheres (radius 1 mm, spacing 2.2 radii, solid
fraction 0.39) with a 5% jitter and random velocities of 0.1 m/s per
component, no gravity, in a periodic box, so every size has the same
density and collision rate and no wall. Each size runs in a process of its
own (its peak memory is its own) and reports: the creation time
(``Simulation.create``: checks, first neighbour build), the compilation
of the chunk alone (``lower().compile()``), the first chunk's time
(compilation plus ``--chunk`` steps), the cost per particle-step of
``Simulation.run``'s compiled chunk (median of ``--repeats``), the cost of
one neighbour rebuild, the rebuilds per step, and the peak resident memory
in bytes per sphere (also above the memory of the JAX runtime itself,
measured before any system is built). The last line also holds the exponent
p of the cost of a step, ``~ N^p``, between the smallest and the largest
size (1.0: linear; the issue's goal is p <= 1.02).

    python benchmarks/scaling.py [--sizes 1e4,1e5,1e6] [--chunk 200] [--vs-liggghts] [--quick]
        [--springs used|all]

``--springs used`` (default): rolling and twisting friction switched off
(``ContactModel(rolling=False, twisting=False)``), the law of LIGGGHTS' input,
so the contact history is the tangential spring alone (three arrays per list
entry); ``all``: the default model, whose history also holds the rolling and
twisting springs (seven arrays), the layout of every figure before 2026-12-25.

``--vs-liggghts``: at the sizes up to 2e5 (10^4 and 10^5 by default),
LIGGGHTS on one core runs the same box (``peers/scaling/in.periodic``,
1000 steps after 200) once jaxdem's process has ended, and the row gets its
``liggghts`` figures and ``ratio_to_liggghts`` (``"absent"`` without it).

The paired timing (with two sizes or more; ``--no-paired`` skips it): one more process builds
the smallest and the largest system and times their chunks alternately
(``--repeats`` rounds, the small chunk five times before each large one),
so that this machine's two speed modes (benchmarks/README.md, "Two speeds
per process"), which change a single size's figure by up to 2x, meet both
alike; the last line's ``paired`` holds every round's figures and ratio,
and ``cost_exponent_paired`` the exponent of the ratio of each size's best
round (the slow mode only adds time), the figure to read for the goal.

``--quick``: sizes 2000 and 16000. One size alone: ``--one N``; two sizes
paired alone: ``--pair N1,N2``.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _common import base_argparser, device_kind, emit, peak_rss_mb

R = 1e-3  # sphere radius [m]
RHO = 2500.0  # density [kg/m^3]
SPACING = 2.2 * R  # lattice spacing [m]
SPEED = 0.1  # velocity scale [m/s]
K_N = 1e4  # normal stiffness [N/m]: ~1% overlap at 0.1 m/s
MASS = RHO * 4.0 / 3.0 * math.pi * R**3  # sphere mass [kg]
LIGGGHTS_MAX = 2e5  # --vs-liggghts: the peer runs at the sizes up to this
LIGGGHTS_STEPS = 1000  # its timed steps, after 200 of warm-up


def lattice(n_side: int):
    """The initial state: positions and velocities ``(n_side^3, 3)``, the box side and ``dt``."""
    import numpy as np

    import jaxdem as jd

    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = (grid + 0.5) * SPACING + rng.uniform(-0.05, 0.05, grid.shape) * R
    vel = rng.normal(0.0, SPEED, grid.shape)
    vel -= vel.mean(axis=0)
    dt = float(jd.contact_duration(K_N, 0.5, 0.5 * MASS)) / 30.0
    return pos, vel, n_side * SPACING, dt


def build(n_side: int, dtype, springs: str = "used"):
    """The periodic box; ``springs="used"``: rolling and twisting switched off, as in
    LIGGGHTS' input (the history holds the tangential spring alone); ``"all"``: the
    default model, whose history also holds the rolling and twisting springs."""
    import jaxdem as jd

    pos, vel, side, dt = lattice(n_side)
    model = jd.ContactModel(rolling=False, twisting=False) if springs == "used" else None
    return jd.Simulation.create(
        pos, R, density=RHO, velocities=vel, material=jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5),
        dt=dt, periodic_box=(side, side, side), dtype=dtype, model=model,
    )  # fmt: skip


def n_side(n: int) -> int:
    """The lattice side whose cube is nearest ``n`` spheres."""
    return max(round(n ** (1 / 3)), 2)


def exponent(ratio: float, n_small: int, n_large: int) -> float:
    """The exponent ``p`` of a cost per particle-step ``~ N^(p - 1)`` from its ``ratio``."""
    return 1.0 + math.log(ratio) / math.log(n_large / n_small)


def advance(sim, chunk: int):
    """One compiled chunk, as ``Simulation.run`` runs it (freed heap handed back first)."""
    import dataclasses

    from jaxdem.internal import compiled_chunk, release_freed

    release_freed(sim)
    return dataclasses.replace(sim, state=compiled_chunk(sim, chunk)(sim.state))


def timed(sim, chunk: int):
    """``advance`` and its wall time [s]."""
    import jax

    t0 = time.perf_counter()
    sim = advance(sim, chunk)
    jax.block_until_ready(sim.state.pos)
    return sim, time.perf_counter() - t0


def liggghts(n_side: int, steps: int, warm: int = 200) -> dict | str:
    """LIGGGHTS (one process) on the same box: wall time of ``steps`` steps after ``warm``.

    ``"absent"`` when ``liggghts`` is not on ``PATH``. The input is
    ``peers/scaling/in.periodic``; the same contact law as the box-filling peer.
    """
    import shutil
    import tempfile

    import numpy as np

    if shutil.which("liggghts") is None:
        return "absent"
    pos, vel, side, dt = lattice(n_side)
    n = pos.shape[0]
    zeta = -math.log(0.5) / math.sqrt(math.pi**2 + math.log(0.5) ** 2)
    gamman = 2.0 * zeta * math.sqrt(K_N / (0.5 * MASS))  # F = -m_eff gamman v_n, e_n = 0.5
    with tempfile.TemporaryDirectory(prefix="jaxdem_scaling_") as tmp:
        data = Path(tmp) / "data.periodic"
        with open(data, "w") as f:
            f.write(f"jaxdem scaling.py lattice\n\n{n} atoms\n1 atom types\n\n")
            for ax in "xyz":
                f.write(f"0.0 {side!r} {ax}lo {ax}hi\n")
            f.write("\nAtoms\n\n")
            ids = np.arange(1, n + 1)[:, None]
            one = np.ones((n, 1))
            atoms = np.hstack([ids, one, 2 * R * one, RHO * one, pos])  # id type d rho x y z
            np.savetxt(f, atoms, fmt=["%d", "%d"] + ["%.17g"] * 5)
            f.write("\nVelocities\n\n")
            np.savetxt(f, np.hstack([ids, vel, np.zeros((n, 3))]), fmt=["%d"] + ["%.17g"] * 6)
        var = {"data": data, "kn": K_N, "kt": 2.0 / 7.0 * K_N, "gamman": gamman, "mu": 0.5,
               "dt": dt, "skin": 0.2 * R, "nwarm": warm, "nsteps": steps}  # fmt: skip
        script = Path(__file__).resolve().parent / "peers" / "scaling" / "in.periodic"
        cmd = ["liggghts", "-in", str(script), "-log", "none"]
        for k, v in var.items():
            cmd += ["-var", k, str(v)]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp, env=env)
    loops = [ln.split() for ln in out.stdout.splitlines() if ln.startswith("Loop time of")]
    timed = [ln for ln in loops if int(ln[8]) == steps]
    if out.returncode != 0 or not timed:
        raise RuntimeError(f"LIGGGHTS failed (rc={out.returncode}): {out.stdout[-1500:]}")
    wall = float(timed[-1][3])
    last = [ln.split() for ln in out.stdout.splitlines() if ln.split()[:1] == [str(warm + steps)]]
    return {"n_spheres": n, "steps": steps, "wall_s": wall,
            "us_per_particle_step": round(1e6 * wall / steps / n, 4),
            "n_contacts": round(float(last[-1][3]) / 2)}  # fmt: skip


def one(n: int, chunk: int, repeats: int, dtype_name: str, springs: str = "used") -> dict:
    """Measure one size in this process."""
    from _common import apply_dtype

    dtype = apply_dtype(dtype_name)
    import jax

    import jaxdem as jd
    from jaxdem.internal import build_neighbors, compiled_chunk, remap_history

    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # the runtime up, before any system
    base = peak_rss_mb()
    t0 = time.perf_counter()
    sim = build(n_side(n), dtype, springs)
    jax.block_until_ready(sim.state.pos)
    create_s = time.perf_counter() - t0

    # Compilation timed on its own: at 10^6 spheres the chunk's own time (~75 s)
    # varies by more than the compilation, so first chunk minus a timed chunk
    # does not resolve it.
    t0 = time.perf_counter()
    compiled_chunk(sim, chunk).lower(sim.state).compile()
    compile_s = time.perf_counter() - t0
    sim, first_s = timed(sim, chunk)
    if bool(sim.state.nbrs.overflow):  # the driver would grow the lists and redo the chunk
        sim = advance(sim.rebuild_neighbors(), chunk)
    builds0 = int(sim.state.nbrs.n_builds)
    walls = []
    for _ in range(repeats):
        sim, wall = timed(sim, chunk)
        walls.append(wall)
    if bool(sim.state.nbrs.overflow):
        raise RuntimeError("neighbour overflow in the timed chunks: raise the headroom")
    builds = int(sim.state.nbrs.n_builds) - builds0
    chunk_s = statistics.median(walls)

    st, pa, sy = sim.state, sim.params, sim.system

    @jd.jit
    def rebuild(state):
        fresh = build_neighbors(
            state.pos, state.radius, state.body, sy.neighbors,
            pa.walls.position(state.time), pa.walls.normal,
        )  # fmt: skip
        return remap_history(
            state.nbrs, fresh, state.contacts.pairs, state.contacts.walls, pa.walls.count
        )

    jax.block_until_ready(rebuild(st))
    rb = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(rebuild(st))
        rb.append(time.perf_counter() - t0)
    n_real = st.n
    rss = peak_rss_mb()
    return {
        "n_spheres": n_real,
        "springs": springs,
        "create_s": round(create_s, 2),
        "first_chunk_s": round(first_s, 2),
        "compile_s": round(compile_s, 2),
        "chunk": chunk,
        "us_per_particle_step": round(1e6 * chunk_s / chunk / n_real, 4),
        "ms_per_rebuild": round(1e3 * statistics.median(rb), 2),
        "rebuilds_per_step": round(builds / (repeats * chunk), 4),
        "n_contacts": int(st.diagnostics.n_pair_contacts),
        "neighbor_slots": sy.neighbors.capacity,
        "peak_rss_mb": round(rss, 1),
        "bytes_per_sphere": round(rss * 2**20 / n_real),
        "runtime_rss_mb": round(base, 1),  # JAX and XLA before any system was built
        "bytes_per_sphere_above_runtime": round((rss - base) * 2**20 / n_real),
    }


def pair(small: int, large: int, chunk: int, repeats: int, dtype_name: str, springs: str) -> dict:
    """The cost per particle-step of ``large`` over ``small``, timed alternately in this process."""
    from _common import apply_dtype

    dtype = apply_dtype(dtype_name)
    sims = []
    for n in (small, large):
        sim = advance(build(n_side(n), dtype, springs), chunk)  # compiled, and one chunk run
        if bool(sim.state.nbrs.overflow):
            sim = advance(sim.rebuild_neighbors(), chunk)
        sims.append(sim)
    a, b = sims
    ratios, small_us, large_us = [], [], []
    for _ in range(repeats):
        walls = []
        for _ in range(5):
            a, w = timed(a, chunk)
            walls.append(w)
        b, w_large = timed(b, chunk)
        us_a = 1e6 * statistics.median(walls) / chunk / a.state.n
        us_b = 1e6 * w_large / chunk / b.state.n
        small_us.append(round(us_a, 4))
        large_us.append(round(us_b, 4))
        ratios.append(round(us_b / us_a, 3))
    if bool(a.state.nbrs.overflow) or bool(b.state.nbrs.overflow):
        raise RuntimeError("neighbour overflow in the timed chunks: raise the headroom")
    # The best of each size: the machine's slow mode only ever adds time, and with the
    # sizes alternated each meets the fast mode in some round.
    ratio = min(large_us) / min(small_us)
    return {
        "n_spheres": [a.state.n, b.state.n],
        "us_per_particle_step": [small_us, large_us],
        "ratios": ratios,
        "median_ratio": statistics.median(ratios),
        "cost_ratio": round(ratio, 3),
        "cost_exponent": round(exponent(ratio, a.state.n, b.state.n), 3),
    }


def child(flag: str, value: str, args) -> dict:
    """This script's ``--one`` or ``--pair`` run in a process of its own: its last line,
    or ``{"error": [the last line of its stderr]}`` if it failed."""
    cmd = [sys.executable, str(Path(__file__).resolve()), flag, value, "--chunk",
           str(args.chunk), "--repeats", str(args.repeats), "--dtype", args.dtype,
           "--springs", args.springs]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    parser = base_argparser("scaling", __doc__)
    parser.add_argument("--sizes", default=None, help="sphere counts (1e4,1e5,1e6; quick 2e3,16e3)")
    parser.add_argument("--chunk", type=int, default=200, help="steps per compiled chunk (200)")
    parser.add_argument("--one", type=float, default=None, help="measure one size here")
    parser.add_argument("--pair", default=None, help="N1,N2: time these two sizes alternately here")
    parser.add_argument(
        "--no-paired",
        dest="paired",
        action="store_false",
        help="skip the paired timing of the smallest and largest size",
    )
    parser.add_argument("--vs-liggghts", action="store_true",
                        help="time LIGGGHTS too, at the sizes up to 2e5")  # fmt: skip
    parser.add_argument("--springs", choices=("used", "all"), default="used",
                        help="the contact history: the tangential spring alone, as LIGGGHTS' "
                             "law (used), or with rolling and twisting springs (all)")  # fmt: skip
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(one(int(args.one), args.chunk, args.repeats, args.dtype, args.springs)))
        return
    if args.pair is not None:
        small, large = (int(float(n)) for n in args.pair.split(","))
        print(json.dumps(pair(small, large, args.chunk, args.repeats, args.dtype, args.springs)))
        return
    sizes = args.sizes or ("2e3,16e3" if args.quick else "1e4,1e5,1e6")
    sizes = [int(float(s)) for s in sizes.split(",")]
    rows = []
    for n in sizes:
        row = child("--one", str(n), args)
        if "error" in row:
            rows.append({"n_requested": n, **row})
            print(f"N={n}: failed: {row['error']}", flush=True)
            continue
        rows.append(row)
        print(f"N={row['n_spheres']:>8d}  {row['us_per_particle_step']:.4f} us/particle-step  "
              f"compile {row['compile_s']:.1f} s  create {row['create_s']:.1f} s  "
              f"rebuild {row['ms_per_rebuild']:.1f} ms  {row['bytes_per_sphere']} B/sphere "
              f"({row['bytes_per_sphere_above_runtime']} above the runtime)",
              flush=True)  # fmt: skip
        if args.vs_liggghts and n <= LIGGGHTS_MAX:  # after jaxdem's process has ended
            peer = row["liggghts"] = liggghts(n_side(n), LIGGGHTS_STEPS)
            if isinstance(peer, dict):
                ratio = row["ratio_to_liggghts"] = round(
                    row["us_per_particle_step"] / peer["us_per_particle_step"], 3
                )
                print(f"          LIGGGHTS {peer['us_per_particle_step']:.4f} us/particle-step "
                      f"(jaxdem / LIGGGHTS {ratio}), {peer['n_contacts']} contacts "
                      f"(jaxdem {row['n_contacts']})", flush=True)  # fmt: skip
    ok = [r for r in rows if "error" not in r]
    p = None
    if len(ok) >= 2:
        a, b = ok[0], ok[-1]
        ratio = b["us_per_particle_step"] / a["us_per_particle_step"]
        p = exponent(ratio, a["n_spheres"], b["n_spheres"])
    paired = None
    if args.paired and len(sizes) >= 2:
        paired = child("--pair", f"{sizes[0]},{sizes[-1]}", args)
        if "error" not in paired:
            print(f"paired in one process: cost ratios {paired['ratios']}, "
                  f"exponent {paired['cost_exponent']}", flush=True)  # fmt: skip
    emit({"bench": "scaling", "device": device_kind(), "dtype": args.dtype,
          "springs": args.springs, "sizes": rows, "paired": paired,
          "cost_exponent_paired": None if not paired or "error" in paired
          else paired["cost_exponent"],
          "cost_exponent": None if p is None else round(p, 3),
          "cost_ratio_largest_to_smallest": None if len(ok) < 2 else round(
              ok[-1]["us_per_particle_step"] / ok[0]["us_per_particle_step"], 3)})  # fmt: skip


if __name__ == "__main__":
    main()
