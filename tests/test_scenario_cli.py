"""The front door: the ``jaxdem`` command, the box-fill scenario, output folders, resume."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxdem import _io
from jaxdem._scenarios._driver import run_scenario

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
