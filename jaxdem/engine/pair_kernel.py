"""The contact forces as a compiled CPU kernel (``pair_kernel.cc``) behind ``jax.ffi``.

On XLA's CPU backend the contact law, written as elementwise arrays over the
pair list (``forces.pair_forces``) and the particle-wall list
(``forces.wall_forces``), runs as a dozen fused loops whose stages are written
to memory and read back, then scattered into per-particle sums.
``pair_kernel.cc`` evaluates the same arithmetic contact by contact (the law
written once, for pairs and walls) and accumulates as it goes. It is used in
the forward pass on the CPU when it was built; the JAX law remains:

- the reference: ``tests/test_pair_kernel.py`` checks the two agree to
  round-off, in float32 and float64, for every contact model, pairs and walls;
- the law on every other backend, and wherever the kernel was not built (a
  machine without a C++ compiler: ``pip install .`` then installs without it,
  see ``setup.py``);
- the derivative: :func:`pair_forces` and :func:`wall_forces` are
  ``jax.custom_jvp`` functions whose tangent rule is ``jax.jvp`` of the JAX
  law in the inputs that move (symbolic zeros elsewhere), taken at the
  kernel's primal (:func:`jaxdem.engine._ffi.with_reference_jvp`): forward and
  reverse mode follow the trajectory of the forward run, and a checkpointed
  gradient's forward sweep runs the kernel alone.

The same library holds the skin test's two maxima (:func:`largest_motion`,
whose law is ``neighbors.lists.largest_motion``), one pass over the rows
where XLA makes two and a transpose, and the cell search's pair list
(:func:`cell_pairs`, whose reference is ``neighbors.lists.cell_pairs``): a
counting sort and one pass over the particles' 27 cells where XLA held
masked blocks of candidates and a sort.

Set ``JAXDEM_PAIR_KERNEL=0`` before the first step is traced to use the JAX
law everywhere, pairs, walls, the skin test and the cell search (:func:`enabled`
reads it at trace time).
Under ``vmap`` one call evaluates every member (``vmap_method="broadcast_all"``),
the members shared between two threads, each member's sums as in a call of
its own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _ffi

__all__ = [
    "built", "enabled", "usable", "walls_usable", "pair_forces", "wall_forces", "largest_motion",
    "cell_pairs",
]  # fmt: skip

_TARGET, _WALLS, _MOTION = "jaxdem_pair_forces", "jaxdem_wall_forces", "jaxdem_largest_motion"
_CELLS = "jaxdem_cell_pairs"


def built() -> bool:
    """Whether the kernel was built at install time and registered with XLA."""
    return _ffi.register(
        "_pair_kernel",
        (
            ("JaxdemPairForces", _TARGET),
            ("JaxdemWallForces", _WALLS),
            ("JaxdemLargestMotion", _MOTION),
            ("JaxdemCellPairs", _CELLS),
        ),
    )


def enabled() -> bool:
    """Built, not switched off (``JAXDEM_PAIR_KERNEL=0``), and the default backend the CPU."""
    if _ffi.switched_off("JAXDEM_PAIR_KERNEL"):
        return False
    return built() and jax.default_backend() == "cpu"


def usable(mat, particles) -> bool:
    """Whether the kernel covers this call: :func:`enabled`, float32/64, scalar parameters."""
    return (
        enabled()
        and _ffi.one_float_dtype(particles.radius)
        and particles.radius.ndim == 1
        and all(jnp.ndim(leaf) == 0 for leaf in jax.tree.leaves(mat))
    )


def _call(model, cfg, mat, dt, particles, lo, hi, hist):
    """One ``ffi_call``: the same results as ``forces.pair_forces`` (see there)."""
    dtype = particles.radius.dtype
    scalars = jnp.stack(
        [
            jnp.asarray(x, dtype)
            for x in (
                mat.k_n,
                mat.e_n,
                mat.k_t,
                mat.e_t,
                mat.mu_s,
                mat.mu_r,
                mat.mu_t,
                mat.beta,
                dt,
            )
        ]  # fmt: skip
    )
    box = (0.0, 0.0, 0.0) if cfg.periodic_box is None else tuple(cfg.periodic_box)
    return _contacts(
        _TARGET, (lo, hi), (scalars,), model, cfg.groups, particles, hist,
        periodic=cfg.periodic_box is not None,
        box_x=np.float64(box[0]), box_y=np.float64(box[1]), box_z=np.float64(box[2]),
    )  # fmt: skip


def _contacts(target, ids, extra, model, groups, particles, hist, **attrs):
    """The kernel ``target`` on a list: per-particle force and torque ``(N, 3)``, the new
    history of the list's ``hist``, the touching count and largest overlap ratio.

    Its operands: the particle columns (positions, velocities and spins as
    ``(N, 3)`` rows, as the state holds them), the list's two index columns
    ``ids``, its history, then ``extra``; ``attrs`` beyond the contact model's.
    """
    dtype, n = particles.radius.dtype, particles.radius.shape[0]
    hist = hist.holding(bool(model.rolling), bool(model.twisting))  # as the law
    # a spring the history does not hold is an empty column, which the kernel skips
    empty = jnp.zeros((0,), dtype)
    roll = (empty,) * 3 if hist.roll is None else (hist.roll.x, hist.roll.y, hist.roll.z)
    columns = (hist.slip.x, hist.slip.y, hist.slip.z, *roll,
               empty if hist.twist is None else hist.twist)  # fmt: skip
    if particles.rows is None:
        rows = tuple(v.stack(axis=1) for v in particles[:4])
    else:
        rows = particles.rows
    operands = (
        *rows,
        particles.radius, particles.radius_lo, particles.mass,
        *(i.astype(jnp.int32) for i in ids),
        *columns,
        *extra,
    )  # fmt: skip
    tally = (groups,) if groups > 1 else ()
    shapes = (
        [jax.ShapeDtypeStruct((n, 3), dtype)] * 2
        + [jax.ShapeDtypeStruct(c.shape, dtype) for c in columns]
        + [jax.ShapeDtypeStruct(tally, jnp.int32), jax.ShapeDtypeStruct(tally, dtype)]
    )
    # The history is updated in place (each entry is read before it is written).
    in_place = {9 + k: 2 + k for k in range(7)}
    out = jax.ffi.ffi_call(
        target, shapes, vmap_method="broadcast_all", input_output_aliases=in_place
    )(
        *operands,
        friction=np.int32(0 if model.friction == "cundall" else 1),
        onset=np.int32(0 if model.onset == "resolved" else 1),
        rolling=bool(model.rolling),
        twisting=bool(model.twisting),
        clip_attractive=bool(model.clip_attractive),
        groups=np.int64(groups),
        **attrs,
    )
    V3 = type(particles.pos)
    new_hist = type(hist)(
        V3(*out[2:5]),
        None if hist.roll is None else V3(*out[5:8]),
        None if hist.twist is None else out[8],
    )
    return out[0], out[1], new_hist, out[9], out[10]


def pair_forces(reference, model, cfg, mat, dt, particles, nbrs, hist):
    """``reference(mat, dt, particles, nbrs, hist)`` evaluated by the kernel.

    ``reference`` is the JAX law with ``model`` and ``cfg`` bound
    (``forces.pair_forces``); it gives the derivatives
    (:func:`jaxdem.engine._ffi.with_reference_jvp`).
    """

    def kernel(mat, dt, particles, nbrs, hist):
        return _call(model, cfg, mat, dt, particles, nbrs.lo, nbrs.hi, hist)

    return _ffi.with_reference_jvp(kernel, reference, mat, dt, particles, nbrs, hist)


def walls_usable(walls, particles) -> bool:
    """Whether the kernel covers this wall list: :func:`enabled`, one dtype, per-wall materials."""
    arrays = (walls.point, walls.normal, walls.amplitude, walls.omega, walls.phase)
    return (
        enabled()
        and _ffi.one_float_dtype(particles.radius, *arrays)
        and particles.radius.ndim == 1
        and walls.count > 0
        and all(jnp.shape(leaf) == (walls.count,) for leaf in jax.tree.leaves(walls.material))
    )


def _wall_call(model, groups, wall_rows, dt, particles, wall_p, wall_w, hist):
    """One ``ffi_call`` for the wall list: the results of ``forces.wall_forces``."""
    wall_pos, wall_vel, normal, material = wall_rows
    extra = (wall_pos, wall_vel, normal, material, jnp.asarray(dt, particles.radius.dtype))
    return _contacts(_WALLS, (wall_p, wall_w), extra, model, groups, particles, hist)


def wall_forces(reference, model, walls, time, dt, particles, nbrs, hist, groups):
    """``reference(walls, time, dt, particles, nbrs, hist)`` evaluated by the kernel.

    ``reference`` is ``forces.wall_forces`` with ``model`` and ``groups``
    bound; it gives the derivatives. The walls' positions and velocities at
    ``time`` are computed here (JAX) and read by the kernel as ``(W, 3)`` rows.
    """

    def kernel(walls, time, dt, particles, nbrs, hist):
        m = walls.material
        table = jnp.stack([m.k_n, m.e_n, m.k_t, m.e_t, m.mu_s, m.mu_r, m.mu_t, m.beta], axis=1)
        wall_rows = (walls.position(time), walls.velocity(time), walls.normal, table)
        wall_rows = tuple(jnp.asarray(a, particles.radius.dtype) for a in wall_rows)
        return _wall_call(model, groups, wall_rows, dt, particles, nbrs.wall_p, nbrs.wall_w, hist)

    return _ffi.with_reference_jvp(kernel, reference, walls, time, dt, particles, nbrs, hist)


def largest_motion(pos, ref_pos, vel, cfg):
    """``neighbors.lists.largest_motion`` in one pass (the skin test, every step).

    Not differentiated: the maxima only decide when the lists are rebuilt and
    how far they reach, so the inputs' tangents are cut here.
    """
    if pos.dtype not in (jnp.float32, jnp.float64):
        from ..neighbors.lists import largest_motion as law

        return law(pos, ref_pos, vel, cfg)
    box = (0.0, 0.0, 0.0) if cfg.periodic_box is None else tuple(cfg.periodic_box)
    scalar = jax.ShapeDtypeStruct((), pos.dtype)
    rows = (jax.lax.stop_gradient(a) for a in (pos, ref_pos, vel))
    return jax.ffi.ffi_call(_MOTION, (scalar, scalar), vmap_method="broadcast_all")(
        *rows,
        periodic=cfg.periodic_box is not None,
        box_x=np.float64(box[0]), box_y=np.float64(box[1]), box_z=np.float64(box[2]),
    )  # fmt: skip


def cell_pairs(pos, radius, body, cfg, margin):
    """``neighbors.lists.cell_pairs`` (the cell search's pair list), by the kernel
    where it applies: the same lists, pair for pair.

    Not differentiated (the lists are integers; the inputs' tangents are cut).
    """
    from ..neighbors import lists as nb

    margin = jnp.asarray(margin, pos.dtype)
    if not (enabled() and _ffi.one_float_dtype(pos, radius, margin)):
        return nb.cell_pairs(pos, radius, body, cfg, margin)
    periodic = cfg.periodic_box is not None
    box = tuple(cfg.periodic_box) if periodic else (0.0, 0.0, 0.0)
    grid = cfg.grid_shape if periodic else (1, 1, 1)
    index = lambda shape: jax.ShapeDtypeStruct(shape, jnp.int32)  # noqa: E731
    shapes = (index((cfg.pair_capacity,)),) * 2 + (index(()),) * 3
    operands = (jax.lax.stop_gradient(a) for a in (pos, radius, body.astype(jnp.int32), margin))
    return tuple(
        jax.ffi.ffi_call(_CELLS, shapes, vmap_method="broadcast_all")(
            *operands,
            capacity=np.int64(cfg.capacity),
            pair_capacity=np.int64(cfg.pair_capacity),
            cell_capacity=np.int64(cfg.cell_capacity),
            table_size=np.int64(cfg.table_size),
            n_large=np.int64(cfg.n_large),
            groups=np.int64(cfg.groups),
            periodic=periodic,
            drop_repeats=cfg.keys_repeat,
            box_x=np.float64(box[0]),
            box_y=np.float64(box[1]),
            box_z=np.float64(box[2]),
            grid_x=np.int64(grid[0]),
            grid_y=np.int64(grid[1]),
            grid_z=np.int64(grid[2]),
            cell_size=np.float64(cfg.cell_size),
        )  # fmt: skip
    )
