"""Shared helpers for the scripts in ``benchmarks/``.

Every benchmark is run as ``python benchmarks/NAME.py [options]`` and prints, as
the very last line of its output, one JSON object ``{"bench": "NAME", ...}``
(see ``docs/benchmarks.md`` in the shared folder and ``benchmarks/README.md``).
Scripts import this module as ``from _common import ...`` (``benchmarks/`` is
``sys.path[0]`` when a script in it is run).

Only numpy and the standard library are imported at module level; jax is
imported inside the functions that need it, so that reading a LIGGGHTS state or
parsing a peer's output never pays for (or depends on) jax.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BOXFILL_CASES",
    "BOXFILL_RADIUS",
    "apply_dtype",
    "base_argparser",
    "boxfill_state_path",
    "device_kind",
    "emit",
    "liggghts_or_absent",
    "parse_liggghts_line",
    "peak_rss_mb",
    "read_liggghts_dump",
    "repo_root",
    "run_liggghts",
    "shared_dir",
    "time_fn",
]

#: Box-filling cases -> spheres per body (consecutive ids in the dumps form one body).
BOXFILL_CASES: dict[str, int] = {"a_spheres": 1, "b_dumbbells": 2, "d_tetra": 4, "c_cubes": 8}
#: Sphere radius of the box-filling set-up [m].
BOXFILL_RADIUS = 0.0025

_SHARED_ENV = "JAXDEM_SHARED"


# --------------------------------------------------------------------------- paths


def repo_root() -> Path:
    """The checkout this file lives in (the parent of ``benchmarks/``)."""
    return Path(__file__).resolve().parent.parent


def _shared_candidates() -> list[Path]:
    env = os.environ.get(_SHARED_ENV)
    if env:
        return [Path(env).expanduser()]
    root = repo_root()
    # the copy in this repository (benchmarks/peers/boxfill), then a workshop folder
    return [root / "benchmarks", *(d / "shared" for d in (root, *root.parents))]


def shared_dir() -> Path:
    """The folder holding ``peers/boxfill/``: ``$JAXDEM_SHARED`` if set, else this
    repository's ``benchmarks/`` (its copy of the peers' set-up and states), else
    the nearest ``shared/`` found walking up from the repository root. A
    candidate holding ``peers/`` wins over one that does not.

    Raises ``FileNotFoundError`` when there is none.
    """
    cands = [c for c in _shared_candidates() if c.is_dir()]
    for c in cands:
        if (c / "peers").is_dir():
            return c
    if cands:
        return cands[0]
    env = os.environ.get(_SHARED_ENV)
    where = (
        f"${_SHARED_ENV}={env!r} is not a directory"
        if env
        else f"no 'shared/' directory in {repo_root()} or any of its parents"
    )
    raise FileNotFoundError(
        f"shared folder not found: {where}. Set {_SHARED_ENV} to the folder that holds "
        "peers/boxfill/ (normally the 'shared/' beside the checkout)."
    )


def _boxfill_dir() -> Path:
    d = shared_dir() / "peers" / "boxfill"
    if not d.is_dir():
        raise FileNotFoundError(f"peer folder not found: {d} (shared folder is {d.parent.parent})")
    return d


def _check_case(case: str) -> None:
    if case not in BOXFILL_CASES:
        raise ValueError(
            f"unknown box-filling case {case!r}; expected one of {list(BOXFILL_CASES)}"
        )


def boxfill_state_path(case: str, state: str = "s2") -> Path:
    """Path of the LIGGGHTS dump of a box-filling state, e.g.
    ``<shared>/peers/boxfill/liggghts/states/a_spheres_s2.dump``.

    ``case`` is one of :data:`BOXFILL_CASES`. Raises ``ValueError`` for an unknown
    case and ``FileNotFoundError`` (with the places searched) if the file is absent.
    """
    _check_case(case)
    name = f"{case}_{state}.dump"
    tried = []
    for c in _shared_candidates():
        p = c / "peers" / "boxfill" / "liggghts" / "states" / name
        if p.is_file():
            return p
        tried.append(str(p))
    hint = f" (${_SHARED_ENV} is set)" if os.environ.get(_SHARED_ENV) else f"; set ${_SHARED_ENV}"
    raise FileNotFoundError(
        f"box-filling state {name} not found; looked for: {', '.join(tried)}{hint}"
    )


# --------------------------------------------------------------------------- LIGGGHTS dumps


def read_liggghts_dump(path: str | os.PathLike) -> dict[str, Any]:
    """Read the first snapshot of a LIGGGHTS/LAMMPS text dump.

    Expects the usual 9 header lines (``ITEM: TIMESTEP``, ``ITEM: NUMBER OF ATOMS``,
    ``ITEM: BOX BOUNDS ...`` + 3 bound lines, ``ITEM: ATOMS id x y z vx vy vz``);
    columns are found by name, so their order does not matter. Velocities are
    zero if the dump has no ``vx vy vz`` columns.

    Returns ``dict(ids (N,) int64, positions (N,3) float64, velocities (N,3)
    float64, box_lo (3,), box_hi (3,), timestep int)``, rows sorted by id.
    """
    path = Path(path)
    with path.open() as f:
        header = [f.readline() for _ in range(9)]
        if not header[-1]:
            raise ValueError(f"{path}: shorter than the 9 header lines of a LIGGGHTS dump")
        items = [h.strip() for h in header]
        if items[0] != "ITEM: TIMESTEP" or items[2] != "ITEM: NUMBER OF ATOMS":
            raise ValueError(f"{path}: not a LIGGGHTS text dump (header {items[:3]!r})")
        if not items[4].startswith("ITEM: BOX BOUNDS") or not items[8].startswith("ITEM: ATOMS"):
            raise ValueError(f"{path}: unexpected dump header {items[4]!r} / {items[8]!r}")
        timestep = int(items[1])
        n = int(items[3])
        bounds = np.array([[float(v) for v in items[5 + k].split()[:2]] for k in range(3)])
        cols = items[8].split()[2:]
        need = ("id", "x", "y", "z")
        missing = [c for c in need if c not in cols]
        if missing:
            raise ValueError(f"{path}: dump has no column(s) {missing} (columns {cols})")
        data = np.loadtxt(f, dtype=np.float64, max_rows=n, ndmin=2) if n else np.zeros((0, 0))
    if data.shape[0] != n or (n and data.shape[1] != len(cols)):
        raise ValueError(f"{path}: expected {n} rows of {len(cols)} columns, got {data.shape}")
    idx = {c: i for i, c in enumerate(cols)}
    ids = np.rint(data[:, idx["id"]]).astype(np.int64) if n else np.zeros(0, np.int64)
    order = np.argsort(ids, kind="stable")
    pos = np.stack([data[:, idx[c]] for c in "xyz"], axis=1) if n else np.zeros((0, 3))
    if all(c in idx for c in ("vx", "vy", "vz")) and n:
        vel = np.stack([data[:, idx[c]] for c in ("vx", "vy", "vz")], axis=1)
    else:
        vel = np.zeros_like(pos)
    return {
        "ids": ids[order],
        "positions": np.ascontiguousarray(pos[order], dtype=np.float64),
        "velocities": np.ascontiguousarray(vel[order], dtype=np.float64),
        "box_lo": bounds[:, 0].copy(),
        "box_hi": bounds[:, 1].copy(),
        "timestep": timestep,
    }


# --------------------------------------------------------------------------- timing


def time_fn(fn: Callable[[], Any], *, repeats: int = 5, warmup: int = 1) -> dict[str, Any]:
    """Time ``fn()`` (which returns jax arrays / a pytree of them).

    The first call is timed on its own as ``compile_s``; ``warmup - 1`` further
    untimed calls follow; then ``repeats`` timed calls. Every call is closed with
    ``jax.block_until_ready``. Returns ``dict(compile_s, times_s, median_s)``.
    """
    import jax

    if warmup < 1:
        raise ValueError("warmup must be >= 1 (the first call is the compile call)")
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t0
    for _ in range(warmup - 1):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "times_s": times, "median_s": statistics.median(times)}


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (``ru_maxrss``: kB on Linux)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if sys.platform == "darwin":  # bytes there
        return rss / 2**20
    return rss / 1024.0


def device_kind() -> str:
    """``jax.devices()[0].device_kind`` (e.g. ``"cpu"``, ``"NVIDIA H100 80GB HBM3"``)."""
    import jax

    return str(jax.devices()[0].device_kind)


def apply_dtype(dtype: str) -> np.dtype:
    """Enable jax x64 mode for ``"float64"`` (must run before arrays are created);
    returns the numpy dtype."""
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
    if dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    return np.dtype(dtype)


# --------------------------------------------------------------------------- reporting


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, type(None), str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):  # numpy / jax arrays
        a = np.asarray(obj)
        return _jsonable(a.item() if a.ndim == 0 else a.tolist())
    return str(obj)


def emit(record: dict[str, Any]) -> str:
    """Print ``record`` as one JSON line (the benchmark's last line of output).

    numpy / jax scalars and arrays become Python numbers / lists, paths become
    strings, NaN and inf become ``null`` (strict JSON). ``record`` must contain
    ``"bench"``. Returns the printed line.
    """
    if "bench" not in record:
        raise KeyError('emit(): the record must contain "bench"')
    line = json.dumps(_jsonable(record), allow_nan=False)
    sys.stderr.flush()
    sys.stdout.flush()
    print(line, flush=True)
    return line


# --------------------------------------------------------------------------- LIGGGHTS peer

_LIGGGHTS_RE = re.compile(
    r"^(?P<case>\S+)\s+(?P<n_spheres>\d+)\s+(?P<n_bodies>\d+)\s+(?P<steps>\d+)\s+"
    r"(?P<wall_s>[-+0-9.eE]+)\s+(?P<us_per_particle_step>[-+0-9.eE]+)(?P<rest>(\s+\S+=\S*)*)\s*$"
)
_LIGGGHTS_KEYS = {
    "cpu_s": ("cpu_s", float),
    "us_cpu": ("us_cpu", float),
    "pair%": ("pair_pct", float),
    "neigh%": ("neigh_pct", float),
    "other%": ("other_pct", float),
    "contacts": ("contacts", int),
    "state": ("state", str),
}


def parse_liggghts_line(line: str) -> dict[str, Any]:
    """Parse one result line of ``run_liggghts.sh``::

        a_spheres 6400 6400 2000 2.429 0.1898 cpu_s=2.44 us_cpu=0.1906 pair%=84.0
            neigh%=0.0 other%=15.9 contacts=14007 state=s2

    into ``dict(case, n_spheres, n_bodies, steps, wall_s, us_per_particle_step,
    cpu_s, us_cpu, pair_pct, neigh_pct, other_pct, contacts, state)``;
    ``us_per_particle_step`` is wall-based, ``us_cpu`` CPU-based. Fields missing
    from older lines (``contacts``, ...) are ``None``. Raises ``ValueError`` for a
    line that is not a result (e.g. ``"c_cubes FAILED (see log)"``).
    """
    m = _LIGGGHTS_RE.match(line.strip())
    if not m:
        raise ValueError(f"not a run_liggghts.sh result line: {line.strip()!r}")
    out: dict[str, Any] = {
        "case": m["case"],
        "n_spheres": int(m["n_spheres"]),
        "n_bodies": int(m["n_bodies"]),
        "steps": int(m["steps"]),
        "wall_s": float(m["wall_s"]),
        "us_per_particle_step": float(m["us_per_particle_step"]),
    }
    out.update({name: None for name, _ in _LIGGGHTS_KEYS.values()})
    for tok in m["rest"].split():
        key, _, val = tok.partition("=")
        if key in _LIGGGHTS_KEYS:
            name, conv = _LIGGGHTS_KEYS[key]
            out[name] = conv(val)
    return out


def run_liggghts(
    case: str,
    steps: int = 2000,
    warm: int = 200,
    *,
    state: str = "s2",
    timeout: float = 900.0,
) -> dict[str, Any] | None:
    """Run the LIGGGHTS peer (``peers/boxfill/run_liggghts.sh STATE steps warm case``).

    Returns ``None`` if ``liggghts`` is not on ``PATH`` (benchmarks then report
    ``"liggghts": "absent"``, see :func:`liggghts_or_absent`), else the parsed
    result line (:func:`parse_liggghts_line`). Logs go to a temporary ``LOGDIR``.
    The script is meant to run from a read-only folder; should that fail, it is
    retried once from a temporary copy of ``peers/boxfill`` (states included). Raises
    ``RuntimeError`` (with the log's tail) if LIGGGHTS fails.
    """
    if shutil.which("liggghts") is None:
        return None
    _check_case(case)
    src = _boxfill_dir()
    with tempfile.TemporaryDirectory(prefix="jaxdem_liggghts_") as tmp:
        tmp = Path(tmp)
        try:
            return _run_liggghts_in(src, case, steps, warm, state, tmp / "logs", timeout)
        except RuntimeError:
            pass  # e.g. the folder must be writable after all: retry once from a copy
        copy = tmp / "boxfill"
        shutil.copytree(src, copy, ignore=shutil.ignore_patterns("results", "perf", "logs"))
        for p in (copy, *copy.rglob("*")):  # copytree keeps the read-only modes
            p.chmod(p.stat().st_mode | (0o700 if p.is_dir() else 0o600))
        return _run_liggghts_in(copy, case, steps, warm, state, tmp / "logs2", timeout)


def _run_liggghts_in(
    folder: Path, case: str, steps: int, warm: int, state: str, logdir: Path, timeout: float
) -> dict[str, Any]:
    logdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, LOGDIR=str(logdir), OMP_NUM_THREADS="1")
    cmd = ["bash", str(folder / "run_liggghts.sh"), state, str(int(steps)), str(int(warm)), case]
    proc = subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=timeout)
    for line in proc.stdout.splitlines():
        if line.split()[:1] == [case]:
            try:
                return parse_liggghts_line(line)
            except ValueError:
                break
    tail = ""
    logs = sorted(logdir.glob(f"bench_{case}_*.out"))
    if logs:
        tail = "\n".join(logs[-1].read_text(errors="replace").splitlines()[-20:])
    raise RuntimeError(
        f"LIGGGHTS run failed ({' '.join(cmd)}, rc={proc.returncode}):\n"
        f"stdout: {proc.stdout.strip()}\nstderr: {proc.stderr.strip()[-2000:]}\nlog tail:\n{tail}"
    )


def liggghts_or_absent(case: str, steps: int = 2000, warm: int = 200, **kw: Any) -> Any:
    """:func:`run_liggghts`, or the string ``"absent"`` when LIGGGHTS is not installed
    (the value benchmarks put under ``"liggghts"`` in their JSON record)."""
    res = run_liggghts(case, steps, warm, **kw)
    return "absent" if res is None else res


# --------------------------------------------------------------------------- CLI


def base_argparser(name: str, description: str | None = None) -> argparse.ArgumentParser:
    """Argument parser with the options every benchmark takes:
    ``--quick`` (small sizes, well under a minute on 2 CPU cores),
    ``--dtype {float32,float64}`` (default float32; see :func:`apply_dtype`),
    ``--repeats N`` (timed repeats, default 5)."""
    p = argparse.ArgumentParser(prog=name, description=description)
    p.add_argument(
        "--quick", action="store_true", help="small sizes: finishes in well under a minute"
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default="float32",
        help="floating-point precision (default: float32)",
    )
    p.add_argument("--repeats", type=int, default=5, help="timed repeats; the median is reported")
    return p
