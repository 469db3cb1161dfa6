"""Real-time sessions: the law on its own thread at a fixed period, on the freshest measurement."""

from __future__ import annotations

import threading
import time

import zenoh

from ..laws import ControlLaw
from ..laws.registry import check_diagnostics, law_step_error
from ..open_request import DEFAULT_PERIOD
from ..pacing import Ticker, grid_ns
from ..protocol import FLAG_RESET, Measurement, SessionKeys, encode_command
from ..realtime import GC_HOLD, start_thread
from ..robot import ReferenceSample
from ..stats import RunningStats
from .base import Checkpointer, ControlSession, finite_command

__all__ = ["RealtimeSession", "MEASUREMENT_RING"]

#: Capacity of a real-time session's measurement ring, drained by its tick thread every tick.
MEASUREMENT_RING = 64
#: Where in each period of the host's monotonic clock a session ticks (the loop steps at 0).
TICK_PHASE = 0.5


class RealtimeSession(ControlSession):
    """The law on its own thread at a fixed period, on the freshest measurement.

    Parameters
    ----------
    period : float, default 1e-3
        Tick period in s. Deadlines are absolute, ``t0 + n·period``; a tick woken more than a
        whole period late skips the missed ticks (counted in ``overruns``) instead of catching up.
    spin_ns : int, optional
        Spin this long before each deadline; default ``pacing.spin_margin_ns`` for the tick
        thread's scheduling policy.

    Notes
    -----
    Commands carry ``seq`` = tick number and ``k`` = the step index of the measurement used.
    Nothing is published before the first measurement arrives. Measurements wait in a ring
    (:data:`MEASUREMENT_RING`) that the tick thread drains at each tick, so no subscriber
    thread competes with the tick for the GIL. While a real-time session is open the garbage
    collector of the process is held off (``realtime.GC_HOLD``).
    """

    timing = "realtime"

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw, kind: str,
                 *, period: float = DEFAULT_PERIOD, spin_ns: int | None = None,
                 checkpointer: Checkpointer | None = None) -> None:
        super().__init__(session, sid, slot, keys, law, kind, checkpointer=checkpointer)
        self.period = period
        self._period_ns = max(1, round(period * 1e9))
        self._spin_ns = spin_ns
        self.ticks = 0
        self.overruns = 0
        self.no_new_measurement = 0
        self.period_error_us = RunningStats()
        # (measurement, arrival number), replaced as a whole so the tick thread reads a consistent pair.
        self._latest: tuple[Measurement, int] | None = None
        self._arrivals = 0
        # Reset requests are counted, not flagged, so one arriving while a tick consumes the
        # previous one is not lost.
        self._resets_requested = 0
        self._stop = threading.Event()
        self._try_recv = None
        self._gc_held = False
        self._thread = threading.Thread(target=self._run, name=f"realtime-{sid[:8]}", daemon=True)
        start_thread(self._thread)

    @property
    def tick_thread_id(self) -> int | None:
        """Native id of the tick thread (for its scheduling report)."""
        return self._thread.native_id

    def start(self) -> None:
        """Subscribe to the meas key into a ring the tick thread drains; hold the collector off."""
        with self._close_lock:
            if self._started or self.closed:
                return
            self._started = True
            GC_HOLD.acquire()
            self._gc_held = True
            self._measurements = self._zenoh.declare_subscriber(
                self.keys.meas, zenoh.handlers.RingChannel(MEASUREMENT_RING))
            self._try_recv = self._measurements.try_recv

    @classmethod
    def command_qos(cls) -> dict:
        # DROP: a tick must never block on a slow reader; the next tick's command supersedes it.
        return dict(express=True, priority=zenoh.Priority.REAL_TIME,
                    congestion_control=zenoh.CongestionControl.DROP)

    def on_measurement(self, payload: bytes) -> None:
        plaintext = self._open(payload)
        if plaintext is None:
            return
        measurement = self._decode(plaintext)
        if measurement is None or self._breaks_rules(measurement, contiguous=False):
            return
        self._next_k = measurement.k + 1
        if measurement.flags & FLAG_RESET:
            self._resets_requested += 1
        self._arrivals += 1
        self._latest = (measurement, self._arrivals)

    def _run(self) -> None:
        # built here: the spin follows this thread's policy; on the half-period grid of the host's
        # clock, so that a loop on the whole-period grid (the project's) sees the same phase
        # from every run and every instance (docs/protocol.md §6.3)
        ticker = Ticker(self._period_ns, spin_ns=self._spin_ns, start_ns=grid_ns(self._period_ns, phase=TICK_PHASE))
        law = self.law
        cmd = self._cmd
        seal = self._seal_cmd
        stop = self._stop
        last_arrival = 0
        resets_applied = 0
        while not stop.is_set():
            n, woke, late = ticker.wait()
            self.overruns = ticker.overruns
            self.period_error_us.add(late / 1000.0)
            self.ticks += 1
            try_recv = self._try_recv
            if try_recv is not None:
                while (sample := try_recv()) is not None:
                    self.on_sample(sample)
            latest = self._latest
            if latest is not None:
                measurement, arrival = latest
                if arrival == last_arrival:
                    self.no_new_measurement += 1
                last_arrival = arrival
                requested = self._resets_requested
                if requested != resets_applied:
                    resets_applied = requested
                    law.reset()
                try:
                    v = finite_command(law.step(measurement.k, measurement.q, ReferenceSample._make(measurement.ref)))
                    command = encode_command(n, measurement.k, v, check_diagnostics(law.diagnostics))
                except Exception as exc:   # as in lockstep: any exception of the law is a law_error
                    self.report_error("law_error", law_step_error(self.kind, measurement.k, exc), seq=measurement.seq)
                else:
                    with self._lock:
                        if not self.closed:
                            cmd.put(seal(command))
                    self.steps += 1
                    if self.checkpointer is not None:
                        self._count_step(measurement.seq, measurement.k)
                        if self._checkpoint_due is not None:
                            self._put_checkpoint()
            self.exec_us.add((time.perf_counter_ns() - woke) / 1000.0)

    def report(self) -> dict:
        doc = super().report()
        doc.update(period_s=self.period, ticks=self.ticks, overruns=self.overruns,
                   no_new_measurement=self.no_new_measurement,
                   period_error_us=self._stats_doc(self.period_error_us))
        return doc

    def close(self) -> None:
        if self.closed:
            return
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._try_recv = None
        super().close()
        if self._gc_held:
            self._gc_held = False
            GC_HOLD.release()
