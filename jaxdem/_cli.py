"""The ``jaxdem`` command line: ``jaxdem run SCENARIO [options]``.

Kept import-light: jax is only imported once a run starts, so ``--help``
answers at once.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from .scenarios import get_scenario, scenario_names


def enable_compilation_cache() -> None:
    """Use JAX's persistent compilation cache (``$JAXDEM_CACHE`` or ~/.cache/jaxdem).

    ``JAXDEM_CACHE=off`` leaves it off.
    """
    import jax

    path = os.environ.get("JAXDEM_CACHE", os.path.expanduser("~/.cache/jaxdem/jax"))
    if path.strip().lower() == "off":
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxdem", description="jaxdem: differentiable discrete element method in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario into an output folder")
    scen = run.add_subparsers(dest="scenario", required=True, metavar="SCENARIO")
    for name in scenario_names():
        scenario = get_scenario(name)
        p = scen.add_parser(name, help=scenario.description, description=scenario.description)
        p.add_argument("--out", default=None, help=f"output folder (default: out-{name})")
        p.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR")
        p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
        p.add_argument("--save-every", type=int, default=None, help="steps between snapshots")
        p.add_argument("--no-vtk", action="store_true", help="skip ParaView frames")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
        scenario.add_arguments(p)
    return parser


def _given(argv) -> set[str]:
    """The options written on the command line (not left at their defaults)."""
    parser = _parser()

    def suppress(p):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    suppress(sub)
            elif action.dest != "help":
                action.default = argparse.SUPPRESS

    suppress(parser)
    return set(vars(parser.parse_args(argv)))


_DRIVER_OPTIONS = {"command", "scenario", "out", "resume", "overwrite", "save_every", "no_vtk",
                   "no_progress"}  # fmt: skip


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    if args.command != "run":
        return 2
    settings = {k: v for k, v in vars(args).items() if k not in _DRIVER_OPTIONS}
    if args.resume is not None and args.out is not None:
        print("jaxdem: give either --out or --resume, not both.", file=sys.stderr)
        return 2
    dtype = args.dtype
    save_every = args.save_every
    try:
        if args.resume is not None:
            # A resumed run keeps everything it was started with: its precision is read
            # from the folder (before JAX starts), and an option given now that
            # contradicts a stored one is refused by run_scenario, naming both values.
            from pathlib import Path

            from .scenarios._driver import resumed_settings, stored_run

            directory = Path(args.resume)
            stored = stored_run(directory, args.scenario)
            given = _given(argv)
            settings = {k: v for k, v in settings.items() if k in given}
            resumed_settings(directory, stored, settings, save_every)  # contradictions
            dtype = stored["settings"].get("dtype", "float32")
        import jax

        if dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        enable_compilation_cache()
        from .scenarios._driver import run_scenario

        summary = run_scenario(
            args.scenario,
            args.out,
            resume=args.resume,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            save_every=save_every,
            vtk=not args.no_vtk,
            **settings,
        )
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"jaxdem: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
