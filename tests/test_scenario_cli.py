"""The front door: the ``jaxdem`` command, the box-fill scenario, output folders, resume."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxdem.io import files as _io
from jaxdem.scenarios._driver import run_scenario

SMALL = dict(n=60, steps=300, spacing=0.012, progress=False, save_every=100)


def test_help_is_fast_and_imports_no_jax_md():
    t = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "jaxdem._cli", "run", "box-fill", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--resume" in out.stdout and "--out" in out.stdout
    assert time.perf_counter() - t < 3.0
    code = "import sys, jaxdem; jaxdem.Simulation; print('jax_md' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"


def test_box_fill_writes_its_folder(tmp_path):
    out = tmp_path / "bf"
    summary = run_scenario("box-fill", out, **SMALL)
    assert summary["steps"] == 300 and summary["n_spheres"] == 60
    names = {p.name for p in out.iterdir()}
    assert {"box-fill.png", "particles.pvd", "summary.json"} <= names
    assert {f"snap_{k:08d}.h5" for k in (0, 100, 200, 300)} <= names
    assert json.loads((out / "summary.json").read_text())["steps"] == 300
    # Spheres fell: the lattice sank under gravity and nothing left the box.
    arrays, _ = _io.read_snapshot(out / "snap_00000300.h5")
    pos = arrays["state/pos"]
    assert np.all((pos[:, :2] > 0) & (pos[:, :2] < 0.1))


def test_existing_output_is_never_overwritten(tmp_path):
    out = tmp_path / "bf"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="bf"):
        run_scenario("box-fill", out, **SMALL)
    assert (out / "precious.txt").read_text() == "keep me"


def test_unknown_scenario_names_the_choices():
    with pytest.raises(ValueError, match="box-fill"):
        run_scenario("box-fil", None)


def test_resume_reproduces_the_uninterrupted_run_bit_for_bit(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    run_scenario("box-fill", full, **SMALL)
    run_scenario("box-fill", part, **{**SMALL, "steps": 200})
    run_scenario("box-fill", None, resume=part, steps=300, progress=False)
    a, _ = _io.read_snapshot(full / "snap_00000300.h5")
    b, _ = _io.read_snapshot(part / "snap_00000300.h5")
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key


def test_cli_reports_bad_input_clearly(tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    (out / "data.txt").write_text("x")
    res = subprocess.run(
        [sys.executable, "-m", "jaxdem._cli", "run", "box-fill", "--out", str(out), "--n", "5"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2
    assert str(out) in res.stderr and "--overwrite" in res.stderr


# the mix holds dumbbells too; the pure-dumbbell fill runs in the slow job
@pytest.mark.parametrize("shape", [pytest.param("dumbbell", marks=pytest.mark.slow), "mixed"])
def test_box_fill_with_aggregates(tmp_path, shape):
    summary = run_scenario(
        "box-fill", tmp_path / shape, n=120, shape=shape, steps=300, progress=False, save_every=150
    )
    assert summary["shape"] == shape and summary["n_spheres"] == 120
    assert summary["n_grains"] == (60 if shape == "dumbbell" else 120 // 5 // 2 + 6 + 6 + 6 + 3)
    arrays, _ = _io.read_snapshot(tmp_path / shape / "snap_00000300.h5")
    pos = arrays["state/pos"]
    assert np.all((pos[:, :2] > 0) & (pos[:, :2] < 0.1))


def test_aggregate_cloud_has_no_overlaps_and_fits_the_box():
    from jaxdem import shapes as _shapes
    from jaxdem.scenarios.box_fill import BoxFill, cloud, grain_counts

    assert grain_counts("mixed", 6400) == {
        "dumbbell": 640, "diamond": 320, "tetrahedron": 320, "rod": 320, "cube": 160
    }  # fmt: skip
    pos, body = BoxFill.grains("rod", 200, seed=1)
    assert pos.shape == (200, 3) and np.array_equal(np.bincount(body), np.full(50, 4))
    r = 0.0025
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    other = body[:, None] != body[None]
    assert d[other].min() >= 2 * r  # members of different grains never overlap
    same = (body[:, None] == body[None]) & ~np.eye(200, dtype=bool)
    assert np.isclose(d[same].min(), 2 * r)  # rigid rods: touching neighbours
    assert np.all(pos[:, :2] >= r) and np.all(pos[:, :2] <= 0.1 - r) and pos[:, 2].min() >= r
    with pytest.raises(ValueError, match="does not fit"):
        cloud([_shapes.rod(0.02)], box=0.1)
    with pytest.raises(ValueError, match="too small"):
        grain_counts("cube", 7)


def test_collapse_scenario_reports_the_pile(tmp_path, x64):
    summary = run_scenario(
        "collapse", tmp_path / "c", n=40, steps=300, progress=False, vtk=False, dtype="float64"
    )
    assert summary["n_spheres"] == 40 and summary["steps"] % summary["gravity_every"] == 0
    names = {p.name for p in (tmp_path / "c").iterdir()}
    assert {"collapse.png", "summary.json"} <= names
    for key in ("bulk_radius_m", "bulk_density_kg_m3", "packing_fraction", "total_energy_J"):
        assert np.isfinite(summary[key])
    # an isolated cloud at rest: no net momentum appears
    assert max(abs(p) for p in summary["momentum_kg_m_s"]) < 1e-6 * summary["n_spheres"] * 1.4e9


def test_pile_properties_of_a_uniform_ball():
    from jaxdem.scenarios.collapse import pile_properties

    rng = np.random.default_rng(0)
    u = rng.normal(size=(20000, 3))
    pos = (
        100.0 * rng.uniform(size=20000)[:, None] ** (1 / 3) * u / np.linalg.norm(u, axis=1)[:, None]
    )
    props = pile_properties(pos, np.full(20000, 1e-6), np.ones(20000), density=1.0)
    assert abs(props["bulk_radius_m"] / 100.0 - 1) < 0.01 and props["bound_fraction"] == 1.0


def test_scenario_plots_leave_the_matplotlib_backend_alone(tmp_path):
    """A scenario writes its PNG without matplotlib.use: a notebook keeps its inline plots."""
    import matplotlib

    from jaxdem.scenarios import get_scenario

    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        scenario = get_scenario("box-fill")
        series = [
            {"time_s": t, "kinetic_energy_J": 1e-3 / (1 + t), "bed_height_m": 0.05}
            for t in (0.0, 0.1, 0.2)
        ]
        scenario.plot(series, tmp_path / "p.png", scenario.settings())
        assert matplotlib.get_backend() == "svg"
        assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    finally:
        matplotlib.use(before)


def test_compilation_cache_off_leaves_jax_alone(monkeypatch):
    """JAXDEM_CACHE=off: enable_compilation_cache does not touch JAX's cache settings."""
    import jax

    from jaxdem._cli import enable_compilation_cache

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAXDEM_CACHE", "off")
    enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == before
