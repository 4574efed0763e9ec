"""The rubble-pile tables of Marohnic et al. (2023): Table 2 (critical spin ratio under
spin-up) and Table 3 (tidal disruption ratio), as ensembles of realizations.

For every composition (grain shape), ``--realizations`` progenitors are made
(``jaxdem.make_progenitor``: collapse until the kinetic energy has stopped
falling; seeds 0, 1, ...) and the experiment runs on all of them in one
vmapped ``jaxdem.Ensemble`` (``jaxdem.experiment_ensemble``). Printed: one
row per composition with our mean +- standard error beside the paper's
value (its piles hold 20,000 member spheres; ours ``--n``), then the JSON
record.

Spin-up: the ratio is P / P_crit at the first check where the largest
remnant's bulk radius grew ``--threshold`` (5%); where the pile shed 5% of
its mass first (small piles flatten and shed at the equator without
swelling), the ratio at shedding, marked ``shed``. Also the fastest spin held
(shortest period). Tidal: the distance at 0.5% growth over the Roche
distance, in percent.

    python benchmarks/applications.py [--experiment spin-up|tidal|both]
        [--shapes sphere,dumbbell,...] [--n 300] [--realizations 4] [--rate 0.05]
        [--max-spin 1.5] [--quick]
"""

from __future__ import annotations

import time

from _common import base_argparser, device_kind, emit

PAPER_ORDER = ["sphere", "dumbbell", "cube", "tetrahedron", "mixed", "diamond", "rod"]
# Table 2 and Table 3 of Marohnic et al. (2023); spheres: S1-S4 / T1-T4 by size.
PAPER_SPIN = {"sphere": {20000: 102.5, 10000: 101.5, 5000: 104.5, 2500: 108.6},
              "dumbbell": 98.4, "cube": 98.2, "tetrahedron": 97.8, "mixed": 96.8,
              "diamond": 96.3, "rod": 94.0}  # fmt: skip
PAPER_TIDAL = {"sphere": {20000: 85.3, 10000: 78.2, 5000: 74.7, 2500: 63.8},
               "dumbbell": 78.7, "cube": 54.9, "tetrahedron": 62.7, "mixed": 70.1,
               "diamond": 60.8, "rod": 58.6}  # fmt: skip


def _paper(table, shape):
    v = table[shape]
    return ", ".join(f"{k}: {x}%" for k, x in v.items()) if isinstance(v, dict) else f"{v}%"


def spin_row(result):
    from jaxdem.internal import mean_and_stderr

    ratios, kinds = [], []
    for r in result["reports"]:
        if r.get("disrupted"):
            ratios.append(r["critical_spin_ratio_percent"])
            kinds.append("radius")
        elif r.get("shed"):
            ratios.append(r["shedding_spin_ratio_percent"])
            kinds.append("shed")
        else:
            ratios.append(None)
            kinds.append("none")
    mean, err = mean_and_stderr(ratios)
    fast, fast_err = mean_and_stderr([r["fastest_spin_ratio_percent"] for r in result["reports"]])
    return {"mean": mean, "stderr": err, "values": ratios, "criterion": kinds,
            "fastest_mean": fast, "fastest_stderr": fast_err}  # fmt: skip


def tidal_row(result):
    from jaxdem.internal import mean_and_stderr

    values = [r.get("disruption_ratio_percent") for r in result["reports"]]
    mean, err = mean_and_stderr(values)
    inbound = [r.get("disrupted_inbound") for r in result["reports"]]
    mass = [r["final"]["mass_fraction"] for r in result["reports"]]
    return {"mean": mean, "stderr": err, "values": values, "inbound": inbound,
            "final_mass_fraction": mass}  # fmt: skip


def main():
    parser = base_argparser("applications", __doc__)
    parser.add_argument("--experiment", choices=("spin-up", "tidal", "both"), default="both")
    parser.add_argument("--shapes", default="sphere", help="comma-separated grain shapes")
    parser.add_argument("--n", type=int, default=None, help="member spheres per pile (300)")
    parser.add_argument("--realizations", type=int, default=None, help="per composition (4)")
    parser.add_argument("--rate", type=float, default=None, help="spin-up rate (0.05)")
    parser.add_argument(
        "--max-spin", type=float, default=None, help="spin-up step limit, in critical spins (1.5)"
    )
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    from jaxdem import experiment_ensemble, progenitors

    n = args.n or (40 if args.quick else 300)
    m = args.realizations or (2 if args.quick else 4)
    rate = args.rate or (0.5 if args.quick else 0.05)
    shapes = [s.strip() for s in args.shapes.split(",") if s.strip()]
    experiments = ["spin-up", "tidal"] if args.experiment == "both" else [args.experiment]
    record = {"bench": "applications", "device": device_kind(), "dtype": args.dtype,
              "members": m, "n_spheres": n, "rate": rate, "max_spin": args.max_spin or 1.5,
              "critical_spin_ratio": {}, "disruption_ratio": {}, "wall_s": {}}  # fmt: skip
    for shape in shapes:
        t0 = time.perf_counter()
        piles = progenitors(n, shape, m)
        record["wall_s"][f"progenitors/{shape}"] = round(time.perf_counter() - t0, 1)
        for name in experiments:
            opts = {}
            if name == "spin-up":
                opts = {"rate": rate, "start": 0.9 if args.quick else 0.5}
                if args.max_spin is not None:
                    opts["max_spin"] = args.max_spin
            result = experiment_ensemble(name, piles, **opts)
            key = f"{name}/{shape}"
            record["wall_s"][key] = round(result["wall_s"], 1)
            record.setdefault("us_per_particle_step", {})[key] = round(
                result["us_per_particle_step"], 4
            )
            if name == "spin-up":
                row = spin_row(result)
                record["critical_spin_ratio"][shape] = row
                print(f"spin-up  {shape:12s} {row['mean']:6.1f} +- {row['stderr']:4.1f} % "
                      f"({'/'.join(row['criterion'])}); fastest {row['fastest_mean']:6.1f} "
                      f"+- {row['fastest_stderr']:4.1f} %; paper: "
                      f"{_paper(PAPER_SPIN, shape)}", flush=True)  # fmt: skip
            else:
                row = tidal_row(result)
                record["disruption_ratio"][shape] = row
                print(f"tidal    {shape:12s} {row['mean']:6.1f} +- {row['stderr']:4.1f} %; "
                      f"paper: {_paper(PAPER_TIDAL, shape)}", flush=True)  # fmt: skip
    emit(record)


if __name__ == "__main__":
    main()
