"""Calibration of contact parameters against synthetic measurements (issue cases a, b, c).

Each case simulates "measurements" at hidden true parameters, starts
``jd.calibrate`` 30% off and reports, per case, the recovered values, their
relative errors, the Gauss-Newton standard deviations, the iterations and
the wall time (compilation included). ``max_rel_err`` is the largest
relative error over all recovered parameters.

- (a) ``rebound``: rebound heights of a dropped bead -> ``e_n``;
- (b) ``runout``: position over time of a bead launched along a floor,
  sliding then rolling to rest -> ``mu_s``, ``mu_r``;
- (c) ``repose``: mean height and spread of the heaps of collapsed columns
  of tetrahedral aggregates -> ``mu_s``, fitted by ``calibrate(method=
  "pooled")``: the start evaluates ``--members`` random columns at 3 values
  of ``mu_s``, then ``--draws`` fresh sets of as many columns one value each,
  against ``--experiments`` "experiment" columns (default draws x members).
  Its precision is statistical; the case reports ``column_runs_for_goal``,
  the number of experiment plus pooled model column runs (half each) at
  which two standard deviations would fit inside the 2% goal, from the
  per-column spread ``s`` this fit measured.

    python benchmarks/calibration.py [--quick] [--cases rebound,runout,repose]
        [--members 128] [--draws 24] [--seed 0]
"""

from __future__ import annotations

import time

from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb


def main():
    parser = base_argparser("calibration", __doc__)
    parser.add_argument("--cases", default="rebound,runout,repose", help="cases to run")
    parser.add_argument(
        "--members",
        type=int,
        default=None,
        help="repose: model columns per draw (default 128; 8 quick)",
    )
    parser.add_argument(
        "--draws",
        type=int,
        default=None,
        help="repose: model draws after the start (default 24; 2 quick)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="repose: seeds of the columns (default 0)"
    )
    parser.add_argument(
        "--experiments",
        type=int,
        default=None,
        help="repose: experiment columns (default draws x members)",
    )
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    import jaxdem as jd

    members = args.members or (8 if args.quick else 128)
    draws = args.draws or (2 if args.quick else 24)
    # The pooled fit's variance s^2 (1 / E + 1 / (draws M)) for a cost of
    # E + (3 + draws) M column runs is lowest near E = draws M.
    experiments = args.experiments or draws * members
    t_start = time.perf_counter()

    def report(it, params, loss):
        print(f"  iteration {it}: {params} loss {loss:.4g} ({time.perf_counter() - t_start:.0f} s)")

    builders = {
        "rebound": lambda: jd.rebound_case(bounces=3 if args.quick else 4, dtype=dtype),
        "runout": lambda: jd.runout_case(
            duration=0.6 if args.quick else 0.8, samples=60 if args.quick else 80, dtype=dtype
        ),
        "repose": lambda: jd.repose_case(
            members=members, experiments=experiments, draws=draws, seed=args.seed, dtype=dtype
        ),
    }
    results = {}
    for name in args.cases.split(","):
        t0 = time.perf_counter()
        case = builders[name]()
        setup = time.perf_counter() - t0
        fit = case.calibrate(callback=report)
        err = fit.relative_error(case.truth)
        results[name] = {
            "truth": case.truth,
            "start": case.start,
            "fitted": fit.params,
            "std": fit.std,
            "rel_err": err,
            "iterations": fit.iterations,
            "converged": fit.converged,
            "final_loss": float(fit.loss_history[-1]),
            "setup_s": round(setup, 2),
            "wall_s": round(fit.wall_s, 2),
        }
        if name == "repose":
            rep = results[name]
            e_run = -(-experiments // members) * members  # whole batches of members
            rep.update(members=members, draws=draws, experiments=e_run, seed=args.seed)
            # The start (3 values of mu_s on draw 0), then one value per draw.
            rep["mu_s_values_run"] = 3 + fit.iterations
            rep["column_runs"] = e_run + members * (3 + fit.iterations)
            rep["total_s"] = round(setup + fit.wall_s, 2)
            rep["describe"] = case.describe
            # std^2 = s^2 (1/E + 1/(draws M)); 2 std <= 2% with E = draws M = N / 2.
            pooled = draws * members
            s = fit.std["mu_s"] / (1 / e_run + 1 / pooled) ** 0.5
            rep["per_column_s"] = round(s, 4)
            rep["column_runs_for_goal"] = int((2 * 2 * s / (0.02 * case.truth["mu_s"])) ** 2)
        print(name, fit, flush=True)
    emit({
        "bench": "calibration",
        "device": device_kind(),
        "dtype": str(dtype),
        "cases": results,
        "max_rel_err": max(max(r["rel_err"].values()) for r in results.values()),
        "goal_max_rel_err": 0.02,
        "peak_rss_mb": peak_rss_mb(),
    })  # fmt: skip


if __name__ == "__main__":
    main()
