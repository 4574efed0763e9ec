"""Finding where a run went wrong: the first non-finite step, its particles and forces.

Called by the driver (:func:`jaxdem.run`) only after a compiled chunk ended in
a non-finite state: it replays the chunk from its start one step (one
``Gravity.every`` unit) at a time, stops at the first step whose result is
not finite, and names the quantity, the first particles affected and which
force (pairs, walls, gravity) is not finite there, with the worst contact of
the first particle.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .compiler import jit
from .forces import Particles, gravity_field, pair_forces, wall_forces
from .integrate import impulse_step
from .system import resolved

__all__ = ["first_nonfinite_step", "describe_nonfinite"]

_QUANTITIES = (("pos", "position"), ("vel", "velocity"), ("spin", "spin"),
               ("acc", "acceleration"))  # fmt: skip


def _finite(state) -> bool:
    return all(bool(np.isfinite(np.asarray(getattr(state, f))).all()) for f, _ in _QUANTITIES)


_step = jit(impulse_step)


def first_nonfinite_step(sim, max_units: int):
    """``(good, bad)``: the last finite simulation and the first non-finite one after it.

    Steps ``sim`` one unit at a time, at most ``max_units`` times; ``bad`` is
    ``None`` if every state stayed finite (the fault did not reproduce).
    """
    system = resolved(sim.system, sim.params)
    good = sim
    for _ in range(max_units):
        state = _step(good.state, good.params, system)
        bad = dataclasses.replace(good, state=state)
        if not _finite(state):
            return good, bad
        good = bad
    return good, None


@jax.jit
def _force_parts(state, params, system):
    """Pair force, wall force and field acceleration ``(N, 3)`` at ``state``."""
    vel = jnp.where(jnp.isfinite(state.vel), state.vel, 0.0)
    spin = jnp.where(jnp.isfinite(state.spin), state.spin, 0.0)
    particles = Particles.of(state, vel, spin)
    dt, model = params.dt, system.model
    f_p = pair_forces(
        model, system.neighbors, params.material, dt, particles, state.nbrs, state.contacts.pairs
    )
    f_w = wall_forces(
        model, params.walls, state.time, dt, particles, state.nbrs, state.contacts.walls
    )
    f_p, f_w = f_p[0], f_w[0]
    field = gravity_field(state, params, system) if system.gravity is not None else f_p * 0
    return f_p, f_w, field


def _rows(mask: np.ndarray, limit: int = 5) -> str:
    idx = np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))
    shown = ", ".join(map(str, idx[:limit])) + (", ..." if idx.size > limit else "")
    return f"{idx.size} particle(s) [{shown}]"


def _worst_contact(state, p: int) -> str:
    """The closest neighbour (or wall) of particle ``p`` in the lists, as text."""
    pos = np.asarray(state.pos, np.float64) + np.asarray(state.pos_lo, np.float64)
    radius = np.asarray(state.radius, np.float64)
    n = pos.shape[0]
    lo, hi = np.asarray(state.nbrs.lo), np.asarray(state.nbrs.hi)
    mine = (hi < n) & ((lo == p) | (hi == p))
    if not mine.any():
        return f"particle {p} has no neighbour in the lists"
    other = np.where(lo[mine] == p, hi[mine], lo[mine])
    dist = np.linalg.norm(pos[other] - pos[p], axis=1)
    overlap = (radius[other] + radius[p] - dist) / np.minimum(radius[other], radius[p])
    k = int(np.nanargmax(np.where(np.isfinite(overlap), overlap, np.inf)))
    return (
        f"its closest neighbour is particle {int(other[k])}: centres {dist[k]:.4g} m apart, "
        f"overlap {100 * overlap[k]:.3g}% of the smaller radius"
    )


def describe_nonfinite(good, bad) -> str:
    """What is not finite at ``bad`` (one step after the finite ``good``), as a sentence."""
    st = bad.state
    step = int(np.asarray(good.state.step_count))
    parts = []
    for field, name in _QUANTITIES:
        mask = ~np.isfinite(np.asarray(getattr(st, field)))
        if mask.any():
            parts.append(f"{name} of {_rows(mask)}")
    text = f"the state became non-finite in the step after step {step} (t = " \
           f"{float(np.asarray(good.state.time)):.6g} s): " + "; ".join(parts)  # fmt: skip
    if np.isfinite(np.asarray(st.pos)).all():
        f_p, f_w, field = (np.asarray(a) for a in _force_parts(st, bad.params, resolved(
            bad.system, bad.params)))  # fmt: skip
        sources = [
            (f_p, "the contact force from particle pairs"),
            (f_w, "the contact force from walls"),
            (field, "the gravitational field (self-gravity or point masses)"),
        ]
        for force, name in sources:
            mask = ~np.isfinite(force)
            if mask.any():
                first = int(np.flatnonzero(mask.any(axis=1))[0])
                text += f". Not finite: {name}, at {_rows(mask)}"
                if force is f_p:
                    text += f"; {_worst_contact(st, first)}"
                break
    else:
        vel = np.asarray(good.state.vel)
        text += (f". The positions overflowed from velocities up to "
                 f"{np.abs(vel).max():.3g} m/s at the last finite step")  # fmt: skip
    return text
