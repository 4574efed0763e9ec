"""Tests for jaxdem.io.files (HDF5 snapshots, VTP/PVD writers, output directories)."""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from jaxdem.io.files import (
    latest_snapshot,
    list_snapshots,
    prepare_output_dir,
    read_snapshot,
    write_pvd,
    write_snapshot,
    write_vtp,
)

VTK_TO_NP = {"Float32": "<f4", "Float64": "<f8", "Int32": "<i4", "Int64": "<i8", "UInt8": "u1"}


def _arrays():
    rng = np.random.default_rng(0)
    return {
        "pos": rng.standard_normal((5, 3)).astype(np.float32),
        "vel": rng.standard_normal((5, 3)),
        "active": np.array([True, False, True, True, False]),
        "species": np.arange(5, dtype=np.int32),
        "step": np.int64(42),
        "empty": np.zeros((0, 3), np.float32),
        "history/slip": rng.standard_normal((4, 3)).astype(np.float32),
        "history/deep/pairs": np.arange(8, dtype=np.int64).reshape(4, 2),
    }


def test_snapshot_roundtrip_dtypes_groups_attrs(tmp_path):
    arrays = _arrays()
    arrays["weird"] = np.array([np.nan, -0.0, np.inf, 1e-45], np.float32)
    attrs = {
        "time": 0.125, "steps": 7, "flag": True, "name": "héllo", "dt32": np.float32(1e-3),
        "box": np.array([1.0, 2.0, 3.0]), "ids": np.array([1, 2], np.int32),
        "config": {"k": 1.5, "nested": {"mu": [0.1, 0.2], "on": False}, "np": np.int64(3)},
        "tags": ["a", "b"], "nothing": None,
    }  # fmt: skip
    path = write_snapshot(tmp_path / "snap_1.h5", arrays, attrs)
    assert path == tmp_path / "snap_1.h5"
    out, out_attrs = read_snapshot(path)
    assert set(out) == set(arrays)
    for k, v in arrays.items():
        got = out[k]
        assert isinstance(got, np.ndarray)
        assert got.dtype == np.asarray(v).dtype and got.shape == np.shape(v), k
        assert got.tobytes() == np.asarray(v).tobytes(), k  # bit-identical, NaN included
    assert out_attrs["time"] == 0.125 and isinstance(out_attrs["time"], float)
    assert out_attrs["steps"] == 7 and isinstance(out_attrs["steps"], int)
    assert out_attrs["flag"] is True
    assert out_attrs["name"] == "héllo"
    assert np.float32(out_attrs["dt32"]) == np.float32(1e-3)
    np.testing.assert_array_equal(out_attrs["box"], attrs["box"])
    assert out_attrs["ids"].dtype == np.int32
    assert out_attrs["config"] == {"k": 1.5, "nested": {"mu": [0.1, 0.2], "on": False}, "np": 3}
    assert out_attrs["tags"] == ["a", "b"] and out_attrs["nothing"] is None
    assert set(out_attrs) == set(attrs)  # internal markers are not exposed


def test_json_string_attr_is_not_decoded(tmp_path):
    """A plain str that happens to look like JSON must come back as the same str."""
    write_snapshot(tmp_path / "s.h5", {}, {"s": '{"a": 1}'})
    _, attrs = read_snapshot(tmp_path / "s.h5")
    assert attrs == {"s": '{"a": 1}'}


def test_snapshot_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        write_snapshot(tmp_path / "a.h5", {}, {"_jaxdem_x": 1})
    with pytest.raises(ValueError, match="1-D"):
        write_snapshot(tmp_path / "a.h5", {}, {"m": np.eye(2)})
    with pytest.raises(TypeError):
        write_snapshot(tmp_path / "a.h5", {"s": np.array(["x"])})
    with pytest.raises(ValueError):
        write_snapshot(tmp_path / "a.h5", {"a//b": np.zeros(2)})
    assert list(tmp_path.iterdir()) == []


def test_snapshot_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "snap_3.h5"
    write_snapshot(path, {"x": np.arange(3.0)}, {"time": 1.0})
    before = path.read_bytes()

    original = h5py.Group.create_dataset
    calls = {"n": 0}

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full (simulated)")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", flaky)
    with pytest.raises(OSError, match="simulated"):
        write_snapshot(path, _arrays(), {"time": 2.0})
    assert calls["n"] == 2
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["snap_3.h5"]

    monkeypatch.setattr(h5py.Group, "create_dataset", original)
    write_snapshot(path, {"x": np.arange(4.0)}, {"time": 2.0})
    arrays, attrs = read_snapshot(path)
    assert arrays["x"].shape == (4,) and attrs["time"] == 2.0
    assert [p.name for p in tmp_path.iterdir()] == ["snap_3.h5"]


def test_list_and_latest_snapshot_numeric_order(tmp_path):
    with pytest.raises(FileNotFoundError):
        list_snapshots(tmp_path / "missing")
    assert latest_snapshot(tmp_path) is None
    for step in (10, 9, 2, 100):
        write_snapshot(tmp_path / f"snap_{step}.h5", {"step": np.int64(step)})
    (tmp_path / "snap_final.h5").write_bytes(b"")  # no integer: ignored
    (tmp_path / "other_500.h5").write_bytes(b"")  # does not match the pattern
    (tmp_path / ".snap_200.h5.abc.tmp").write_bytes(b"")  # a crashed temp file
    names = [p.name for p in list_snapshots(tmp_path)]
    assert names == ["snap_2.h5", "snap_9.h5", "snap_10.h5", "snap_100.h5"]
    assert latest_snapshot(tmp_path) == tmp_path / "snap_100.h5"
    (tmp_path / "snap_100.h5").unlink()
    assert latest_snapshot(tmp_path).name == "snap_10.h5"


def _decode(el: ET.Element) -> np.ndarray:
    assert el.get("format") == "binary"
    raw = base64.b64decode(el.text.strip())
    nbytes = int(np.frombuffer(raw[:8], "<u8")[0])
    assert len(raw) == 8 + nbytes
    arr = np.frombuffer(raw[8:], VTK_TO_NP[el.get("type")])
    ncomp = int(el.get("NumberOfComponents", "1"))
    return arr.reshape(-1, ncomp) if ncomp > 1 else arr


@pytest.mark.parametrize("pos_dtype", [np.float32, np.float64])
def test_vtp_payload_roundtrip(tmp_path, pos_dtype):
    rng = np.random.default_rng(1)
    n = 7
    pos = rng.standard_normal((n, 3)).astype(pos_dtype)
    data = {
        "radius": rng.uniform(0.5, 1.0, n).astype(np.float32),
        "velocity": rng.standard_normal((n, 3)),
        "species": np.arange(n, dtype=np.int32),
        "cluster": np.arange(n, dtype=np.int64) * 3,
        "active": np.ones(n, bool),
    }
    path = write_vtp(tmp_path / "snap_0.vtp", pos, data)
    root = ET.parse(path).getroot()
    assert root.get("type") == "PolyData" and root.get("header_type") == "UInt64"
    assert root.get("byte_order") == "LittleEndian"
    piece = root.find("PolyData/Piece")
    assert piece.get("NumberOfPoints") == str(n) and piece.get("NumberOfVerts") == str(n)
    points = piece.find("Points/DataArray")
    assert points.get("type") == ("Float32" if pos_dtype == np.float32 else "Float64")
    np.testing.assert_array_equal(_decode(points), pos)
    arrays = {el.get("Name"): el for el in piece.find("PointData")}
    assert piece.find("PointData").get("Scalars") == "radius"
    assert set(arrays) == set(data)
    expected_types = {
        "radius": "Float32",
        "velocity": "Float64",
        "species": "Int32",
        "cluster": "Int64",
        "active": "UInt8",
    }
    for name, value in data.items():
        assert arrays[name].get("type") == expected_types[name]
        np.testing.assert_array_equal(_decode(arrays[name]), value)
    verts = {el.get("Name"): _decode(el) for el in piece.find("Verts")}
    np.testing.assert_array_equal(verts["connectivity"], np.arange(n))
    np.testing.assert_array_equal(verts["offsets"], np.arange(1, n + 1))
    assert [p.name for p in tmp_path.iterdir()] == ["snap_0.vtp"]


def test_vtp_empty_2d_and_errors(tmp_path):
    root = ET.parse(write_vtp(tmp_path / "e.vtp", np.zeros((0, 3)))).getroot()
    assert _decode(root.find("PolyData/Piece/Points/DataArray")).shape == (0, 3)
    root = ET.parse(write_vtp(tmp_path / "p.vtp", np.ones((2, 2), np.float32))).getroot()
    np.testing.assert_array_equal(
        _decode(root.find("PolyData/Piece/Points/DataArray")), [[1, 1, 0], [1, 1, 0]]
    )
    with pytest.raises(ValueError):
        write_vtp(tmp_path / "bad.vtp", np.zeros((3, 3)), {"radius": np.ones(2)})
    with pytest.raises(ValueError):
        write_vtp(tmp_path / "bad.vtp", np.zeros(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.vtp", "p.vtp"]


def test_pvd_lists_entries(tmp_path):
    entries = [(0.0, "snap_0.vtp"), (0.1, "snap_10.vtp"), (1 / 3, "sub/snap_20.vtp")]
    path = write_pvd(tmp_path / "series.pvd", entries)
    root = ET.parse(path).getroot()
    assert root.get("type") == "Collection"
    got = [(float(d.get("timestep")), d.get("file")) for d in root.iter("DataSet")]
    assert got == entries


def test_prepare_output_dir(tmp_path):
    new = tmp_path / "a" / "b"
    assert prepare_output_dir(new) == new and new.is_dir()
    assert prepare_output_dir(new) == new  # empty existing dir is fine
    (new / "snap_0.h5").write_bytes(b"x")
    with pytest.raises(FileExistsError) as exc:
        prepare_output_dir(new)
    msg = str(exc.value)
    assert str(new) in msg and "--overwrite" in msg and "--resume" in msg and "--out" in msg
    assert (new / "snap_0.h5").exists()  # nothing deleted

    for name in (
        "snap_10.h5",
        "x.vtp",
        "series.pvd",
        "plot.png",
        "summary.json",
        "track.jsonl",  # a scenario's check-by-check track (jaxdem.scenarios._driver.TRACK)
        ".track.jsonl.0a1b.tmp",
        ".snap_11.h5.0a1b.tmp",
    ):
        (new / name).write_bytes(b"x")
    assert prepare_output_dir(new, overwrite=True) == new
    assert list(new.iterdir()) == []

    (new / "snap_0.h5").write_bytes(b"x")
    (new / "notes.txt").write_bytes(b"mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        prepare_output_dir(new, overwrite=True)
    assert sorted(p.name for p in new.iterdir()) == ["notes.txt", "snap_0.h5"]

    afile = tmp_path / "file"
    afile.write_bytes(b"")
    with pytest.raises(FileExistsError, match="not a directory"):
        prepare_output_dir(afile)
