"""Tests for benchmarks/_common.py (the helpers every benchmark script shares)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "_common.py"


def _load(path=_PATH, name="_jaxdem_bench_common"):
    """The benchmark module at ``path`` (its folder on sys.path while it imports ``_common``)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    sys.path.insert(0, str(path.parent))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(path.parent))
    return mod


bc = _load()

DUMP = """ITEM: TIMESTEP
1234
ITEM: NUMBER OF ATOMS
3
ITEM: BOX BOUNDS ff ff ff
0 0.1
-0.05 0.05
0 0.65
ITEM: ATOMS id x y z vx vy vz
3 0.3 0.03 0.003 -1.0 -2.0 -3.0
1 0.1 0.01 0.001 1.0 2.0 3.0
2 0.2 0.02 0.002 1e-6 -2.5e-07 0
"""

LINE = (
    "a_spheres 6400 6400 2000 2.429 0.1898 cpu_s=2.44 us_cpu=0.1906 pair%=84.0 "
    "neigh%=0.0 other%=15.9 contacts=14007 state=s2"
)


def test_import_does_not_need_jax():
    src = _PATH.read_text()
    top = [ln for ln in src.splitlines() if ln.startswith(("import ", "from "))]
    assert not any("jax" in ln for ln in top), top


def test_read_tiny_dump(tmp_path):
    p = tmp_path / "tiny.dump"
    p.write_text(DUMP)
    d = bc.read_liggghts_dump(p)
    assert d["timestep"] == 1234
    np.testing.assert_array_equal(d["ids"], [1, 2, 3])
    assert d["positions"].shape == (3, 3) and d["positions"].dtype == np.float64
    np.testing.assert_allclose(d["positions"][:, 0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(d["positions"][2], [0.3, 0.03, 0.003])
    np.testing.assert_allclose(d["velocities"][0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(d["velocities"][1], [1e-6, -2.5e-7, 0.0])
    np.testing.assert_allclose(d["box_lo"], [0.0, -0.05, 0.0])
    np.testing.assert_allclose(d["box_hi"], [0.1, 0.05, 0.65])


def test_read_dump_reordered_columns_no_velocity(tmp_path):
    lines = DUMP.splitlines()
    lines[8] = "ITEM: ATOMS x y z id"
    lines[9:] = ["0.5 0.6 0.7 2", "0.1 0.2 0.3 1"]
    lines[3] = "2"
    p = tmp_path / "r.dump"
    p.write_text("\n".join(lines) + "\n")
    d = bc.read_liggghts_dump(p)
    np.testing.assert_array_equal(d["ids"], [1, 2])
    np.testing.assert_allclose(d["positions"], [[0.1, 0.2, 0.3], [0.5, 0.6, 0.7]])
    np.testing.assert_array_equal(d["velocities"], np.zeros((2, 3)))


def test_read_dump_rejects_garbage(tmp_path):
    p = tmp_path / "bad.dump"
    p.write_text("hello\n" * 12)
    with pytest.raises(ValueError):
        bc.read_liggghts_dump(p)
    p.write_text(DUMP.replace("NUMBER OF ATOMS\n3", "NUMBER OF ATOMS\n5"))
    with pytest.raises(ValueError):
        bc.read_liggghts_dump(p)


def test_read_real_a_spheres_state():
    try:
        path = bc.boxfill_state_path("a_spheres")
    except FileNotFoundError as e:
        pytest.skip(str(e))
    d = bc.read_liggghts_dump(path)
    assert d["positions"].shape == (6400, 3)
    assert d["velocities"].shape == (6400, 3)
    np.testing.assert_array_equal(d["ids"], np.arange(1, 6401))
    assert np.all(d["positions"][:, 2] > 0)
    # settled: everything inside the 10 cm box, resting on or above the floor
    assert np.all(d["positions"] >= d["box_lo"]) and np.all(d["positions"] <= d["box_hi"])
    assert d["positions"][:, 2].min() >= bc.BOXFILL_RADIUS * 0.99


def test_boxfill_state_path_env(tmp_path, monkeypatch):
    states = tmp_path / "peers" / "boxfill" / "liggghts" / "states"
    states.mkdir(parents=True)
    (states / "c_cubes_s2.dump").write_text(DUMP)
    monkeypatch.setenv("JAXDEM_SHARED", str(tmp_path))
    assert bc.boxfill_state_path("c_cubes") == states / "c_cubes_s2.dump"
    assert bc.shared_dir() == tmp_path
    with pytest.raises(FileNotFoundError, match="d_tetra_s2.dump"):
        bc.boxfill_state_path("d_tetra")
    with pytest.raises(ValueError):
        bc.boxfill_state_path("e_blobs")
    monkeypatch.setenv("JAXDEM_SHARED", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="JAXDEM_SHARED"):
        bc.shared_dir()


def test_emit_last_line_is_json(capsys):
    print("a human-readable table")
    rec = {
        "bench": "demo",
        "n": np.int64(6400),
        "x": np.float32(0.25),
        "ok": np.bool_(True),
        "arr": np.arange(3),
        "bad": float("nan"),
        "path": Path("/tmp/x"),
    }
    bc.emit(rec)
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0] == "a human-readable table"
    parsed = json.loads(out[-1])
    assert parsed == {
        "bench": "demo",
        "n": 6400,
        "x": 0.25,
        "ok": True,
        "arr": [0, 1, 2],
        "bad": None,
        "path": "/tmp/x",
    }
    with pytest.raises(KeyError):
        bc.emit({"no_bench": 1})


def test_parse_liggghts_line():
    r = bc.parse_liggghts_line(LINE + "\n")
    assert r == {
        "case": "a_spheres",
        "n_spheres": 6400,
        "n_bodies": 6400,
        "steps": 2000,
        "wall_s": 2.429,
        "us_per_particle_step": 0.1898,
        "cpu_s": 2.44,
        "us_cpu": 0.1906,
        "pair_pct": 84.0,
        "neigh_pct": 0.0,
        "other_pct": 15.9,
        "contacts": 14007,
        "state": "s2",
    }
    old = bc.parse_liggghts_line(
        "c_cubes 6400 800 2000 3.712 0.2900 cpu_s=2.27 us_cpu=0.1773 pair%=40.8 "
        "neigh%=0.0 other%=58.8 state=s2"
    )
    assert old["n_bodies"] == 800 and old["contacts"] is None and old["us_cpu"] == 0.1773
    with pytest.raises(ValueError):
        bc.parse_liggghts_line("c_cubes FAILED (see log)")


def test_run_liggghts_absent(monkeypatch):
    monkeypatch.setattr(bc.shutil, "which", lambda name: None)
    assert bc.run_liggghts("a_spheres") is None
    assert bc.liggghts_or_absent("a_spheres") == "absent"


@pytest.mark.skipif(shutil.which("liggghts") is None, reason="liggghts not installed")
def test_run_liggghts_short():
    try:
        bc.boxfill_state_path("c_cubes")
    except FileNotFoundError as e:
        pytest.skip(str(e))
    r = bc.run_liggghts("c_cubes", steps=50, warm=10)
    assert r["case"] == "c_cubes" and r["steps"] == 50
    assert r["n_spheres"] == 6400 and r["n_bodies"] == 800
    assert r["wall_s"] > 0 and r["contacts"] > 0


def test_time_fn_and_misc():
    import jax.numpy as jnp

    calls = []

    def fn():
        calls.append(1)
        return jnp.ones(4) * 2.0

    t = bc.time_fn(fn, repeats=3, warmup=2)
    assert len(calls) == 5
    assert len(t["times_s"]) == 3 and t["compile_s"] >= 0
    assert min(t["times_s"]) <= t["median_s"] <= max(t["times_s"])
    with pytest.raises(ValueError):
        bc.time_fn(fn, warmup=0)
    assert bc.peak_rss_mb() > 1.0
    assert isinstance(bc.device_kind(), str) and bc.device_kind()


def test_base_argparser():
    p = bc.base_argparser("demo")
    a = p.parse_args([])
    assert (a.quick, a.dtype, a.repeats) == (False, "float32", 5)
    a = p.parse_args(["--quick", "--dtype", "float64", "--repeats", "2"])
    assert (a.quick, a.dtype, a.repeats) == (True, "float64", 2)
    with pytest.raises(SystemExit):
        p.parse_args(["--dtype", "float16"])


def _load_brazil_nut():
    return _load(_PATH.parent / "brazil_nut.py", "_jaxdem_bench_bn")


def test_shaken_bed_box_stl_is_an_open_box():
    """Five faces of two triangles each: the floor z = 0 and four sides; no lid."""
    text = _load_brazil_nut()._box_stl(0.03, 0.1)
    v = np.array([[float(x) for x in line.split()[1:]] for line in text.splitlines()
                  if line.startswith("vertex")])  # fmt: skip
    assert text.count("facet normal") == 10 and v.shape == (30, 3)
    assert v.min() == 0.0 and v[:, :2].max() == 0.03 and v[:, 2].max() == 0.1
    tris = v.reshape(10, 3, 3)
    assert sum(np.all(t[:, 2] == 0.0) for t in tris) == 2  # the floor
    assert not any(np.all(t[:, 2] == 0.1) for t in tris)  # open top


@pytest.mark.skipif(shutil.which("liggghts") is None, reason="LIGGGHTS is not installed")
def test_liggghts_shakes_a_small_bed_and_keeps_it():
    import jaxdem as jd

    bn = _load_brazil_nut()
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    mat = jd.Material(k_n=2e3, mu_s=1.0)
    sim = jd.Simulation.create(
        0.004 + 0.0055 * g, 0.0025, density=2700.0, material=mat, gravity=(0, 0, -9.8),
        walls=jd.box((0, 0, 0), (0.03, 0.03, 1.0), mat, open_top=True), dt=2e-6,
    )  # fmt: skip
    settings = {"k_n": 2e3, "dt": 2e-6, "amplitude": 0.01, "omega": 54.2}
    out = bn.liggghts_shaken(sim, settings, 2000, 0.03)
    assert out["n_spheres"] == out["atoms_at_end"] == 27 and out["steps"] == 2000
    assert out["us_per_particle_step"] > 0
