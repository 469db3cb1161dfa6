"""Campaigns: many runs of one base scenario over axes of dotted scenario keys, in parallel.

A sweep file (TOML) names a base scenario and the axes to vary::

    name = "noise_robustness"           # optional; default: the file's stem
    description = "..."                 # optional
    base = "../paper_c2.toml"           # required; relative to this file
    combine = "grid"                    # "grid" (default): every combination; "zip": i-th with i-th
    divergence_threshold = 1.0          # optional, m (default DEFAULT_DIVERGENCE_THRESHOLD)

    [set]                               # optional: overrides applied to every run, like --set
    "simulation.duration" = 2.0

    [[axis]]                            # one table per axis; the key is any dotted scenario key
    key = "noise.power"
    start = 1e-8                        # a range: start, stop, num (linear) ...
    stop = 1e-4
    num = 5
    log = true                          # ... log-spaced (start, stop > 0); figures use log-x

    [[axis]]
    key = "controller.kind"
    values = ["hc", "fc", "ftc"]        # a list (``log = true`` allowed: log-x figures)

    [[axis]]
    key = "robot.delta"
    random = {distribution = "uniform", low = 0.2, high = 0.4, n = 10, seed = 7}
    # distributions: "uniform" (low, high), "loguniform" (0 < low < high), "normal" (mean, std)

Each axis has exactly one of ``values``, ``start``/``stop``/``num`` or ``random``. A linear range
whose ``start`` and ``stop`` are integers with a whole spacing gives integers (seeds:
``start = 1, stop = 20, num = 20``). Runs are numbered in grid order (the last axis varies
fastest) or zip order; that index orders every output.

Everything is validated before anything runs: the sweep file (unknown keys, wrong types,
ranges), then every run's scenario is resolved with ``load_scenario(base, {**set, **values})``
— the same call as ``wmr-cosim run BASE --set key=value ...`` — so a bad value fails with the
scenario's own message, prefixed with the run and its axis values. Errors raise
:class:`SweepError` (``FILE: key: got X, expected Y``).

Outputs in ``DIR``: ``sweep.toml`` (the sweep as resolved: absolute base, every axis as a
``values`` list; it runs again as a sweep file), ``results.jsonl`` (the progress file: one JSON
line per finished run, appended and flushed as runs finish), ``runs.csv``, ``summary.csv``,
``figures/`` and, with ``keep_runs``, ``runs/<run id>/`` (``run_scenario``'s files). A run is
identified by the SHA-256 of its resolved scenario data (:func:`run_id`); started again into
the same directory a sweep skips the runs already in ``results.jsonl``.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from .progress import ProgressLine
from .scenario import ScenarioError, is_number, load_scenario, read_toml

__all__ = [
    "SweepError", "Axis", "SweepSpec", "Run", "SweepResult", "load_sweep", "resolve_runs", "run_sweep",
    "run_task", "run_id", "flatten_metrics", "HEADLINE_METRICS", "DEFAULT_DIVERGENCE_THRESHOLD",
    "SEED_KEY", "CONTROLLER_KEY", "RETRIED_STATUSES",
]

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
#: Metadata of metrics.json that is not a metric and differs between identical runs.
_NOT_METRICS = ("started", "finished")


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


# -- runs ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    """One run of a sweep: its index, id, axis values and resolved scenario data."""

    index: int
    run_id: str
    values: dict
    data: dict = field(repr=False)


def run_id(data: Mapping[str, Any]) -> str:
    """A run's identity: the first 16 hex digits of SHA-256 of its resolved scenario data."""
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _describe(index: int, values: Mapping[str, Any]) -> str:
    return f"run {index} (" + ", ".join(f"{k} = {v!r}" for k, v in values.items()) + ")"


def _resolve_chunk(base: str, fixed: dict, chunk: list[tuple[int, dict]]) -> list[tuple[int, dict | None, str]]:
    """Resolve some runs' scenarios: ``(index, data, "")`` or ``(index, None, message)``."""
    out = []
    for index, values in chunk:
        try:
            out.append((index, load_scenario(base, {**fixed, **values}).data, ""))
        except ScenarioError as exc:
            out.append((index, None, str(exc)))
    return out


def resolve_runs(spec: SweepSpec, executor: Executor | None = None) -> list[Run]:
    """Resolve and validate every run's scenario, before anything runs.

    Each run is ``load_scenario(spec.base, {**spec.fixed, **values})``, the call of ``wmr-cosim
    run BASE --set ...``. Validation checks the reference at every step, ~0.1 s a 20 s run,
    so with an ``executor`` it is spread over its processes.

    Raises
    ------
    SweepError
        At the first run (in run order) whose scenario does not validate, with the scenario's
        message; or when two runs resolve to the same scenario.
    """
    combos = spec.combinations()
    indexed = list(enumerate(combos))
    base = str(spec.base)
    if executor is None or len(indexed) < 8:
        resolved = _resolve_chunk(base, spec.fixed, indexed)
    else:
        size = max(1, len(indexed) // (4 * (os.cpu_count() or 1)))
        chunks = [indexed[i:i + size] for i in range(0, len(indexed), size)]
        resolved = [r for part in executor.map(_resolve_chunk, [base] * len(chunks), [spec.fixed] * len(chunks),
                                                chunks) for r in part]
    runs: list[Run] = []
    first_of: dict[str, int] = {}
    for index, data, message in sorted(resolved, key=lambda r: r[0]):
        if data is None:
            raise SweepError.for_run(spec.source, _describe(index, combos[index]), message)
        rid = run_id(data)
        if rid in first_of:
            raise SweepError(spec.source, _describe(index, combos[index]), "the same scenario as run "
                             f"{first_of[rid]}", "axes whose values give distinct runs")
        first_of[rid] = index
        runs.append(Run(index=index, run_id=rid, values=combos[index], data=data))
    return runs


def run_task(task: Mapping[str, Any]) -> dict:
    """Run one sweep run (in a worker process or a Dask worker); never raises.

    Parameters
    ----------
    task : mapping
        ``index``, ``run_id``, ``values``, ``data`` (the resolved, validated scenario table),
        ``source``, ``base_dir`` and ``out_dir`` (None: keep no files).

    Returns
    -------
    dict
        The record of ``results.jsonl``: ``index``, ``run_id``, ``values``, ``status`` and
        ``metrics`` (the metrics.json document; ``{"status", "message"}`` alone if the run
        could not start). An exception is recorded as status ``error`` with its message.
    """
    from .links import InprocLink
    from .master import run_scenario
    from .scenario import Scenario

    record = {"index": task["index"], "run_id": task["run_id"], "values": task["values"]}
    try:
        # The data was validated when the sweep was resolved; validating again would redo the
        # reference check (~0.1 s) for nothing.
        scenario = Scenario(data=copy.deepcopy(task["data"]), source=task["source"], base_dir=Path(task["base_dir"]))
        result = run_scenario(scenario, task["out_dir"], InprocLink(), link_name="inproc")
        metrics = result.metrics
        if task.get("record") == "mcap" and task["out_dir"] is not None:
            from .recorders.mcap import write_run_mcap

            write_run_mcap(task["out_dir"], **({"columns": result.columns, "rows": result.series}
                                               if result.series is not None else {}))
    except Exception as exc:  # a worker must report a failure, not lose the run
        metrics = {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
    return {**record, "status": metrics["status"], "metrics": metrics}


def _failed_record(task: Mapping[str, Any], status: str, message: str) -> dict:
    return {"index": task["index"], "run_id": task["run_id"], "values": task["values"], "status": status,
            "metrics": {"status": status, "message": message}}


def _ignore_sigint() -> None:
    # Ctrl-C is the parent's to handle: it stops submitting and leaves results.jsonl whole.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _local_executor(workers: int) -> ProcessPoolExecutor:
    # spawn: fork after fmpy/zenoh threads exist can deadlock a child
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_ignore_sigint)


# -- progress --------------------------------------------------------------------------------------

class _SweepProgress:
    """Runs done / total, runs per second, time left and failures (``ProgressLine``)."""

    def __init__(self, total: int, already_done: int = 0, stream: Any = None) -> None:
        self.line = ProgressLine(total, already_done, stream)
        self.total = total
        self.done = already_done
        self.skipped = already_done
        self.failed = 0
        if already_done:
            self.line.stream.write(f"sweep: {already_done} of {total} runs already done, resuming\n")
            self.line.stream.flush()

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        if self.line.due(self.done):
            self._draw()

    def _draw(self) -> None:
        elapsed = self.line.elapsed
        ran = self.done - self.skipped
        rate = ran / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        self.line.write(f"sweep {self.done}/{self.total} ({100 * self.done / max(1, self.total):5.1f}%)  "
                        f"{rate:5.2f} runs/s  {elapsed:6.1f}s elapsed  ~{left:5.0f}s left  {self.failed} failed")

    def close(self) -> None:
        self.line.close()


# -- the progress file -----------------------------------------------------------------------------

def _read_progress(path: Path) -> dict[str, dict]:
    """Finished records by run id; a partial last line (a killed sweep) is cut off the file."""
    if not path.exists():
        return {}
    raw = path.read_bytes()
    whole = raw[: raw.rfind(b"\n") + 1]
    if len(whole) != len(raw):
        with open(path, "r+b") as f:
            f.truncate(len(whole))
    records: dict[str, dict] = {}
    for line in whole.decode("utf-8").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue   # a torn line from a crash mid-write: that run runs again
        if isinstance(record, dict) and record.get("status") not in RETRIED_STATUSES and "run_id" in record:
            records[record["run_id"]] = record
    return records


# -- results ---------------------------------------------------------------------------------------

def flatten_metrics(document: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Scalar entries of a metrics document with dotted names (``l2.channel1.ratio``).

    Tables are walked; None, lists and the timestamps ``started``/``finished`` are left out.
    """
    out: dict[str, Any] = {}
    for key, value in document.items():
        if not prefix and key in _NOT_METRICS:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_metrics(value, name + "."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
    return out


def _cell(value: Any) -> Any:
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return "" if value is None else value


def _is_diverged(record: Mapping[str, Any], threshold: float) -> bool:
    error = record["metrics"].get("final_position_error")
    return (record["status"] != "ok" or not isinstance(error, (int, float)) or not math.isfinite(error)
            or error > threshold)


def _write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(buffer.getvalue(), encoding="utf-8")
    os.replace(tmp, path)


def write_runs_csv(path: Path, spec: SweepSpec, records: Sequence[dict]) -> None:
    """One row per run in run order: index, run id, swept values, status, message, metrics."""
    flat = [flatten_metrics(r["metrics"]) for r in records]
    metric_columns: dict[str, None] = {}
    for row in flat:
        for name in row:
            if name not in ("status", "message"):
                metric_columns.setdefault(name, None)
    keys = [a.key for a in spec.axes]
    header = ["index", "run_id", *keys, "status", "message", *metric_columns]
    rows = ([r["index"], r["run_id"], *(_cell(r["values"][k]) for k in keys), r["status"],
             f.get("message", ""), *(_cell(f.get(name)) for name in metric_columns)]
            for r, f in zip(records, flat))
    _write_csv(path, header, rows)


@dataclass
class _Group:
    controller: str
    axis: str
    value: Any
    records: list


def _controller_of(record: Mapping[str, Any], default: str) -> str:
    return record["values"].get(CONTROLLER_KEY, record["metrics"].get("controller", default))


def _groups(spec: SweepSpec, records: Sequence[dict], base_controller: str) -> list[_Group]:
    """Runs grouped by controller and by each value of each summarized axis, in order."""
    controllers = list(dict.fromkeys(_controller_of(r, base_controller) for r in records))
    axes = [a for a in spec.axes if a.key not in (SEED_KEY, CONTROLLER_KEY)]
    groups = []
    for controller in controllers:
        mine = [r for r in records if _controller_of(r, base_controller) == controller]
        if not axes:
            groups.append(_Group(controller, "", "", mine))
        for axis in axes:
            for value in dict.fromkeys(json.dumps(v) for v in axis.values):
                groups.append(_Group(controller, axis.key, json.loads(value),
                                     [r for r in mine if json.dumps(r["values"][axis.key]) == value]))
    return groups


def _finite_values(records: Sequence[dict], metric: str) -> np.ndarray:
    """A metric over the runs that finished (status ok) with a finite value."""
    values = []
    for r in records:
        if r["status"] != "ok":
            continue
        value = flatten_metrics(r["metrics"]).get(metric)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            values.append(float(value))
    return np.array(values, dtype=float)


_STATS = ("mean", "std", "median", "p5", "p95")


def _stats(values: np.ndarray) -> list[float]:
    if values.size == 0:
        return [math.nan] * len(_STATS)
    std = float(np.std(values, ddof=1)) if values.size > 1 else math.nan
    return [float(np.mean(values)), std, float(np.median(values)), float(np.percentile(values, 5)),
            float(np.percentile(values, 95))]


def write_summary_csv(path: Path, spec: SweepSpec, records: Sequence[dict], base_controller: str) -> None:
    """Per controller and per value of each swept axis (not seeds, not controller): statistics.

    Columns: controller, axis, value, runs, ok, diverged, then ``<metric>.<stat>`` for each
    headline metric and stat (mean, sample std, median, p5, p95) over the runs with status ok
    and a finite value.
    """
    header = ["controller", "axis", "value", "runs", "ok", "diverged",
              *(f"{m}.{s}" for m in HEADLINE_METRICS for s in _STATS)]
    rows = []
    for group in _groups(spec, records, base_controller):
        stats = [x for m in HEADLINE_METRICS for x in _stats(_finite_values(group.records, m))]
        rows.append([group.controller, group.axis, _cell(group.value), len(group.records),
                     sum(r["status"] == "ok" for r in group.records),
                     sum(_is_diverged(r, spec.divergence_threshold) for r in group.records), *stats])
    _write_csv(path, header, rows)


_COLORS = {"hc": "tab:blue", "ftc": "tab:orange", "fc": "tab:green"}
_LABELS = {"iae_paper.x": "IAE $e_x$", "iae_paper.y": "IAE $e_y$", "iae_paper.theta": r"IAE $e_\theta$",
           "iae_paper.phi": r"IAE $e_\phi$", "isv_paper": "ISV", "final_position_error": "final |e_pos| [m]"}


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", key)


def write_figures(fig_dir: Path, spec: SweepSpec, records: Sequence[dict], base_controller: str) -> list[Path]:
    """Each headline metric against each swept axis; bands for numeric axes, box plots for all.

    Bands: the median across the other axes and seeds, and the p5–p95 band, one line per
    controller (log-x for log axes, log-y when every value is > 0). Box plots: the spread at
    each value per controller. Without a summarized axis: box plots per controller.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    groups = _groups(spec, records, base_controller)
    controllers = list(dict.fromkeys(g.controller for g in groups))
    axes = list(dict.fromkeys(g.axis for g in groups))
    written = []
    for axis_key in axes:
        axis = next((a for a in spec.axes if a.key == axis_key), None)
        mine = [g for g in groups if g.axis == axis_key]
        if axis is not None and axis.numeric and len(axis.values) > 1:
            fig, panels = plt.subplots(2, 3, figsize=(12, 6.5), sharex=True)
            for panel, metric in zip(panels.flat, HEADLINE_METRICS):
                positive = True
                for controller in controllers:
                    xs, med, lo, hi = [], [], [], []
                    for g in (g for g in mine if g.controller == controller):
                        v = _finite_values(g.records, metric)
                        if v.size:
                            xs.append(g.value)
                            med.append(np.median(v))
                            lo.append(np.percentile(v, 5))
                            hi.append(np.percentile(v, 95))
                            positive = positive and bool(np.all(v > 0))
                    if not xs:
                        continue
                    color = _COLORS.get(controller)
                    panel.fill_between(xs, lo, hi, color=color, alpha=0.2, lw=0)
                    panel.plot(xs, med, "o-", color=color, ms=3, lw=1.2, label=controller.upper())
                if metric == "final_position_error":
                    panel.axhline(spec.divergence_threshold, color="k", ls="--", lw=0.8, label="diverged above")
                if axis.log:
                    panel.set_xscale("log")
                if positive and panel.has_data():
                    panel.set_yscale("log")
                panel.set_title(_LABELS.get(metric, metric), fontsize=10)
                panel.grid(True, alpha=0.3, which="both")
            for panel in panels[-1]:
                panel.set_xlabel(axis_key)
            panels.flat[0].legend(fontsize=8)
            fig.suptitle(f"{spec.name}: median and p5–p95 across runs vs {axis_key}", fontsize=11)
            written.append(_save(fig, fig_dir / f"bands_{_safe_name(axis_key)}.png", plt))

        fig, panels = plt.subplots(2, 3, figsize=(12, 6.5))
        values = list(dict.fromkeys(json.dumps(g.value) for g in mine))
        width = 0.8 / max(1, len(controllers))
        for panel, metric in zip(panels.flat, HEADLINE_METRICS):
            positive = True
            for c_index, controller in enumerate(controllers):
                data, positions = [], []
                for v_index, value in enumerate(values):
                    g = next(g for g in mine if g.controller == controller and json.dumps(g.value) == value)
                    v = _finite_values(g.records, metric)
                    if v.size:
                        data.append(v)
                        positions.append(v_index + (c_index - (len(controllers) - 1) / 2) * width)
                        positive = positive and bool(np.all(v > 0))
                if data:
                    color = _COLORS.get(controller, "tab:gray")
                    panel.boxplot(data, positions=positions, widths=width * 0.85, patch_artist=True,
                                  boxprops={"facecolor": color, "alpha": 0.5}, medianprops={"color": "k"},
                                  flierprops={"markersize": 2}, manage_ticks=False)
                    panel.plot([], [], "s", color=color, alpha=0.5, label=controller.upper())
            panel.set_xticks(range(len(values)))
            panel.set_xticklabels([_tick(json.loads(v)) for v in values] if axis_key else ["all runs"],
                                  fontsize=8, rotation=30 if len(values) > 6 else 0)
            if positive and panel.has_data():
                panel.set_yscale("log")
            panel.set_title(_LABELS.get(metric, metric), fontsize=10)
            panel.grid(True, alpha=0.3, axis="y")
        for panel in panels[-1]:
            panel.set_xlabel(axis_key or "controller")
        panels.flat[0].legend(fontsize=8)
        fig.suptitle(f"{spec.name}: spread across runs" + (f" per {axis_key}" if axis_key else ""), fontsize=11)
        written.append(_save(fig, fig_dir / f"box_{_safe_name(axis_key or 'controller')}.png", plt))
    return written


def _tick(value: Any) -> str:
    return f"{value:g}" if is_number(value) else str(value)


def _save(fig, path: Path, plt) -> Path:
    from .figures import write_png

    fig.tight_layout()
    write_png(fig, path, dpi=90)
    plt.close(fig)
    return path


# -- the sweep -------------------------------------------------------------------------------------

@dataclass
class SweepResult:
    """What a sweep produced: every run's record (run order) and the output directory."""

    out_dir: Path
    records: list
    ran: int          # runs executed by this invocation (the rest came from results.jsonl)
    timing: dict = field(default_factory=dict)   # resolve_s, run_s, write_s: wall time per phase

    @property
    def complete(self) -> bool:
        """Every run has a final record (none lost with its worker or interrupted)."""
        return all(r["status"] not in RETRIED_STATUSES for r in self.records)

    @property
    def failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)


def _prebuild_plants(runs: Sequence[Run]) -> None:
    # Build and extract the FMU once here rather than racing to build it in every worker.
    import plant_fmu

    from .plant import extract_fmu

    # A user FMU (plant.fmu, an absolute path) is only extracted; a built-in model is built too.
    plants = {(r.data["simulation"]["fmi"], r.data["plant"]["model"] or "wmr", r.data["plant"]["fmu"]) for r in runs}
    for fmi, model, fmu in sorted(plants, key=str):
        extract_fmu(fmu if fmu is not None else plant_fmu.fmu_path(fmi, model=model))


def run_sweep(spec: SweepSpec | str | Path, out_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, keep_runs: bool = False, progress: bool = True,
              stream: Any = None, max_runs: int | None = None, record: str | None = None) -> SweepResult:
    """Run a sweep into ``out_dir`` (resuming from its ``results.jsonl``) and write the results.

    Parameters
    ----------
    spec : SweepSpec or path
        A loaded sweep or a sweep file.
    out_dir : path
        Output directory (created).
    workers : int, optional
        Local worker processes (default ``os.cpu_count()``); ignored with ``scheduler``.
    scheduler : str, optional
        A Dask distributed scheduler address (``tcp://HOST:PORT``): the runs go to its workers,
        which must import this package and see the base scenario's files at the same paths.
    keep_runs : bool
        Keep each run's directory ``runs/<run id>/`` (timeseries.csv, metrics.json, scenario.toml).
    progress : bool
        Show progress on ``stream`` (default stderr).
    max_runs : int, optional
        Execute at most this many of the pending runs, then write the results of those done so
        far (a partial sweep; the next call finishes it).
    record : {"mcap"}, optional
        With ``keep_runs``, also write each run's ``run.mcap`` (``orchestration.recorders.mcap``).

    Raises
    ------
    SweepError
        For a bad sweep file or a run whose scenario does not validate, before anything runs,
        or a scheduler that cannot be reached.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_sweep(spec)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError("--workers", "workers", workers, "an integer >= 1")
    out_dir = Path(out_dir)
    stream = stream if stream is not None else sys.stderr
    local = _local_executor(workers if scheduler is None else (os.cpu_count() or 1))
    timing: dict[str, float] = {}
    start = time.perf_counter()
    try:
        runs = resolve_runs(spec, local)
        timing["resolve_s"] = time.perf_counter() - start
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "sweep.toml").write_text(spec.to_toml(), encoding="utf-8")
        progress_path = out_dir / "results.jsonl"
        done = _read_progress(progress_path)
        by_id = {r.run_id: r for r in runs}
        pending = [r for r in runs if r.run_id not in done]
        if max_runs is not None:
            pending = pending[:max_runs]
        records: dict[str, dict] = {rid: rec for rid, rec in done.items() if rid in by_id}
        if pending:
            _prebuild_plants(pending)
        meter = _SweepProgress(len(runs), len(records), stream) if progress else None
        source, base_dir = str(spec.base), str(spec.base.parent)
        tasks = [{"index": r.index, "run_id": r.run_id, "values": r.values, "data": r.data, "source": source,
                  "base_dir": base_dir, "out_dir": str(out_dir / "runs" / r.run_id) if keep_runs else None,
                  "record": record}
                 for r in pending]
        with open(progress_path, "a", encoding="utf-8") as log:
            def finished(record: dict) -> None:
                records[record["run_id"]] = record
                if record["status"] not in RETRIED_STATUSES:
                    # one write of one whole line, flushed: a kill leaves at most a torn last line
                    log.write(json.dumps(record, default=str) + "\n")
                    log.flush()
                if meter is not None:
                    meter.update(record["status"] != "ok")

            start = time.perf_counter()
            if scheduler is None:
                _run_local(local, tasks, finished)
            else:
                local.shutdown()
                _run_dask(scheduler, tasks, finished)
            timing["run_s"] = time.perf_counter() - start
        if meter is not None:
            meter.close()
    finally:
        local.shutdown(wait=True, cancel_futures=True)

    start = time.perf_counter()
    ordered = sorted(records.values(), key=lambda r: r["index"])
    base_controller = runs[0].data["controller"]["kind"] if runs else ""
    write_runs_csv(out_dir / "runs.csv", spec, ordered)
    write_summary_csv(out_dir / "summary.csv", spec, ordered, base_controller)
    if ordered:
        write_figures(out_dir / "figures", spec, ordered, base_controller)
    timing["write_s"] = time.perf_counter() - start
    return SweepResult(out_dir=out_dir, records=ordered, ran=len(pending), timing=timing)


def _run_local(executor: ProcessPoolExecutor, tasks: list[dict], finished: Callable[[dict], None]) -> None:
    futures = {executor.submit(run_task, task): task for task in tasks}
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                record = future.result()
            except BrokenProcessPool as exc:
                record = _failed_record(task, "worker_lost", f"worker process died: {exc}")
            except Exception as exc:  # e.g. an unpicklable result: recorded, the sweep goes on
                record = _failed_record(task, "error", f"{type(exc).__name__}: {exc}")
            finished(record)
    except KeyboardInterrupt:
        for future in futures:
            future.cancel()
        raise


def _run_dask(address: str, tasks: list[dict], finished: Callable[[dict], None]) -> None:
    from distributed import Client, as_completed as dask_as_completed

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepError("--scheduler", "scheduler", address,
                         f"a reachable Dask scheduler address tcp://HOST:PORT ({exc})") from None
    try:
        futures = client.map(run_task, tasks, key=[f"wmr-run-{t['run_id']}" for t in tasks], pure=False)
        task_of = {f.key: t for f, t in zip(futures, tasks)}
        for future in dask_as_completed(futures):
            task = task_of[future.key]
            try:
                record = future.result()
            except Exception as exc:  # KilledWorker, a lost connection: the run is retried on resume
                record = _failed_record(task, "worker_lost", f"{type(exc).__name__}: {exc}")
            finished(record)
            future.release()
    finally:
        client.close()
