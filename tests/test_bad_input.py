"""Every public entry point refuses bad input with a jaxdem error naming the argument,
before anything is traced or compiled.

One parametrised sweep: each case calls an entry point with one bad value (negative,
zero, NaN or infinite where meaningless; wrong shapes, lengths and dtypes; unknown
names; empty systems; contradictory options) and checks that a jaxdem error
(:class:`jaxdem.InputError`, :class:`jaxdem.OverlapError`, or a ``FileExistsError``
for an output folder) is raised, that its message matches the pattern given (the
argument's name, and where useful the value), and that JAX traced or compiled
nothing meanwhile (``jax.monitoring`` events).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import shapes
from jaxdem._cli import main as cli_main
from jaxdem.scenarios._driver import run_scenario

_EVENTS: list[str] = []
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/backend_compile_duration")  # fmt: skip
jax.monitoring.register_event_duration_secs_listener(
    lambda name, *a, **k: _EVENTS.append(name) if name in _COMPILE_EVENTS else None
)

S, RHO, K_N = 0.01, 2700.0, 2.827e5
MAT = jd.Material(k_n=K_N, e_n=0.5, mu_s=0.5)
FLOOR = jd.plane((0, 0, 0), (0, 0, 1), MAT)
POS = np.array([[0.0, 0.0, 2 * S], [3 * S, 0.0, 2 * S], [0.0, 3 * S, 2 * S]])
DT = 1e-5


def create(**changes):
    args = dict(positions=POS, radii=S, density=RHO, material=MAT, walls=FLOOR, dt=DT)
    args.update(changes)
    return jd.Simulation.create(args.pop("positions"), args.pop("radii"), **args)


def _sim():
    return create()


CASES = {
    # Simulation.create: arrays
    "empty": (lambda: create(positions=np.zeros((0, 3))), "empty system"),
    "positions 2d": (lambda: create(positions=np.zeros((3, 2))), r"positions .* \(3, 2\)"),
    "positions nan": (lambda: create(positions=POS * np.nan), "positions contains NaN"),
    "positions inf": (lambda: create(positions=POS + np.inf), "positions contains NaN or inf"),
    "positions text": (lambda: create(positions="abc"), "positions"),
    "radii negative": (lambda: create(radii=-S), r"radii must be > 0.*-0\.01"),
    "radii zero": (lambda: create(radii=0.0), "radii must be > 0"),
    "radii nan": (lambda: create(radii=np.nan), "radii contains NaN"),
    "radii length": (lambda: create(radii=[S, S]), r"radii has shape \(2,\), expected \(3,\)"),
    "density negative": (lambda: create(density=-1.0), "density must be > 0"),
    "density inf": (lambda: create(density=np.inf), "density contains NaN or inf"),
    "masses length": (
        lambda: create(density=None, masses=[1.0, 1.0]),
        r"masses has shape \(2,\), expected \(3,\)",
    ),  # fmt: skip
    "masses and density": (lambda: create(masses=1.0), "exactly one of masses"),
    "neither mass": (lambda: create(density=None), "exactly one of masses"),
    "velocities shape": (
        lambda: create(velocities=np.zeros((2, 3))),
        r"velocities has shape \(2, 3\), expected \(3, 3\)",
    ),  # fmt: skip
    "velocities nan": (lambda: create(velocities=np.full((3, 3), np.nan)), "velocities contains"),
    "spins shape": (lambda: create(spins=np.zeros(4)), r"spins has shape \(4,\)"),
    "body ids length": (lambda: create(body_ids=[0, 1]), r"body_ids has shape \(2,\)"),
    "body ids gap": (lambda: create(body_ids=[0, 2, 2]), "body_ids must be the integers 0 .. B-1"),
    "body ids negative": (lambda: create(body_ids=[-1, 0, 0]), "negative ids"),
    "body ids fraction": (lambda: create(body_ids=[0.5, 0, 0]), "body_ids must be integers"),
    "dtype int": (lambda: create(dtype="int32"), "dtype=int32 is not supported"),
    "dtype unknown": (lambda: create(dtype="quad"), "dtype='quad' is not a dtype"),
    # Simulation.create: numbers and choices
    "dt zero": (lambda: create(dt=0.0), "dt must be > 0"),
    "dt negative": (lambda: create(dt=-1e-5), "dt must be > 0"),
    "dt nan": (lambda: create(dt=np.nan), "dt must be finite"),
    "dt text": (lambda: create(dt="fast"), "dt must be a number"),
    "dt unstable": (lambda: create(dt=1e-2), "stability limit"),
    "gravity shape": (lambda: create(gravity=(0, -9.81)), "gravity must be a 3-vector"),
    "gravity nan": (lambda: create(gravity=(0, 0, np.nan)), "gravity contains NaN"),
    "skin negative": (lambda: jd.NeighborSearch(skin=-1e-3), "skin must be >= 0"),
    "skin text": (lambda: jd.NeighborSearch(skin="wide"), "skin must be >= 0"),
    "skin inf": (lambda: create(neighbors=jd.NeighborSearch(skin=np.inf)), "skin must be finite"),
    "capacity zero": (lambda: jd.NeighborSearch(capacity=0), "capacity must be a positive integer"),
    "capacity fraction": (
        lambda: jd.NeighborSearch(capacity=2.5),
        "capacity must be a positive integer",
    ),  # fmt: skip
    "model type": (lambda: create(model="reset"), "model must be a jaxdem.ContactModel"),
    "neighbors type": (
        lambda: create(neighbors={"skin": 1e-3}),
        "neighbors must be a jaxdem.NeighborSearch",
    ),  # fmt: skip
    "model and old keywords": (
        lambda: create(model=jd.ContactModel(), friction="reset"),
        r"both model= and the old keywords friction=; put them into model=jd.ContactModel",
    ),  # fmt: skip
    "material type": (lambda: create(material={"k_n": 1.0}), "material must be a jaxdem.Material"),
    "walls type": (lambda: create(walls=[FLOOR]), "walls must be jaxdem.Walls"),
    "friction name": (
        lambda: jd.ContactModel(friction="sticky"),
        "unknown friction rule 'sticky'.*'cundall'",
    ),  # fmt: skip
    "friction name, old keyword": (
        lambda: create(friction="sticky"),
        "friction='sticky'.*unknown friction rule",
    ),  # fmt: skip
    "onset name": (lambda: jd.ContactModel(onset="late"), "unknown onset 'late'"),
    "rotation name": (lambda: create(rotation="euler"), "rotation='euler'.*'splitting'"),
    "backend name": (
        lambda: jd.NeighborSearch(backend="octree"),
        "unknown neighbour backend 'octree'.*'cell'",
    ),  # fmt: skip
    "gravity method": (lambda: create(self_gravity="magic"), "self_gravity='magic'"),
    "self gravity type": (lambda: create(self_gravity=3), "self_gravity must be"),
    "point masses type": (lambda: create(point_masses=[1.0]), "point_masses must be"),
    "G zero": (lambda: create(G=0.0), "G must be > 0"),
    "softening negative": (lambda: create(softening=-1.0), "softening must be >= 0"),
    "periodic box shape": (lambda: create(periodic_box=(1.0, 1.0)), "periodic_box must be three"),
    "periodic box negative": (lambda: create(periodic_box=(1.0, -1.0, 1.0)), "periodic_box"),
    "aggregates periodic": (
        lambda: create(body_ids=[0, 0, 1], periodic_box=(1.0, 1.0, 1.0)),
        "aggregates .* periodic box",
    ),  # fmt: skip
    "rolling off but used": (
        lambda: create(material=jd.Material(K_N, mu_r=0.1), model=jd.ContactModel(rolling=False)),
        "mu_r is nonzero but the rolling term is switched off",
    ),  # fmt: skip
    # Material
    "k_n negative": (lambda: jd.Material(k_n=-1.0), "k_n must be finite and > 0"),
    "k_n zero": (lambda: jd.Material(k_n=0.0), "k_n must be finite and > 0"),
    "k_n inf": (lambda: jd.Material(k_n=np.inf), "k_n must be finite and > 0"),
    "k_n nan": (lambda: jd.Material(k_n=np.nan), "k_n must be finite and > 0"),
    "e_n zero": (lambda: jd.Material(K_N, e_n=0.0), r"e_n must lie in \(0, 1\]"),
    "e_n above one": (lambda: jd.Material(K_N, e_n=1.5), r"e_n must lie in \(0, 1\]"),
    "mu_s negative": (lambda: jd.Material(K_N, mu_s=-0.1), "mu_s must be finite and >= 0"),
    "mu_r nan": (lambda: jd.Material(K_N, mu_r=np.nan), "mu_r must be finite and >= 0"),
    "beta inf": (lambda: jd.Material(K_N, beta=np.inf), "beta must be finite and >= 0"),
    # walls
    "plane zero normal": (lambda: jd.plane((0, 0, 0), (0, 0, 0), MAT), "normal .* zero length"),
    "plane nan point": (lambda: jd.plane((0, np.nan, 0), (0, 0, 1), MAT), "point"),
    "box inverted": (lambda: jd.box((0, 0, 0), (-1, 1, 1), MAT), "hi > lo"),
    "box shape": (lambda: jd.box((0, 0), (1, 1), MAT), "3-vectors"),
    "oscillating nan": (lambda: FLOOR.oscillating((0, 0, np.nan), 10.0), "amplitude"),
    "oscillating omega": (lambda: FLOOR.oscillating((0, 0, 0.01), -1.0), "omega"),
    # shapes
    "quaternion not unit": (
        lambda: shapes.dumbbell(S).place((0, 0, 0), (1, 0, 0, 1)),
        r"has length 1.41421, not 1",
    ),  # fmt: skip
    "quaternion shape": (lambda: shapes.dumbbell(S).place((0, 0, 0), (1, 0, 0)), "4 components"),
    "shape scale": (lambda: shapes.dumbbell(S).scaled(0.0), "size must be finite and > 0"),
    "shape radii": (lambda: shapes.custom([[0, 0, 0]], [-1.0]), "radi"),
    "shape name": (lambda: shapes.get_shape("blob"), "blob"),
    # gravity
    "Gravity method": (lambda: jd.Gravity(method="magic"), "gravity method 'magic'"),
    "Gravity theta": (lambda: jd.Gravity(theta=1.5), r"theta=...\) must be in \(0, 1\)"),
    "Gravity every": (lambda: jd.Gravity(every=0), r"every=...\) must be an integer >= 1"),
    "point mass negative": (lambda: jd.PointMasses.create([[0, 0, 0]], -1.0), "point masses"),
    "point mass shape": (lambda: jd.PointMasses.create([[0, 0]], 1.0), r"\(P, 3\)"),
    # parameters
    "suggest radius": (lambda: jd.suggest_parameters(-1.0, density=RHO, v_max=1.0), "radius"),
    "suggest regime": (lambda: jd.suggest_parameters(S, density=RHO), "No regime"),
    "check dt": (lambda: jd.check_parameters(MAT, S, 1e-3, dt=np.nan), "dt must be finite"),
    # ensembles, sweeps, calibration
    "stack empty": (lambda: jd.Ensemble.stack([]), "at least one simulation"),
    "replicate scalar": (lambda: jd.Ensemble.replicate(SIM, mu_s=0.3), "mu_s needs one value"),
    "replicate lengths": (
        lambda: jd.Ensemble.replicate(SIM, mu_s=[0.1, 0.2], e_n=[0.5]),
        "one common length",
    ),  # fmt: skip
    "replicate name": (lambda: jd.Ensemble.replicate(SIM, mu_q=[0.1]), "unknown parameter 'mu_q'"),
    "set_param name": (lambda: jd.set_param(SIM.params, "walls.colour", 1.0), "walls.colour"),
    "calibrate empty": (lambda: jd.calibrate(lambda p: p, [1.0], {}), "at least one parameter"),
    "calibrate bounds": (
        lambda: jd.calibrate(lambda p: p["a"], [1.0], {"a": 2.0}, bounds={"a": (0.0, 1.0)}),
        "outside its bounds",
    ),
    "calibrate mode": (
        lambda: jd.calibrate(lambda p: p["a"], [1.0], {"a": 0.5}, mode="magic"),
        "mode must be",
    ),  # fmt: skip
    "calibrate measured": (
        lambda: jd.calibrate(lambda p: p["a"], [np.nan], {"a": 0.5}),
        "measured contains NaN",
    ),  # fmt: skip
    "calibrate sigma": (
        lambda: jd.calibrate(lambda p: p["a"], [1.0], {"a": 0.5}, sigma=0.0),
        "sigma must be > 0",
    ),  # fmt: skip
    "calibrate max_iter": (
        lambda: jd.calibrate(lambda p: p["a"], [1.0], {"a": 0.5}, max_iter=0),
        "max_iter",
    ),  # fmt: skip
    # run / advance
    "run negative": (lambda: SIM.run(-5), "n_steps must be >= 0"),
    "run save_every": (lambda: SIM.run(10, save_every=0), "save_every"),
    "run chunk": (lambda: SIM.run(10, save_every=3, chunk=2), "multiple of chunk"),
    "trajectory every": (lambda: jd.trajectory(SIM, 10, lambda s: s.pos, every=3), "every"),
    "advance checkpoint": (lambda: jd.advance(SIM, 10, checkpoint=0), "checkpoint"),
    # scenarios and the command line
    "scenario name": (lambda: run_scenario("box-fil", None), "unknown scenario 'box-fil'"),
    "scenario setting": (lambda: run_scenario("box-fill", None, colour=1), "no setting"),
    "scenario n": (lambda: run_scenario("box-fill", "/nonexistent/x", n=0), "--n must be >= 1"),
    "scenario shape": (lambda: run_scenario("box-fill", "/nonexistent/x", shape="blob"), "blob"),
    "cli n": (lambda: _cli(["run", "box-fill", "--n", "-5"]), "--n must be >= 1"),
    "cli out and resume": (
        lambda: _cli(["run", "box-fill", "--out", "a", "--resume", "b"]),
        "either --out or --resume",
    ),  # fmt: skip
    "cli resume missing": (
        lambda: _cli(["run", "box-fill", "--resume", "/nonexistent/run"]),
        "no snapshot",
    ),  # fmt: skip
}


class CliError(jd.InputError):
    """What the command line printed when it exited with status 2."""


def _cli(argv):
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli_main(argv + ["--no-progress"] if argv[0] == "run" and len(argv) > 2 else argv)
    if code == 2:
        raise CliError(err.getvalue())
    raise AssertionError(f"exit {code}")


SIM = None


@pytest.fixture(scope="module", autouse=True)
def _simulation():
    global SIM
    SIM = _sim()
    yield
    SIM = None


JAXDEM_ERRORS = (jd.InputError, jd.OverlapError, FileNotFoundError, FileExistsError)


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_refused_before_compiling(case, monkeypatch):
    fn, pattern = CASES[case]
    monkeypatch.chdir("/tmp")
    _EVENTS.clear()
    with pytest.raises(JAXDEM_ERRORS, match=pattern) as err:
        fn()
    assert not isinstance(err.value, AssertionError)
    assert not _EVENTS, f"{case}: JAX traced or compiled {len(_EVENTS)} time(s) first"


def test_sweep_covers_every_public_entry_point():
    """The entry points the issue names each have cases above."""
    names = " ".join(CASES)
    for entry in ("positions", "radii", "dt", "k_n", "plane", "box", "quaternion", "Gravity",
                  "stack", "replicate", "calibrate", "scenario", "cli"):  # fmt: skip
        assert entry in names, entry
    assert math.isfinite(DT)
