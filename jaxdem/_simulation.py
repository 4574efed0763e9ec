"""Building a simulation from arrays, and the :class:`Simulation` bundle.

``Simulation`` groups the three parts a step needs: the dynamic
:class:`State`, the traced :class:`Params` and the static :class:`System`.
It is itself an immutable pytree; :meth:`Simulation.run` returns a new one.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _neighbors as nb
from ._bodies import bodies_from_members, member_motion
from ._contact import ContactModel
from ._errors import JaxdemWarning
from ._gravity import G_SI, Gravity, PointMasses, build_gravity_plan, point_mass_accelerations
from ._gravity_fast import needs_rebuild
from ._integrate import (
    accelerations,
    body_forces,
    gravity_field,
    impulse_step,
    initial_history,
    inline_field,
)
from ._material import Material
from ._neighbors import NeighborConfig
from ._rigid import RotationSolver, quat_rotate
from ._state import Diagnostics, State
from ._system import Params, System
from ._walls import Walls, no_walls

__all__ = ["Simulation", "make_state"]

# Neighbour capacities are sized to the counts found times this factor. The
# pair list gets less: every entry is evaluated each step, so its padding
# costs time (measured: 1.3x padding made the settled 6400-sphere step 28%
# slower than none), while an overflow only costs one reallocation.
HEADROOM = 1.3
PAIR_HEADROOM = 1.1


def _vec3(name, value, n, dtype):
    if value is None:
        return np.zeros((n, 3), dtype)
    arr = np.asarray(value, dtype)
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3) like positions, got {arr.shape}.")
    return arr


def make_state(
    positions,
    radii,
    *,
    masses=None,
    density=None,
    velocities=None,
    spins=None,
    body_ids=None,
    dtype=None,
) -> State:
    """A :class:`State` of free spheres, before any neighbour list is built.

    Args:
        positions: ``(N, 3)`` centres [m].
        radii: ``(N,)`` or scalar radius [m].
        masses: ``(N,)`` or scalar mass [kg]; or give ``density``.
        density: material density [kg/m^3], ``m = 4/3 pi rho s^3``.
        velocities, spins: ``(N, 3)``, default zero.
        body_ids: ``(N,)`` int body ids (default: every sphere its own body).
        dtype: float dtype (default: JAX's default float, float32 unless x64).
    """
    dtype = np.dtype(dtype or jnp.result_type(float))
    pos = np.asarray(positions, dtype)
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
        raise ValueError(f"positions must have shape (N, 3) with N >= 1, got {pos.shape}.")
    n = pos.shape[0]
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions contain NaN or inf.")
    radius = np.broadcast_to(np.asarray(radii, dtype), (n,)).copy()
    if not np.all(radius > 0):
        raise ValueError("every radius must be > 0.")
    if (masses is None) == (density is None):
        raise ValueError("give exactly one of masses= or density=.")
    if masses is None:
        mass = (4.0 / 3.0) * math.pi * float(density) * radius.astype(np.float64) ** 3
    else:
        mass = np.broadcast_to(np.asarray(masses, np.float64), (n,))
    if not np.all(mass > 0):
        raise ValueError("every mass must be > 0 (check masses= or density=).")
    body = np.arange(n, dtype=np.int32) if body_ids is None else np.asarray(body_ids, np.int32)
    zero3 = np.zeros((n, 3), dtype)
    placeholder = NeighborConfig(
        capacity=1, pair_capacity=1, wall_capacity=1, skin=0.0, cell_size=1.0, backend="brute"
    )
    return State(
        pos=jnp.asarray(pos),
        vel=jnp.asarray(_vec3("velocities", velocities, n, dtype)),
        spin=jnp.asarray(_vec3("spins", spins, n, dtype)),
        acc=jnp.asarray(zero3),
        ang_acc=jnp.asarray(zero3),
        radius=jnp.asarray(radius),
        mass=jnp.asarray(mass.astype(dtype)),
        inertia=jnp.asarray((0.4 * mass * radius.astype(np.float64) ** 2).astype(dtype)),
        body=jnp.asarray(body),
        contact_mass=jnp.asarray(mass.astype(dtype)),
        field_acc=jnp.asarray(zero3),
        time=jnp.asarray(0.0, dtype),
        step_count=jnp.asarray(0, jnp.int32),
        nbrs=nb.empty(n, placeholder, 0, dtype),  # sized by Simulation.create
        contacts=initial_history(placeholder, dtype),
        diagnostics=Diagnostics(
            n_pair_contacts=jnp.asarray(0, jnp.int32),
            n_wall_contacts=jnp.asarray(0, jnp.int32),
            max_overlap=jnp.asarray(0.0, dtype),
        ),
    )


def uses_below_one(e) -> bool:
    """True when every concrete value of ``e`` is below 1 (an empty set counts as true)."""
    return bool(np.all(np.asarray(e) < 1.0))


class Simulation(eqx.Module):
    """A state, its parameters and its static structure, advanced together.

    Build one with :meth:`Simulation.create`; advance it with :meth:`run`
    (a Python driver over compiled chunks) or :meth:`step` (one pure step).
    """

    state: State
    params: Params
    system: System

    @classmethod
    def create(
        cls,
        positions,
        radii,
        *,
        material: Material,
        masses=None,
        density=None,
        velocities=None,
        spins=None,
        walls: Walls | None = None,
        gravity=(0.0, 0.0, 0.0),
        dt: float,
        skin: float | None = None,
        periodic_box=None,
        neighbor_backend: str = "cell",
        capacity: int | None = None,
        friction: str = "cundall",
        rolling: bool | None = None,
        twisting: bool | None = None,
        clip_attractive: bool = False,
        smooth_onset: bool = False,
        body_ids=None,
        rotation: str = "tsit5",
        self_gravity=None,
        G: float = G_SI,
        softening: float = 0.0,
        point_masses: PointMasses | None = None,
        dtype=None,
    ) -> Simulation:
        """Build a simulation of free spheres from arrays (SI units).

        ``skin`` defaults to 20% of the largest radius. ``rolling`` and
        ``twisting`` default to on when ``material`` (or a wall material) has a
        nonzero ``mu_r`` / ``mu_t``. ``capacity`` (neighbour slots per particle)
        is sized automatically with headroom and grows when it overflows.

        ``body_ids`` ``(N,)`` (integers ``0 .. B-1``) bonds particles into rigid
        aggregates: particles with the same id move as one body whose mass,
        centre of mass and inertia come from its members; particles of one
        body never touch each other, and the dashpots use the bodies' masses.
        ``rotation`` chooses the integrator of the bodies' rotation
        (``"tsit5"``, ``"dopri5"`` or the fixed-step ``"rk4"``).

        ``self_gravity`` turns on mutual gravity: ``True`` (direct sum every
        step), a method name, or a :class:`jaxdem.Gravity` (method, and
        ``every=k`` for multiple time stepping), with constant ``G`` (SI by
        default) and Plummer ``softening`` [m]. ``point_masses``
        (:class:`jaxdem.PointMasses`) adds external attractors.
        """
        state = make_state(
            positions,
            radii,
            masses=masses,
            density=density,
            velocities=velocities,
            spins=spins,
            body_ids=body_ids,
            dtype=dtype,
        )
        if body_ids is not None:
            if periodic_box is not None:
                raise ValueError("aggregates (body_ids) in a periodic box are not supported yet.")
            state = _with_bodies(state)
        walls = no_walls(material) if walls is None else walls
        dt = float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}.")

        def uses(name):
            vals = [np.asarray(getattr(material, name)), np.asarray(getattr(walls.material, name))]
            return bool(any(np.any(v > 0) for v in vals))

        if friction == "reset" and not (
            uses_below_one(material.e_t) and uses_below_one(walls.material.e_t)
        ):
            warnings.warn(
                "friction='reset' (pkdgrav's rule) slides with F_T = min(mu_s |F_N|, C_t |u_t|): "
                "with e_t = 1 (C_t = 0) a sliding contact feels no friction at all. Give "
                "e_t < 1, or use friction='cundall'.",
                JaxdemWarning,
                stacklevel=2,
            )
        model = ContactModel(
            friction=friction,
            rolling=uses("mu_r") if rolling is None else rolling,
            twisting=uses("mu_t") if twisting is None else twisting,
            clip_attractive=clip_attractive,
            smooth_onset=smooth_onset,
        )
        r_max = float(np.max(np.asarray(state.radius)))
        skin = 0.2 * r_max if skin is None else float(skin)
        if skin < 0:
            raise ValueError(f"skin must be >= 0, got {skin}.")
        box = None if periodic_box is None else tuple(float(b) for b in periodic_box)
        n = state.n
        cfg = NeighborConfig(
            capacity=capacity or 8,
            pair_capacity=max(4 * n, 64),
            wall_capacity=max(n, 16) if walls.count else 1,
            skin=skin,
            cell_size=2.0 * r_max + skin,
            cell_capacity=8,
            table_size=1 << max(10, int(math.ceil(math.log2(8 * n)))),  # few collisions
            periodic_box=box,
            backend=neighbor_backend,
        )
        grav = _gravity_config(self_gravity, point_masses)
        if grav is not None and not softening >= 0:
            raise ValueError(f"softening must be >= 0 [m], got {softening}.")
        if point_masses is not None:
            state = dataclasses.replace(
                state, points=jax.tree.map(lambda x: jnp.asarray(x, state.pos.dtype), point_masses)
            )
        params = Params(
            material=material, walls=walls, gravity=gravity, dt=dt, G=G, softening=softening
        )
        params = jax.tree.map(lambda x: jnp.asarray(x, state.pos.dtype), params)
        system = System(
            neighbors=cfg, model=model, rotation=RotationSolver(method=rotation), gravity=grav
        )
        sim = cls(state=state, params=params, system=system)
        return sim.rebuild_neighbors().initialized()

    # -- neighbour allocation -------------------------------------------------
    def rebuild_neighbors(self, *, headroom: float = HEADROOM) -> Simulation:
        """Build the neighbour lists now, sized to what they hold plus ``headroom``.

        Contact history is carried over (keyed by the pair).
        """
        st, walls = self.state, self.params.walls
        cfg = self.system.neighbors
        reach = 2.0 * float(np.max(np.asarray(st.radius))) + cfg.skin
        if cfg.cell_size < reach:  # radii grew, or a hand-made config: never miss a pair
            cfg = dataclasses.replace(cfg, cell_size=reach)
        wall_pos = walls.position(st.time)
        while True:
            nbrs = _build_jit(st.pos, st.radius, st.body, cfg, wall_pos, walls.normal)
            if not bool(nbrs.overflow):
                break
            cfg = grow(cfg, nbrs, headroom)
        sized = fit(cfg, nbrs, headroom)
        if sized != cfg:
            cfg = sized
            nbrs = _build_jit(st.pos, st.radius, st.body, cfg, wall_pos, walls.normal)
        return self._install(nbrs, cfg)

    def with_neighbor_config(self, cfg: NeighborConfig) -> Simulation:
        """Lists rebuilt at exactly the capacities of ``cfg`` (no headroom), history kept.

        Raises ``ValueError`` if they would overflow. Useful to give runs that
        start from different states the same shapes (one compilation).
        """
        st, walls = self.state, self.params.walls
        nbrs = _build_jit(st.pos, st.radius, st.body, cfg, walls.position(st.time), walls.normal)
        if bool(nbrs.overflow):
            raise ValueError(
                f"neighbour capacities of {cfg} are too small for the current state; "
                "use rebuild_neighbors() to size them automatically."
            )
        return self._install(nbrs, cfg)

    def _install(self, nbrs, cfg: NeighborConfig) -> Simulation:
        """Adopt freshly built lists, carrying the contact history over by pair."""
        st, walls = self.state, self.params.walls
        nbrs = eqx.tree_at(lambda s: s.n_builds, nbrs, st.nbrs.n_builds + 1)
        old_walls = st.contacts.walls
        if st.nbrs.ref_wall.shape[0] != walls.count:  # wall set changed: no wall history
            old_walls = jax.tree.map(jnp.zeros_like, old_walls)
        pairs, wall_hist = nb.remap_history(
            st.nbrs, nbrs, st.contacts.pairs, old_walls, walls.count
        )
        contacts = type(st.contacts)(pairs=pairs, walls=wall_hist)
        state = dataclasses.replace(st, nbrs=nbrs, contacts=contacts)
        system = dataclasses.replace(self.system, neighbors=cfg)
        return dataclasses.replace(self, state=state, system=system)

    def initialized(self) -> Simulation:
        """Accelerations at the current positions (the history is not advanced)."""
        sim = self.with_gravity_plan()
        state = _initialized_jit(sim.state, sim.params, sim.system)
        return dataclasses.replace(sim, state=state)

    def with_gravity_plan(self) -> Simulation:
        """Build the fast gravity tree's plan if it is missing or particles moved too far."""
        g = self.system.gravity
        if g is None or g.method != "fast" or not g.self_gravity:
            return self
        s = self.state
        plan = s.gravity_plan
        if plan is not None and plan.n == s.n and not bool(needs_rebuild(plan, s.pos)):
            return self
        plan = build_gravity_plan(s.pos, s.mass, s.radius, g)
        return dataclasses.replace(self, state=dataclasses.replace(s, gravity_plan=plan))

    def step(self) -> Simulation:
        """One pure time step (jit-compiled); ``Gravity(every=k)`` steps ``k`` at once."""
        return dataclasses.replace(self, state=_step_jit(self.state, self.params, self.system))

    def run(self, n_steps: int, **kwargs) -> Simulation:
        """Advance ``n_steps`` steps; see :func:`jaxdem.run` for the options."""
        from ._runner import run

        return run(self, n_steps, **kwargs)

    def __repr__(self) -> str:
        cfg = self.system.neighbors
        return (
            f"Simulation({self.state!r}, dt={float(self.params.dt):.3g} s, "
            f"walls={self.params.walls.count}, backend={cfg.backend!r}, "
            f"friction={self.system.model.friction!r}, rolling={self.system.model.rolling}, "
            f"twisting={self.system.model.twisting})"
        )


def _room(count, headroom, extra):
    return int(math.ceil(int(count) * headroom)) + extra


def fit(cfg: NeighborConfig, nbrs, headroom: float = HEADROOM) -> NeighborConfig:
    """Capacities for the counts of ``nbrs`` plus headroom (shrinks or grows).

    Floors sized for a dense packing (8 later neighbours and 3 pairs per
    particle, half the particles at a wall) spare a loose initial state, such
    as a lattice about to collapse into a pile, a string of reallocations:
    each one recompiles the step.
    """
    n = nbrs.idx.shape[1]
    return dataclasses.replace(
        cfg,
        capacity=max(_room(nbrs.max_count, headroom, 2), 8),
        pair_capacity=max(_room(nbrs.n_pairs, PAIR_HEADROOM * headroom / HEADROOM, 64), 3 * n),
        wall_capacity=max(_room(nbrs.n_wall_pairs, headroom, 16), n // 2 + 16),
        cell_capacity=max(_room(nbrs.max_occupancy, 1.0, 2), 6),
    )


def grow(cfg: NeighborConfig, nbrs, headroom: float = HEADROOM) -> NeighborConfig:
    """Capacities at least doubled where ``nbrs`` overflowed, and enough for its counts.

    Doubling keeps the number of reallocations (recompilations) logarithmic.
    When a cell overflowed the other counts may be low, so the per-particle
    and pair capacities are doubled too.
    """
    sized = fit(cfg, nbrs, headroom)
    cell = int(nbrs.max_occupancy) > cfg.cell_capacity
    slots = cell or int(nbrs.max_count) > cfg.capacity
    pairs = cell or int(nbrs.n_pairs) > cfg.pair_capacity
    walls = int(nbrs.n_wall_pairs) > cfg.wall_capacity
    if bool(nbrs.overflow) and not (slots or pairs or walls):
        # The overflow happened at an earlier rebuild of the chunk, whose counts are
        # gone: which list is unknown, so grow them all (else the chunk would be redone
        # with the same capacities forever).
        cell = slots = pairs = walls = True

    def new(current, needed, overflowed):
        return max(current * 2, needed) if overflowed else current

    return dataclasses.replace(
        cfg,
        capacity=new(cfg.capacity, sized.capacity, slots),
        pair_capacity=new(cfg.pair_capacity, sized.pair_capacity, pairs),
        wall_capacity=new(cfg.wall_capacity, sized.wall_capacity, walls),
        cell_capacity=new(cfg.cell_capacity, sized.cell_capacity, cell),
    )


def resize_state(state: State, cfg: NeighborConfig) -> State:
    """Grow the state's lists to the capacities of ``cfg`` (history kept)."""
    nbrs, pairs, walls = nb.resize(state.nbrs, state.contacts.pairs, state.contacts.walls, cfg)
    contacts = type(state.contacts)(pairs=pairs, walls=walls)
    return dataclasses.replace(state, nbrs=nbrs, contacts=contacts)


_build_jit = jax.jit(nb.build, static_argnums=3)
_step_jit = jax.jit(impulse_step)


@jax.jit
def _initialized_jit(s: State, params, system) -> State:
    field = gravity_field(s, params, system) if system.gravity is not None else None
    if field is not None:
        s = dataclasses.replace(s, field_acc=field)
        if s.points is not None:
            pts = s.points
            acc_p = point_mass_accelerations(pts, s.pos, s.mass, params.G, params.softening)
            s = dataclasses.replace(s, points=dataclasses.replace(pts, acc=acc_p))
    inline = field if inline_field(system) else None
    if s.bodies is not None:
        b = s.bodies
        arm = quat_rotate(b.quat[s.body], b.offsets)
        f, t, _, diag = body_forces(s, params, system, s.vel, s.spin, s.time, arm, inline)
        bodies = dataclasses.replace(b, force=f, torque=t)
        return dataclasses.replace(s, bodies=bodies, diagnostics=diag)
    acc, ang_acc, _, diag = accelerations(s, params, system, s.vel, s.spin, s.time, inline)
    return dataclasses.replace(s, acc=acc, ang_acc=ang_acc, diagnostics=diag)


def _gravity_config(self_gravity, point_masses) -> Gravity | None:
    if isinstance(self_gravity, Gravity):
        return self_gravity
    if self_gravity is True:
        return Gravity()
    if isinstance(self_gravity, str):
        return Gravity(method=self_gravity)
    if self_gravity not in (None, False):
        raise ValueError(
            f"self_gravity must be True/False, a method name or a jaxdem.Gravity, got "
            f"{self_gravity!r}."
        )
    return None if point_masses is None else Gravity(self_gravity=False)


def _with_bodies(state: State) -> State:
    """Attach rigid bodies built from the members, and move members rigidly."""
    bodies = bodies_from_members(
        state.pos, state.vel, state.spin, state.mass, state.radius, state.body, state.pos.dtype
    )
    _, vel, spin, _ = member_motion(
        bodies, state.body, bodies.com, bodies.vel, bodies.quat, bodies.spin()
    )
    return dataclasses.replace(
        state, bodies=bodies, vel=vel, spin=spin, contact_mass=bodies.mass[state.body]
    )
