"""Rotation solvers of aggregates, compared in one process (issue: trustworthy runs).

For the peers' settled aggregate states (dumbbells, tetrahedra, cubes; 6400
member spheres, ``box_fill.py``'s set-up) it times the whole step of
``Simulation.run`` (parameters folded in, chunks of ``--steps``) for each
rotation solver, interleaving the solvers repeat by repeat so that a change
of the machine's load hits all of them alike, and reports the median per
solver and its ratio to the default (``splitting``). It also reports each
solver's accuracy on a torque-free tumbling body at the step the box uses
(relative energy and angular-momentum error after 10^4 steps, float64).

    python benchmarks/rotation.py [--quick] [--shapes dumbbells,tetrahedra,cubes]
        [--solvers splitting,rk4,tsit5] [--steps 500] [--repeats 5]
"""

from __future__ import annotations

import statistics
import time

from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb
from box_fill import DT, SHAPES, build_sim


def _chunk(sim, steps):
    import dataclasses

    from jaxdem.internal import compiled_chunk

    fn = compiled_chunk(sim, steps)
    return lambda s: dataclasses.replace(s, state=fn(s.state))


def tumbling_errors(method: str, steps: int = 10_000) -> dict:
    """Energy and angular-momentum error of a free asymmetric body (float64, x64 on)."""
    import jax
    import jax.numpy as jnp

    import jaxdem as jd
    from jaxdem.internal import RotationSolver, quat_rotate, rotate_bodies

    inertia = jnp.asarray([[1.0, 2.0, 3.0]]) * 1e-9  # kg m^2, grain-sized
    w0 = jnp.asarray([[30.0, 100.0, 20.0]])  # rad/s: h w = 2.5e-4 at the box's dt
    q0 = jnp.asarray([[1.0, 0.0, 0.0, 0.0]])
    solver = RotationSolver(method=method)
    torque = None if method == "splitting" else jnp.zeros_like(w0)

    @jd.jit
    def run(q, w):
        def body(c, _):
            return rotate_bodies(*c, torque, inertia, DT, solver), None

        return jax.lax.scan(body, (q, w), None, length=steps)[0]

    q, w = run(q0, w0)
    L0, L = (quat_rotate(a, inertia * b) for a, b in ((q0, w0), (q, w)))
    ke0, ke = (0.5 * jnp.sum(inertia * b**2) for b in (w0, w))
    return {
        "energy_rel_err": float(abs(ke - ke0) / ke0),
        "L_rel_err": float(jnp.linalg.norm(L - L0) / jnp.linalg.norm(L0)),
    }


def main():
    parser = base_argparser("rotation", __doc__)
    parser.add_argument("--shapes", default="dumbbells,tetrahedra,cubes")
    parser.add_argument("--solvers", default="splitting,rk4,tsit5")
    parser.add_argument("--steps", type=int, default=None, help="steps per timed chunk (500)")
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    steps = args.steps or (100 if args.quick else 500)
    repeats = 3 if args.quick else args.repeats
    shapes = args.shapes.split(",")
    solvers = args.solvers.split(",")

    import jax

    rows = {}
    for shape in shapes:
        case, per_body = SHAPES[shape]
        sims, chunks = {}, {}
        for solver in solvers:
            sims[solver] = build_sim(case, dtype, per_body, rotation=solver)
            chunks[solver] = _chunk(sims[solver], steps)
            t0 = time.perf_counter()
            jax.block_until_ready(chunks[solver](sims[solver]).state.pos)
            rows.setdefault(shape, {})[solver] = {"compile_s": round(time.perf_counter() - t0, 2)}
        times = {s: [] for s in solvers}
        for _ in range(repeats):  # interleaved
            for solver in solvers:
                t0 = time.perf_counter()
                jax.block_until_ready(chunks[solver](sims[solver]).state.pos)
                times[solver].append(time.perf_counter() - t0)
        n = sims[solvers[0]].state.n
        ref = statistics.median(times[solvers[0]])
        for solver in solvers:
            med = statistics.median(times[solver])
            rows[shape][solver].update(
                ms_per_step=round(1e3 * med / steps, 4),
                us_per_particle_step=round(1e6 * med / steps / n, 4),
                ratio_to_first=round(med / ref, 3),
            )
    apply_dtype("float64")
    accuracy = {solver: tumbling_errors(solver) for solver in solvers}
    print(f"{'shape':<11} " + " ".join(f"{s:>24}" for s in solvers))
    for shape, row in rows.items():
        cells = [f"{row[s]['us_per_particle_step']:.4f} us ({row[s]['ratio_to_first']:.2f}x)"
                 for s in solvers]  # fmt: skip
        print(f"{shape:<11} " + " ".join(f"{c:>24}" for c in cells))
    for solver, acc in accuracy.items():
        print(f"{solver}: tumbling body, 1e4 steps: energy {acc['energy_rel_err']:.2e}, "
              f"L {acc['L_rel_err']:.2e}")  # fmt: skip
    emit(
        {
            "bench": "rotation", "device": device_kind(), "dtype": args.dtype,
            "steps_per_chunk": steps, "repeats": repeats, "solvers": solvers, "shapes": rows,
            "tumbling_accuracy_float64": accuracy, "peak_rss_mb": round(peak_rss_mb(), 1),
        }
    )  # fmt: skip


if __name__ == "__main__":
    main()
