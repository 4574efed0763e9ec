"""Running a scenario into an output folder, and resuming it."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .._errors import InputError
from ..io import files as _io
from ._base import get_scenario

__all__ = ["run_scenario", "read_track"]


def _series(directory: Path, scenario, settings) -> list[dict]:
    from ..io.checkpoint import load_simulation

    return [
        scenario.summarize(load_simulation(p)[0], settings) for p in _io.list_snapshots(directory)
    ]


def run_scenario(
    name: str,
    out=None,
    *,
    resume=None,
    overwrite: bool = False,
    progress: bool = True,
    save_every: int | None = None,
    vtk: bool = True,
    **settings,
) -> dict:
    """Run scenario ``name`` into folder ``out`` (or continue ``resume``); return its summary.

    The folder receives HDF5 snapshots (resumable), ParaView frames, a PNG of
    the headline quantity and ``summary.json``. A resumed run continues from
    the latest snapshot with the settings stored in it (``steps`` may be
    raised) and reproduces the uninterrupted run bit for bit.
    """
    from ..io.checkpoint import load_simulation
    from ..io.output import Output

    scenario = get_scenario(name)
    if resume is not None:
        directory = Path(resume)
        stored = stored_run(directory, name)
        settings = resumed_settings(directory, stored, settings, save_every)
        save_every = stored["save_every"]
        # Settings and dtype are checked before the snapshot is read into JAX.
        sim, attrs = load_simulation(_io.latest_snapshot(directory))
        writer = Output(
            directory, resume=True, vtk=vtk, attrs=attrs_of(name, settings, save_every),
            fields=scenario.frame_fields(sim, settings),
        )  # fmt: skip
        checks = scenario.check_every(settings)
        track = _read_track(directory, int(sim.state.step_count)) if checks else []
        if checks:
            _write_track(directory, track)
    else:
        directory = Path(out if out is not None else f"out-{name}")
        settings = scenario.settings(**{k: v for k, v in settings.items() if v is not None})
        scenario.validate(settings)
        if save_every is not None and save_every <= 0:
            raise InputError(f"--save-every must be a positive number of steps, got {save_every}.")
        _io.prepare_output_dir(directory, overwrite=overwrite)  # fail before any work
        sim = scenario.build(settings)
        # With Gravity(every=k) the run advances in units of k steps.
        k = 1 if sim.system.gravity is None else sim.system.gravity.every
        total = settings["steps"] = k * -(-int(settings["steps"]) // k)
        checks = scenario.check_every(settings)
        unit = checks or k
        save_every = save_every or unit * max(total // (10 * unit), 1)
        save_every = min(save_every, total) if total else k
        if save_every % unit:
            what = "steps between checks" if checks else "gravity kicks"
            raise InputError(f"--save-every ({save_every}) must be a multiple of {unit} ({what}).")
        writer = Output(
            directory, overwrite=True, vtk=vtk, attrs=attrs_of(name, settings, save_every),
            fields=scenario.frame_fields(sim, settings),
        )  # fmt: skip
        writer.write(sim)
        track = [_entry(scenario, sim, settings)] if checks else []
        if checks:
            _write_track(directory, track)
    start = int(sim.state.step_count)
    t0 = time.perf_counter()
    if checks:
        sim = _checked_run(sim, scenario, settings, writer, save_every, checks, track, progress)
    else:
        sim = _plain_run(sim, settings["steps"], writer, save_every, progress)
    wall = time.perf_counter() - t0
    steps_run = int(sim.state.step_count) - start
    series = track if checks else _series(directory, scenario, settings)
    scenario.plot(series, directory / f"{name}.png", settings)
    summary = scenario.summarize(sim, settings)
    summary.update(scenario.report(series, settings))
    summary.update(
        scenario=name, output=str(directory), wall_s=round(wall, 3), steps_run=steps_run,
        dt=settings["dt"],
    )  # fmt: skip
    if steps_run > 0:
        summary["us_per_particle_step"] = 1e6 * wall / steps_run / sim.state.n
    _io._atomic_write_bytes(
        directory / "summary.json", json.dumps(summary, indent=2, default=_json).encode()
    )
    return summary


def _plain_run(sim, total: int, writer, save_every: int, progress: bool):
    """``total - step`` steps, snapshots every ``save_every``."""
    remaining = total - int(sim.state.step_count)
    if remaining <= 0:
        return sim
    # Chunks end on multiples of save_every, so a resumed run takes the same chunks.
    first = min(save_every - int(sim.state.step_count) % save_every, remaining)
    if first != save_every:
        sim = sim.run(first, chunk=first, writer=writer, progress=progress)
        remaining -= first
    if remaining > 0:
        sim = sim.run(remaining, save_every=save_every, writer=writer, progress=progress)
    if int(sim.state.step_count) % save_every:
        writer.write(sim)
    return sim


def _checked_run(sim, scenario, settings, writer, save_every, checks, track, progress):
    """Chunks of ``checks`` steps up to ``settings["steps"]``, each followed by a track
    entry (written at once) and a snapshot every ``save_every``, until
    ``scenario.finished``. Chunks end on multiples of ``checks``, so a resumed run
    takes the same chunks and writes the same track."""
    from ..engine.runner import _progress

    total = int(settings["steps"])
    bar = _progress(max(total - int(sim.state.step_count), 0), progress)
    directory = writer.directory
    try:
        while int(sim.state.step_count) < total and not scenario.finished(track, settings):
            step = int(sim.state.step_count)
            n = min(checks - step % checks, total - step)
            sim = sim.run(n, chunk=n, progress=False)
            track.append(_entry(scenario, sim, settings))
            _append_track(directory, track[-1])
            if int(sim.state.step_count) % save_every == 0:
                writer.write(sim)
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    if int(sim.state.step_count) % save_every:
        writer.write(sim)
    return sim


TRACK = "track.jsonl"


def _entry(scenario, sim, settings) -> dict:
    st = sim.state
    return {"step": int(st.step_count), "time_s": float(st.time), **scenario.track(sim, settings)}


def _write_track(directory: Path, track: list[dict]) -> None:
    lines = "".join(json.dumps(e, default=_json) + "\n" for e in track)
    _io._atomic_write_bytes(Path(directory) / TRACK, lines.encode())


def _append_track(directory: Path, entry: dict) -> None:
    with open(Path(directory) / TRACK, "a") as f:
        f.write(json.dumps(entry, default=_json) + "\n")


def _read_track(directory: Path, up_to: int) -> list[dict]:
    """The track entries of ``directory`` up to step ``up_to`` (those after the snapshot
    being resumed are recomputed, identically)."""
    path = Path(directory) / TRACK
    if not path.exists():
        return []
    entries = []
    for line in path.read_text().splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a kill; it is recomputed
            break
    return [e for e in entries if e["step"] <= up_to]


def read_track(directory) -> list[dict]:
    """The check-by-check track of a scenario run with checks (``track.jsonl``)."""
    return _read_track(Path(directory), 2**62)


# Options that only change how a run is shown or saved, not what it computes.
_PRESENTATION = frozenset({"progress", "vtk"})


def stored_run(directory: Path, name: str) -> dict:
    """The scenario record (name, settings, save_every) of the latest snapshot in ``directory``.

    Read with h5py only, so the command line can set JAX's precision from it
    before JAX starts.
    """
    snap = _io.latest_snapshot(directory) if directory.is_dir() else None
    if snap is None:
        raise FileNotFoundError(f"--resume {directory}: no snapshot (snap_*.h5) to resume from.")
    stored = _io.read_snapshot_attrs(snap).get("scenario") or {}
    if stored.get("name") != name:
        raise InputError(
            f"--resume {directory}: it holds scenario {stored.get('name')!r}, not {name!r}."
        )
    return stored


def resumed_settings(directory: Path, stored: dict, given: dict, save_every=None) -> dict:
    """The stored settings, with ``steps`` raised if given; any other given setting that
    contradicts the stored one is refused, naming both values."""
    settings = dict(stored["settings"])
    given = {k: v for k, v in given.items() if v is not None and k not in _PRESENTATION}
    if save_every is not None:
        given["save_every"] = save_every
    current = dict(settings, save_every=stored["save_every"])
    for key, value in given.items():
        if key == "steps":
            continue
        if key not in current:
            raise InputError(f"--resume {directory}: the scenario has no setting {key!r}.")
        if _differs(value, current[key]):
            flag = "--" + key.replace("_", "-")
            raise InputError(
                f"--resume {directory}: {flag} {value} contradicts the run being resumed, which "
                f"was started with {flag} {current[key]}. Drop {flag} to continue it as it was, "
                "or start a new run in another folder."
            )
    if given.get("steps") is not None:
        settings["steps"] = int(given["steps"])
    return settings


def _differs(a, b) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool):
        return not np.isclose(float(a), float(b), rtol=1e-12, atol=0.0)
    return str(a) != str(b)


def attrs_of(name, settings, save_every):
    return {"scenario": {"name": name, "settings": settings, "save_every": save_every}}


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    return str(x)
