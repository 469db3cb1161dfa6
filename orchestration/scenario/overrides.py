"""``--set key=value`` overrides of a scenario: parsed as TOML values, applied by dotted key."""

from __future__ import annotations

import tomllib
from typing import Any

from controller_service.scenario_tables import ScenarioError

__all__ = ["parse_override", "apply_overrides", "set_dotted"]


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key=value`` of ``--set``; the value is read as a TOML value, else a string."""
    if "=" not in text:
        raise ScenarioError("--set", text, text, "key=value")
    key, _, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not key:
        raise ScenarioError("--set", text, text, "a dotted scenario key before '='")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return key, parsed


def apply_overrides(texts: list[str]) -> dict[str, Any]:
    """Parse a list of ``key=value`` strings into an ordered mapping."""
    return dict(parse_override(t) for t in texts)


def set_dotted(data: dict, key: str, value: Any, source: str = "--set") -> None:
    """Set ``data[a][b]... = value`` for the dotted ``key`` ``a.b...``, making missing tables."""
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise ScenarioError(source, ".".join(parts[: i + 1]), child, "a table")
        node = child
    node[parts[-1]] = value
