"""Scenarios: the typed description of one co-simulation run, loaded from TOML and validated.

- :mod:`.model`: :class:`Scenario` and :data:`DEFAULTS`, every default of ``WMR-SPEC.md`` §9;
- :mod:`.loading`: :func:`load_scenario` (a file) and :func:`scenario_from_dict` (a table);
- :mod:`.overrides`: ``--set key=value``;
- :mod:`.validation`: every key's type and range, checked before anything runs.

An error names the file, the dotted key, what it got and what was expected::

    scenarios/bad.toml: simulation.step: got -0.001, expected a number > 0
"""

from controller_service.scenario_tables import ScenarioError, is_number, read_toml

from .loading import load_scenario, scenario_from_dict
from .model import CHANNELS, DEFAULTS, PAPER_DISTURBANCE, Scenario
from .overrides import apply_overrides, parse_override

__all__ = [
    "ScenarioError", "Scenario", "DEFAULTS", "PAPER_DISTURBANCE", "CHANNELS",
    "load_scenario", "scenario_from_dict", "parse_override", "apply_overrides", "is_number", "read_toml",
]
