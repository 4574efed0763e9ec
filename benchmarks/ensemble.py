"""Ensemble throughput: M box fills of 1000 spheres in one compiled call.

Builds M realizations of the ``box-fill`` scenario (1000 spheres, seeds
0..M-1, all with member 0's parameters: the scenario sizes k_n and dt from
each packing's speeds, 0.1% apart), lets them fall for a while so that
contacts are at work (20000 steps: the lattice has fallen onto the floor;
``pair_contacts_per_member`` says how many), then times ``Ensemble.advance``
in its default layout (``"packed"`` on a CPU: the members end to end on one
particle axis) and in
``layout="vmap"`` (one ``vmap``-ed scan, one rebuild decision for all)
against M sequential ``jd.advance`` calls of the members, in the same
process. Reports particle-steps per second for each M, and for the largest
M ``throughput_ratio`` = ensemble throughput / sequential throughput (and
``vmap_throughput_ratio``), plus the ensemble stepped with a plain ``vmap``
(per-member rebuild becomes a select that rebuilds every member every step)
as ``plain_vmap_over_ensemble_time``, against the vmap layout.

``jitted`` times the largest ensemble inside a jitted function, against the
eager ``ensemble_s``: with its state the argument (``state_traced``: traced
clocks, packed and checked as the step runs), and the whole ensemble the
argument, its parameters traced too (``all_traced``: the vmap layout by
default; ``all_traced_packed``: ``layout="packed"``, checked the same way;
both with the rolling and twisting terms on, as for any traced parameters).

``--host-devices K`` splits the CPU into K XLA host devices
(``--xla_force_host_platform_device_count``, set before jax starts) and
shards each ensemble over them (``Ensemble.shard``), so that the members of
each device step on their own thread; the sequential runs stay on one
device. Sizes that K does not divide run unsharded.

    python benchmarks/ensemble.py [--quick] [--sizes 1,4,16,64] [--steps 400]
        [--host-devices 2] [--no-plain]
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb, time_fn


def members(m: int, n: int, dtype, settle: int):
    import jaxdem as jd
    from jaxdem.internal import BoxFill

    scenario = BoxFill()
    sims = []
    for seed in range(m):
        settings = scenario.settings(n=n, seed=seed)
        settings["dtype"] = dtype
        sims.append(scenario.build(settings))
    sims = [sims[0]] + [dataclasses.replace(s, params=sims[0].params) for s in sims[1:]]
    ens = jd.Ensemble.stack(sims).run(settle, progress=False)
    return ens, [ens.member(i) for i in range(m)]


def main():
    parser = base_argparser("ensemble", __doc__)
    parser.add_argument("--sizes", default=None, help="ensemble sizes (1,4,16,64; quick 1,4)")
    parser.add_argument("--n", type=int, default=1000, help="spheres per member (1000)")
    parser.add_argument("--steps", type=int, default=None, help="timed steps (400; quick 100)")
    parser.add_argument(
        "--settle",
        type=int,
        default=None,
        help="steps before timing (20000: beds in contact; quick 1000)",
    )
    parser.add_argument(
        "--host-devices", type=int, default=1, help="XLA CPU devices to shard over (1: none)"
    )
    parser.add_argument(
        "--no-plain", action="store_true", help="skip the plain-vmap comparison (minutes)"
    )
    args = parser.parse_args()
    if args.host_devices > 1:
        flag = f"--xla_force_host_platform_device_count={args.host_devices}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    dtype = apply_dtype(args.dtype)
    import jax

    import jaxdem as jd

    if args.host_devices > 1 and jax.device_count("cpu") != args.host_devices:
        raise SystemExit(f"asked for {args.host_devices} host devices, jax has {jax.devices()}")
    sizes = [int(s) for s in (args.sizes or ("1,4" if args.quick else "1,4,16,64")).split(",")]
    steps = args.steps or (100 if args.quick else 400)
    args.settle = args.settle or (1000 if args.quick else 20000)
    repeats = 2 if args.quick else min(args.repeats, 3)
    rows = []
    t_setup = time.perf_counter()
    ens_all, sims_all = members(max(sizes), args.n, dtype, args.settle)
    # Fit every member's lists once, so the timed runs never overflow.
    ens_all = ens_all.run(steps, progress=False)
    cfg = ens_all.system.neighbors
    sims_all = [ens_all.member(i) for i in range(max(sizes))]
    setup_s = time.perf_counter() - t_setup
    # What a user runs one member at a time: ``jd.advance`` called directly, so the
    # rolling and twisting switches follow the (concrete) parameters. Inside a
    # ``jax.jit`` wrapper they would be traced and both terms on: 1.4-2x slower.
    single = lambda s: jd.advance(s, steps).state.pos  # noqa: E731
    seq_t = time_fn(lambda: single(sims_all[0]), repeats=repeats)["median_s"]
    plain_ratio = None
    for m in sizes:
        ens = jd.Ensemble.stack(sims_all[:m])
        sharded = args.host_devices > 1 and m % args.host_devices == 0
        if sharded:
            ens = ens.shard()
        t = time_fn(lambda ens=ens: ens.advance(steps).state.pos, repeats=repeats)
        tv = time_fn(lambda ens=ens: ens.advance(steps, layout="vmap").state.pos, repeats=repeats)
        run_all = lambda m=m: [jax.block_until_ready(single(s)) for s in sims_all[:m]]  # noqa: E731
        seq = time_fn(run_all, repeats=repeats)["median_s"]
        ps = m * args.n * steps
        row = {
            "m": m,
            "sharded": sharded,
            "layout": ens.layout(),
            "compile_s": round(t["compile_s"], 2),
            "ensemble_s": round(t["median_s"], 4),
            "vmap_s": round(tv["median_s"], 4),
            "sequential_s": round(seq, 4),
            "particle_steps_per_s": ps / t["median_s"],
            "sequential_particle_steps_per_s": ps / seq,
            "throughput_ratio": seq / t["median_s"],
            "vmap_throughput_ratio": seq / tv["median_s"],
        }
        rows.append(row)
        print(row, flush=True)
    # The largest ensemble inside a jitted function, as users write it: with its
    # state an argument (traced clocks: packed, checked as it runs), and whole
    # (traced parameters too: vmap by default, packed when asked; the rolling and
    # twisting terms are on, as for any traced parameters).
    ens = jd.Ensemble.stack(sims_all[: sizes[-1]])
    variants = {
        "state_traced": (lambda st: dataclasses.replace(ens, state=st).advance(steps), ens.state),
        "all_traced": (lambda e: e.advance(steps), ens),
        "all_traced_packed": (lambda e: e.advance(steps, layout="packed"), ens),
    }
    jitted_row = {"m": sizes[-1]}
    for name, (fn, arg) in variants.items():
        fn = jd.jit(lambda a, fn=fn: fn(a).state.pos)
        tj = time_fn(lambda fn=fn, arg=arg: fn(arg), repeats=repeats)
        jitted_row[f"{name}_compile_s"] = round(tj["compile_s"], 2)
        jitted_row[f"{name}_s"] = round(tj["median_s"], 4)
        jitted_row[f"{name}_over_ensemble_time"] = tj["median_s"] / rows[-1]["ensemble_s"]
    print(jitted_row, flush=True)
    if not args.no_plain:
        ens = jd.Ensemble.stack(sims_all[: sizes[-1]])
        plain = dataclasses.replace(
            ens, system=dataclasses.replace(ens.system, ensemble_axis=None)
        )  # jax.vmap without the ensemble-wide rebuild decision
        from jaxdem.internal import scan_steps

        plain_fn = jd.jit(jax.vmap(lambda s, p: scan_steps(s, p, plain.system, steps).pos))
        t_plain = time_fn(lambda: plain_fn(plain.state, plain.params), repeats=repeats)
        plain_ratio = t_plain["median_s"] / rows[-1]["vmap_s"]
    emit({
        "bench": "ensemble",
        "device": device_kind(),
        "dtype": str(dtype),
        "n_spheres": args.n,
        "steps": steps,
        "sizes": sizes,
        "host_devices": args.host_devices,
        "setup_s": round(setup_s, 1),
        "single_run_s": round(seq_t, 4),
        "rows": rows,
        "throughput_ratio": rows[-1]["throughput_ratio"],
        "vmap_throughput_ratio": rows[-1]["vmap_throughput_ratio"],
        "plain_vmap_over_ensemble_time": plain_ratio,
        "jitted": jitted_row,
        "pair_contacts_per_member": float(np.mean(ens_all.state.diagnostics.n_pair_contacts)),
        "capacity": cfg.capacity,
        "pair_capacity": cfg.pair_capacity,
        "peak_rss_mb": peak_rss_mb(),
    })  # fmt: skip


if __name__ == "__main__":
    main()
