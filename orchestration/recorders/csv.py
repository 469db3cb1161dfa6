"""``timeseries.csv``: every row of a run, streamed to disk as the run goes.

The rows are formatted by a child process (``_csv_writer``) on the other core; a thread of the
run's process feeds it, so the run's loop never waits for the disk or the formatting.
"""

from __future__ import annotations

import os
import queue
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from ._csv_writer import END_MARKER, format_rows

if TYPE_CHECKING:
    from orchestration.recorders.derive import DeriveParameters

__all__ = ["TimeseriesCsv", "QUEUED_BYTES", "PIPE_BYTES"]


class TimeseriesCsv:
    """Streams rows of floats to a CSV file as the run goes.

    Floats are written in their shortest round-trip form (``format_rows``), so the file holds
    exactly the numbers of the run. With ``background=True`` (default) rows go as packed
    doubles to a writer process (``orchestration.recorders._csv_writer``) that formats them on the other
    core; otherwise they are formatted here. Handing rows over never waits for that process: a
    thread of this process feeds the pipe, so a writer that starts slowly (its imports) or
    stalls holds up at most ``QUEUED_BYTES`` of blocks here, not the run's loop. Either way only
    whole lines reach the file; a run killed mid-way keeps every row that reached the writer.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], *, block_rows: int = 200,
                 background: bool = True, metrics_path: str | Path | None = None,
                 derive: "DeriveParameters | None" = None) -> None:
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
        self._queue: queue.Queue | None = None
        self._room = threading.Condition()   # guards _queued, the bytes handed to the pump not yet written
        self._queued = 0
        self._pump: threading.Thread | None = None
        self._pump_error: BaseException | None = None
        self.derive = derive
        if derive is not None and not background:
            raise ValueError("derive: the rows are derived in the writer process, which needs background=True")
        if background:
            command = [sys.executable, "-m", "orchestration.recorders._csv_writer", str(self.path),
                       str(derive.raw_width if derive is not None else len(columns))]
            if metrics_path is not None:
                command.append(str(metrics_path))   # the writer marks it if this process dies
            if derive is not None:
                command += ["--derive", derive.to_json()]
            # one BLAS thread: the writer's array math is element-wise, and idle BLAS threads
            # spinning on the run's core would cost the loop more than they ever give
            env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"} if derive is not None else None
            self._proc = subprocess.Popen(command, stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE if derive is not None else None, env=env)
            _widen_pipe(self._proc.stdin.fileno())
            self._queue = queue.Queue()
            self._pump = threading.Thread(target=self._feed_writer, name=f"csv-pump-{self._proc.pid}", daemon=True)
            self._pump.start()
        else:
            self._file = open(self.path, "ab")
        self._closed = False

    @property
    def writer_pid(self) -> int | None:
        """Pid of the writer process (None when rows are formatted in this process)."""
        return self._proc.pid if self._proc is not None else None

    def _feed_writer(self) -> None:
        """The pump thread: hand queued blocks to the writer's pipe (the GIL is free while it waits)."""
        stdin = self._proc.stdin
        while True:
            data = self._queue.get()
            if data is None:
                return
            try:
                stdin.write(data)
                stdin.flush()
            except (OSError, ValueError) as exc:   # the writer died; close() reports it
                with self._room:
                    self._pump_error = exc
                    self._room.notify_all()
                return
            with self._room:
                self._queued -= memoryview(data).nbytes
                self._room.notify()

    def _send(self, data) -> None:
        """Hand a bytes-like block of whole rows on: to the pump thread, or format it here."""
        if self._queue is not None:
            size = memoryview(data).nbytes
            with self._room:
                while self._queued and self._queued + size > QUEUED_BYTES and self._pump_error is None:
                    self._room.wait()
                if self._pump_error is not None:
                    return
                self._queued += size
            self._queue.put(data)
        else:
            self._file.write(format_rows(data, len(self.columns)))
            self._file.flush()

    def write(self, row) -> None:
        """Write one row (a sequence of ``len(columns)`` floats); rows go on in blocks."""
        self._row.pack_into(self._block, self._pending * self._row.size, *row)
        self._pending += 1
        if self._pending == self._block_rows:
            self.flush()

    def write_raw(self, data) -> None:
        """Hand over a block of raw step values to derive (``derive`` mode): whole raw rows, bytes-like.

        The data is handed on as it is: the caller must not change it afterwards.
        """
        if self._closed or not len(data):
            return
        self._send(data)
        self.rows += len(data) // (8 * self.derive.raw_width)

    def write_block(self, rows) -> None:
        """Write whole rows at once: a C-contiguous float64 array of shape (n, len(columns)).

        The array is handed on as it is: the caller must not change it afterwards.
        """
        if self._closed or not len(rows):
            return
        self.flush()
        self._send(memoryview(rows).cast("B"))
        self.rows += len(rows)

    def flush(self) -> None:
        """Hand the rows of :meth:`write` written so far on."""
        if not self._pending or self._closed:
            return
        self._send(bytes(memoryview(self._block)[: self._pending * self._row.size]))
        self.rows += self._pending
        self._pending = 0

    def close(self) -> dict | None:
        """Flush and wait until every row is on disk.

        Returns
        -------
        dict or None
            In ``derive`` mode, the writer's deriver state (``BlockDeriver.result``); else None.

        Raises
        ------
        OSError
            If the writer process died or failed (its rows so far are on disk).
        """
        if self._closed:
            return None
        self.flush()
        self._closed = True
        if self._proc is None:
            self._file.close()
            return None
        self._queue.put(None)
        self._pump.join()
        try:
            if self._pump_error is None:
                self._proc.stdin.write(END_MARKER)
            self._proc.stdin.close()
        except OSError as exc:
            self._pump_error = self._pump_error or exc
        # the writer's own child: its pickle is trusted like its rows
        result = self._proc.stdout.read() if self._proc.stdout is not None else None
        if self._proc.wait() != 0 or self._pump_error is not None or (self.derive is not None and not result):
            raise OSError(f"CSV writer for {self.path} failed (exit status {self._proc.returncode}"
                          + (f", {self._pump_error}" if self._pump_error else "")
                          + (", no derived state returned" if self.derive is not None and not result else "") + ")")
        if self.derive is None:
            return None
        import pickle

        return pickle.loads(result)

    def __enter__(self) -> "TimeseriesCsv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: Bytes of blocks a run may hand over before the writer took them (seconds of a real-time run,
#: a few dozen blocks of a lockstep one): past that, a writer that fell behind slows the run
#: down instead of filling memory. A lockstep loop in C outruns the writer, and the whole run
#: waits for the writer at its end anyway, so a longer queue would only hold more memory.
QUEUED_BYTES = 8 << 20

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
