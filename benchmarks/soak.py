"""Soak: the settled 6400-sphere box run for a million steps (issue: trustworthy runs).

Starts from the peers' settled state (as ``box_fill.py``) and runs
``Simulation.run`` in chunks of 1000 steps for ``--steps`` steps (10^6 by
default, about 45 minutes on 2 CPU cores; ``--quick``: 10^4). After every
chunk it records the process's resident memory (RSS), the kinetic energy,
how many particles lie outside the box and the largest overlap, and it
counts the overlap warnings the driver raised. The JSON line reports whether
memory stayed flat after the first chunk (``rss_growth_mb`` from the end of
the first chunk to the end of the run), the kinetic energy's first, largest
and last values, and the cost per particle-step.

    python benchmarks/soak.py [--quick] [--steps N] [--dtype float32|float64]
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb
from box_fill import R, build_sim

_CAPACITIES = ("capacity", "pair_capacity", "wall_capacity", "cell_capacity")

BOX = 0.1  # side of the box-fill box [m] (box_fill.build_sim)


def rss_mb() -> float:
    """Resident memory of this process now [MB] (Linux ``/proc/self/statm``)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main():
    parser = base_argparser("soak", __doc__)
    parser.add_argument("--steps", type=int, default=None, help="steps (10^6; quick 10^4)")
    parser.add_argument("--chunk", type=int, default=1000, help="steps per compiled chunk")
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    steps = args.steps or (10_000 if args.quick else 1_000_000)
    steps = args.chunk * max(steps // args.chunk, 1)

    import jax
    import numpy as np

    import jaxdem as jd

    sim = build_sim("a_spheres", dtype)
    n = sim.state.n
    samples = []

    def record(s):
        st = s.state
        pos = np.asarray(st.pos, np.float64)
        outside = (pos[:, 0] < -R) | (pos[:, 0] > BOX + R) | (pos[:, 1] < -R)
        outside |= (pos[:, 1] > BOX + R) | (pos[:, 2] < -R)
        samples.append(
            dict(
                step=int(st.step_count), rss_mb=rss_mb(), ke=float(st.kinetic_energy()),
                outside=int(outside.sum()), max_overlap=float(st.diagnostics.max_overlap),
                finite=bool(np.isfinite(pos).all()),
                capacity=tuple(getattr(s.system.neighbors, f) for f in _CAPACITIES),
            )
        )  # fmt: skip

    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", jd.OverlapWarning)
        sim = sim.run(steps, chunk=args.chunk, progress=False, callback=record)
        jax.block_until_ready(sim.state.pos)
    wall = time.perf_counter() - t0
    overlap_warnings = sum(issubclass(w.category, jd.OverlapWarning) for w in caught)
    first, last = samples[0], samples[-1]
    kes = [s["ke"] for s in samples]
    record_out = {
        "bench": "soak",
        "device": device_kind(),
        "dtype": args.dtype,
        "n_spheres": n,
        "steps": steps,
        "chunk": args.chunk,
        "wall_s": round(wall, 1),
        "us_per_particle_step": round(1e6 * wall / steps / n, 4),
        "rss_after_first_chunk_mb": round(first["rss_mb"], 1),
        "rss_last_mb": round(last["rss_mb"], 1),
        "rss_growth_mb": round(last["rss_mb"] - first["rss_mb"], 1),
        "rss_max_after_first_chunk_mb": round(max(s["rss_mb"] for s in samples), 1),
        # the shape of any growth: a step (a recompilation after a capacity growth)
        # or a slope (a leak)
        "rss_mb_at_fraction": {
            str(f): round(samples[min(int(f * len(samples)), len(samples) - 1)]["rss_mb"], 1)
            for f in (0.1, 0.25, 0.5, 0.75, 1.0)
        },
        "chunks_recompiled": len({s["capacity"] for s in samples}) - 1,
        "ke_first_j": first["ke"],
        "ke_max_j": max(kes),
        "ke_last_j": last["ke"],
        "particles_outside_box_max": max(s["outside"] for s in samples),
        "max_overlap_fraction": max(s["max_overlap"] for s in samples),
        "overlap_warnings": overlap_warnings,
        "always_finite": all(s["finite"] for s in samples),
        "n_contacts_last": int(sim.state.diagnostics.n_pair_contacts),
        "neighbor_builds": int(sim.state.nbrs.n_builds),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    emit(record_out)


if __name__ == "__main__":
    main()
