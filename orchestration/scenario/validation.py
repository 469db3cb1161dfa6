"""Validation of a merged scenario table: every key's type and range, before anything runs.

An error names the file, the dotted key, what it got and what was expected::

    scenarios/bad.toml: simulation.step: got -0.001, expected a number > 0
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from controller_service.laws import GainError, is_builtin, resolve_law
from controller_service.scenario_tables import (ScenarioError, check_number, geometry_of, is_number, reference_of,
                                                validate_robot)

from .model import COUPLINGS

__all__ = ["validate", "OPEN_TABLES"]

_MODES = ("lockstep", "realtime")
_DISTURBANCE_KINDS = ("none", "paper", "sinusoid")
_NOISE_KINDS = ("none", "band_limited", "gaussian")
_PROFILE_KEYS = ("bias", "amp", "omega", "phase")

#: Tables whose keys are free-form here and validated by their owner (law, reference, profiles).
OPEN_TABLES = frozenset({"controller.gains", "reference", "disturbance", "plant.variables", "plant.start"})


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


def validate(data: dict, source: str, base_dir: Path) -> None:
    """Check every table of a merged scenario (defaults filled in); normalise numbers in place."""
    if not isinstance(data["name"], str):
        raise ScenarioError(source, "name", data["name"], "a string")
    if not isinstance(data["description"], str):
        raise ScenarioError(source, "description", data["description"], "a string")

    check_number(data, "simulation", "duration", source, low=0.0)
    check_number(data, "simulation", "step", source, low=0.0, high=1.0)
    _choice(data, "simulation", "mode", _MODES, source)
    _choice(data, "simulation", "coupling", COUPLINGS, source)
    if data["simulation"]["coupling"] != "feedthrough" and data["simulation"]["mode"] != "lockstep":
        raise ScenarioError(source, "simulation.coupling", data["simulation"]["coupling"],
                            "'feedthrough' in real time (the plant holds the freshest command; "
                            "'jacobi' is a lockstep coupling)")
    check_number(data, "simulation", "seed", source, low=0, high=2 ** 63, low_open=False, integer=True)
    sim = data["simulation"]
    if sim["fmi"] not in (2, 3):
        raise ScenarioError(source, "simulation.fmi", sim["fmi"], "2 or 3")
    n = sim["duration"] / sim["step"]
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ScenarioError(source, "simulation.duration", sim["duration"],
                            f"a whole multiple of simulation.step = {sim['step']:g}")

    validate_robot(data, source)

    _validate_reference(data, source, base_dir)
    _validate_disturbance(data, source)
    _validate_noise(data, source)

    ctl = data["controller"]
    _validate_law(ctl, data, source, base_dir)

    for key in ("gamma", "rho", "epsilon"):
        check_number(data, "metrics", key, source, low=0.0)
    check_number(data, "realtime", "watchdog", source, low=0.0)
    _choice(data, "realtime", "on_stale", ("stop", "hold"), source)
    _validate_realtime_privileges(data, source)
    check_number(data, "link", "step_timeout", source, low=0.0)
    check_number(data, "link", "checkpoint_every", source, low=0, high=1_000_000, low_open=False, high_open=False,
                 integer=True)
    check_number(data, "link", "failover_after", source, low=0.0)

    _validate_faults(data, source)
    _validate_plant(data, source, base_dir)
    if ctl["kind"] == "ftc":
        _check_ftc_reference(data, source, base_dir)


def _validate_realtime_privileges(data: dict, source: str) -> None:
    from controller_service.realtime import MAX_PRIORITY, RealtimeError, parse_cpu_list

    check_number(data, "realtime", "priority", source, low=0, high=MAX_PRIORITY, low_open=False, high_open=False,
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
    from ..plant_spec import validate_plant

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
    try:
        law(ctl["gains"], geometry_of(data), data["simulation"]["step"])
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
        check_number(data, "faults", key, source, low=0.0, high=1.0, low_open=False, high_open=False)
    for key in ("measurement_delay", "measurement_jitter", "command_delay", "command_jitter"):
        check_number(data, "faults", key, source, low=0.0, low_open=False)
    for start, end in (("freeze_start", "freeze_end"), ("burst_start", "burst_end")):
        a, b = faults[start], faults[end]
        if (a is None) != (b is None):
            raise ScenarioError(source, f"faults.{start if a is None else end}", None,
                                f"a time in s, given together with faults.{end if a is None else start}")
        if a is not None:
            check_number(data, "faults", start, source, low=0.0, low_open=False)
            check_number(data, "faults", end, source, low=faults[start])
    faults["burst_std"] = _four(faults["burst_std"], "faults.burst_std", source, low=0.0)
    if faults["controller_crash_time"] is not None:
        check_number(data, "faults", "controller_crash_time", source, low=0.0, low_open=False)


def _validate_reference(data: dict, source: str, base_dir: Path) -> None:
    from controller_service.references import TrajectoryError

    reference = reference_of(data, source, base_dir)
    sim = data["simulation"]
    try:
        reference.check_feasible(sim["duration"], geometry_of(data), sim["step"])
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
    check_number(data, "noise", "sample_time", source, low=0.0)
    ratio = noise["sample_time"] / data["simulation"]["step"]
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ScenarioError(source, "noise.sample_time", noise["sample_time"],
                            f"a whole multiple of simulation.step = {data['simulation']['step']:g}")


def _check_ftc_reference(data: dict, source: str, base_dir: Path) -> None:
    """FTC's chained form takes x as its independent variable: it needs ẋ_d > 0 throughout."""
    from controller_service.references import reference_from_table

    reference = reference_from_table(data["reference"], base_dir=base_dir)
    sim = data["simulation"]
    n = int(round(sim["duration"] / sim["step"]))
    for k in range(0, n + 1, max(1, n // 2000)):
        t = k * sim["step"]
        if reference.sample(t).dx <= 0.0:
            raise ScenarioError(source, "controller.kind", "ftc",
                                f"a reference with dx_d/dt > 0 throughout for FTC (chained form in x); "
                                f"dx_d/dt <= 0 at t = {t:.3f} s — use hc or fc for this reference")
