"""The scenario interface and its registry of string aliases."""

from __future__ import annotations

import abc
import argparse
import importlib

from .._errors import InputError

__all__ = ["Scenario", "get_scenario", "scenario_names"]

_REGISTRY = {
    "box-fill": "jaxdem.scenarios.box_fill:BoxFill",
    "brazil-nut": "jaxdem.scenarios.brazil_nut:BrazilNut",
    "collapse": "jaxdem.scenarios.collapse:Collapse",
    "spin-up": "jaxdem.scenarios.spin_up:SpinUp",
    "tidal": "jaxdem.scenarios.tidal:Tidal",
}


class Scenario(abc.ABC):
    """A named set-up: builds a simulation, runs it, reports and plots its result."""

    name: str
    description: str

    @staticmethod
    @abc.abstractmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        """Options of this scenario for ``jaxdem run NAME``."""

    def settings(self, **overrides) -> dict:
        """The scenario's default settings (its command-line defaults) with ``overrides``."""
        parser = argparse.ArgumentParser(add_help=False)
        self.add_arguments(parser)
        settings = vars(parser.parse_args([]))
        unknown = set(overrides) - set(settings) - {"dtype"}
        if unknown:
            raise InputError(
                f"scenario {self.name!r} has no setting(s) {sorted(unknown)}; "
                f"its settings are {sorted(settings)}."
            )
        settings.update(overrides)
        return settings

    @abc.abstractmethod
    def validate(self, settings: dict) -> None:
        """Refuse bad settings (:class:`jaxdem.InputError`) before any folder is made or
        anything built."""

    @abc.abstractmethod
    def build(self, settings: dict):
        """The initial :class:`jaxdem.Simulation` for the settings."""

    @abc.abstractmethod
    def summarize(self, sim, settings: dict) -> dict:
        """Headline numbers of the (final) state."""

    @abc.abstractmethod
    def plot(self, series: list[dict], path, settings: dict) -> None:
        """PNG of the headline quantity over the saved snapshots (or over the track,
        for a scenario with checks)."""

    # A scenario with checks (``check_every`` not None) runs in chunks of that
    # many steps; after each the driver appends ``track(sim)`` to the folder's
    # ``track.jsonl`` and stops early once ``finished(track)`` holds.

    def check_every(self, settings: dict) -> int | None:
        """Steps between checks (``None``: no checks; the run takes its steps)."""
        return None

    def track(self, sim, settings: dict) -> dict:
        """Headline numbers of the state at a check (cheap: it runs every check)."""
        return {}

    def finished(self, track: list[dict], settings: dict) -> bool:
        """True when the experiment is over (for example the pile has disrupted)."""
        return False

    def frame_fields(self, sim, settings: dict) -> dict:
        """Extra per-particle fields of the ParaView frames (name -> ``(N,)`` array)."""
        return {}

    def report(self, series: list[dict], settings: dict) -> dict:
        """The experiment's result, added to the summary, from its track (with checks)
        or from the summaries of its snapshots (without)."""
        return {}


def scenario_names() -> list[str]:
    return sorted(_REGISTRY)


def get_scenario(name: str) -> Scenario:
    try:
        target = _REGISTRY[name]
    except KeyError:
        raise InputError(
            f"unknown scenario {name!r}; available: {', '.join(scenario_names())}."
        ) from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)()


def figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """``(fig, axes)`` of a matplotlib ``Figure`` that pyplot does not know.

    A scenario writes its plots to files with it and never touches the
    backend: ``matplotlib.use("Agg")`` in library code would switch a
    notebook's inline backend off for the rest of the session. Save with
    ``fig.savefig``; nothing needs closing.
    """
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    return fig, fig.subplots(nrows, ncols)
