"""The recorder: the observer of every step (its errors and metrics, the CSV stream, the figures, the series)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

from ..metrics import TimingStats
from .csv import TimeseriesCsv
from .derive import RAW_RTT, BlockDeriver, DeriveParameters, FigureBuffer

__all__ = ["Recorder", "WRITER_DERIVES_FROM_STEPS", "LOCKSTEP_BLOCK_ROWS", "REALTIME_BLOCK_ROWS"]

LOCKSTEP_BLOCK_ROWS, REALTIME_BLOCK_ROWS = 1000, 100
#: A lockstep run of at least this many steps has its blocks derived by the CSV writer process
#: (a real-time run always): the loop saves its share of each step, but the writer starts later
#: (it imports numpy) and derives as well as formats every row, so only a long run ends sooner
#: (benchmarks/bench_cosim.py measures both sides).
WRITER_DERIVES_FROM_STEPS = 20_000

class Recorder:
    """Observer of every step: errors and metrics, the CSV stream, the figure buffer, the series.

    :meth:`record` only packs the step's raw values (states, reference, command, disturbance,
    diagnostics) into a preallocated block; every ``block_rows`` steps the block is derived at
    once (:class:`~orchestration.recorders.derive.BlockDeriver`: reference state, errors, metric sums, L2
    integrals; bit-identical to the per-step formulas) and streamed to the CSV, the figure
    buffer and, with ``keep_series``, the run's in-memory series. A run that writes a CSV, keeps
    no series, is not stepped in C (``fast_loop``) and is long (``WRITER_DERIVES_FROM_STEPS``) or real time hands its raw blocks to
    the CSV writer process, which derives them on the other core and returns the sums and
    figure rows at :meth:`close`; otherwise they are derived here. With :attr:`live` set (a
    ``orchestration.live.LiveStream``), every step whose index reaches its ``next_k`` is also
    offered to the live stream as the raw values just packed.

    Parameters
    ----------
    scenario : Scenario
        The run's scenario (step, geometry, metric parameters, number of steps).
    out_dir : path or None
        Where ``timeseries.csv`` goes; None: nothing is written.
    realtime : bool
        Record the real-time columns too (``REALTIME_COLUMNS``).
    keep_series : bool, default False
        Keep every row in memory (``series``; 8 bytes per column and step, about 7 MB for a
        20 s run at 1 kHz, 180 MB for 10 minutes).
    block_rows : int, optional
        Steps per block (a run killed mid-block loses at most these rows): 1,000 in lockstep,
        where fewer, larger blocks cost least; 100 in real time, where handing a block on must
        fit in the slack of one period without making the next step late.
    fast_loop : bool, default False
        The loop takes a fraction of the writer's time a row (the step kernel,
        ``orchestration.kernel``): derive here at any length, so the writer only formats.
    """

    def __init__(self, scenario, out_dir: Path | None, *, realtime: bool, keep_series: bool = False,
                 block_rows: int | None = None, fast_loop: bool = False) -> None:
        import numpy as np

        parameters = DeriveParameters.for_scenario(scenario, realtime=realtime)
        self.deriver = BlockDeriver(parameters)
        self.timing = TimingStats()
        self.columns = parameters.columns
        # derived in the writer process when nothing here needs the rows as the run goes, the
        # loop is slower than the writer, and the run is long enough to pay for the writer's
        # slower start (numpy)
        self._derive_here = (out_dir is None or keep_series or fast_loop
                             or not (realtime or scenario.n_steps >= WRITER_DERIVES_FROM_STEPS))
        # out_dir None: metrics only (campaigns), nothing written
        self.csv = TimeseriesCsv(out_dir / "timeseries.csv", self.columns, metrics_path=out_dir / "metrics.json",
                                 derive=None if self._derive_here else parameters) \
            if out_dir is not None else _NoCsv()
        self.series = np.empty((scenario.n_steps, len(self.columns))) if keep_series else None
        self.steps = 0          # steps handed on so far; record() adds to the pending block
        self._width = parameters.raw_width
        self._raw = struct.Struct(f"<{self._width}d")
        self._raw_size = self._raw.size
        self._pack = self._raw.pack_into
        self._block_rows = block_rows = block_rows or (REALTIME_BLOCK_ROWS if realtime else LOCKSTEP_BLOCK_ROWS)
        self._block = bytearray(self._raw_size * block_rows)
        self._pending = 0
        #: the live stream (``orchestration.live.LiveStream``) that samples the steps, or None
        self.live = None

    @property
    def tracking(self):
        """The tracking metric sums (complete after :meth:`close`)."""
        return self.deriver.tracking

    @property
    def l2(self):
        """The L2 metric sums of an HC run, else None (complete after :meth:`close`)."""
        return self.deriver.l2

    @property
    def figures(self) -> FigureBuffer:
        """The figure rows (complete after :meth:`close`)."""
        return self.deriver.figures

    def record(self, k: int, q, qm, ref, v1: float, v2: float, d, diag, rtt_ns: int | None,
               realtime: tuple = ()) -> None:
        """Record step k (steps come in order from 0); ``rtt_ns``: the lockstep round trip (None in real time)."""
        i = self._pending
        offset = i * self._raw_size
        self._pack(self._block, offset, *q, *qm, *ref, v1, v2, *d, *diag,
                   math.nan if rtt_ns is None else rtt_ns * 1e-3, *realtime)
        self._pending = i + 1
        live = self.live
        if live is not None and k >= live.next_k:
            live.offer(k, self._block[offset:offset + self._raw_size], self.timing)
        if i + 1 == self._block_rows:
            self.flush()

    def free_rows(self):
        """The pending block's unwritten raw rows, a (rows, raw width) float64 array over its own memory.

        For a writer in C (``orchestration.kernel``): it fills the first rows, then :meth:`filled`.
        """
        import numpy as np

        return np.frombuffer(self._block, dtype=float).reshape(self._block_rows, self._width)[self._pending:]

    def filled(self, n: int, k0: int) -> None:
        """Take ``n`` rows written into :meth:`free_rows` (steps k0 …): offer the live stream its samples, hand a full block on."""
        first = self._pending
        self._pending = first + n
        live = self.live
        if live is not None:
            size = self._raw_size
            k = max(k0, live.next_k)
            while k < k0 + n:
                offset = (first + k - k0) * size
                live.offer(k, self._block[offset:offset + size], self.timing)
                k = max(k + 1, live.next_k)
        if self._pending == self._block_rows:
            self.flush()

    def flush(self) -> None:
        """Hand the pending block on: derive it here, or send it to the writer that derives it."""
        import numpy as np

        n = self._pending
        if n == 0:
            return
        block = memoryview(self._block)[:n * self._raw_size]
        if not self._derive_here:
            block = bytes(block)   # a copy for the writer: _block is reused
        raw = np.frombuffer(block).reshape(n, self._width)
        rtt = raw[:, RAW_RTT]
        if not np.isnan(rtt).all():
            self.timing.rtt_us.frombytes(np.ascontiguousarray(rtt).tobytes())
        self._pending = 0
        k0, self.steps = self.steps, self.steps + n
        if not self._derive_here:
            self.csv.write_raw(block)
            return
        rows = self.deriver.derive(raw)
        if self.series is not None:
            self.series[k0:k0 + n] = rows
        self.csv.write_block(rows)

    def offer_last(self) -> None:
        """Hand the last recorded step to the live stream, if it was not sampled (after :meth:`close`).

        Every block but the last is full, so step k's raw values stay at row ``k % block_rows``
        of the reused block.
        """
        k = self.steps - 1
        if self.live is None or k < 0 or k == self.live.last_k:
            return
        offset = (k % self._block_rows) * self._raw_size
        self.live.offer(k, self._block[offset:offset + self._raw_size], self.timing)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            result = self.csv.close()
            if result is not None:
                self.deriver.adopt(result)


class _NoCsv:
    def write_block(self, rows) -> None:
        pass

    def close(self) -> None:
        return None
