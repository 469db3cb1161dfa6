"""What every run records besides its CSV: the columns, a decimated copy for figures, and the
atomically written JSON documents (the CSV itself is ``orchestration.recorders.csv``).

``metrics.json`` is written to a temporary file and renamed, so a reader never sees half a
document.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from controller_service.laws import DIAGNOSTIC_FIELDS

__all__ = ["COLUMNS", "REALTIME_COLUMNS", "FigureBuffer", "write_json_atomic", "read_timeseries"]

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


class FigureBuffer:
    """Keeps every ``stride``-th row (at most about ``max_points`` rows) for the figures.

    Blocks keep their kept rows as arrays; ``rows`` turns them into tuples once, when the
    figures ask for them.
    """

    def __init__(self, n_steps: int, max_points: int = 4000) -> None:
        self.stride = max(1, math.ceil(n_steps / max_points))
        self._rows: list[tuple] = []
        self._blocks: list = []

    @property
    def rows(self) -> list[tuple]:
        """The kept rows, in step order."""
        if self._blocks:
            for block in self._blocks:
                self._rows.extend(map(tuple, block.tolist()))
            self._blocks.clear()
        return self._rows

    def record(self, k: int, row: tuple) -> None:
        if k % self.stride == 0:
            self.rows.append(row)

    def record_block(self, k0: int, rows) -> None:
        """Keep the rows of steps k0, k0 + 1, … (an array) whose step is a multiple of the stride."""
        kept = rows[-k0 % self.stride::self.stride]
        if len(kept):
            self._blocks.append(kept.copy())   # a copy: the block's array is reused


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
