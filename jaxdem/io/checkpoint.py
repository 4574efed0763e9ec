"""Saving a whole :class:`Simulation` to one HDF5 snapshot, and loading it back.

Every leaf of the state and parameter pytrees is stored under its key path
(``state/pos``, ``state/contacts/pairs/slip``, ``params/material/k_n``, ...)
with its exact dtype; the static :class:`System` is stored as JSON. Loading
rebuilds the same pytree, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError
from ..engine.integrate import initial_history
from ..engine.simulation import Simulation, make_state
from ..engine.system import Params, System
from ..gravity.field import Gravity, PointMasses
from ..neighbors import lists as nb
from ..neighbors.lists import NeighborConfig
from ..physics.bodies import Bodies
from ..physics.contact import ContactModel
from ..physics.material import Material
from ..physics.rigid import RotationSolver
from ..physics.walls import Walls
from . import files as _io

__all__ = ["save_simulation", "load_simulation", "system_to_json", "system_from_json"]

FORMAT = "jaxdem-snapshot-1"
# Leaves added after the format was fixed: snapshots written before them load
# with zeros there (the low parts of float-pair positions).
_ADDED_LATER = {  # datasets of later formats, and their values in older snapshots
    "state/pos_lo": 0.0,
    "state/bodies/com_lo": 0.0,
    "state/time_lo": 0.0,
    "state/radius_lo": 0.0,
    "params/spin_up": 0.0,
    "params/encounter/GM": 0.0,
    "params/encounter/q": 1.0,
    "params/encounter/v_inf": 1.0,
    "params/encounter/t_peri": 0.0,
}


def _name(path) -> str:
    out = []
    for key in path:
        if isinstance(key, jax.tree_util.GetAttrKey):
            out.append(key.name)
        elif isinstance(key, jax.tree_util.SequenceKey):
            out.append(str(key.idx))
        elif isinstance(key, jax.tree_util.FlattenedIndexKey):
            out.append("xyz"[key.key] if len(path) and key.key < 3 else str(key.key))
        elif isinstance(key, jax.tree_util.DictKey):
            out.append(str(key.key))
        else:
            out.append(str(key))
    return "/".join(out)


def system_to_json(system: System) -> dict:
    return {
        "neighbors": dataclasses.asdict(system.neighbors),
        "model": dataclasses.asdict(system.model),
        "rotation": dataclasses.asdict(system.rotation),
        "gravity": None if system.gravity is None else dataclasses.asdict(system.gravity),
        "spin_up": system.spin_up,
        "tidal": system.tidal,
    }


def system_from_json(data: dict) -> System:
    nb = dict(data["neighbors"])
    if nb.get("periodic_box") is not None:
        nb["periodic_box"] = tuple(nb["periodic_box"])
    return System(
        neighbors=NeighborConfig(**nb),
        model=ContactModel(**_model_fields(data["model"])),
        rotation=RotationSolver(**data.get("rotation", {})),
        gravity=None if data.get("gravity") is None else Gravity(**data["gravity"]),
        spin_up=bool(data.get("spin_up", False)),
        tidal=bool(data.get("tidal", False)),
    )


def _model_fields(model: dict) -> dict:
    """ContactModel fields of a stored model; ``smooth_onset`` (before ``onset``) is dropped.

    A snapshot written before ``onset`` existed ran the plain law: it resumes with
    ``onset="step"``, so the continued run is the one that was started.
    """
    model = dict(model)
    if "smooth_onset" in model:
        model.pop("smooth_onset")
        model.setdefault("onset", "step")
    return model


def save_simulation(path, sim: Simulation, attrs: dict | None = None) -> Path:
    """Write ``sim`` (state, parameters, structure) atomically to ``path``."""
    arrays = {}
    for prefix, tree in (("state", sim.state), ("params", sim.params)):
        for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            arrays[f"{prefix}/{_name(p)}"] = np.asarray(leaf)
    meta = {
        "format": FORMAT,
        "system": system_to_json(sim.system),
        "n": sim.state.n,
        "n_walls": sim.params.walls.count,
        "n_bodies": None if sim.state.bodies is None else sim.state.bodies.count,
        "n_points": None if sim.state.points is None else sim.state.points.count,
        "dtype": str(sim.state.pos.dtype),
        "time": float(sim.state.time),
        "step": int(sim.state.step_count),
    }
    return _io.write_snapshot(path, arrays, {"jaxdem": meta, **(attrs or {})})


def _template(
    n: int, n_walls: int, system: System, dtype, n_bodies=None, n_points=None, held=None
) -> Simulation:
    """A simulation of the snapshot's shapes; ``held`` says which optional arrays it has
    (``rolling``, ``twisting`` springs and ``field_acc``; all by default)."""
    held = {"rolling": True, "twisting": True, "field_acc": True, **(held or {})}
    state = make_state(np.arange(3 * n).reshape(n, 3), 1.0, masses=1.0, dtype=dtype)
    if n_bodies is not None:
        z3, z1 = jnp.zeros((n_bodies, 3), dtype), jnp.zeros((n_bodies,), dtype)
        bodies = Bodies(
            com=z3, vel=z3, quat=jnp.zeros((n_bodies, 4), dtype), w_body=z3, mass=z1,
            inertia=z3, force=z3, torque=z3, offsets=jnp.zeros((n, 3), dtype), com_lo=z3,
        )  # fmt: skip
        state = dataclasses.replace(state, bodies=bodies)
    if n_points is not None:
        state = dataclasses.replace(
            state, points=PointMasses.create(np.zeros((n_points, 3)), 1.0, dtype=dtype)
        )
    cfg = system.neighbors
    state = dataclasses.replace(
        state,
        nbrs=nb.empty(n, cfg, n_walls, dtype),
        contacts=initial_history(cfg, dtype, rolling=held["rolling"], twisting=held["twisting"]),
        field_acc=state.field_acc if held["field_acc"] else None,
    )
    w = n_walls
    ones = np.ones((w,))
    walls = Walls(
        point=np.zeros((w, 3)),
        normal=np.zeros((w, 3)),
        amplitude=np.zeros((w, 3)),
        omega=np.zeros((w,)),
        phase=np.zeros((w,)),
        material=Material(k_n=ones, e_n=ones, k_t=ones),
    )
    params = Params(material=Material(k_n=1.0), walls=walls, gravity=(0, 0, 0), dt=1.0)
    return Simulation(state=state, params=params, system=system)


def load_simulation(path) -> tuple[Simulation, dict]:
    """Read a snapshot written by :func:`save_simulation`; returns ``(sim, attrs)``."""
    arrays, attrs = _io.read_snapshot(path)
    meta = attrs.get("jaxdem")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(f"{path} is not a jaxdem simulation snapshot ({FORMAT}).")
    dtype = np.dtype(meta["dtype"])
    if dtype == np.float64 and jnp.result_type(float) != np.float64:
        raise InputError(
            f"{path} holds a float64 simulation but JAX's 64-bit mode is off, so it would be "
            "truncated to float32: call jax.config.update('jax_enable_x64', True) first (the "
            "jaxdem command does this by itself when it resumes a float64 run)."
        )
    system = system_from_json(meta["system"])
    template = _template(
        meta["n"],
        meta["n_walls"],
        system,
        np.dtype(meta["dtype"]),
        meta.get("n_bodies"),
        meta.get("n_points"),
        # what the run held (a term that is off has no springs; no gravity, no field)
        held=dict(
            rolling="state/contacts/pairs/roll/x" in arrays,
            twisting="state/contacts/pairs/twist" in arrays,
            field_acc="state/field_acc" in arrays,
        ),
    )
    out = []
    for prefix, tree in (("state", template.state), ("params", template.params)):
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        leaves = []
        for p, leaf in flat:
            key = f"{prefix}/{_name(p)}"
            if key not in arrays and key in _ADDED_LATER:
                arrays[key] = np.full(np.shape(leaf), _ADDED_LATER[key], np.asarray(leaf).dtype)
            if key not in arrays:
                raise InputError(f"{path}: missing dataset {key!r}; the file is incomplete.")
            leaves.append(jnp.asarray(arrays[key]))
        out.append(jax.tree_util.tree_unflatten(treedef, leaves))
    sim = Simulation(state=out[0], params=out[1], system=system)
    return sim, attrs
