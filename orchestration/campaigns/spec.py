"""The sweep file: its format, its axes and its validation (:func:`load_sweep`)."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from ..scenario import ScenarioError, is_number, read_toml

__all__ = ["SweepError", "Axis", "SweepSpec", "load_sweep", "HEADLINE_METRICS", "DEFAULT_DIVERGENCE_THRESHOLD",
           "SEED_KEY", "CONTROLLER_KEY", "RETRIED_STATUSES"]


#: The metrics summarized per controller and swept value (dotted names of metrics.json).
HEADLINE_METRICS = ("iae_paper.x", "iae_paper.y", "iae_paper.theta", "iae_paper.phi", "isv_paper",
                    "final_position_error")

#: A run whose final position error exceeds this (m) counts as diverged: the paper reference's
#: own amplitude (y_d = sin πt), 5-10x the error of a run that still tracks (HC and FC end case
#: C2 0.09-0.2 m off the path, the disturbance's offset).
DEFAULT_DIVERGENCE_THRESHOLD = 1.0

#: Axes that are not summarized as "swept values": seeds are the spread, controllers the lines.
SEED_KEY = "simulation.seed"
CONTROLLER_KEY = "controller.kind"

#: Statuses that mean "not finished" rather than "failed": never written to results.jsonl, so
#: a restarted sweep runs them again (a worker process that died, a run cut short by Ctrl-C).
RETRIED_STATUSES = frozenset({"worker_lost", "interrupted"})

_TOP_KEYS = ("name", "description", "base", "combine", "divergence_threshold", "set", "axis")
_AXIS_KEYS = ("key", "values", "start", "stop", "num", "log", "random")
_RANDOM_KEYS = {"uniform": ("low", "high"), "loguniform": ("low", "high"), "normal": ("mean", "std")}
_COMBINE = ("grid", "zip")


class SweepError(ScenarioError):
    """A sweep that cannot run; the message reads ``FILE: key: got X, expected Y``."""

    @classmethod
    def for_run(cls, source: str, run: str, error: ScenarioError | str) -> "SweepError":
        """A run whose scenario does not validate: ``FILE: run 3 (k = v): <scenario message>``."""
        return cls.from_message(source, f"{run}: {error}")


def _is_integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# -- the sweep file --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Axis:
    """One swept key and its values, in order.

    ``log`` asks for log-x figures (a log range, a ``loguniform`` draw or ``log = true``).
    """

    key: str
    values: tuple
    log: bool = False

    @property
    def numeric(self) -> bool:
        """Whether every value is a number (then figures plot metrics against it)."""
        return all(is_number(v) for v in self.values)


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file: the base scenario, the fixed overrides and the axes."""

    source: str
    name: str
    description: str
    base: Path
    combine: str
    divergence_threshold: float
    fixed: dict
    axes: tuple[Axis, ...]

    def combinations(self) -> list[dict[str, Any]]:
        """Each run's axis values, ``{key: value}``, in run order."""
        keys = [a.key for a in self.axes]
        if self.combine == "zip":
            rows = zip(*(a.values for a in self.axes))
        else:
            rows = product(*(a.values for a in self.axes))
        return [dict(zip(keys, row)) for row in rows]

    def to_toml(self) -> str:
        """The sweep as resolved: absolute base path and every axis as an explicit list."""
        import tomli_w

        document: dict[str, Any] = {"name": self.name}
        if self.description:
            document["description"] = self.description
        document.update(base=str(self.base), combine=self.combine,
                        divergence_threshold=self.divergence_threshold)
        if self.fixed:
            document["set"] = dict(self.fixed)
        document["axis"] = [{"key": a.key, "values": list(a.values), **({"log": True} if a.log else {})}
                            for a in self.axes]
        return tomli_w.dumps(document)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (not yet its runs' scenarios: see :func:`resolve_runs`).

    Raises
    ------
    SweepError
        For an unreadable file, invalid TOML, an unknown key, a wrong type or value, or zipped
        axes of different lengths; the message names the file and the key.
    """
    path = Path(path)
    source = str(path)
    raw = read_toml(path, SweepError)
    for key, value in raw.items():
        if key not in _TOP_KEYS:
            raise SweepError(source, key, value, f"a known key (one of: {', '.join(_TOP_KEYS)})")

    name = raw.get("name", path.stem)
    description = raw.get("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise SweepError(source, key, value, "a string")
    if "base" not in raw:
        raise SweepError(source, "base", None, "the base scenario file, relative to the sweep file")
    if not isinstance(raw["base"], str) or not raw["base"]:
        raise SweepError(source, "base", raw["base"], "a path to a scenario TOML file")
    base = (path.parent / raw["base"]).resolve()
    if not base.is_file():
        raise SweepError(source, "base", raw["base"], f"an existing scenario file (no file {base})")
    combine = raw.get("combine", "grid")
    if combine not in _COMBINE:
        raise SweepError(source, "combine", combine, "one of " + ", ".join(repr(c) for c in _COMBINE))
    threshold = raw.get("divergence_threshold", DEFAULT_DIVERGENCE_THRESHOLD)
    if not is_number(threshold) or threshold <= 0:
        raise SweepError(source, "divergence_threshold", threshold, "a number > 0 (m)")

    fixed_raw = raw.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise SweepError(source, "set", fixed_raw, "a table of dotted scenario keys")
    fixed = dict(_flatten_table(fixed_raw))

    axes_raw = raw.get("axis")
    if not isinstance(axes_raw, list) or not axes_raw or not all(isinstance(a, dict) for a in axes_raw):
        raise SweepError(source, "axis", axes_raw, "one or more [[axis]] tables")
    axes = tuple(_parse_axis(a, i, source) for i, a in enumerate(axes_raw))
    seen: set[str] = set()
    for i, axis in enumerate(axes):
        if axis.key in seen:
            raise SweepError(source, f"axis[{i}].key", axis.key, "each key swept by one axis only")
        if axis.key in fixed:
            raise SweepError(source, f"axis[{i}].key", axis.key, "a key not also fixed in [set]")
        seen.add(axis.key)
    if combine == "zip":
        n = len(axes[0].values)
        for i, axis in enumerate(axes):
            if len(axis.values) != n:
                raise SweepError(source, f"axis[{i}] ({axis.key})", f"{len(axis.values)} values",
                                 f"{n} values, as axis[0] ({axes[0].key}): zipped axes have one length")
    return SweepSpec(source=source, name=name, description=description, base=base, combine=combine,
                     divergence_threshold=float(threshold), fixed=fixed, axes=axes)


def _flatten_table(table: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    # [set.simulation] duration = 2 and "simulation.duration" = 2 mean the same override
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _flatten_table(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


_DOTTED_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def _parse_axis(raw: dict, i: int, source: str) -> Axis:
    where = f"axis[{i}]"
    for key, value in raw.items():
        if key not in _AXIS_KEYS:
            raise SweepError(source, f"{where}.{key}", value, f"one of: {', '.join(_AXIS_KEYS)}")
    key = raw.get("key")
    if not isinstance(key, str) or not _DOTTED_KEY.match(key):
        raise SweepError(source, f"{where}.key", key, "a dotted scenario key, e.g. 'noise.power'")
    where = f"{where} ({key})"
    log = raw.get("log", False)
    if not isinstance(log, bool):
        raise SweepError(source, f"{where}.log", log, "true or false")
    forms = [name for name, present in (("values", "values" in raw),
                                        ("range", any(k in raw for k in ("start", "stop", "num"))),
                                        ("random", "random" in raw)) if present]
    if len(forms) != 1:
        raise SweepError(source, where, ", ".join(forms) or "no values",
                         "exactly one of: values = [...]; start, stop, num; random = {...}")
    if forms[0] == "values":
        values = raw["values"]
        if not isinstance(values, list) or not values:
            raise SweepError(source, f"{where}.values", values, "a non-empty list")
        if log and not all(is_number(v) and v > 0 for v in values):
            raise SweepError(source, f"{where}.values", values, "numbers > 0 with log = true")
        return Axis(key, tuple(values), log)
    if forms[0] == "range":
        return Axis(key, _range_values(raw, where, source, log), log)
    if log:
        raise SweepError(source, f"{where}.log", log, "no log with random (use distribution = 'loguniform')")
    values, log = _random_values(raw["random"], f"{where}.random", source)
    return Axis(key, values, log)


def _range_values(raw: dict, where: str, source: str, log: bool) -> tuple:
    for key in ("start", "stop", "num"):
        if key not in raw:
            raise SweepError(source, f"{where}.{key}", None, "start, stop and num together")
    start, stop, num = raw["start"], raw["stop"], raw["num"]
    for key, value in (("start", start), ("stop", stop)):
        if not is_number(value):
            raise SweepError(source, f"{where}.{key}", value, "a number")
        if log and value <= 0:
            raise SweepError(source, f"{where}.{key}", value, "a number > 0 for a log range")
    if not _is_integer(num) or num < 1:
        raise SweepError(source, f"{where}.num", num, "an integer >= 1")
    if num == 1:
        if start != stop:
            raise SweepError(source, f"{where}.stop", stop, f"start = {start!r} when num = 1")
        return (start,)
    if log:
        values = [float(v) for v in np.logspace(math.log10(start), math.log10(stop), num)]
        values[0], values[-1] = float(start), float(stop)   # exact endpoints, not 10**log10(x)
        return tuple(values)
    if _is_integer(start) and _is_integer(stop) and (stop - start) % (num - 1) == 0:
        return tuple(range(start, stop + (1 if stop >= start else -1), (stop - start) // (num - 1) or 1))
    return tuple(float(v) for v in np.linspace(start, stop, num))


def _random_values(raw: Any, where: str, source: str) -> tuple[tuple, bool]:
    if not isinstance(raw, dict):
        raise SweepError(source, where, raw, "a table {distribution, ..., n, seed}")
    distribution = raw.get("distribution")
    if distribution not in _RANDOM_KEYS:
        raise SweepError(source, f"{where}.distribution", distribution,
                         "one of " + ", ".join(repr(d) for d in _RANDOM_KEYS))
    allowed = ("distribution", "n", "seed", *_RANDOM_KEYS[distribution])
    for key, value in raw.items():
        if key not in allowed:
            raise SweepError(source, f"{where}.{key}", value, f"one of: {', '.join(allowed)} for {distribution!r}")
    for key in allowed:
        if key not in raw:
            raise SweepError(source, f"{where}.{key}", None, f"{', '.join(allowed)} for {distribution!r}")
    n, seed = raw["n"], raw["seed"]
    if not _is_integer(n) or n < 1:
        raise SweepError(source, f"{where}.n", n, "an integer >= 1")
    if not _is_integer(seed) or seed < 0:
        raise SweepError(source, f"{where}.seed", seed, "an integer >= 0")
    for key in _RANDOM_KEYS[distribution]:
        if not is_number(raw[key]):
            raise SweepError(source, f"{where}.{key}", raw[key], "a number")
    rng = np.random.default_rng(seed)
    if distribution == "normal":
        if raw["std"] <= 0:
            raise SweepError(source, f"{where}.std", raw["std"], "a number > 0")
        draws = rng.normal(raw["mean"], raw["std"], n)
    else:
        low, high = raw["low"], raw["high"]
        if high <= low:
            raise SweepError(source, f"{where}.high", high, f"a number > low = {low!r}")
        if distribution == "loguniform":
            if low <= 0:
                raise SweepError(source, f"{where}.low", low, "a number > 0 for 'loguniform'")
            draws = np.exp(rng.uniform(math.log(low), math.log(high), n))
        else:
            draws = rng.uniform(low, high, n)
    return tuple(float(v) for v in draws), distribution == "loguniform"
