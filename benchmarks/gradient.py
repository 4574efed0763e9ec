"""Cost of one reverse-mode gradient through a trajectory, against the forward run.

A loose lattice of spheres (64 by default) falls into an open box and
settles: contacts form and break, neighbour lists are rebuilt, tangential
histories are carried. The outcome is a weighted sum of the final
positions; its gradient is taken with respect to ``e_n``, ``mu_s`` and the
initial velocities. For 1e3, 1e4 and 1e5 steps the script reports

- the forward time and the time of ``jax.grad`` with ``checkpoint=True``
  (sqrt(n) segments of sqrt(n) steps, ``jax.checkpoint``): ``grad_over_forward``;
- the temporary memory XLA allocates for each program
  (``compiled.memory_analysis().temp_size_in_bytes``): forward, checkpointed
  gradient and, where it compiles in reasonable memory, the plain gradient
  that stores every step. ``memory_growth_exponent`` is the fitted slope of
  log(checkpointed memory) against log(steps) (0.5 means sqrt growth).

The settling pile is chaotic: the gradient's size grows exponentially with
the horizon (``grad_abs_max``, about 1e5 per 2000 steps here) and overflows
float32 somewhere past 6000 steps (``grad_finite``). The timing and memory
figures do not depend on that; docs/gradients.md says what it means.

    python benchmarks/gradient.py [--quick] [--steps 1000,10000,100000] [--n 64]
"""

from __future__ import annotations

import time

import numpy as np
from _common import apply_dtype, base_argparser, device_kind, emit, peak_rss_mb


def build(n: int, dtype):
    import jaxdem as jd

    mat = jd.Material(k_n=2e4, e_n=0.5, mu_s=0.4)
    side = int(np.ceil(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    rng = np.random.default_rng(0)
    pos = 0.01 + 0.0095 * g + rng.uniform(-1e-3, 1e-3, g.shape)
    walls = jd.box((0, 0, 0), (0.01 + 0.0095 * side, 0.01 + 0.0095 * side, 1.0), mat)
    sim = jd.Simulation.create(
        pos, 0.004, density=2500.0, material=mat, walls=walls, gravity=(0, 0, -9.81), dt=5e-5,
        dtype=dtype,
    )  # fmt: skip
    return sim


def main():
    parser = base_argparser("gradient", __doc__)
    parser.add_argument("--steps", default=None, help="step counts (1000,10000,100000)")
    parser.add_argument("--n", type=int, default=64, help="spheres (64)")
    args = parser.parse_args()
    dtype = apply_dtype(args.dtype)
    import jax
    import jax.numpy as jnp

    import jaxdem as jd

    counts = [int(s) for s in (args.steps or ("1000,4000" if args.quick else
                                               "1000,10000,100000")).split(",")]  # fmt: skip
    sim = build(args.n, dtype)
    # Capacities for the whole run, found by the driver (no overflow in the timed runs).
    sim = sim.with_neighbor_config(sim.run(max(counts), progress=False).system.neighbors)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(args.n, 3)), sim.state.pos.dtype)

    def outcome(x, n_steps, checkpoint):
        params = jd.set_param(jd.set_param(sim.params, "e_n", x["e_n"]), "mu_s", x["mu_s"])
        state = sim.state.__class__(**{**vars(sim.state), "vel": x["vel"]})
        out = jd.advance(jd.Simulation(state, params, sim.system), n_steps, checkpoint=checkpoint)
        return jnp.sum(w * out.state.pos)

    x0 = {"e_n": jnp.asarray(0.5, dtype), "mu_s": jnp.asarray(0.4, dtype), "vel": sim.state.vel}

    def temp_mb(fn):
        compiled = jd.jit(fn).lower(x0).compile()  # jaxdem's XLA options, as users should
        return compiled.memory_analysis().temp_size_in_bytes / 2**20, compiled

    rows = []
    for n_steps in counts:
        fwd_mb, fwd = temp_mb(lambda x, n=n_steps: outcome(x, n, False))
        ck_mb, ck = temp_mb(jax.grad(lambda x, n=n_steps: outcome(x, n, True)))
        plain_mb = None
        if n_steps <= 10_000:
            plain_mb, _ = temp_mb(jax.grad(lambda x, n=n_steps: outcome(x, n, False)))
        jax.block_until_ready(fwd(x0))
        jax.block_until_ready(ck(x0))
        t_f, t_g = [], []
        for _ in range(2 if n_steps >= 100_000 else 3):
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(x0))
            t_f.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            g = jax.block_until_ready(ck(x0))
            t_g.append(time.perf_counter() - t0)
        finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(g)))
        row = {
            "steps": n_steps,
            "forward_s": float(np.median(t_f)),
            "grad_s": float(np.median(t_g)),
            "grad_over_forward": float(np.median(t_g) / np.median(t_f)),
            "forward_temp_mb": round(fwd_mb, 2),
            "grad_checkpointed_temp_mb": round(ck_mb, 2),
            "grad_plain_temp_mb": None if plain_mb is None else round(plain_mb, 2),
            "grad_finite": finite,
            "grad_abs_max": float(
                max(np.nanmax(np.abs(np.asarray(v))) for v in jax.tree.leaves(g))
            ),
        }
        rows.append(row)
        print(row, flush=True)
    steps = np.log([r["steps"] for r in rows])
    mem = np.log([r["grad_checkpointed_temp_mb"] for r in rows])
    slope = float(np.polyfit(steps, mem, 1)[0]) if len(rows) > 1 else None
    at = next((r for r in rows if r["steps"] == 10_000), rows[-1])
    emit({
        "bench": "gradient",
        "device": device_kind(),
        "dtype": str(dtype),
        "n_spheres": args.n,
        "rows": rows,
        "grad_over_forward": at["grad_over_forward"],
        "grad_over_forward_at_steps": at["steps"],
        "memory_growth_exponent": slope,
        "goal_grad_over_forward": 4.0,
        "peak_rss_mb": peak_rss_mb(),
    })  # fmt: skip


if __name__ == "__main__":
    main()
