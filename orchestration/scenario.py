"""Scenarios: the typed description of one co-simulation run, loaded from TOML and validated.

Every default of ``WMR-SPEC.md`` §9 lives here, in ``DEFAULTS``, and nowhere else. A scenario
file only states what differs from the defaults. Validation happens before anything runs; an
error names the file, the dotted key, what it got and what was expected::

    scenarios/bad.toml: simulation.step: got -0.001, expected a number > 0
"""

from __future__ import annotations

import copy
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller_service.design import DEFAULT_EPSILON, DEFAULT_GAMMA, DEFAULT_RHO
from controller_service.laws import ControlLaw, GainError, is_builtin, resolve_law
from controller_service.robot import RobotGeometry

from .faults import FAULT_DEFAULTS

__all__ = [
    "ScenarioError", "Scenario", "DEFAULTS", "PAPER_DISTURBANCE", "CHANNELS",
    "load_scenario", "scenario_from_dict", "parse_override", "apply_overrides", "is_number", "read_toml",
]

CHANNELS = ("x", "y", "theta", "phi")

#: The paper's disturbance of case C2 (spec §1) as per-channel sinusoid profiles:
#: d1 = 0.1 + 0.1 sin 2t, d2 = −0.1 − 0.1 cos 2t = −0.1 + 0.1 sin(2t − π/2), d3 = 0.1, d4 = −0.1.
PAPER_DISTURBANCE = {
    "d1": {"bias": 0.1, "amp": 0.1, "omega": 2.0, "phase": 0.0},
    "d2": {"bias": -0.1, "amp": 0.1, "omega": 2.0, "phase": -math.pi / 2},
    "d3": {"bias": 0.1, "amp": 0.0, "omega": 0.0, "phase": 0.0},
    "d4": {"bias": -0.1, "amp": 0.0, "omega": 0.0, "phase": 0.0},
}

_ZERO_PROFILE = {"bias": 0.0, "amp": 0.0, "omega": 0.0, "phase": 0.0}

#: Every default in one place (spec §9). Source of each: paper (P) or ours (O).
DEFAULTS: dict[str, Any] = {
    "name": "",
    "description": "",
    "simulation": {
        "duration": 20.0,        # O: fits Table I's ISV magnitudes
        "step": 1e-3,            # P: ode4 at 1 ms
        "mode": "lockstep",      # O
        "seed": 0,               # O
        "fmi": 2,                # O: FMI version of the plant FMU
    },
    "robot": {
        "l": 0.5,                # O: not given by the paper
        "delta": 0.3,            # O: not given by the paper
        "phi_max": 1.45,         # O: Assumption 4, above max φ_d = 1.37
        "x0": -2.0,              # P
        "y0": -1.0,              # P
        "theta0": math.atan(math.pi),  # P
        "phi0": 0.0,             # P
    },
    "reference": {"kind": "sinusoid"},   # P: x_d = t, y_d = sin(πt)
    "disturbance": {
        "kind": "none",          # "none" | "paper" | "sinusoid" (per channel d1…d4 tables)
        "step_time": None,       # a step added to d from this time on (s) ...
        "step_value": [0.0, 0.0, 0.0, 0.0],   # ... of this size per channel
    },
    "noise": {
        "kind": "none",          # "none" | "band_limited" (Simulink's block) | "gaussian"
        "power": 1e-4,           # P: noise power per channel (band_limited)
        "sample_time": 1e-3,     # P: 1 ms
        "std": 0.0,              # gaussian: standard deviation per channel
    },
    "controller": {"kind": "hc", "gains": {}},   # P: gains default to the paper's, per law
    # O: the paper gives no γ, ρ, ε; these are the design check's (`wmr-cosim design`)
    "metrics": {"gamma": DEFAULT_GAMMA, "rho": DEFAULT_RHO, "epsilon": DEFAULT_EPSILON},
    "realtime": {
        "watchdog": 0.02,        # O: a command older than this (s) is stale
        "on_stale": "stop",      # "stop" (safe stop, v = 0) | "hold" the last command
        "priority": 0,           # O: SCHED_FIFO priority of the loop, 0 = normal (docs/realtime.md)
        "cpu": [],               # O: CPUs of every thread of the run, [] = any
        "lock_memory": True,     # O: mlockall with priority > 0 (ros2_control's lock_memory)
    },
    "link": {"step_timeout": 0.5},   # O: lockstep command wait (s)
    "faults": dict(FAULT_DEFAULTS),  # O: none unless asked (orchestration/faults.py)
    # O: the plant; model None and fmu None: the built-in "wmr" (orchestration/plant_spec.py)
    "plant": {"model": None, "fmu": None, "variables": {}, "start": {}},
}

_MODES = ("lockstep", "realtime")
_DISTURBANCE_KINDS = ("none", "paper", "sinusoid")
_NOISE_KINDS = ("none", "band_limited", "gaussian")
_PROFILE_KEYS = ("bias", "amp", "omega", "phase")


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
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def is_number(value: Any) -> bool:
    """A finite int or float, not a bool (TOML values a scenario may give as numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``data`` is the resolved nested table (defaults filled in)."""

    data: dict
    source: str = "<scenario>"
    base_dir: Path = Path(".")

    # Convenience views of the fields the master reads on every run.
    @property
    def name(self) -> str:
        return self.data["name"] or Path(self.source).stem

    @property
    def step(self) -> float:
        return self.data["simulation"]["step"]

    @property
    def n_steps(self) -> int:
        """Number of steps: duration / step, rounded (time is k·h with integer k)."""
        sim = self.data["simulation"]
        return int(round(sim["duration"] / sim["step"]))

    @property
    def mode(self) -> str:
        return self.data["simulation"]["mode"]

    @property
    def seed(self) -> int:
        return self.data["simulation"]["seed"]

    @property
    def controller_kind(self) -> str:
        return self.data["controller"]["kind"]

    @property
    def gains(self) -> dict:
        return dict(self.data["controller"]["gains"])

    def law_class(self) -> type[ControlLaw]:
        """The class ``controller.kind`` names; a user law is imported from ``base_dir`` or the Python path."""
        return resolve_law(self.controller_kind, search_path=(self.base_dir,))

    @property
    def geometry(self) -> RobotGeometry:
        r = self.data["robot"]
        return RobotGeometry(l=r["l"], delta=r["delta"], phi_max=r["phi_max"])

    def reference(self):
        """The reference trajectory of the ``[reference]`` table (a new object each call)."""
        from .references import reference_from_table

        return reference_from_table(self.data["reference"], base_dir=self.base_dir)

    def initial_state(self) -> tuple[float, float, float, float]:
        r = self.data["robot"]
        return (r["x0"], r["y0"], r["theta0"], r["phi0"])

    def disturbance_profiles(self) -> dict[str, dict[str, float]]:
        """Per-channel sinusoid profiles d_i(t) = bias + amp sin(ω t + phase) for the FMU."""
        dist = self.data["disturbance"]
        if dist["kind"] == "paper":
            return copy.deepcopy(PAPER_DISTURBANCE)
        if dist["kind"] == "sinusoid":
            return {f"d{i}": {**_ZERO_PROFILE, **dist.get(f"d{i}", {})} for i in range(1, 5)}
        return {f"d{i}": dict(_ZERO_PROFILE) for i in range(1, 5)}

    def disturbance_step(self) -> tuple[int, tuple[float, float, float, float]] | None:
        """(step index from which it applies, value per channel), or None."""
        dist = self.data["disturbance"]
        if dist["step_time"] is None:
            return None
        return int(round(dist["step_time"] / self.step)), tuple(dist["step_value"])

    def realtime_settings(self):
        """The real-time privileges the run asks for (``realtime.priority``, ``.cpu``, ``.lock_memory``)."""
        from controller_service.realtime import RealtimeSettings

        rt = self.data["realtime"]
        return RealtimeSettings(priority=rt["priority"], cpus=tuple(rt["cpu"]), lock_memory=rt["lock_memory"])

    def plant(self):
        """The plant to run: FMU, role mapping and start values (:class:`orchestration.plant_spec.PlantSetup`)."""
        from .plant_spec import plant_setup

        return plant_setup(self.data)

    def fmu_parameters(self) -> dict[str, float]:
        """Values set in the plant FMU before initialization, by FMU variable name."""
        return self.plant().parameters

    def to_toml(self) -> str:
        """The resolved scenario as TOML (keys whose value is None are left out)."""
        import tomli_w

        return tomli_w.dumps(_drop_none(self.data))

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Scenario":
        data = copy.deepcopy(self.data)
        for key, value in overrides.items():
            _set_dotted(data, key, value)
        return scenario_from_dict(data, source=self.source, base_dir=self.base_dir)


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    return value


def read_toml(path: Path, error: type[ScenarioError] = ScenarioError) -> dict:
    """Read a TOML file; an unreadable file or invalid TOML raises ``error`` naming the file."""
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(source, "file", str(path), f"a readable TOML file ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(source, "file", "invalid TOML", f"valid TOML ({exc})") from None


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
        _set_dotted(raw, key, value, source=source)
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
            _set_dotted(raw, key, value, source=source)
    data = _merge(DEFAULTS, raw, source, prefix="")
    _validate(data, source, Path(base_dir))
    return Scenario(data=data, source=source, base_dir=Path(base_dir))


# -- overrides -----------------------------------------------------------------------------------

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


def _set_dotted(data: dict, key: str, value: Any, source: str = "--set") -> None:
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


# -- schema ----------------------------------------------------------------------------------------

# Tables whose keys are free-form here and validated by their owner (law, reference, profiles).
_OPEN_TABLES = {"controller.gains", "reference", "disturbance", "plant.variables", "plant.start"}


def _merge(defaults: Mapping, raw: Any, source: str, prefix: str) -> dict:
    """Defaults overlaid with ``raw``; an unknown key is an error except in open tables."""
    if not isinstance(raw, Mapping):
        raise ScenarioError(source, prefix.rstrip(".") or "scenario", raw, "a table")
    out = copy.deepcopy(dict(defaults))
    open_table = prefix.rstrip(".") in _OPEN_TABLES
    for key, value in raw.items():
        dotted = f"{prefix}{key}"
        if key not in defaults and not open_table:
            raise ScenarioError(source, dotted, value, f"a known key (one of: {', '.join(defaults) or 'none'})")
        default = defaults.get(key)
        out[key] = _merge(default, value, source, dotted + ".") if isinstance(default, dict) else value
    return out


def _number(data: dict, section: str, key: str, source: str, *, low: float | None = None,
            high: float | None = None, low_open: bool = True, high_open: bool = True,
            integer: bool = False) -> None:
    value = data[section][key]
    dotted = f"{section}.{key}"
    if integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(source, dotted, value, "an integer" + _range_text(low, high, low_open, high_open))
    elif not is_number(value):
        raise ScenarioError(source, dotted, value, "a number" + _range_text(low, high, low_open, high_open))
    bad_low = low is not None and (value <= low if low_open else value < low)
    bad_high = high is not None and (value >= high if high_open else value > high)
    if bad_low or bad_high:
        raise ScenarioError(source, dotted, value,
                            ("an integer" if integer else "a number") + _range_text(low, high, low_open, high_open))
    data[section][key] = value if integer else float(value)


def _range_text(low, high, low_open, high_open) -> str:
    if low is not None and high is not None:
        return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f" {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f" {'<' if high_open else '<='} {high:g}"
    return ""


def _choice(data: dict, section: str, key: str, choices: tuple[str, ...], source: str) -> None:
    value = data[section][key]
    if value not in choices:
        raise ScenarioError(source, f"{section}.{key}", value, "one of " + ", ".join(repr(c) for c in choices))


def _four(value: Any, key: str, source: str, *, low: float | None = None) -> list[float]:
    """A number for all four channels, or a list of four numbers."""
    values = [value] * 4 if is_number(value) else value
    if not isinstance(values, list) or len(values) != 4 or not all(is_number(v) for v in values):
        raise ScenarioError(source, key, value, "a number or a list of 4 numbers (x, y, theta, phi)")
    if low is not None and any(v < low for v in values):
        raise ScenarioError(source, key, value, f"values >= {low:g}")
    return [float(v) for v in values]


def _validate(data: dict, source: str, base_dir: Path) -> None:
    if not isinstance(data["name"], str):
        raise ScenarioError(source, "name", data["name"], "a string")
    if not isinstance(data["description"], str):
        raise ScenarioError(source, "description", data["description"], "a string")

    _number(data, "simulation", "duration", source, low=0.0)
    _number(data, "simulation", "step", source, low=0.0, high=1.0)
    _choice(data, "simulation", "mode", _MODES, source)
    _number(data, "simulation", "seed", source, low=0, high=2 ** 63, low_open=False, integer=True)
    sim = data["simulation"]
    if sim["fmi"] not in (2, 3):
        raise ScenarioError(source, "simulation.fmi", sim["fmi"], "2 or 3")
    n = sim["duration"] / sim["step"]
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ScenarioError(source, "simulation.duration", sim["duration"],
                            f"a whole multiple of simulation.step = {sim['step']:g}")

    for key in ("x0", "y0", "theta0", "phi0"):
        _number(data, "robot", key, source)
    _number(data, "robot", "l", source, low=0.0)
    _number(data, "robot", "phi_max", source, low=0.0, high=math.pi / 2)
    _number(data, "robot", "delta", source)
    if data["robot"]["delta"] == 0.0:
        raise ScenarioError(source, "robot.delta", 0.0, "a non-zero look-ahead distance")
    if abs(data["robot"]["phi0"]) > data["robot"]["phi_max"]:
        raise ScenarioError(source, "robot.phi0", data["robot"]["phi0"],
                            f"|phi0| <= robot.phi_max = {data['robot']['phi_max']:g}")

    _validate_reference(data, source, base_dir)
    _validate_disturbance(data, source)
    _validate_noise(data, source)

    ctl = data["controller"]
    _validate_law(ctl, data, source, base_dir)

    for key in ("gamma", "rho", "epsilon"):
        _number(data, "metrics", key, source, low=0.0)
    _number(data, "realtime", "watchdog", source, low=0.0)
    _choice(data, "realtime", "on_stale", ("stop", "hold"), source)
    _validate_realtime_privileges(data, source)
    _number(data, "link", "step_timeout", source, low=0.0)

    _validate_faults(data, source)
    _validate_plant(data, source, base_dir)
    if ctl["kind"] == "ftc":
        _check_ftc_reference(data, source, base_dir)


def _validate_realtime_privileges(data: dict, source: str) -> None:
    from controller_service.realtime import MAX_PRIORITY, RealtimeError, parse_cpu_list

    _number(data, "realtime", "priority", source, low=0, high=MAX_PRIORITY, low_open=False, high_open=False,
            integer=True)
    rt = data["realtime"]
    cpu = rt["cpu"]
    available = os.cpu_count() or 1
    expected = f"a list of CPU numbers in 0..{available - 1} or a CPU list like \"0-1\""
    if isinstance(cpu, str):
        try:
            cpu = list(parse_cpu_list(cpu))
        except RealtimeError:
            raise ScenarioError(source, "realtime.cpu", rt["cpu"], expected) from None
    if not isinstance(cpu, list) or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < available
                                            for c in cpu):
        raise ScenarioError(source, "realtime.cpu", rt["cpu"], expected)
    rt["cpu"] = sorted(set(cpu))
    if not isinstance(rt["lock_memory"], bool):
        raise ScenarioError(source, "realtime.lock_memory", rt["lock_memory"], "true or false")


def _validate_plant(data: dict, source: str, base_dir: Path) -> None:
    from .plant_spec import validate_plant

    if not isinstance(data["plant"], Mapping):
        raise ScenarioError(source, "plant", data["plant"], "a table")
    validate_plant(data, source, base_dir)


def _validate_law(ctl: dict, data: dict, source: str, base_dir: Path) -> None:
    """Resolve ``controller.kind`` (a user law is imported here), check its gains, build it once."""
    try:
        law = resolve_law(ctl["kind"], search_path=(base_dir,))
    except GainError as exc:   # LawSpecError: already "controller.kind: got X, expected Y"
        raise ScenarioError.from_message(source, str(exc)) from None
    if not isinstance(ctl["gains"], Mapping):
        raise ScenarioError(source, "controller.gains", ctl["gains"], "a table of gains")
    r = data["robot"]
    try:
        law(ctl["gains"], RobotGeometry(l=r["l"], delta=r["delta"], phi_max=r["phi_max"]), data["simulation"]["step"])
    except GainError as exc:
        message = str(exc)
        raise ScenarioError.from_message(
            source, message if message.startswith("controller.") else f"controller.{message}") from None
    except Exception as exc:   # a user law's own checks or constructor failing otherwise
        if is_builtin(ctl["kind"]):
            raise
        raise ScenarioError(source, "controller.kind", ctl["kind"],
                            f"a law that can be built with these gains ({type(exc).__name__}: {exc})") from None


def _validate_faults(data: dict, source: str) -> None:
    faults = data["faults"]
    for key in ("measurement_drop", "command_drop"):
        _number(data, "faults", key, source, low=0.0, high=1.0, low_open=False, high_open=False)
    for key in ("measurement_delay", "measurement_jitter", "command_delay", "command_jitter"):
        _number(data, "faults", key, source, low=0.0, low_open=False)
    for start, end in (("freeze_start", "freeze_end"), ("burst_start", "burst_end")):
        a, b = faults[start], faults[end]
        if (a is None) != (b is None):
            raise ScenarioError(source, f"faults.{start if a is None else end}", None,
                                f"a time in s, given together with faults.{end if a is None else start}")
        if a is not None:
            _number(data, "faults", start, source, low=0.0, low_open=False)
            _number(data, "faults", end, source, low=faults[start])
    faults["burst_std"] = _four(faults["burst_std"], "faults.burst_std", source, low=0.0)
    if faults["controller_crash_time"] is not None:
        _number(data, "faults", "controller_crash_time", source, low=0.0, low_open=False)


def _validate_reference(data: dict, source: str, base_dir: Path) -> None:
    from .references import REFERENCE_KINDS, TrajectoryError, make_reference

    ref = data["reference"]
    if not isinstance(ref, Mapping):
        raise ScenarioError(source, "reference", ref, "a table")
    kind = ref.get("kind", "sinusoid")
    if kind not in REFERENCE_KINDS:
        raise ScenarioError(source, "reference.kind", kind, "one of " + ", ".join(repr(k) for k in REFERENCE_KINDS))
    params = {k: v for k, v in ref.items() if k != "kind"}
    sim = data["simulation"]
    try:
        reference = make_reference(kind, params, base_dir=base_dir)
        reference.check_feasible(sim["duration"], RobotGeometry(
            l=data["robot"]["l"], delta=data["robot"]["delta"], phi_max=data["robot"]["phi_max"]), sim["step"])
    except TrajectoryError as exc:
        raise ScenarioError.from_message(source, str(exc)) from None


def _validate_disturbance(data: dict, source: str) -> None:
    dist = data["disturbance"]
    allowed = {"kind", "step_time", "step_value", "d1", "d2", "d3", "d4"}
    for key in dist:
        if key not in allowed:
            raise ScenarioError(source, f"disturbance.{key}", dist[key], "one of " + ", ".join(sorted(allowed)))
    _choice(data, "disturbance", "kind", _DISTURBANCE_KINDS, source)
    for i in range(1, 5):
        channel = f"d{i}"
        if channel not in dist:
            continue
        if dist["kind"] != "sinusoid":
            raise ScenarioError(source, f"disturbance.{channel}", dist[channel],
                                "per-channel profiles only with disturbance.kind = 'sinusoid'")
        profile = dist[channel]
        if not isinstance(profile, Mapping):
            raise ScenarioError(source, f"disturbance.{channel}", profile, "a table {bias, amp, omega, phase}")
        for key, value in profile.items():
            if key not in _PROFILE_KEYS:
                raise ScenarioError(source, f"disturbance.{channel}.{key}", value, "one of " + ", ".join(_PROFILE_KEYS))
            if not is_number(value):
                raise ScenarioError(source, f"disturbance.{channel}.{key}", value, "a number")
    if dist["step_time"] is not None:
        value = dist["step_time"]
        if not is_number(value) or value < 0.0:
            raise ScenarioError(source, "disturbance.step_time", value, "a time >= 0 s")
        k = value / data["simulation"]["step"]
        if abs(k - round(k)) > 1e-9 * max(1.0, k):
            raise ScenarioError(source, "disturbance.step_time", value, "a whole multiple of simulation.step")
    sv = dist["step_value"]
    if not isinstance(sv, list) or len(sv) != 4 or not all(is_number(v) for v in sv):
        raise ScenarioError(source, "disturbance.step_value", sv, "a list of 4 numbers (d1, d2, d3, d4)")
    dist["step_value"] = [float(v) for v in sv]


def _validate_noise(data: dict, source: str) -> None:
    noise = data["noise"]
    _choice(data, "noise", "kind", _NOISE_KINDS, source)
    noise["power"] = _four(noise["power"], "noise.power", source, low=0.0)
    noise["std"] = _four(noise["std"], "noise.std", source, low=0.0)
    _number(data, "noise", "sample_time", source, low=0.0)
    ratio = noise["sample_time"] / data["simulation"]["step"]
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ScenarioError(source, "noise.sample_time", noise["sample_time"],
                            f"a whole multiple of simulation.step = {data['simulation']['step']:g}")


def _check_ftc_reference(data: dict, source: str, base_dir: Path) -> None:
    """FTC's chained form takes x as its independent variable: it needs ẋ_d > 0 throughout."""
    from .references import reference_from_table

    reference = reference_from_table(data["reference"], base_dir=base_dir)
    sim = data["simulation"]
    n = int(round(sim["duration"] / sim["step"]))
    for k in range(0, n + 1, max(1, n // 2000)):
        t = k * sim["step"]
        if reference.sample(t).dx <= 0.0:
            raise ScenarioError(source, "controller.kind", "ftc",
                                f"a reference with dx_d/dt > 0 throughout for FTC (chained form in x); "
                                f"dx_d/dt <= 0 at t = {t:.3f} s — use hc or fc for this reference")
