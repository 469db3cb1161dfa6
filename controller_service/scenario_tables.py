"""The controller's tables of a scenario file: ``[robot]``, ``[reference]`` and ``[controller]``.

Two sides read them: the orchestrator's scenario (``orchestration.scenario``), which adds the
tables of the run (simulation, noise, disturbance, plant, ...), and ``wmr-controller --ros2
--scenario FILE``, which needs a law, the robot's geometry and the reference, and nothing of the
master. Their defaults (``WMR-SPEC.md`` §9), the error type of a scenario file and the generic
checks both sides apply live here, once.

An error names the file, the dotted key, what it got and what was expected::

    scenarios/bad.toml: robot.l: got -0.5, expected a number > 0
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .robot import RobotGeometry

__all__ = [
    "ScenarioError", "is_number", "read_toml", "merge_defaults", "check_number",
    "ROBOT_DEFAULTS", "REFERENCE_DEFAULTS", "CONTROLLER_DEFAULTS", "ControllerTables", "load_controller_tables",
]

_PAPER_GEOMETRY = RobotGeometry()

#: ``[robot]``: geometry (RobotGeometry's defaults) and the initial state. Source of each: paper (P) or ours (O).
ROBOT_DEFAULTS: dict[str, float] = {
    "l": _PAPER_GEOMETRY.l,               # O: not given by the paper
    "delta": _PAPER_GEOMETRY.delta,       # O: not given by the paper
    "phi_max": _PAPER_GEOMETRY.phi_max,   # O: Assumption 4, above max φ_d = 1.37
    "x0": -2.0,                           # P
    "y0": -1.0,                           # P
    "theta0": math.atan(math.pi),         # P
    "phi0": 0.0,                          # P
}
#: ``[reference]``: P, x_d = t, y_d = sin(πt).
REFERENCE_DEFAULTS: dict[str, Any] = {"kind": "sinusoid"}
#: ``[controller]``: P, the gains default to the paper's, per law.
CONTROLLER_DEFAULTS: dict[str, Any] = {"kind": "hc", "gains": {}}


class ScenarioError(ValueError):
    """A scenario that cannot run; the message reads ``FILE: key: got X, expected Y``."""

    def __init__(self, source: str, key: str, got: Any, expected: str) -> None:
        self.source, self.key = source, key
        super().__init__(f"{source}: {key}: got {_show(got)}, expected {expected}")

    @classmethod
    def from_message(cls, source: str, message: str) -> "ScenarioError":
        """Wrap another validator's message, which already names its key (``key: got …``)."""
        err = cls.__new__(cls)
        err.source, err.key = source, message.partition(":")[0]
        ValueError.__init__(err, f"{source}: {message}")
        return err


def _show(value: Any) -> str:
    return "a table" if isinstance(value, dict) else repr(value)


def is_number(value: Any) -> bool:
    """A finite int or float, not a bool (TOML values a scenario may give as numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def read_toml(path: Path, error: type[ScenarioError] = ScenarioError) -> dict:
    """Read a TOML file; an unreadable file or invalid TOML raises ``error`` naming the file."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise error(source, "file", str(path), f"a readable TOML file ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(source, "file", "invalid TOML", f"valid TOML ({exc})") from None


def merge_defaults(defaults: Mapping, raw: Any, source: str, prefix: str = "", *,
                   open_tables: Collection[str] = ()) -> dict:
    """``defaults`` overlaid with ``raw``; an unknown key is an error except in ``open_tables``.

    ``open_tables`` are dotted names of tables whose keys are free-form here and checked by their
    owner (a law's gains, a reference's parameters).
    """
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, prefix.rstrip(".") or "scenario", raw, "a table")
    out = copy.deepcopy(dict(defaults))
    open_table = prefix.rstrip(".") in open_tables
    for key, value in raw.items():
        dotted = f"{prefix}{key}"
        if key not in defaults and not open_table:
            raise ScenarioError(source, dotted, value, f"a known key (one of: {', '.join(defaults) or 'none'})")
        default = defaults.get(key)
        out[key] = (merge_defaults(default, value, source, dotted + ".", open_tables=open_tables)
                    if isinstance(default, dict) else value)
    return out


def check_number(data: dict, section: str, key: str, source: str, *, low: float | None = None,
                 high: float | None = None, low_open: bool = True, high_open: bool = True,
                 integer: bool = False) -> None:
    """Check ``data[section][key]`` is a number (an integer) in the range; store it as float (int)."""
    value = data[section][key]
    dotted = f"{section}.{key}"
    what = ("an integer" if integer else "a number") + _range_text(low, high, low_open, high_open)
    if integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(source, dotted, value, what)
    elif not is_number(value):
        raise ScenarioError(source, dotted, value, what)
    bad_low = low is not None and (value <= low if low_open else value < low)
    bad_high = high is not None and (value >= high if high_open else value > high)
    if bad_low or bad_high:
        raise ScenarioError(source, dotted, value, what)
    data[section][key] = value if integer else float(value)


def _range_text(low, high, low_open, high_open) -> str:
    if low is not None and high is not None:
        return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f" {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f" {'<' if high_open else '<='} {high:g}"
    return ""


def validate_robot(data: dict, source: str) -> None:
    """Check ``data["robot"]``: geometry as :class:`RobotGeometry` takes it, and |φ0| ≤ φ_max."""
    for key in ("x0", "y0", "theta0", "phi0"):
        check_number(data, "robot", key, source)
    check_number(data, "robot", "l", source, low=0.0)
    check_number(data, "robot", "phi_max", source, low=0.0, high=math.pi / 2)
    check_number(data, "robot", "delta", source)
    robot = data["robot"]
    if robot["delta"] == 0.0:
        raise ScenarioError(source, "robot.delta", 0.0, "a non-zero look-ahead distance")
    if abs(robot["phi0"]) > robot["phi_max"]:
        raise ScenarioError(source, "robot.phi0", robot["phi0"], f"|phi0| <= robot.phi_max = {robot['phi_max']:g}")


def geometry_of(data: Mapping) -> RobotGeometry:
    """The :class:`RobotGeometry` of a checked ``[robot]`` table."""
    robot = data["robot"]
    return RobotGeometry(l=robot["l"], delta=robot["delta"], phi_max=robot["phi_max"])


def reference_of(data: Mapping, source: str, base_dir: Path):
    """The reference of ``data["reference"]`` (a new object), or ScenarioError naming the key."""
    from .references import REFERENCE_KINDS, TrajectoryError, make_reference

    table = data["reference"]
    if not isinstance(table, Mapping):
        raise ScenarioError(source, "reference", table, "a table")
    kind = table.get("kind", REFERENCE_DEFAULTS["kind"])
    if kind not in REFERENCE_KINDS:
        raise ScenarioError(source, "reference.kind", kind, "one of " + ", ".join(repr(k) for k in REFERENCE_KINDS))
    try:
        return make_reference(kind, {k: v for k, v in table.items() if k != "kind"}, base_dir=base_dir)
    except TrajectoryError as exc:
        raise ScenarioError.from_message(source, str(exc)) from None


@dataclass(frozen=True)
class ControllerTables:
    """The controller's part of a scenario file, checked: what a controller host needs of it."""

    kind: str
    gains: dict = field(default_factory=dict)
    geometry: RobotGeometry = field(default_factory=RobotGeometry)
    reference_table: dict = field(default_factory=lambda: dict(REFERENCE_DEFAULTS))
    source: str = "<scenario>"
    base_dir: Path = Path(".")

    def reference(self):
        """The reference trajectory of the ``[reference]`` table (a new object each call)."""
        return reference_of({"reference": self.reference_table}, self.source, self.base_dir)


_TABLES = {"robot": ROBOT_DEFAULTS, "reference": REFERENCE_DEFAULTS, "controller": CONTROLLER_DEFAULTS}


def load_controller_tables(path: str | Path) -> ControllerTables:
    """Read ``[robot]``, ``[reference]`` and ``[controller]`` of a scenario file and check them.

    The file's other tables belong to the run (``orchestration.scenario`` checks them) and are
    not read here. The law's gains are checked where the law is built (``laws.make_law``).

    Raises
    ------
    ScenarioError
        An unreadable file, invalid TOML, an unknown key in these tables, or a bad value.
    """
    path = Path(path)
    source = str(path)
    raw = read_toml(path)
    data = merge_defaults(_TABLES, {name: raw[name] for name in _TABLES if name in raw}, source,
                          open_tables=("controller.gains", "reference"))
    validate_robot(data, source)
    base_dir = path.parent
    reference_of(data, source, base_dir)   # checked now, not at the first sample
    controller = data["controller"]
    if not isinstance(controller["kind"], str):
        raise ScenarioError(source, "controller.kind", controller["kind"], "a law's name")
    if not isinstance(controller["gains"], Mapping):
        raise ScenarioError(source, "controller.gains", controller["gains"], "a table of gains")
    return ControllerTables(kind=controller["kind"], gains=dict(controller["gains"]), geometry=geometry_of(data),
                            reference_table=dict(data["reference"]), source=source, base_dir=base_dir)
