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
  of tetrahedral aggregates, averaged over ``--members`` random columns (and
  ``--experiments`` independent "experiment" columns, default 2.5 times as
  many) -> ``mu_s``, fitted by Gauss-Newton with the start's Jacobian (the
  start evaluates 3 values of ``mu_s``, every later iteration one). Its precision is statistical;
  the case reports ``members_for_goal``, the model's ensemble size at which
  two standard deviations would fit inside the 2% goal with the same ratio
  of experiment to model columns (``members * (2 std / (0.02 mu_s))^2``).

    python benchmarks/calibration.py [--quick] [--cases rebound,runout,repose] [--members 448]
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
        help="repose: model columns (default 448; 8 quick)",
    )
    parser.add_argument(
        "--experiments",
        type=int,
        default=None,
        help="repose: experiment columns (default 2.5 x members)",
    )
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    import jaxdem as jd

    members = args.members or (8 if args.quick else 448)
    # The experiment runs once, the model at 3 + 1-2 values of mu_s, so the variance
    # s^2 (1 / E + 1 / M) per unit of cost is lowest near E = sqrt(5) M.
    experiments = args.experiments or int(2.5 * members)
    t_start = time.perf_counter()

    def report(it, params, loss):
        print(f"  iteration {it}: {params} loss {loss:.4g} ({time.perf_counter() - t_start:.0f} s)")

    builders = {
        "rebound": lambda: jd.rebound_case(bounces=3 if args.quick else 4, dtype=dtype),
        "runout": lambda: jd.runout_case(
            duration=0.6 if args.quick else 0.8, samples=60 if args.quick else 80, dtype=dtype
        ),
        "repose": lambda: jd.repose_case(members=members, experiments=experiments, dtype=dtype),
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
            results[name]["members"] = members
            results[name]["experiments"] = experiments
            # Gauss-Newton: the start (3 values of mu_s, a central difference) and
            # one evaluation per iteration, of 1 value with the start's Jacobian, else 3.
            per_iteration = 1 if case.options.get("jacobian") == "first" else 3
            results[name]["model_evaluations"] = fit.iterations + 1
            results[name]["mu_s_values_run"] = 3 + per_iteration * fit.iterations
            results[name]["total_s"] = round(setup + fit.wall_s, 2)
            results[name]["describe"] = case.describe
            results[name]["members_for_goal"] = int(
                members * (2 * fit.std["mu_s"] / (0.02 * case.truth["mu_s"])) ** 2
            )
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
