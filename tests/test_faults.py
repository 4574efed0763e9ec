"""Faults a long run must survive: a resume keeps every setting, a kill while writing a
snapshot loses nothing, a full disk stops cleanly, a non-finite state is named."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.io import files as _io
from jaxdem.scenarios._driver import run_scenario

SMALL = dict(n=60, steps=300, spacing=0.012, progress=False, save_every=100)
CLI = [sys.executable, "-m", "jaxdem._cli", "run", "box-fill"]
SMALL_CLI = ["--n", "60", "--spacing", "0.012", "--save-every", "100", "--no-progress"]


def _same_snapshots(a_dir, b_dir, step):
    a, _ = _io.read_snapshot(a_dir / f"snap_{step:08d}.h5")
    b, _ = _io.read_snapshot(b_dir / f"snap_{step:08d}.h5")
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        assert np.array_equal(a[key], b[key]), key


def _cli(*args, cwd):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow  # three command-line runs: 30 s
def test_cli_resume_keeps_float64_and_refuses_contradictions(tmp_path, x64):
    """Started in float64, resumed with the README's command (no --dtype): it goes on
    in float64 (before: float32, 2e-5 m off) and equals the uninterrupted run bit for
    bit; an option that contradicts the stored run is refused, naming both values."""
    part = tmp_path / "part"
    first = _cli(*SMALL_CLI, "--steps", "200", "--dtype", "float64", "--out", str(part),
                 cwd=tmp_path)  # fmt: skip
    assert first.returncode == 0, first.stderr
    second = _cli("--resume", str(part), "--steps", "300", cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert "truncated" not in second.stderr
    full = tmp_path / "full"
    run_scenario("box-fill", full, **SMALL, dtype="float64")
    _same_snapshots(full, part, 300)
    arrays, _ = _io.read_snapshot(part / "snap_00000300.h5")
    assert arrays["state/pos"].dtype == np.float64
    for option, stored in (("--dtype", "float64"), ("--n", "60"), ("--seed", "0")):
        value = {"--dtype": "float32", "--n": "100", "--seed": "3"}[option]
        res = _cli("--resume", str(part), "--steps", "400", option, value, cwd=tmp_path)
        assert res.returncode == 2
        assert f"{option} {value} contradicts" in res.stderr, res.stderr
        assert f"started with {option} {stored}" in res.stderr, res.stderr
    assert not (part / "snap_00000400.h5").exists()


@pytest.mark.slow  # a killed subprocess run and two more: 30 s
def test_kill_while_writing_a_snapshot_loses_nothing(tmp_path):
    """SIGKILL while the snapshot of step 200 is being written (its temp file is
    complete but not yet renamed): snapshots 0 and 100 stay readable, no snapshot
    200 appears, and --resume removes the stale temp file and continues from step
    100 to the uninterrupted result, bit for bit."""
    part = tmp_path / "part"
    script = textwrap.dedent(f"""
        import sys, time
        from jaxdem.io import files as _io
        from jaxdem.scenarios._driver import run_scenario
        fsync = _io._fsync_path
        def hang(path):
            if "snap_00000200" in str(path) and str(path).endswith(".tmp"):
                print("WRITING", flush=True)
                time.sleep(600)
            fsync(path)
        _io._fsync_path = hang
        run_scenario("box-fill", {str(part)!r}, **{SMALL!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=tmp_path)  # fmt: skip
    try:
        for line in proc.stdout:
            if line.strip() == "WRITING":
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.wait(timeout=120)
    assert proc.returncode == -signal.SIGKILL
    names = {p.name for p in part.iterdir()}
    assert {"snap_00000000.h5", "snap_00000100.h5"} <= names
    assert "snap_00000200.h5" not in names
    stale = [n for n in names if n.startswith(".snap_00000200.h5.") and n.endswith(".tmp")]
    assert stale, names
    _io.read_snapshot(part / "snap_00000100.h5")  # readable
    run_scenario("box-fill", None, resume=part, steps=300, progress=False)
    assert not [n for n in os.listdir(part) if n.endswith(".tmp")]
    full = tmp_path / "full"
    run_scenario("box-fill", full, **SMALL)
    _same_snapshots(full, part, 300)


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_full_disk_stops_with_a_clear_error_and_keeps_earlier_snapshots(tmp_path, monkeypatch):
    out = tmp_path / "run"
    write = _io.write_snapshot

    def full_disk(path, arrays, attrs=None):
        if "snap_00000200" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(path, arrays, attrs)

    monkeypatch.setattr(_io, "write_snapshot", full_disk)
    with pytest.raises(jd.OutputError, match="No space left on device") as err:
        run_scenario("box-fill", out, **SMALL)
    message = str(err.value)
    assert "step 200" in message and "snap_00000100.h5" in message and "--resume" in message
    for step in (0, 100):
        _io.read_snapshot(out / f"snap_{step:08d}.h5")
    assert not [n for n in os.listdir(out) if n.endswith(".tmp")]
    monkeypatch.setattr(_io, "write_snapshot", write)  # space freed: resume finishes
    run_scenario("box-fill", None, resume=out, steps=300, progress=False)
    assert (out / "snap_00000300.h5").exists()


S, RHO, K_N = 0.01, 2700.0, 2.827e5


def _pair_and_bystander(walls=None):
    mat = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5)
    pos = [[0.0, 0.0, 0.1], [1.98 * S, 0.0, 0.1], [0.5, 0.5, 0.1]]
    tau = float(jd.contact_duration(K_N, 0.5, 0.5 * 4 / 3 * np.pi * RHO * S**3))
    return jd.Simulation.create(pos, S, density=RHO, material=mat, dt=tau / 50, walls=walls)


def test_nonfinite_state_names_step_particles_and_force():
    """k_n set to NaN after creation: the run stops at the first step, naming the two
    touching particles, the pair force as the origin and their contact; the last
    finite state comes with the error."""
    sim = _pair_and_bystander()
    sim = jd.Simulation(sim.state, jd.set_param(sim.params, "material.k_n", np.nan), sim.system)
    with pytest.raises(jd.NonFiniteError) as err:
        sim.run(200, chunk=100, progress=False)
    message = str(err.value)
    assert "after step 0" in message, message
    assert "2 particle(s) [0, 1]" in message, message
    assert "contact force from particle pairs" in message, message
    assert "closest neighbour is particle 1" in message, message
    good = err.value.simulation
    assert int(good.state.step_count) == 0 and np.isfinite(np.asarray(good.state.vel)).all()


def test_nonfinite_wall_force_is_named():
    mat = jd.Material(k_n=K_N, e_n=0.5)
    floor = jd.plane((0, 0, 0.1 - 0.99 * S), (0, 0, 1), mat)  # sphere 0 touches it
    sim = _pair_and_bystander(walls=floor)
    params = jd.set_param(sim.params, "walls.material.e_n", np.nan)
    sim = jd.Simulation(sim.state, params, sim.system)
    with pytest.raises(jd.NonFiniteError, match="contact force from walls"):
        sim.run(100, progress=False)


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_advance_raises_on_overflow_and_on_nan_unless_told_not_to():
    """advance keeps its capacities: a pair list of one slot overflows when a second
    pair comes near. By default that raises (as a NaN state does); throw=False
    returns the state with its overflow flag set."""
    mat = jd.Material(k_n=K_N, e_n=0.5)
    pos = [[0.0, 0.0, 0.0], [2.1 * S, 0.0, 0.0], [4.2 * S, 0.0, 0.0]]  # gaps of 1 mm
    vel = [[1.0, 0, 0], [0.0, 0, 0], [-1.0, 0, 0]]
    tau = float(jd.contact_duration(K_N, 0.5, 0.5 * 4 / 3 * np.pi * RHO * S**3))
    search = jd.NeighborSearch(skin=0.05 * S, backend="brute")
    sim = jd.Simulation.create(pos, S, density=RHO, velocities=vel, material=mat, dt=tau / 50,
                               neighbors=search)  # fmt: skip
    cfg = sim.system.neighbors
    import dataclasses

    small = sim.with_neighbor_config(dataclasses.replace(cfg, capacity=1, pair_capacity=1))
    with pytest.raises(Exception, match="neighbour list overflowed"):
        jax.block_until_ready(jd.advance(small, 400).state.pos)
    out = jd.advance(small, 400, throw=False)
    assert bool(out.state.nbrs.overflow)
    bad = jd.Simulation(sim.state, jd.set_param(sim.params, "dt", np.nan), sim.system)
    with pytest.raises(Exception, match="NaN or infinite"):
        jax.block_until_ready(jd.advance(bad, 10).state.pos)
    with pytest.raises(Exception, match="NaN or infinite"):
        jax.block_until_ready(jd.trajectory(bad, 10, _height)[1])
    assert not np.isfinite(np.asarray(jd.advance(bad, 10, throw=False).state.pos)).all()


def _height(state):
    return state.pos[:, 2]


def _fast_cloud():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = 3.0 * (grid - grid.mean(0)) + rng.uniform(-0.3, 0.3, grid.shape)
    vel = 0.05 * rng.normal(size=pos.shape)
    return jd.Simulation.create(
        pos, 1.0, masses=1.0, velocities=vel, material=jd.Material(k_n=2e4, e_n=0.5),
        dt=1e-3, G=1.0, self_gravity=jd.Gravity(method="fast", margin=0.01),
    )  # fmt: skip


@pytest.mark.slow  # the default suite must stay under 10 min cold; runs in the slow job
def test_resume_with_the_gravity_tree_is_bit_for_bit(tmp_path):
    """The tree's plan is not stored in snapshots; the driver rebuilds it after every
    snapshot, as a resume does, so the resumed run equals the uninterrupted one (before:
    the uninterrupted run kept a plan built earlier, and the two parted)."""
    full = _fast_cloud().run(600, save_every=200, writer=jd.Output(tmp_path / "a"),
                             progress=False)  # fmt: skip
    _fast_cloud().run(400, save_every=200, writer=jd.Output(tmp_path / "b"), progress=False)
    back, _ = jd.resume(tmp_path / "b")
    assert int(back.state.step_count) == 400
    back = back.run(200, save_every=200, writer=jd.Output(tmp_path / "b", resume=True),
                    progress=False)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(back.state.pos), np.asarray(full.state.pos))
    np.testing.assert_array_equal(np.asarray(back.state.vel), np.asarray(full.state.vel))


def _fake_run_folder(tmp_path, dtype="float64"):
    """A folder whose one snapshot holds only the run's metadata (no arrays)."""
    folder = tmp_path / "run"
    folder.mkdir()
    settings = {"n": 60, "seed": 0, "dtype": dtype, "steps": 200, "spacing": 0.012}
    attrs = {
        "scenario": {"name": "box-fill", "settings": settings, "save_every": 100},
        "jaxdem": {"format": "jaxdem-snapshot-1", "dtype": dtype},
    }
    _io.write_snapshot(folder / "snap_00000200.h5", {}, attrs)
    return folder


def test_resume_refuses_contradicting_options_before_starting(tmp_path, capsys):
    from jaxdem._cli import main

    folder = _fake_run_folder(tmp_path)
    code = main(["run", "box-fill", "--resume", str(folder), "--dtype", "float32", "--n", "60"])
    err = capsys.readouterr().err
    assert code == 2 and "--dtype float32 contradicts" in err and "--dtype float64" in err
    code = main(["run", "box-fill", "--resume", str(folder), "--save-every", "50"])
    assert code == 2 and "--save-every 50 contradicts" in capsys.readouterr().err


def test_float64_snapshot_is_not_truncated_to_float32(tmp_path):
    folder = _fake_run_folder(tmp_path)
    if jax.config.read("jax_enable_x64"):
        pytest.skip("x64 is on in this process")
    with pytest.raises(jd.InputError, match="holds a float64 simulation but JAX's 64-bit"):
        jd.resume(folder)
