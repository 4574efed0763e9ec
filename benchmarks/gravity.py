"""Self-gravity benchmark: time per evaluation and force error vs the exact sum.

N particles of total mass 1 (G = 1) in a uniform sphere of radius 1 (default),
a Plummer sphere (scale radius 1, truncated at 20) or two Plummer clumps (scale
0.25, centres 2 apart). ``--method direct`` times the exact blocked sum
(``jaxdem.gravity.field.gravity_accelerations``); ``--method fast`` the tree of
``jaxdem.gravity.tree`` (host plan built once, reported as ``build_s``; the
timed part is the jitted evaluation from the plan).

Errors are per-particle relative force errors ``|a - a_ref| / |a_ref|`` against
an exact float64 numpy sum: over all particles for N <= 2e4, else over a random
subset of ``--n-ref`` targets. ``--vs-peers`` times fmm3dpy (``lfmm3d``, gradient
x 4 pi) and pytreegrav (``Accel``) on the same particles in the same run,
interleaved with the jaxdem evaluation; absent peers are reported as "absent".

    python benchmarks/gravity.py --n 100000 --method fast --vs-peers
        [--dist uniform|plummer|two-clump] [--theta 0.5] [--order 3]
        [--leaf-size 32] [--source-leaf 8] [--softening 0]
        [--fmm3d-eps 1e-3] [--pytreegrav-theta 0.35]
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb

FULL_REF_MAX = 20_000


def particles(dist: str, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)

    def unit(k):
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1)[:, None]

    def plummer(k, a):
        u = rng.uniform(1e-6, 1.0, k)
        r = a / np.sqrt(u ** (-2.0 / 3.0) - 1.0)
        r = np.where(r > 20 * a, rng.uniform(0, 20 * a, k), r)  # truncate the far tail
        return unit(k) * r[:, None]

    if dist == "uniform":
        return unit(n) * rng.random(n)[:, None] ** (1.0 / 3.0)
    if dist == "plummer":
        return plummer(n, 1.0)
    if dist == "two-clump":
        h = n // 2
        return np.concatenate([plummer(h, 0.25) - [1.0, 0, 0], plummer(n - h, 0.25) + [1.0, 0, 0]])
    raise ValueError(f"unknown distribution {dist!r}")


def reference(pos: np.ndarray, m: np.ndarray, idx: np.ndarray, eps: float) -> np.ndarray:
    """Exact softened accelerations (G = 1) at targets ``idx``, float64 numpy."""
    out = []
    for chunk in np.array_split(idx, max(1, idx.size * pos.shape[0] // 4_000_000)):
        d = pos[None, :, :] - pos[chunk, None, :]
        s2 = np.einsum("ijk,ijk->ij", d, d) + eps * eps
        s2[s2 == 0] = np.inf
        out.append(np.einsum("ij,ijk->ik", m[None, :] / s2**1.5, d))
    return np.concatenate(out)


def errors(a: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    rel = np.linalg.norm(np.asarray(a, np.float64) - ref, axis=1) / np.linalg.norm(ref, axis=1)
    return float(np.sqrt(np.mean(rel**2))), float(np.percentile(rel, 99))


def peers():
    try:
        import fmm3dpy
    except ImportError:
        fmm3dpy = None
    try:
        import pytreegrav
    except ImportError:
        pytreegrav = None
    return fmm3dpy, pytreegrav


def main():
    parser = base_argparser("gravity", __doc__)
    parser.add_argument("--n", type=int, default=None, help="particles (default 1e5; quick 1e4)")
    parser.add_argument("--method", choices=("direct", "fast"), default="fast")
    parser.add_argument("--dist", choices=("uniform", "plummer", "two-clump"), default="uniform")
    parser.add_argument("--theta", type=float, default=None, help="fast: opening angle")
    parser.add_argument("--order", type=int, default=None, help="fast: multipole order 2-4")
    parser.add_argument("--leaf-size", type=int, default=None, help="fast: particles per group")
    parser.add_argument("--source-leaf", type=int, default=None, help="fast: particles per leaf")
    parser.add_argument("--softening", type=float, default=0.0, help="Plummer softening eps")
    parser.add_argument("--n-ref", type=int, default=1000, help="error targets when N > 2e4")
    parser.add_argument("--vs-peers", action="store_true", help="time fmm3dpy and pytreegrav")
    parser.add_argument("--fmm3d-eps", type=float, default=1e-3, help="fmm3dpy precision")
    parser.add_argument("--pytreegrav-theta", type=float, default=0.35)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)

    import jax
    import jax.numpy as jnp

    from jaxdem.internal import gravity_accelerations
    from jaxdem.internal import gravity_tree as gf

    n = args.n or (10_000 if args.quick else 100_000)
    repeats = args.repeats
    if args.method == "direct" and n > 30_000:
        repeats = 1  # one exact evaluation at 1e5 already takes a minute or more here
    pos = particles(args.dist, n, args.seed)
    m = np.full(n, 1.0 / n)
    eps = float(args.softening)
    rng = np.random.default_rng(args.seed + 1)
    idx = np.arange(n) if n <= FULL_REF_MAX else np.sort(rng.choice(n, args.n_ref, replace=False))
    t0 = time.perf_counter()
    ref = reference(pos, m, idx, eps)
    ref_s = time.perf_counter() - t0

    xj, mj = jnp.asarray(pos, dtype), jnp.asarray(m, dtype)
    record = {
        "bench": "gravity",
        "method": args.method,
        "dist": args.dist,
        "n": n,
        "dtype": args.dtype,
        "softening": eps,
        "device": device_kind(),
        "n_ref_targets": int(idx.size),
    }
    if args.method == "fast":
        knobs = {
            "theta": gf.DEFAULT_THETA if args.theta is None else args.theta,
            "order": gf.DEFAULT_ORDER if args.order is None else args.order,
            "leaf_size": gf.DEFAULT_LEAF_SIZE if args.leaf_size is None else args.leaf_size,
            "source_leaf": args.source_leaf or args.leaf_size or gf.DEFAULT_LEAF_SIZE,
        }
        # near jobs of about 256 source particles
        knobs["near_chunk"] = max(1, 256 // knobs["source_leaf"])
        t0 = time.perf_counter()
        plan = gf.build_plan(pos, m, **knobs)
        record.update(knobs)
        record["build_s"] = round(time.perf_counter() - t0, 3)
        record["interactions_per_particle"] = round(plan.interactions_per_particle, 1)
        fn = jax.jit(gf.evaluate, static_argnames=())
        ours = lambda: fn(plan, xj, mj, eps, G=1.0)  # noqa: E731
    else:
        fn = jax.jit(lambda p, q, e: gravity_accelerations(p, q, e, G=1.0, method="direct"))
        ours = lambda: fn(xj, mj, eps)  # noqa: E731

    t0 = time.perf_counter()
    acc = np.asarray(jax.block_until_ready(ours()))
    record["compile_s"] = round(time.perf_counter() - t0, 3)
    rms, p99 = errors(acc[idx], ref)

    fmm3dpy, pytreegrav = peers() if args.vs_peers else (None, None)
    runs = {"ours": ours}
    if fmm3dpy is not None:
        src = np.ascontiguousarray(pos.T)

        def fmm3d():
            out = fmm3dpy.lfmm3d(eps=args.fmm3d_eps, sources=src, charges=m, pg=2)
            return 4.0 * np.pi * out.grad.T  # lfmm3d carries 1/(4 pi); a = +G grad(sum m/r)

        runs["fmm3d"] = fmm3d
    if pytreegrav is not None:
        hs = np.full(n, eps) if eps > 0 else None

        def ptg():
            return pytreegrav.Accel(pos, m, hs, theta=args.pytreegrav_theta, G=1.0, parallel=True)

        runs["pytreegrav"] = ptg
    results = {}
    for name, f in runs.items():
        if name != "ours":
            results[name] = np.asarray(f())  # warm-up (numba compile), result for the error
    times = {k: [] for k in runs}
    for _ in range(repeats):  # interleaved: every code sees the same machine load
        for name, f in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}

    ms = 1e3 * med["ours"]
    record.update(
        {
            "repeats": repeats,
            "ms_per_eval": round(ms, 3),
            "rms_rel_err": rms,
            "p99_rel_err": p99,
            "ref_s": round(ref_s, 2),
        }
    )
    if args.method == "direct":
        record["pairs_per_s"] = round(n * (n - 1) / med["ours"], 1)
    record["particles_per_s"] = round(n / med["ours"], 1)
    if args.vs_peers:
        knobs = (("fmm3d", "eps", args.fmm3d_eps), ("pytreegrav", "theta", args.pytreegrav_theta))
        for peer, knob, value in knobs:
            if peer not in runs:
                record[peer] = "absent"
                continue
            rms_p, p99_p = errors(results[peer][idx], ref)
            record.update({
                f"{peer}_{knob}": value,
                f"{peer}_ms_per_eval": round(1e3 * med[peer], 3),
                f"{peer}_rms_rel_err": rms_p,
                f"{peer}_p99_rel_err": p99_p,
                f"ratio_to_{peer}": round(med["ours"] / med[peer], 3),
            })  # fmt: skip
    record["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(
        f"{args.method} N={n} {args.dist}: {ms:.1f} ms/eval, rms {rms:.2e}, p99 {p99:.2e}"
        + (f"; fmm3d {record.get('fmm3d_ms_per_eval')} ms" if args.vs_peers else "")
    )
    emit(record)


if __name__ == "__main__":
    main()
