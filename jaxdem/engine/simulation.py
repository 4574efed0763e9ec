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

from .._errors import InputError, JaxdemWarning
from ..gravity.field import G_SI, Gravity, PointMasses, build_gravity_plan, point_mass_accelerations
from ..gravity.tree import needs_rebuild
from ..neighbors import lists as nb
from ..neighbors.lists import NeighborConfig, NeighborSearch
from ..physics.bodies import bodies_from_members, contact_inertia, member_arms, member_velocities
from ..physics.contact import ContactModel
from ..physics.material import Material
from ..physics.rigid import RotationSolver, quat_rotate
from ..physics.walls import Walls, no_walls
from . import checks
from .capacity import HEADROOM, fit, grow
from .compiler import jit
from .forces import accelerations, body_forces, gravity_field, inline_field
from .heap import expect, release_freed
from .integrate import build_neighbors, impulse_step, initial_history
from .state import Diagnostics, State
from .system import SWITCHES, Params, System, resolved, switch_value

__all__ = ["Simulation", "make_state"]


def _float_dtype(dtype) -> np.dtype:
    """The float dtype asked for, refused when JAX cannot hold it (float64 without x64)."""
    default = np.dtype(jnp.result_type(float))
    if dtype is None:
        return default
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise InputError(f"dtype={dtype!r} is not a dtype; use 'float32' or 'float64'.") from None
    if dt not in (np.float32, np.float64):
        raise InputError(f"dtype={dt} is not supported; use 'float32' or 'float64'.")
    if dt == np.float64 and default != np.float64:
        raise InputError(
            "dtype=float64 needs JAX's 64-bit mode, which is off: call "
            "jax.config.update('jax_enable_x64', True) before creating the simulation "
            "(the jaxdem command does this for --dtype float64)."
        )
    return dt


def _finite(name: str, arr: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise InputError(f"{name} contains NaN or inf (first at index {bad}); give finite values.")
    return arr


def per_particle(name: str, value, n: int, dtype, *, vector: bool = False) -> np.ndarray:
    """``value`` as an ``(N,)`` (or ``(N, 3)``) array; a scalar (or 3-vector) is broadcast.

    Raises :class:`InputError` naming ``name``, the shape given and the one expected.
    """
    try:
        arr = np.asarray(value, dtype)
    except (TypeError, ValueError):
        raise InputError(
            f"{name} must be numbers, got {type(value).__name__} {value!r:.60}."
        ) from None
    shape = (n, 3) if vector else (n,)
    allowed = [(), (3,), shape] if vector else [(), shape]
    if arr.shape not in allowed:
        what = f"({n}, 3): one 3-vector per particle" if vector else f"({n},): one per particle"
        raise InputError(
            f"{name} has shape {arr.shape}, expected {what} (or a single value for all), "
            f"like positions ({n}, 3)."
        )
    return _finite(name, np.broadcast_to(arr, shape).copy())


def _positive(name: str, arr: np.ndarray, fix: str) -> np.ndarray:
    if not np.all(arr > 0):
        i = int(np.argmax(~(arr > 0)))
        raise InputError(
            f"{name} must be > 0 everywhere, got {arr.reshape(-1)[i]!r} at index {i}; {fix}."
        )
    return arr


def _body_ids(body_ids, n: int) -> np.ndarray:
    if body_ids is None:
        return np.arange(n, dtype=np.int32)
    raw = np.asarray(body_ids)
    if raw.shape != (n,):
        raise InputError(
            f"body_ids has shape {raw.shape}, expected ({n},): one body id per particle."
        )
    if raw.dtype.kind not in "iub" and not (raw.dtype.kind == "f" and np.all(raw == np.round(raw))):
        raise InputError(f"body_ids must be integers, got dtype {raw.dtype}.")
    body = raw.astype(np.int64)
    b = int(body.max()) + 1 if n else 0
    used = np.bincount(body[body >= 0], minlength=b) if np.all(body >= 0) else None
    if used is None or np.any(used == 0):
        missing = "negative ids" if used is None else f"id {int(np.argmax(used == 0))} unused"
        raise InputError(
            f"body_ids must be the integers 0 .. B-1, each used at least once ({missing}); "
            "renumber them, e.g. with np.unique(body_ids, return_inverse=True)[1]."
        )
    return body.astype(np.int32)


def split_positions(pos64: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """``(hi, lo)`` in ``dtype`` with ``hi + lo`` equal to ``pos64`` to ``dtype``'s eps squared."""
    hi = pos64.astype(dtype)
    lo = (pos64 - hi.astype(np.float64)).astype(dtype)
    return hi, lo


@dataclasses.dataclass(frozen=True)
class ParticleArrays:
    """Validated per-particle inputs in NumPy (float64 except velocities and spins)."""

    pos: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    vel: np.ndarray
    spin: np.ndarray
    body: np.ndarray
    dtype: np.dtype

    @property
    def n(self) -> int:
        return self.pos.shape[0]

    def contact_mass(self) -> np.ndarray:
        """Mass of each particle's body (its own for a free sphere) [kg]."""
        body_mass = np.bincount(self.body, self.mass)
        return body_mass[self.body]

    def felt_inertia(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """How heavy each particle's rigid body feels at a contact (:func:`contact_inertia`)."""
        return contact_inertia(self.pos, self.mass, self.radius, self.body)


def particle_arrays(
    positions, radii, *, masses=None, density=None, velocities=None, spins=None, body_ids=None,
    dtype=None,
) -> ParticleArrays:  # fmt: skip
    """Check and convert the per-particle arguments of :func:`make_state` (NumPy only).

    Raises:
        InputError: an argument of the wrong shape, non-finite, or out of range
            (the message names it, the value and the fix).
    """
    dtype = _float_dtype(dtype)
    try:
        pos64 = np.asarray(positions, np.float64)
    except (TypeError, ValueError):
        raise InputError(
            f"positions must be an (N, 3) array of numbers, got {type(positions).__name__}."
        ) from None
    if pos64.ndim != 2 or pos64.shape[1] != 3 or pos64.shape[0] == 0:
        raise InputError(
            f"positions must have shape (N, 3) with N >= 1, got {pos64.shape}"
            + ("; an empty system has nothing to simulate." if pos64.size == 0 else ".")
        )
    n = pos64.shape[0]
    _finite("positions", pos64)
    radius = _positive(
        "radii", per_particle("radii", radii, n, np.float64), "every sphere needs a radius"
    )
    if (masses is None) == (density is None):
        raise InputError("give exactly one of masses= (kg) or density= (kg/m^3).")
    if masses is None:
        rho = _positive("density", per_particle("density", density, n, np.float64),
                        "give a density in kg/m^3")  # fmt: skip
        mass = (4.0 / 3.0) * math.pi * rho * radius**3
    else:
        mass = _positive(
            "masses", per_particle("masses", masses, n, np.float64), "give masses in kg"
        )
    vel = per_particle(
        "velocities", 0.0 if velocities is None else velocities, n, dtype, vector=True
    )
    spin = per_particle("spins", 0.0 if spins is None else spins, n, dtype, vector=True)
    body = _body_ids(body_ids, n)
    return ParticleArrays(pos64, radius, mass, vel, spin, body, dtype)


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

    Positions are kept as a float pair ``pos + pos_lo`` (see :class:`State`),
    split here from the float64 values given.

    Raises:
        InputError: an argument of the wrong shape, non-finite, or out of range
            (the message names it, the value and the fix).
    """
    arrays = particle_arrays(
        positions, radii, masses=masses, density=density, velocities=velocities, spins=spins,
        body_ids=body_ids, dtype=dtype,
    )  # fmt: skip
    return state_of(arrays)


def state_of(a: ParticleArrays) -> State:
    """The :class:`State` of checked particle arrays (free spheres, no lists yet)."""
    dtype, n = a.dtype, a.n
    hi, lo = split_positions(a.pos, dtype)
    r_hi, r_lo = split_positions(a.radius, dtype)
    mass, radius, body, vel, spin = a.mass, a.radius, a.body, a.vel, a.spin
    zero3 = np.zeros((n, 3), dtype)
    placeholder = NeighborConfig(
        capacity=1, pair_capacity=1, wall_capacity=1, skin=0.0, cell_size=1.0, backend="brute"
    )
    return State(
        pos=jnp.asarray(hi),
        pos_lo=jnp.asarray(lo),
        vel=jnp.asarray(vel),
        spin=jnp.asarray(spin),
        acc=jnp.asarray(zero3),
        ang_acc=jnp.asarray(zero3),
        radius=jnp.asarray(r_hi),
        radius_lo=jnp.asarray(r_lo),
        mass=jnp.asarray(mass.astype(dtype)),
        inertia=jnp.asarray((0.4 * mass * radius**2).astype(dtype)),
        body=jnp.asarray(body),
        contact_mass=jnp.asarray(mass.astype(dtype)),
        field_acc=jnp.asarray(zero3),
        time=jnp.asarray(0.0, dtype),
        time_lo=jnp.asarray(0.0, dtype),
        step_count=jnp.asarray(0, jnp.int32),
        nbrs=nb.empty(n, placeholder, 0, dtype),  # sized by Simulation.create
        contacts=initial_history(placeholder, dtype),
        diagnostics=Diagnostics(
            n_pair_contacts=jnp.asarray(0, jnp.int32),
            n_wall_contacts=jnp.asarray(0, jnp.int32),
            max_overlap=jnp.asarray(0.0, dtype),
        ),
    )


def _scalar(name: str, value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number ({what}), got {value!r}.") from None
    if not math.isfinite(x):
        raise InputError(f"{name} must be finite ({what}), got {x}.")
    return x


def _vector(name: str, value) -> np.ndarray:
    try:
        v = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a 3-vector [m/s^2], got {value!r}.") from None
    if v.shape != (3,):
        raise InputError(f"{name} must be a 3-vector such as (0, 0, -9.81), got shape {v.shape}.")
    return _finite(name, v)


_MODEL_KEYWORDS = ("friction", "rolling", "twisting", "clip_attractive", "onset")
_SEARCH_KEYWORDS = {"neighbor_backend": "backend", "skin": "skin", "capacity": "capacity"}


def _model_and_search(model, neighbors, deprecated: dict):
    """``(ContactModel, NeighborSearch)`` of ``create``'s arguments, old keywords included.

    The flattened keywords of earlier versions build the same objects, with a
    ``DeprecationWarning`` naming the replacement; giving both is refused.
    """
    known = {*_MODEL_KEYWORDS, *_SEARCH_KEYWORDS, "smooth_onset"}
    unknown = sorted(set(deprecated) - known)
    if unknown:
        raise TypeError(f"Simulation.create() got an unexpected keyword argument {unknown[0]!r}")
    if deprecated.pop("smooth_onset", None) is not None:
        warnings.warn(
            "Simulation.create(smooth_onset=...) is deprecated and has no effect: the default "
            "contact law (onset='resolved') is continuous at contact onset and exit.",
            DeprecationWarning,
            stacklevel=3,
        )
    groups = (
        ("model", model, ContactModel, {k: k for k in _MODEL_KEYWORDS}),
        ("neighbors", neighbors, NeighborSearch, _SEARCH_KEYWORDS),
    )
    built = []
    for name, given, cls, names in groups:
        old = {names[k]: deprecated[k] for k in names if k in deprecated}
        if old:
            args = ", ".join(f"{k}={v!r}" for k, v in old.items())
            keys = ", ".join(f"{k}=" for k in names if k in deprecated)
            if given is not None:
                raise InputError(
                    f"Simulation.create got both {name}= and the old keywords {keys}; "
                    f"put them into {name}=jd.{cls.__name__}({args})."
                )
            first = next(k for k in names if k in deprecated)
            given = _build(first, deprecated[first], cls, **old)
            warnings.warn(
                f"Simulation.create({keys}...) is deprecated and will be removed in the next "
                f"release; pass {name}=jd.{cls.__name__}({args}) instead.",
                DeprecationWarning,
                stacklevel=3,
            )
        if given is None:
            given = cls()
        if not isinstance(given, cls):
            raise InputError(
                f"{name} must be a jaxdem.{cls.__name__}, got {type(given).__name__}; build one "
                f"with jd.{cls.__name__}(...)."
            )
        built.append(given)
    return tuple(built)


def _build(name: str, value, cls, **kwargs):
    """``cls(**kwargs)``, with its refusal of a bad choice reported under ``name``."""
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as err:
        raise InputError(f"{name}={value!r}: {err}") from None


def _uses(material, wall_material, name: str) -> bool:
    """Whether any concrete value of ``name`` (``mu_r``, ``mu_t``) is nonzero."""
    mats = [m for m in (material, wall_material) if m is not None]
    return any(bool(np.any(np.asarray(getattr(m, name)) != 0)) for m in mats)


def _periodic_box(periodic_box) -> tuple[float, float, float]:
    box = np.asarray(periodic_box, np.float64)
    if box.shape != (3,) or not np.all(np.isfinite(box)) or not np.all(box > 0):
        raise InputError(
            f"periodic_box must be three positive side lengths [m], got {periodic_box!r}."
        )
    return tuple(float(b) for b in box)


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
        dt: float,
        masses=None,
        density=None,
        velocities=None,
        spins=None,
        body_ids=None,
        walls: Walls | None = None,
        gravity=(0.0, 0.0, 0.0),
        model: ContactModel | None = None,
        neighbors: NeighborSearch | None = None,
        rotation: str = "splitting",
        self_gravity=None,
        G: float = G_SI,
        softening: float = 0.0,
        point_masses: PointMasses | None = None,
        periodic_box=None,
        dtype=None,
        **deprecated,
    ) -> Simulation:
        """Build a simulation of free spheres from arrays (SI units).

        The common case needs ``positions``, ``radii``, ``density`` (or
        ``masses``), ``material`` and ``dt``, with ``walls`` and uniform
        ``gravity`` as needed. Model choices come as the objects that hold
        them: ``model=jd.ContactModel(...)`` (friction rule, rolling and
        twisting terms, onset; default ``ContactModel()``: Cundall-Strack,
        rolling and twisting following ``mu_r`` / ``mu_t``),
        ``neighbors=jd.NeighborSearch(...)`` (backend, skin, initial capacity;
        sized automatically by default and grown when they overflow) and
        ``self_gravity=jd.Gravity(...)``. The keywords ``friction``,
        ``rolling``, ``twisting``, ``clip_attractive``, ``onset``,
        ``neighbor_backend``, ``capacity`` and ``skin`` of earlier versions
        still work, with a ``DeprecationWarning`` that names the replacement.

        Everything is checked before anything is compiled: array shapes and
        values (:class:`jaxdem.InputError` names the argument), ``dt`` against
        the stability limit of the stiffest contact (refused above it, a
        warning below 10 steps per contact), the initial overlaps (refused
        beyond 50% of a radius, naming the worst pair) and the float
        precision against the typical overlap (:class:`jaxdem.PrecisionWarning`).

        ``body_ids`` ``(N,)`` (integers ``0 .. B-1``) bonds particles into rigid
        aggregates: particles with the same id move as one body whose mass,
        centre of mass and inertia come from its members; particles of one
        body never touch each other, and the dashpots use the bodies' masses.
        ``rotation`` chooses the integrator of the bodies' rotation: the
        fixed-step ``"splitting"`` (default: symplectic, conserves angular
        momentum exactly, forward- and reverse-mode derivatives) or ``"rk4"``,
        or the adaptive ``"tsit5"`` / ``"dopri5"`` (reverse mode only);
        see :mod:`jaxdem.physics.rigid`.

        ``self_gravity`` turns on mutual gravity: ``True`` (direct sum every
        step), a method name, or a :class:`jaxdem.Gravity` (method, and
        ``every=k`` for multiple time stepping), with constant ``G`` (SI by
        default) and Plummer ``softening`` [m]. ``point_masses``
        (:class:`jaxdem.PointMasses`) adds external attractors.
        """
        # 1. Everything is checked in NumPy and Python before any array is built
        # or anything compiled (the bad-input sweep in tests/test_bad_input.py).
        model, neighbors = _model_and_search(model, neighbors, deprecated)
        arrays = particle_arrays(
            positions, radii, masses=masses, density=density, velocities=velocities,
            spins=spins, body_ids=body_ids, dtype=dtype,
        )  # fmt: skip
        if not isinstance(material, Material):
            raise InputError(
                f"material must be a jaxdem.Material, got {type(material).__name__}; build one "
                "with jd.Material(k_n, e_n, mu_s=...) or jd.suggest_parameters(...).material()."
            )
        if walls is not None and not isinstance(walls, Walls):
            raise InputError(
                f"walls must be jaxdem.Walls (jd.plane, jd.box, or their sum), got "
                f"{type(walls).__name__}."
            )
        dt = _scalar("dt", dt, "the time step in seconds, e.g. jd.suggest_parameters(...).dt")
        if not dt > 0:
            raise InputError(f"dt must be > 0 [s], got {dt}; jd.suggest_parameters proposes one.")
        gravity = _vector("gravity", gravity)
        G = _scalar("G", G, "the gravitational constant, 6.674e-11 in SI units")
        if not G > 0:
            raise InputError(f"G must be > 0, got {G}.")
        softening = _scalar("softening", softening, "a length in m, or 0")
        if not softening >= 0:
            raise InputError(f"softening must be >= 0 [m], got {softening}.")
        if body_ids is not None and periodic_box is not None:
            raise InputError(
                "aggregates (body_ids) in a periodic box are not supported yet; drop "
                "periodic_box= or use free spheres."
            )
        rotation = _build("rotation", rotation, RotationSolver, method=rotation)
        n = arrays.n
        # A few large particles last (an intruder, a boulder): cells sized for the rest.
        backend, skin, capacity = neighbors.backend, neighbors.skin, neighbors.capacity
        n_large = nb.large_tail(arrays.radius) if backend == "cell" else 0
        r_cell = float(np.max(arrays.radius[: n - n_large]))
        # NeighborSearch refused a negative skin; _scalar refuses inf and NaN
        skin = 0.2 * r_cell if skin is None else _scalar("skin", skin, "a length in m")
        box = None if periodic_box is None else _periodic_box(periodic_box)
        has_walls = walls is not None and walls.count > 0
        cfg = _build(
            "neighbors", neighbors, NeighborConfig,
            capacity=int(capacity or 8), pair_capacity=max(4 * n, 64),
            wall_capacity=max(n, 16) if has_walls else 1, skin=skin,
            cell_size=2.0 * r_cell + skin, cell_capacity=8,
            table_size=1 << max(10, int(math.ceil(math.log2(8 * n)))),  # few collisions
            periodic_box=box, backend=backend, n_large=n_large,
        )  # fmt: skip
        grav = _gravity_config(self_gravity, point_masses)
        wall_material = walls.material if has_walls else None
        for label, mat in (("material", material), ("walls", wall_material)):
            if mat is not None and model.friction == "reset" and not uses_below_one(mat.e_t):
                warnings.warn(
                    "friction='reset' (pkdgrav's rule) slides with F_T = min(mu_s |F_N|, "
                    f"C_t |u_t|): with e_t = 1 ({label}) a sliding contact feels no friction "
                    "at all. Give e_t < 1, or use friction='cundall'.",
                    JaxdemWarning,
                    stacklevel=2,
                )
        rolling_on, twisting_on = (
            switch_value(model, switch, _uses(material, wall_material, name))
            for switch, name in SWITCHES
        )
        checks.check_time_step(
            dt, arrays.felt_inertia(), arrays.contact_mass(), arrays.radius, material,
            wall_material, rolling=rolling_on, twisting=twisting_on,
        )  # fmt: skip

        # 2. Build: arrays, bodies, lists (compiled), then the checks that need them.
        expect(n * _STATE_BYTES)  # a large system: large blocks mapped from here on
        state = state_of(arrays)
        del arrays  # its float64 host copies, before the build's peak
        state = _held(state, model, grav)
        if body_ids is not None:
            state = _with_bodies(state)
        walls = no_walls(material) if walls is None else walls
        real = state.pos.dtype
        if point_masses is not None:
            state = dataclasses.replace(
                state, points=jax.tree.map(lambda x: jnp.asarray(x, real), point_masses)
            )
        params = Params(
            material=material, walls=walls, gravity=gravity, dt=dt, G=G, softening=softening
        )
        params = jax.tree.map(lambda x: jnp.asarray(x, real), params)
        system = System(neighbors=cfg, model=model, rotation=rotation, gravity=grav)
        sim = cls(state=state, params=params, system=system)
        del state  # its first, empty lists
        sim = sim.rebuild_neighbors()
        checks.check_initial_overlaps(sim)
        checks.check_precision(sim.state, sim.params)
        sim = sim.initialized()
        release_freed(sim)  # creation's host arrays and build temporaries (``heap.py``)
        return sim

    # -- neighbour allocation -------------------------------------------------
    def rebuild_neighbors(self, *, headroom: float = HEADROOM) -> Simulation:
        """Build the neighbour lists now, sized to what they hold plus ``headroom``.

        Contact history is carried over (keyed by the pair).
        """
        st, walls = self.state, self.params.walls
        cfg = self.system.neighbors
        reach = nb.cell_reach(st.radius, cfg)
        if cfg.cell_size < reach:  # radii grew, or a hand-made config: never miss a pair
            cfg = dataclasses.replace(cfg, cell_size=reach)
        wall_pos = walls.position(st.time)
        reach = _reach(self)
        while True:
            nbrs = _build_jit(st.pos, st.radius, st.body, cfg, wall_pos, walls.normal, 0, reach)
            if not bool(nbrs.overflow):
                break
            cfg = grow(cfg, nbrs, headroom)
        sized = fit(cfg, nbrs, headroom)
        if sized != cfg:
            built, cfg = cfg, sized
            if nb.refits(nbrs, built, cfg):  # the same lists, padded or cut: no second compile
                nbrs = nb.refit(nbrs, built, cfg)
            else:
                nbrs = _build_jit(st.pos, st.radius, st.body, cfg, wall_pos, walls.normal, 0, reach)
        return self._install(nbrs, cfg)

    def with_neighbor_config(self, cfg: NeighborConfig) -> Simulation:
        """Lists rebuilt at exactly the capacities of ``cfg`` (no headroom), history kept.

        Raises ``ValueError`` if they would overflow. Useful to give runs that
        start from different states the same shapes (one compilation).
        """
        st, walls = self.state, self.params.walls
        wall_pos = walls.position(st.time)
        nbrs = _build_jit(st.pos, st.radius, st.body, cfg, wall_pos, walls.normal, 0, _reach(self))
        if bool(nbrs.overflow):
            raise InputError(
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
            old_walls = _zeros(old_walls, st.nbrs.wall_p.shape[0])
        hist = (st.contacts.pairs, old_walls)
        if any(np.any(np.asarray(h)) for h in jax.tree.leaves(hist)):
            pairs, wall_hist = _remap_jit(st.nbrs, nbrs, *hist, walls.count)
        else:  # a fresh state (creation): zero history, as remapping it would give
            pairs = _zeros(st.contacts.pairs, cfg.pair_capacity)
            wall_hist = _zeros(old_walls, cfg.wall_capacity)
        contacts = type(st.contacts)(pairs=pairs, walls=wall_hist)
        state = dataclasses.replace(st, nbrs=nbrs, contacts=contacts)
        system = dataclasses.replace(self.system, neighbors=cfg)
        return dataclasses.replace(self, state=state, system=system)

    def initialized(self) -> Simulation:
        """Accelerations at the current positions (the history is not advanced)."""
        sim = self.with_gravity_plan()
        s = sim.state
        new = _initialized_jit(s, sim.params, resolved(sim.system, sim.params))
        return dataclasses.replace(sim, state=_with_initial(s, new))

    def with_gravity_plan(self, *, rebuild: bool = False) -> Simulation:
        """Build the fast gravity tree's plan if it is missing or particles moved too far.

        ``rebuild=True`` builds it anew regardless. The driver does that after
        every snapshot, so a run resumed from a snapshot (which does not store
        the plan) builds the same plan at the same step and continues bit for bit.
        """
        g = self.system.gravity
        if g is None or g.method != "fast" or not g.self_gravity:
            return self
        s = self.state
        plan = s.gravity_plan
        fresh = plan is not None and plan.n == s.n and not bool(needs_rebuild(plan, s.pos))
        if fresh and not rebuild:
            return self
        plan = build_gravity_plan(s.pos, s.mass, s.radius, g)
        return dataclasses.replace(self, state=dataclasses.replace(s, gravity_plan=plan))

    def step(self) -> Simulation:
        """One pure time step (jit-compiled); ``Gravity(every=k)`` steps ``k`` at once."""
        system = resolved(self.system, self.params)
        return dataclasses.replace(self, state=_step_jit(self.state, self.params, system))

    def run(self, n_steps: int, **kwargs) -> Simulation:
        """Advance ``n_steps`` steps; see :func:`jaxdem.run` for the options."""
        from .runner import run

        return run(self, n_steps, **kwargs)

    def __repr__(self) -> str:
        cfg = self.system.neighbors
        model = resolved(self.system, self.params).model
        return (
            f"Simulation({self.state!r}, dt={float(self.params.dt):.3g} s, "
            f"walls={self.params.walls.count}, backend={cfg.backend!r}, "
            f"friction={model.friction!r}, rolling={model.rolling}, twisting={model.twisting})"
        )


def _reach(sim: Simulation) -> float:
    """One step's largest travel [m] (particle plus wall speed), as the step computes it."""
    if sim.system.model.onset != "resolved":
        return 0.0
    walls = sim.params.walls
    speed = float(np.max(np.linalg.norm(np.asarray(sim.state.vel), axis=1), initial=0.0))
    if walls.count:
        speed += float(np.max(np.linalg.norm(np.asarray(walls.velocity(sim.state.time)), axis=1)))
    return speed * float(sim.params.dt)


_build_jit = jax.jit(build_neighbors, static_argnums=3)
# Compiled, so its (K, K, N) matches are fused rather than held (op by op they
# raised the peak memory of creating 3.4e5 spheres by a third).
_remap_jit = jax.jit(nb.remap_history, static_argnums=4)
_step_jit = jit(impulse_step)


_STATE_BYTES = 168  # the smallest state of a free sphere in float32 [B] (docs/performance.md)


def _held(state: State, model: ContactModel, gravity) -> State:
    """``state`` without the arrays a system of ``model`` and ``gravity`` never uses.

    The springs of the terms ``model`` switches off (``ContactModel(rolling=False,
    twisting=False)``: three history arrays per list entry instead of seven;
    where a term follows its parameter, ``None``, they stay, since a traced
    ``mu_r`` turns it on), and the field acceleration without self-gravity or
    point masses (see :func:`jaxdem.engine.integrate.carried`).
    """

    def drop(h):
        return h._replace(
            roll=None if model.rolling is False else h.roll,
            twist=None if model.twisting is False else h.twist,
        )

    c = state.contacts
    contacts = type(c)(pairs=drop(c.pairs), walls=drop(c.walls))
    field = state.field_acc if gravity is not None else None
    return dataclasses.replace(state, contacts=contacts, field_acc=field)


def _zeros(hist, size: int):
    """Zero contact history for a list of ``size`` entries, made on the host (no compile)."""
    return jax.tree.map(lambda h: jnp.asarray(np.zeros((size,), h.dtype)), hist)


@jax.jit
def _initialized_jit(s: State, params, system) -> dict:
    """The accelerations (and field) at the current positions: only the new arrays.

    The state itself is not an output: returning it copied every one of its
    buffers (about 280 bytes a sphere) while the input was still alive, and
    creating 10^6 spheres peaked at 1.66 GB, against 0.98 GB now
    (``benchmarks/README.md``, "Peak memory at 10^6").
    """
    out = {}
    field = gravity_field(s, params, system) if system.gravity is not None else None
    if field is not None:
        out["field_acc"] = field
        if s.points is not None:
            pts = s.points
            out["points_acc"] = point_mass_accelerations(
                pts, s.pos, s.mass, params.G, params.softening
            )
    inline = field if inline_field(system) else None
    if s.bodies is not None:
        arm = quat_rotate(s.bodies.quat[s.body], s.bodies.offsets)
        out["force"], out["torque"], _, out["diagnostics"] = body_forces(
            s, params, system, s.vel, s.spin, s.time, arm, inline
        )
        return out
    out["acc"], out["ang_acc"], _, out["diagnostics"] = accelerations(
        s, params, system, s.vel, s.spin, s.time, inline
    )
    return out


def _with_initial(s: State, new: dict) -> State:
    """``s`` with the arrays of :func:`_initialized_jit` in place."""
    if "points_acc" in new:
        s = dataclasses.replace(s, points=dataclasses.replace(s.points, acc=new["points_acc"]))
    if "field_acc" in new:
        s = dataclasses.replace(s, field_acc=new["field_acc"])
    if "force" in new:
        bodies = dataclasses.replace(s.bodies, force=new["force"], torque=new["torque"])
        return dataclasses.replace(s, bodies=bodies, diagnostics=new["diagnostics"])
    return dataclasses.replace(
        s, acc=new["acc"], ang_acc=new["ang_acc"], diagnostics=new["diagnostics"]
    )


def _gravity_config(self_gravity, point_masses) -> Gravity | None:
    if point_masses is not None and not isinstance(point_masses, PointMasses):
        raise InputError(
            f"point_masses must be a jaxdem.PointMasses (PointMasses.create(positions, "
            f"masses)), got {type(point_masses).__name__}."
        )
    if isinstance(self_gravity, Gravity):
        return self_gravity
    if self_gravity is True:
        return Gravity()
    if isinstance(self_gravity, str):
        return _build("self_gravity", self_gravity, Gravity, method=self_gravity)
    if self_gravity not in (None, False):
        raise InputError(
            f"self_gravity must be True/False, a method name or a jaxdem.Gravity, got "
            f"{self_gravity!r}."
        )
    return None if point_masses is None else Gravity(self_gravity=False)


def _with_bodies(state: State) -> State:
    """Attach rigid bodies built from the members, and move members rigidly."""
    pos = np.asarray(state.pos, np.float64) + np.asarray(state.pos_lo, np.float64)
    bodies = bodies_from_members(
        pos, state.vel, state.spin, state.mass, state.radius, state.body, state.pos.dtype
    )
    arm = member_arms(bodies.offsets, state.body, bodies.quat)
    vel, spin = member_velocities(state.body, bodies.vel, bodies.spin(), arm)
    return dataclasses.replace(
        state, bodies=bodies, vel=vel, spin=spin, contact_mass=bodies.mass[state.body]
    )
