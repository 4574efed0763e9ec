"""File I/O for jaxdem: HDF5 snapshots, ParaView VTP/PVD output, output directories.

Only numpy and h5py are used (no jax). Every writer is atomic: it writes a hidden temp file
``.<name>.<hex>.tmp`` in the destination directory, fsyncs it and ``os.replace``-s it onto the
final name, so a crash leaves the old file or the new one, never a truncated one; on an
exception the temp file is removed. Units are the simulation's own; nothing is converted.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import secrets
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .._errors import InputError

_RESERVED = "_jaxdem_"  # prefix of root attributes used internally by the snapshot format
_JSON_MARKER = _RESERVED + "json_attrs"  # JSON list of attr names stored as JSON strings
_VERSION_ATTR, _IO_VERSION = _RESERVED + "io_version", 1
_OUTPUT_PATTERNS = ("snap_*.h5", "*.vtp", "*.pvd", "*.png", "summary.json", "track.jsonl")
_TMP_RE = re.compile(r"^\.(?P<name>.+)\.[0-9a-f]+\.tmp$")
PathArg = str | os.PathLike


# --------------------------------------------------------------------------- atomic writes
def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def _atomic_target(path: PathArg) -> Iterator[Path]:
    """Yield a new temp path beside ``path``; on success fsync + replace, on error delete."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):
        _fsync_path(path.parent)  # make the rename itself durable


def _atomic_write_bytes(path: PathArg, data: bytes) -> Path:
    with _atomic_target(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


# --------------------------------------------------------------------------- HDF5 snapshots
def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    raise TypeError(f"attribute value of type {type(obj).__name__} is not JSON serializable")


def write_snapshot(path: PathArg, arrays: Mapping[str, Any], attrs: Mapping | None = None) -> Path:
    """Atomically write one HDF5 snapshot file and return its path.

    Args:
        path: destination (conventionally ``snap_<step>.h5``); its directory must exist.
        arrays: name -> array-like (numpy, jax, ...); each becomes one dataset with exactly its
            shape and dtype (float32 stays float32, bool stays bool), so a resumed run is
            bit-identical. ``/`` in a name makes groups (``"history/slip"``). No str arrays.
        attrs: name -> value, stored as root attributes: ``bool``/``int``/``float``/``str``,
            numpy scalars and 0-/1-D numeric arrays natively; ``dict``/``list``/``tuple``/
            ``None`` as a JSON string (decoded again on read). ``_jaxdem_*`` is reserved.
    """
    prepared: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype.kind in "OUT":
            raise TypeError(f"array {name!r}: dtype {arr.dtype} cannot be stored in a snapshot")
        if not name or any(part == "" for part in name.strip("/").split("/")):
            raise InputError(f"invalid dataset name {name!r}")
        prepared[name] = arr
    native: dict[str, Any] = {}
    json_names: list[str] = []
    for name, value in (attrs or {}).items():
        if name.startswith(_RESERVED):
            raise InputError(f"attribute names starting with {_RESERVED!r} are reserved: {name!r}")
        if value is None or isinstance(value, dict | list | tuple):
            native[name] = json.dumps(value, sort_keys=True, default=_json_default)
            json_names.append(name)
        elif isinstance(value, str | bool | int | float | np.generic | np.ndarray):
            if isinstance(value, np.ndarray) and (value.ndim > 1 or value.dtype.kind in "OUT"):
                msg = f"shape {value.shape} dtype {value.dtype}; use `arrays` for it"
                raise InputError(f"attribute {name!r}: not a scalar or 1-D numeric array ({msg})")
            native[name] = value
        else:
            raise TypeError(f"attribute {name!r}: unsupported type {type(value).__name__}")
    with _atomic_target(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for name, arr in prepared.items():
                f.create_dataset(name, data=arr)
            for name, value in native.items():
                f.attrs[name] = value
            f.attrs[_VERSION_ATTR] = _IO_VERSION
            f.attrs[_JSON_MARKER] = json.dumps(sorted(json_names))
            f.flush()
    return Path(path)


def read_snapshot(path: PathArg) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`write_snapshot`.

    Returns ``(arrays, attrs)``: ``arrays`` maps dataset paths (``"a/b"`` for grouped ones)
    to numpy arrays of the stored shape and dtype (0-d datasets -> 0-d arrays). In ``attrs``
    numeric/bool scalars are Python ``int``/``float``/``bool`` (values exact), 1-D arrays keep
    their dtype, and JSON-stored values (dict, list, None) are decoded.
    """
    arrays: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                arrays[name] = np.asarray(obj[()])

        f.visititems(visit)
    return arrays, read_snapshot_attrs(path)


def read_snapshot_attrs(path: PathArg) -> dict[str, Any]:
    """The attributes of a snapshot (as :func:`read_snapshot`), without reading its arrays."""
    with h5py.File(path, "r") as f:
        raw = dict(f.attrs.items())
    json_names = set(json.loads(raw.get(_JSON_MARKER, "[]")))
    attrs: dict[str, Any] = {}
    for name, value in raw.items():
        if name.startswith(_RESERVED):
            continue
        if name in json_names:
            attrs[name] = json.loads(value)
        else:
            attrs[name] = value.item() if isinstance(value, np.generic) else value
    return attrs


def remove_stale_temporaries(directory: PathArg) -> list[str]:
    """Delete the temp files that interrupted atomic writes left in ``directory``.

    Only ``.<jaxdem output name>.<hex>.tmp`` files (those :func:`_atomic_target`
    creates) are removed; returns their names.
    """
    removed = []
    for entry in Path(directory).iterdir():
        m = _TMP_RE.match(entry.name)
        if m and entry.is_file() and any(Path(m.group("name")).match(p) for p in _OUTPUT_PATTERNS):
            entry.unlink()
            removed.append(entry.name)
    return removed


def list_snapshots(directory: PathArg, pattern: str = "snap_*.h5") -> list[Path]:
    """Files in ``directory`` matching ``pattern``, sorted by the last integer in the name.

    ``snap_9.h5`` sorts before ``snap_10.h5`` (numeric, not lexical). Files whose name holds
    no integer are skipped. Raises ``FileNotFoundError`` if ``directory`` does not exist.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"snapshot directory {str(directory)!r} does not exist")
    found = [(p, re.findall(r"\d+", p.stem)) for p in directory.glob(pattern) if p.is_file()]
    return [p for _, _, p in sorted((int(d[-1]), p.name, p) for p, d in found if d)]


def latest_snapshot(directory: PathArg, pattern: str = "snap_*.h5") -> Path | None:
    """The snapshot with the largest step number in ``directory``, or None if there is none."""
    snaps = list_snapshots(directory, pattern)
    return snaps[-1] if snaps else None


# --------------------------------------------------------------------------- ParaView output
_VTK_NAMES = ("Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")
_VTK_TYPES = {t.lower(): t for t in (*_VTK_NAMES, "Float32", "Float64")}  # numpy name -> VTK


def _data_array(parent: ET.Element, name: str, arr: np.ndarray, ncomp: int) -> None:
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)
    if arr.dtype.name not in _VTK_TYPES:
        raise TypeError(f"VTK array {name!r}: unsupported dtype {arr.dtype}")
    payload = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).tobytes()
    header = np.array([len(payload)], dtype="<u8").tobytes()
    attrib = {"type": _VTK_TYPES[arr.dtype.name], "Name": name, "format": "binary"}
    el = ET.SubElement(parent, "DataArray", attrib, NumberOfComponents=str(ncomp))
    el.text = base64.b64encode(header + payload).decode("ascii")


def _xml_bytes(root: ET.Element) -> bytes:
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


def write_vtp(path: PathArg, positions: Any, point_data: Mapping | None = None) -> Path:
    """Atomically write particles as a VTK XML PolyData file (``.vtp``) for ParaView.

    Args:
        path: destination ``.vtp`` file.
        positions: ``(N, 3)`` (or ``(N, 2)``, padded with z = 0) particle centres. float32
            and float64 are written as-is; other dtypes as Float64.
        point_data: name -> per-particle array, ``(N,)`` scalars or ``(N, k)`` k-component
            vectors (e.g. ``"velocity"`` ``(N, 3)``). Int8..UInt64, Float32, Float64 keep
            their VTK type (``int32`` -> ``Int32``, ...); bool is written as UInt8.

    Each particle is one point and one vertex cell (``Verts`` connectivity/offsets, Int64).
    Encoding: every ``DataArray`` is ``format="binary"`` inline, i.e. base64 of
    ``[UInt64 byte count][little-endian raw data]`` (``header_type="UInt64"``, no
    compression), so the file is plain valid XML.

    Radius convention: pass radii as ``point_data["radius"]`` (also made the active scalar).
    In ParaView apply *Glyph*: Glyph Type = Sphere, Scale Array = ``radius``, Scale Factor = 2
    (the default Sphere glyph has radius 0.5), Glyph Mode = All Points.
    """
    pos = np.asarray(positions)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise InputError(f"positions must have shape (N, 3) or (N, 2), got {pos.shape}")
    if pos.dtype not in (np.float32, np.float64):
        pos = pos.astype(np.float64)
    if pos.shape[1] == 2:
        pos = np.concatenate([pos, np.zeros((pos.shape[0], 1), pos.dtype)], axis=1)
    n = pos.shape[0]
    root = ET.Element("VTKFile", type="PolyData", version="1.0", byte_order="LittleEndian")
    root.set("header_type", "UInt64")
    piece = ET.SubElement(ET.SubElement(root, "PolyData"), "Piece", NumberOfPoints=str(n))
    for kind in ("Verts", "Lines", "Strips", "Polys"):
        piece.set(f"NumberOf{kind}", str(n if kind == "Verts" else 0))
    pdata = ET.SubElement(piece, "PointData")
    for name, value in (point_data or {}).items():
        arr = np.asarray(value)
        if arr.ndim not in (1, 2) or arr.shape[0] != n:
            raise InputError(
                f"point_data {name!r}: expected shape ({n},) or ({n}, k), got {arr.shape}"
            )
        _data_array(pdata, name, arr, 1 if arr.ndim == 1 else arr.shape[1])
    if "radius" in (point_data or {}):
        pdata.set("Scalars", "radius")
    _data_array(ET.SubElement(piece, "Points"), "Points", pos, 3)
    verts = ET.SubElement(piece, "Verts")
    _data_array(verts, "connectivity", np.arange(n, dtype=np.int64), 1)
    _data_array(verts, "offsets", np.arange(1, n + 1, dtype=np.int64), 1)
    return _atomic_write_bytes(path, _xml_bytes(root))


def write_pvd(path: PathArg, entries: Sequence[tuple[float, str]]) -> Path:
    """Atomically write a ParaView collection (``.pvd``) describing a time series.

    ``entries`` is a sequence of ``(time, filename)``; ``filename`` (e.g. ``"snap_10.vtp"``)
    is relative to the directory of ``path``. Times are written with ``repr`` (exact).
    Opening the ``.pvd`` in ParaView loads all files with the time slider set up.
    """
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for time, filename in entries:
        attrib = {"timestep": repr(float(time)), "group": "", "part": "0"}
        ET.SubElement(coll, "DataSet", attrib, file=Path(filename).as_posix())
    return _atomic_write_bytes(path, _xml_bytes(root))


# --------------------------------------------------------------------------- output dirs
def _is_jaxdem_output(entry: Path) -> bool:
    if not (entry.is_file() or entry.is_symlink()):
        return False
    m = _TMP_RE.match(entry.name)  # leftover temp file of one of our atomic writes
    name = Path(m.group("name") if m else entry.name)
    return any(name.match(p) for p in _OUTPUT_PATTERNS)


def prepare_output_dir(path: PathArg, *, overwrite: bool = False) -> Path:
    """Create the output directory ``path`` (with parents) and return it as a Path.

    An existing empty directory is accepted. A non-empty one raises ``FileExistsError``
    unless ``overwrite=True``; then only jaxdem outputs (``snap_*.h5``, ``*.vtp``, ``*.pvd``,
    ``*.png``, ``summary.json``, a scenario's ``track.jsonl`` and leftover
    ``.<one of those>.<hex>.tmp``) are deleted, and
    if anything else is present nothing is deleted and ``FileExistsError`` is raised.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output path '{out}' is not a directory; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    entries = sorted(out.iterdir())
    if not entries:
        return out
    if not overwrite:
        raise FileExistsError(
            f"output directory '{out}' already exists and is not empty ({len(entries)} "
            f"entries). Choose a new --out directory, pass --overwrite to replace its jaxdem "
            f"outputs, or use --resume {out} to continue from its latest snapshot."
        )
    foreign = [e.name for e in entries if not _is_jaxdem_output(e)]
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise FileExistsError(
            f"refusing to --overwrite '{out}': it contains {len(foreign)} file(s) that are "
            f"not jaxdem outputs ({shown}). Remove them yourself or choose a new --out."
        )
    for e in entries:
        e.unlink()
    return out
