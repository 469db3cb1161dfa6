"""Observers that record a run as it goes: the streamed CSV, a decimated copy for figures,
and the atomically written JSON documents.

A run that dies keeps every whole row written so far: rows are written in chunks of whole
lines, and ``metrics.json`` is written to a temporary file and renamed, so a reader never
sees half a document.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from controller_service.laws import DIAGNOSTIC_FIELDS

__all__ = ["COLUMNS", "REALTIME_COLUMNS", "TimeseriesCsv", "FigureBuffer", "write_json_atomic", "read_timeseries"]

#: Columns of ``timeseries.csv``; the first is ``time``.
COLUMNS: tuple[str, ...] = (
    "time",
    "x", "y", "theta", "phi",
    "x_meas", "y_meas", "theta_meas", "phi_meas",
    "x_d", "y_d", "theta_d", "phi_d",
    "v1", "v2",
    "e_x", "e_y", "e_theta", "e_phi",
    "d1", "d2", "d3", "d4",
    *DIAGNOSTIC_FIELDS,
    "l2_zz1", "l2_ww1", "l2_zz2", "l2_ww2",
    "rtt_us",
)
#: Extra columns in real-time mode.
REALTIME_COLUMNS: tuple[str, ...] = ("lateness_us", "cmd_age_us", "stale")


class TimeseriesCsv:
    """Streams rows to a CSV file, flushing whole lines every ``flush_every`` rows.

    Floats are written with ``repr`` (shortest round-trip form), so the file holds exactly
    the numbers of the run.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], flush_every: int = 200) -> None:
        self.path = Path(path)
        self.columns = columns
        self._flush_every = flush_every
        self._pending: list[str] = []
        self._file = open(self.path, "w", encoding="ascii", newline="")
        self._file.write(",".join(columns) + "\n")
        self._file.flush()
        self.rows = 0

    def write(self, row) -> None:
        self._pending.append(",".join(map(repr, row)))
        if len(self._pending) >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        if self._pending and not self._file.closed:
            # one write of whole lines: a kill between writes never leaves half a row
            self._file.write("\n".join(self._pending) + "\n")
            self._file.flush()
            self.rows += len(self._pending)
            self._pending.clear()

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()

    def __enter__(self) -> "TimeseriesCsv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FigureBuffer:
    """Keeps every ``stride``-th row (at most about ``max_points`` rows) for the figures."""

    def __init__(self, n_steps: int, max_points: int = 4000) -> None:
        self.stride = max(1, math.ceil(n_steps / max_points))
        self.rows: list[tuple] = []

    def record(self, k: int, row: tuple) -> None:
        if k % self.stride == 0:
            self.rows.append(row)


def write_json_atomic(path: str | Path, document: Any) -> None:
    """Write JSON to ``path`` via a temporary file and a rename (never a partial document)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(_finite(document), f, indent=2, allow_nan=False, default=_jsonable)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: write them as null (a diverged run's sums, say)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def read_timeseries(path: str | Path):
    """Read a ``timeseries.csv`` (whole rows only) into a dict of numpy columns."""
    import numpy as np

    with open(path, encoding="ascii") as f:
        header = f.readline().strip().split(",")
        rows = [line for line in f if line.endswith("\n") and line.count(",") == len(header) - 1]
    data = np.array([[float(c) for c in line.split(",")] for line in rows]) if rows else np.empty((0, len(header)))
    return {name: data[:, i] for i, name in enumerate(header)}
