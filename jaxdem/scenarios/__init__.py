"""Ready-made scenarios, looked up by name (``jaxdem run NAME``)."""

from __future__ import annotations

from ._base import Scenario as Scenario
from ._base import get_scenario as get_scenario
from ._base import scenario_names as scenario_names
