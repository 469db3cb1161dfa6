"""Loading a scenario: a TOML file or a table, merged with the defaults, overridden, validated."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from controller_service.scenario_tables import ScenarioError, merge_defaults, read_toml

from .model import DEFAULTS, Scenario
from .overrides import set_dotted
from .validation import OPEN_TABLES, validate

__all__ = ["load_scenario", "scenario_from_dict"]


def load_scenario(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Load, merge with the defaults, apply ``--set`` overrides, and validate a scenario file.

    Raises
    ------
    ScenarioError
        For a missing or unreadable file, invalid TOML, an unknown key, a wrong type or an
        out-of-range value; the message names the file and the key.
    """
    path = Path(path)
    source = str(path)
    raw = read_toml(path)
    for key, value in (overrides or {}).items():
        set_dotted(raw, key, value, source=source)
    return scenario_from_dict(raw, source=source, base_dir=path.parent)


def scenario_from_dict(raw: Mapping[str, Any], *, source: str = "<scenario>",
                       base_dir: Path | str = ".", overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Validate a (partial) scenario table against the schema and fill in the defaults.

    ``overrides`` (dotted keys, as ``--set``) are applied to a copy of ``raw`` first; ``base_dir``
    is where relative file names in the table (``reference.file``) are looked up.
    """
    if overrides:
        if not isinstance(raw, Mapping):
            raise ScenarioError(source, "scenario", raw, "a table")
        raw = copy.deepcopy(dict(raw))
        for key, value in overrides.items():
            set_dotted(raw, key, value, source=source)
    data = merge_defaults(DEFAULTS, raw, source, open_tables=OPEN_TABLES)
    validate(data, source, Path(base_dir))
    return Scenario(data=data, source=source, base_dir=Path(base_dir))
