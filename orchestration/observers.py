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
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

from controller_service.laws import DIAGNOSTIC_FIELDS

from ._csv_writer import END_MARKER, format_rows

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
    """Streams rows of floats to a CSV file as the run goes.

    Floats are written in their shortest round-trip form (``format_rows``), so the file holds exactly the
    numbers of the run. With ``background=True`` (default) rows are packed as doubles and sent
    in blocks of ``block_rows`` to a writer process (``orchestration._csv_writer``) that formats
    them on the other core; otherwise they are formatted here. Either way only whole lines reach
    the file, and a run killed mid-way keeps every row handed over before the kill.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], *, block_rows: int = 200,
                 background: bool = True, metrics_path: str | Path | None = None) -> None:
        self.path = Path(path)
        self.columns = columns
        self.rows = 0
        self._block_rows = block_rows
        with open(self.path, "w", encoding="ascii", newline="") as f:
            f.write(",".join(columns) + "\n")
        self._row = struct.Struct(f"<{len(columns)}d")
        self._block = bytearray(self._row.size * block_rows)
        self._pending = 0
        self._proc: subprocess.Popen | None = None
        self._file = None
        if background:
            command = [sys.executable, "-m", "orchestration._csv_writer", str(self.path), str(len(columns))]
            if metrics_path is not None:
                command.append(str(metrics_path))   # the writer marks it if this process dies
            self._proc = subprocess.Popen(command, stdin=subprocess.PIPE)
            _widen_pipe(self._proc.stdin.fileno())
        else:
            self._file = open(self.path, "ab")
        self._closed = False

    @property
    def writer_pid(self) -> int | None:
        """Pid of the writer process (None when rows are formatted in this process)."""
        return self._proc.pid if self._proc is not None else None

    def write(self, row) -> None:
        self._row.pack_into(self._block, self._pending * self._row.size, *row)
        self._pending += 1
        if self._pending == self._block_rows:
            self.flush()

    def write_block(self, rows) -> None:
        """Write whole rows at once: a C-contiguous float64 array of shape (n, len(columns))."""
        if self._closed or not len(rows):
            return
        self.flush()
        data = memoryview(rows).cast("B")
        if self._proc is not None:
            self._proc.stdin.write(data)
            self._proc.stdin.flush()
        else:
            self._file.write(format_rows(rows))
            self._file.flush()
        self.rows += len(rows)

    def flush(self) -> None:
        if not self._pending or self._closed:
            return
        data = memoryview(self._block)[: self._pending * self._row.size]
        if self._proc is not None:
            # one write of whole rows; the writer keeps a partial read until the row completes
            self._proc.stdin.write(data)
            self._proc.stdin.flush()
        else:
            import numpy as np

            self._file.write(format_rows(np.frombuffer(data, dtype=np.float64).reshape(-1, len(self.columns))))
            self._file.flush()
        self.rows += self._pending
        self._pending = 0

    def close(self) -> None:
        """Flush and wait until every row is on disk."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        if self._proc is not None:
            self._proc.stdin.write(END_MARKER)
            self._proc.stdin.close()
            if self._proc.wait() != 0:
                raise OSError(f"CSV writer for {self.path} exited with status {self._proc.returncode}")
        else:
            self._file.close()

    def __enter__(self) -> "TimeseriesCsv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: Bytes the pipe to the CSV writer holds: several blocks of rows (a 1000-row block is 300 kB),
#: so handing one over never waits for the writer to catch up unless it really falls behind.
PIPE_BYTES = 1 << 20


def _widen_pipe(fd: int) -> None:
    """Grow a pipe to ``PIPE_BYTES`` (Linux; 64 kB otherwise, and where the limit is lower)."""
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (ImportError, AttributeError, OSError):
        pass   # a narrower pipe only means the run waits on the writer sooner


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
