"""Force assembly: contact, wall, gravity and external forces on every particle.

``contact_forces`` evaluates the pair and wall laws over the neighbour lists;
``accelerations`` adds uniform gravity, the tidal field of a flyby and the
self-gravity field; ``body_forces`` sums them per aggregate about its centre
of mass (``segment_sum`` over body ids). The step (``engine/integrate.py``)
calls these and nothing below them.

Each near pair is evaluated once, oriented from its lower index ``lo`` to its
higher index ``hi``; the force on ``hi`` is exactly minus the force on
``lo`` and the moments are equal and opposite, so linear and angular momentum
are conserved to round-off. Per-particle sums are ``segment_sum`` over the
pair ends (out-of-range sentinel entries are dropped).

Both laws take the particles as one :class:`Particles` value and the
neighbour lists. Pair displacements are formed from the float-pair
positions and radii (``physics/floatpair.py``) and overlaps as its ``gap``, so
an overlap is rounded at its own scale, not at the scale of the coordinates
or of the centre distance: float32 resolves overlaps of 1e-10 m between
5 mm spheres as float64 does.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax
from jax.custom_derivatives import SymbolicZero

from .._errors import InputError
from ..gravity.field import gravity_accelerations, point_mass_field
from ..gravity.tidal import hyperbolic_orbit, tidal_acceleration
from ..gravity.tree import fast_accelerations
from ..neighbors.lists import NeighborConfig, NeighborList, group_of, minimum_image
from ..physics import floatpair as fp
from ..physics import fusion as _fusion
from ..physics import vec as V
from ..physics.contact import ContactGeometry, ContactHistory, ContactModel, contact_law
from ..physics.material import Material
from ..physics.vec import V3
from ..physics.walls import Walls
from . import pair_kernel as _kernel
from .body_kernel import body_sums
from .state import Contacts, Diagnostics, State
from .system import Params, System

__all__ = [
    "Particles", "pair_forces", "pair_forces_law", "wall_forces", "contact_forces", "accelerations",
    "body_forces", "gravity_field", "external_acceleration", "inline_field",
]  # fmt: skip


class Particles(NamedTuple):
    """What the contact laws read of every particle (components as :class:`V3`, ``(N,)``).

    pos, pos_lo: centre as a float pair ``pos + pos_lo`` [m] (``physics/floatpair.py``).
    vel: velocity [m/s] (the predicted one, in the step).
    spin: angular velocity [rad/s].
    radius, radius_lo: ``(N,)`` sphere radius as a float pair [m] (the low part
        keeps what the dtype rounds off a given radius: 5.6e-11 m of 2.5 mm in
        float32, a tenth of a light contact's overlap).
    mass: ``(N,)`` mass of the dashpots' reduced mass [kg] (the body's for
        aggregate members).
    rows: ``pos``, ``pos_lo``, ``vel`` and ``spin`` as the ``(N, 3)`` arrays
        they were split from (:meth:`of`), or ``None``. The compiled kernel
        (``engine/pair_kernel.py``) reads these: stacking the components back
        into rows was a copy of each array per step, 30% of the step at 10^6
        spheres (benchmarks/README.md, "Scale"). The laws read the components.
    """

    pos: V3
    pos_lo: V3
    vel: V3
    spin: V3
    radius: Array
    mass: Array
    radius_lo: Array
    rows: tuple[Array, Array, Array, Array] | None = None

    @classmethod
    def of(cls, state, vel, spin) -> Particles:
        """The particles of ``state`` moving with ``vel`` and ``spin`` ``(N, 3)``."""
        rows = (state.pos, state.pos_lo, vel, spin)
        pos, lo, v, w = (V3.from_array(a, axis=1) for a in rows)
        r_lo = state.radius_lo if state.radius_lo is not None else jnp.zeros_like(state.radius)
        return cls(pos, lo, v, w, state.radius, state.contact_mass, r_lo, rows)

    def take(self, k) -> Particles:
        """The particles at indices ``k`` (any shape; without ``rows``); see
        :func:`_gather_columns`."""
        leaves, treedef = jax.tree.flatten(self._replace(rows=None))
        return jax.tree.unflatten(treedef, list(_gather_columns(tuple(leaves), k)))


@jax.custom_jvp
def _gather_columns(columns, k):
    """``c[k]`` for every column ``c``: one gather each, which XLA fuses into its consumers.

    The derivative gathers the tangents of the columns that move (position,
    velocity, spin; not radius or mass) as rows of one table, so that reverse
    mode transposes it into one scatter-add of rows per gather instead of one
    per column (12 for a pair end). Measured on the 64-sphere gradient of
    ``benchmarks/gradient.py`` (2000 steps, checkpointed, alternating
    processes): 0.49-0.58 s against 0.54-0.70 s; the forward pass is unchanged
    (benchmarks/README.md, "One scatter of rows in the gradient").
    """
    return tuple(c[k] for c in columns)


def _gather_columns_jvp(primals, tangents):
    columns, k = primals
    dcols, _ = tangents
    out = _gather_columns(columns, k)
    moving = [i for i, t in enumerate(dcols) if not isinstance(t, SymbolicZero)]
    dout = [jnp.zeros_like(o) for o in out]
    if moving:
        rows = jnp.stack([dcols[i] for i in moving], axis=-1)[k]
        for j, i in enumerate(moving):
            dout[i] = rows[..., j]
    return out, tuple(dout)


_gather_columns.defjvp(_gather_columns_jvp, symbolic_zeros=True)


def _segment(values: V3, ids, n) -> V3:
    return values.map(lambda c: jax.ops.segment_sum(c, ids, num_segments=n))


def _tally(touching, ratio, owner, n: int, groups: int):
    """Touching count and largest overlap ratio; per block of ``groups`` if packed.

    ``owner`` ``(P,)`` is the particle of each entry (``n`` when empty). With
    ``groups > 1`` (an ensemble packed into one particle axis) both are
    ``(groups,)``, one per member, so each member reports its own contacts.
    """
    ratio = jnp.where(touching, ratio, 0.0)
    if groups == 1:
        return jnp.sum(touching, dtype=jnp.int32), jnp.max(ratio, initial=0.0)
    block = group_of(jnp.minimum(owner, n - 1), n, groups)
    count = jax.ops.segment_sum(touching.astype(jnp.int32), block, num_segments=groups)
    # The largest ratio as the largest bit pattern: non-negative floats order
    # like their integer bits, and XLA:CPU's integer scatter-max is ~4x faster
    # than its float one (0.069 against 0.28 ms for 60000 entries into 16; it
    # was 8% of the packed 16-member step). A NaN becomes the positive one, the
    # largest pattern, so it still propagates; an empty block gives 0.
    ratio = jnp.where(ratio == ratio, ratio, jnp.nan)
    bits = jnp.dtype(f"int{8 * ratio.dtype.itemsize}")
    worst = jax.ops.segment_max(lax.bitcast_convert_type(ratio, bits), block, num_segments=groups)
    return count, lax.bitcast_convert_type(jnp.maximum(worst, 0), ratio.dtype)


def pair_forces(
    model: ContactModel,
    cfg: NeighborConfig,
    mat: Material,
    dt,
    particles: Particles,
    nbrs: NeighborList,
    hist: ContactHistory,
):
    """Per-particle contact force and torque from the pair list ``nbrs.lo``, ``nbrs.hi``.

    :func:`pair_forces_law`, evaluated by the compiled CPU kernel of
    ``engine/pair_kernel.py`` where that applies (built, on the CPU, scalar
    parameters) and by the JAX law itself elsewhere; derivatives are always the
    JAX law's.
    """
    if _kernel.usable(mat, particles):
        law = functools.partial(pair_forces_law, model, cfg)
        return _kernel.pair_forces(law, model, cfg, mat, dt, particles, nbrs, hist)
    return pair_forces_law(model, cfg, mat, dt, particles, nbrs, hist)


def pair_forces_law(
    model: ContactModel,
    cfg: NeighborConfig,
    mat: Material,
    dt,
    particles: Particles,
    nbrs: NeighborList,
    hist: ContactHistory,
):
    """The pair forces of :func:`pair_forces` as JAX arrays: the reference law.

    The displacement of a pair is the float pair ``two_sum(pos_hi, -pos_lo)``
    plus the low parts (minimum image when periodic), and the overlap is
    the float-pair ``gap`` of it and of the radius sum: rounded at the scale of
    the overlap.
    Returns ``force`` and ``torque`` ``(N, 3)``, the new pair history
    (``(P,)``), the number of touching pairs and the largest overlap / smaller
    radius.
    """
    lo, hi = nbrs.lo, nbrs.hi
    n = particles.radius.shape[0]
    valid = hi < n
    a = particles.take(jnp.minimum(lo, n - 1))
    b = particles.take(jnp.minimum(hi, n - 1))
    # XLA's CPU backend duplicates a shared producer into every consumer's loop:
    # without boundaries every output would recompute the whole law. Stages
    # (``_fusion.stage``) keep each recomputed graph small.
    rho_hi, rho_err = fp.two_sum(b.pos, -a.pos)
    rho_hi = minimum_image(rho_hi, cfg)
    rho_lo = rho_err + (b.pos_lo - a.pos_lo)
    s_sum, s_err = fp.two_sum(a.radius, b.radius)
    gathered = (
        a.radius, b.radius, a.mass, b.mass, a.spin, b.spin, b.vel - a.vel,
        rho_hi, rho_lo, s_sum, s_err + (a.radius_lo + b.radius_lo),
    )  # fmt: skip
    gathered = _fusion.stage(gathered)
    s_lo, s_hi, m_lo, m_hi, w_lo, w_hi, dv, rho_hi, rho_lo, s_sum, s_sum_lo = gathered
    # the overlap rounded at its own scale, not the distance's (``floatpair.gap``)
    gap, d = fp.gap(rho_hi, rho_lo, s_sum, s_sum_lo)
    n_hat = (rho_hi + rho_lo) * V.safe_div(1.0, d)
    n_hat, d, gap = _fusion.stage((n_hat, d, gap))
    overlap = jnp.where(valid, gap, 0.0)
    l_lo = V.safe_div(s_lo**2 - s_hi**2 + d**2, 2.0 * d)
    l_hi = d - l_lo
    u = dv + V.cross(n_hat, w_hi) * l_hi + V.cross(n_hat, w_lo) * l_lo
    geom = ContactGeometry(
        n_hat=n_hat,
        overlap=overlap,
        u=u,
        w_rel=w_hi - w_lo,
        w_mean=(w_lo + w_hi) * 0.5,
        arm_coef=V.safe_div(l_lo - l_hi, 2.0 * l_lo * l_hi),
        r_eff=s_lo * s_hi / (s_lo + s_hi),
        mass=m_lo * m_hi / (m_lo + m_hi),
    )
    geom, l_lo, l_hi = _fusion.stage((geom, l_lo, l_hi))
    force, f_t, moment, hist = contact_law(model, mat, dt, geom, hist)
    # Materialise the law's results once; without the stage XLA fuses the
    # whole law into every consumer below and evaluates it many times over.
    force, f_t, moment, n_hat, l_lo, l_hi = _fusion.stage((force, f_t, moment, n_hat, l_lo, l_hi))
    lever = V.cross(n_hat, f_t)
    total_force = _segment(force, lo, n) - _segment(force, hi, n)
    total_torque = _segment(lever * l_lo + moment, lo, n) + _segment(lever * l_hi - moment, hi, n)
    count, ratio = _tally(overlap > 0, overlap / jnp.minimum(s_lo, s_hi), lo, n, cfg.groups)
    return total_force.stack(axis=1), total_torque.stack(axis=1), hist, count, ratio


def wall_forces(
    model: ContactModel,
    walls: Walls,
    time,
    dt,
    particles: Particles,
    nbrs: NeighborList,
    hist: ContactHistory,
    groups: int = 1,
):
    """Force and torque ``(N, 3)`` from the particle-wall list ``(Q,)``.

    The wall is a neighbour of infinite mass and radius; the contact point is
    on the wall surface, so the lever arm is the centre's distance to it.
    ``groups`` as in :attr:`NeighborConfig.groups` (per-member tallies).
    Evaluated by the compiled CPU kernel where it applies (as
    :func:`pair_forces`), by the JAX law (:func:`_wall_forces_law`) elsewhere.
    """
    if walls.count == 0:
        zero = jnp.zeros((particles.radius.shape[0], 3), particles.radius.dtype)
        none = jnp.zeros((groups,) if groups > 1 else (), jnp.int32)
        return zero, zero, hist, none, none.astype(particles.radius.dtype)
    if _kernel.walls_usable(walls, particles):
        law = functools.partial(_wall_forces_law, model, groups=groups)
        return _kernel.wall_forces(law, model, walls, time, dt, particles, nbrs, hist, groups)
    return _wall_forces_law(model, walls, time, dt, particles, nbrs, hist, groups)


def _wall_forces_law(model, walls, time, dt, particles, nbrs, hist, groups=1):
    """The wall forces of :func:`wall_forces` as JAX arrays: the reference law."""
    wall_p, wall_w = nbrs.wall_p, nbrs.wall_w
    n = particles.radius.shape[0]
    valid = wall_p < n
    p = particles.take(jnp.minimum(wall_p, n - 1))
    rows = lambda a: V3.from_array(a[wall_w], axis=1)  # noqa: E731
    wall_pos, wall_vel, normal = (
        rows(walls.position(time)),
        rows(walls.velocity(time)),
        rows(walls.normal),
    )
    s, w_p = p.radius, p.spin
    # centre to plane as a pair; s - dist_hi is exact near contact (Sterbenz)
    dist_hi = V.dot(p.pos - wall_pos, normal)
    dist_lo = V.dot(p.pos_lo, normal)
    dist = dist_hi + dist_lo
    # An empty entry, or a sphere wholly behind the wall, is out of reach (x = -s):
    # at x = 0 the resolved onset's dashpot would act on it.
    overlap = jnp.where(valid & (dist > -s), (s - dist_hi) + (p.radius_lo - dist_lo), -s)
    n_hat = -normal  # from particle to wall
    u = wall_vel - p.vel + V.cross(n_hat, w_p) * dist
    geom = ContactGeometry(
        n_hat=n_hat,
        overlap=overlap,
        u=u,
        w_rel=-w_p,
        w_mean=w_p * 0.5,
        arm_coef=V.safe_div(-1.0, 2.0 * dist),
        r_eff=s,
        mass=p.mass,
    )
    mat = jax.tree.map(lambda x: x[wall_w], walls.material)
    force, f_t, moment, hist = contact_law(model, mat, dt, geom, hist)
    force, f_t, moment, dist = _fusion.stage((force, f_t, moment, dist))
    torque = V.cross(n_hat, f_t) * dist + moment
    count, ratio = _tally(overlap > 0, overlap / s, wall_p, n, groups)
    sums = (_segment(v, wall_p, n).stack(axis=1) for v in (force, torque))
    return *sums, hist, count, ratio


def inline_field(system: System) -> bool:
    """Whether the gravitational field is part of every step's force (``every == 1``)."""
    return system.gravity is not None and system.gravity.every == 1


def gravity_field(state: State, params: Params, system: System) -> Array:
    """Acceleration ``(N, 3)`` from self-gravity and point masses at ``state.pos``."""
    acc = jnp.zeros_like(state.pos)
    g = system.gravity
    if g is None:
        return acc
    with jax.named_scope("gravity"):
        if g.self_gravity and g.method == "fast":
            if state.gravity_plan is None:
                raise InputError(
                    "Gravity(method='fast') needs state.gravity_plan: use Simulation.run or "
                    "Simulation.initialized(), which build it."
                )
            acc = acc + fast_accelerations(
                state.pos, state.mass, params.softening, G=params.G, plan=state.gravity_plan
            )
        elif g.self_gravity:
            acc = acc + gravity_accelerations(
                state.pos, state.mass, params.softening, G=params.G, method=g.method,
                block=g.block,
            )  # fmt: skip
        if state.points is not None:
            acc = acc + point_mass_field(state.pos, state.points, params.G, params.softening)
    return acc


def external_acceleration(state: State, params: Params, system: System):
    """Uniform gravity ``(3,)``, or ``(N, 3)`` with the tidal field of a flyby.

    With ``system.tidal`` the particles are in the free-falling frame of the
    encounter (:mod:`jaxdem.gravity.tidal`); its clock is ``step_count * dt`` (exact
    over any number of steps, unlike an accumulated time), measured from the
    pericentre passage at ``encounter.t_peri``.
    """
    if not system.tidal:
        return params.gravity
    enc = params.encounter
    clock = state.step_count.astype(state.pos.dtype) * params.dt - enc.t_peri
    centre = hyperbolic_orbit(enc.GM, enc.q, enc.v_inf, clock)[0]
    return params.gravity + tidal_acceleration(state.pos + state.pos_lo, centre, enc.GM)


def accelerations(state: State, params: Params, system: System, vel, spin, time, field=None):
    """Contact + wall + uniform gravity (+ ``field``) accelerations at ``state.pos``.

    ``field`` ``(N, 3)`` is the self-gravity and point-mass acceleration when
    it is part of the step (:func:`gravity_field`). Returns ``(acc (N, 3),
    ang_acc (N, 3), contacts, diagnostics)``; the new contact history is the
    one carried over one step of ``params.dt``.
    """
    force, torque, contacts, diag = contact_forces(state, params, system, vel, spin, time)
    acc = force / state.mass[:, None] + external_acceleration(state, params, system)
    if field is not None:
        acc = acc + field
    return acc, torque / state.inertia[:, None], contacts, diag


def _sum_rows(terms):
    """The sum of ``(N, 3)`` arrays, added as columns and stacked back.

    XLA:CPU (jaxlib 0.10) runs a fusion that only adds ``(N, 3)`` operands as
    a scalar loop, 1.2 ns an element: 70 us for each of the force and torque
    sums of the 6400-sphere box of cubes, against 10 us for both as columns
    (benchmarks/README.md, "Forces as rows"). A sum fused into a consumer
    that divides or multiplies (the spheres' ``force / mass``) is not such a
    fusion and is better left to XLA (:func:`contact_forces`)."""
    if len(terms) == 1:
        return terms[0]
    columns = [V3.from_array(a, axis=1) for a in terms]
    return sum(columns[1:], columns[0]).stack(axis=1)


def _contact_terms(state: State, params: Params, system: System, vel, spin, time):
    """The pair kernel's force and torque rows ``(N, 3)``, and the wall kernel's
    where there are walls, as two lists; the new contact history; the diagnostics."""
    particles = Particles.of(state, vel, spin)
    dt, model = params.dt, system.model
    with jax.named_scope("contacts"):
        f_p, t_p, h_p, n_p, ov_p = pair_forces(
            model, system.neighbors, params.material, dt, particles, state.nbrs,
            state.contacts.pairs,
        )  # fmt: skip
    with jax.named_scope("walls"):
        f_w, t_w, h_w, n_w, ov_w = wall_forces(
            model,
            params.walls,
            time,
            dt,
            particles,
            state.nbrs,
            state.contacts.walls,
            system.neighbors.groups,
        )
    walls = params.walls.count > 0
    diag = Diagnostics(
        n_pair_contacts=n_p.astype(jnp.int32),
        n_wall_contacts=n_w.astype(jnp.int32),
        max_overlap=jnp.maximum(state.diagnostics.max_overlap, jnp.maximum(ov_p, ov_w)),
    )
    terms = ([f_p, f_w], [t_p, t_w]) if walls else ([f_p], [t_p])
    return *terms, Contacts(pairs=h_p, walls=h_w), diag


def contact_forces(state: State, params: Params, system: System, vel, spin, time):
    """Contact + wall force and torque ``(N, 3)`` on every particle (torque about its centre)."""
    forces, torques, contacts, diag = _contact_terms(state, params, system, vel, spin, time)
    return sum(forces[1:], forces[0]), sum(torques[1:], torques[0]), contacts, diag


def body_forces(state: State, params: Params, system: System, vel, spin, time, arm, field=None):
    """Net force (gravity, and ``field`` if given, included) and torque about every COM."""
    forces, torques, contacts, diag = _contact_terms(state, params, system, vel, spin, time)
    external = external_acceleration(state, params, system)
    forces.append(state.mass[:, None] * (external if field is None else external + field))
    force, torque = _sum_rows(forces), _sum_rows(torques)
    with jax.named_scope("body_sums"):
        f, t = body_sums(force, torque, arm, state.body, state.bodies.count)
    return f, t, contacts, diag
