"""How much the same step's speed varies from one process to the next.

On the 2-core machine these benchmarks were measured on, a process runs the
same compiled step at one of two speeds, about 1.9x apart, and keeps its
speed for seconds to minutes; one pinned to a single core does not show the
two modes. This script measures that spread. It starts ``--processes``
fresh processes with both cores, and as many pinned to core 0 with
``taskset -c 0`` (when ``taskset`` exists). Each builds a 1000-sphere box
fill (``BoxFill``, seed 0, ``--settle`` steps) and times ``jd.advance`` over
400 steps, ``--repeats`` times after a warm-up. It reports every process's median and,
for each group, ``slow_share``: the share of processes whose median is
more than 1.5x the group's fastest. Take a ratio between two variants only
from processes in the same mode, or from many processes.

    python benchmarks/modes.py [--processes 6] [--settle 2000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time

from _common import apply_dtype, base_argparser, device_kind, emit

STEPS = 400


def one(settle: int, repeats: int, dtype) -> dict:
    """Time one process's runs (the child's side)."""
    import jax

    import jaxdem as jd
    from jaxdem.internal import BoxFill

    scenario = BoxFill()
    settings = scenario.settings(n=1000, seed=0)
    settings["dtype"] = dtype
    sim = scenario.build(settings).run(settle, progress=False)
    run = jd.jit(lambda s: jd.advance(s, STEPS).state.pos)
    jax.block_until_ready(run(sim))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(sim))
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "times_s": [round(t, 4) for t in times]}


def spawn(args, settle: int, pin: bool) -> dict:
    cmd = [sys.executable, __file__, "--one", "--settle", str(settle)]
    cmd += ["--dtype", args.dtype, "--repeats", str(args.repeats)]
    if pin:
        cmd = ["taskset", "-c", "0", *cmd]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def summary(rows: list[dict]) -> dict:
    medians = [r["median_s"] for r in rows]
    fastest = min(medians)
    return {
        "median_s": [round(m, 4) for m in medians],
        "fastest_s": round(fastest, 4),
        "slowest_over_fastest": round(max(medians) / fastest, 3),
        "slow_share": sum(m > 1.5 * fastest for m in medians) / len(medians),
    }


def main():
    parser = base_argparser("modes", __doc__)
    parser.add_argument("--processes", type=int, default=None, help="processes per group (6)")
    parser.add_argument("--settle", type=int, default=None, help="steps before timing (2000)")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    settle = args.settle or (300 if args.quick else 2000)
    dtype = apply_dtype(args.dtype)
    if args.one:
        print(json.dumps(one(settle, args.repeats, dtype)))
        return
    count = args.processes or (2 if args.quick else 6)
    pin = shutil.which("taskset") is not None
    both, single = [], []
    for i in range(count):  # alternate, so that a slow spell of the machine hits both
        both.append(spawn(args, settle, pin=False))
        print("two cores", i, both[-1]["median_s"], flush=True)
        if pin:
            single.append(spawn(args, settle, pin=True))
            print("one core ", i, single[-1]["median_s"], flush=True)
    emit({
        "bench": "modes",
        "device": device_kind(),
        "dtype": str(dtype),
        "n_spheres": 1000,
        "steps": STEPS,
        "processes": count,
        "two_cores": summary(both),
        "one_core": summary(single) if pin else "taskset absent",
    })  # fmt: skip


if __name__ == "__main__":
    main()
