"""The results of a sweep: the progress file (``results.jsonl``), ``runs.csv`` and ``summary.csv``."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .spec import CONTROLLER_KEY, HEADLINE_METRICS, RETRIED_STATUSES, SEED_KEY, SweepSpec

__all__ = ["flatten_metrics", "read_progress", "write_runs_csv", "write_summary_csv", "summary_groups", "finite_values"]

#: Metadata of metrics.json that is not a metric and differs between identical runs.
_NOT_METRICS = ("started", "finished")


def read_progress(path: Path) -> dict[str, dict]:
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
class SummaryGroup:
    controller: str
    axis: str
    value: Any
    records: list


def _controller_of(record: Mapping[str, Any], default: str) -> str:
    return record["values"].get(CONTROLLER_KEY, record["metrics"].get("controller", default))


def summary_groups(spec: SweepSpec, records: Sequence[dict], base_controller: str) -> list[SummaryGroup]:
    """Runs grouped by controller and by each value of each summarized axis, in order."""
    controllers = list(dict.fromkeys(_controller_of(r, base_controller) for r in records))
    axes = [a for a in spec.axes if a.key not in (SEED_KEY, CONTROLLER_KEY)]
    groups = []
    for controller in controllers:
        mine = [r for r in records if _controller_of(r, base_controller) == controller]
        if not axes:
            groups.append(SummaryGroup(controller, "", "", mine))
        for axis in axes:
            for value in dict.fromkeys(json.dumps(v) for v in axis.values):
                groups.append(SummaryGroup(controller, axis.key, json.loads(value),
                                     [r for r in mine if json.dumps(r["values"][axis.key]) == value]))
    return groups


def finite_values(records: Sequence[dict], metric: str) -> np.ndarray:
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
    for group in summary_groups(spec, records, base_controller):
        stats = [x for m in HEADLINE_METRICS for x in _stats(finite_values(group.records, m))]
        rows.append([group.controller, group.axis, _cell(group.value), len(group.records),
                     sum(r["status"] == "ok" for r in group.records),
                     sum(_is_diverged(r, spec.divergence_threshold) for r in group.records), *stats])
    _write_csv(path, header, rows)
