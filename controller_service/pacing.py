"""Pacing a loop to the wall clock on absolute deadlines: sleep, then spin the last part.

One implementation for every paced loop of the project: the orchestrator's real-time loop, a
real-time session's tick thread in the service, the ROS 2 controller node's clock and the
benchmarks' pacing floor.

Each wait sleeps until :func:`spin_margin_ns` before the deadline, then spins on
``time.perf_counter_ns``: ``time.sleep`` alone overshoots by tens of µs; a spin alone would burn
a core. How long to spin depends on the thread's scheduling policy:

* under SCHED_FIFO, a fifth of the period and at most :data:`FIFO_SPIN_MAX_NS`: a loop that spins
  through the whole period would starve its own message threads, which share its priority;
* at normal priority, four fifths of the period: the spin keeps the vCPU from halting between
  ticks, and on virtual machines the wake-up from a halted vCPU is the latency floor (cyclictest
  an order of magnitude slower idle than with its vCPUs kept busy). The normal scheduler still
  preempts the spin for any other runnable thread, and the sleep of each period leaves the GIL
  free.
"""

from __future__ import annotations

import os
import time

__all__ = ["FIFO_SPIN_MAX_NS", "spin_margin_ns", "thread_is_fifo", "sleep_until_ns", "grid_ns", "Ticker", "AwakeTime"]

#: The longest spin before a deadline under SCHED_FIFO (ns).
FIFO_SPIN_MAX_NS = 200_000


def spin_margin_ns(period_ns: int, *, fifo: bool) -> int:
    """How long before each deadline a loop of this period stops sleeping and spins (ns)."""
    if fifo:
        return min(FIFO_SPIN_MAX_NS, period_ns // 5)
    return period_ns * 4 // 5


def thread_is_fifo() -> bool:
    """True when the calling thread runs under SCHED_FIFO (Linux: policy 0 is the calling thread)."""
    try:
        return os.sched_getscheduler(0) == os.SCHED_FIFO
    except (AttributeError, OSError):   # no sched_getscheduler on this platform
        return False


def sleep_until_ns(deadline_ns: int, spin_ns: int) -> int:
    """Sleep until ``spin_ns`` before ``deadline_ns`` (``time.perf_counter_ns``), spin to it; the wake-up time."""
    now = time.perf_counter_ns()
    remaining = deadline_ns - now - spin_ns
    if remaining > 0:
        time.sleep(remaining * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


def grid_ns(period_ns: int, *, phase: float = 0.0, after_ns: int | None = None) -> int:
    """The first instant at or after ``after_ns`` on the grid ``phase·period (mod period)`` of the clock.

    ``time.perf_counter_ns`` is CLOCK_MONOTONIC on Linux, the same clock in every process of a
    host: loops that start on one grid keep one phase to each other, run after run. The
    real-time loop steps on phase 0 and a service's real-time session ticks on phase 0.5
    (docs/protocol.md §6.3).

    Parameters
    ----------
    period_ns : int
        The grid's period (ns), > 0.
    phase : float, default 0.0
        Where in the period, in [0, 1).
    after_ns : int, optional
        Not before this instant (``time.perf_counter_ns``); default one period from now.
    """
    after_ns = time.perf_counter_ns() + period_ns if after_ns is None else int(after_ns)
    offset = int(phase * period_ns) % period_ns
    return after_ns + (offset - after_ns) % period_ns


class Ticker:
    """Ticks on absolute deadlines ``t0 + n·period``; a tick woken a whole period late skips the missed ones.

    Build it on the thread that waits: the spin margin follows that thread's policy.

    Parameters
    ----------
    period_ns : int
        The period (ns), > 0.
    spin_ns : int, optional
        Spin this long before each deadline; default :func:`spin_margin_ns` for the calling
        thread's policy.
    start_ns : int, optional
        The first deadline (``time.perf_counter_ns``); default one period from now.

    Attributes
    ----------
    overruns : int
        Ticks skipped because a wake-up came more than a period late.
    """

    def __init__(self, period_ns: int, *, spin_ns: int | None = None, start_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns: got {period_ns!r}, expected an integer > 0")
        self.period_ns = int(period_ns)
        self.spin_ns = spin_margin_ns(self.period_ns, fifo=thread_is_fifo()) if spin_ns is None else int(spin_ns)
        self._t0 = time.perf_counter_ns() + self.period_ns if start_ns is None else int(start_ns)
        self._n = 0
        self.overruns = 0

    def wait(self) -> tuple[int, int, int]:
        """Wait for the next tick: ``(tick number n, wake-up time ns, lateness ns past n's deadline)``."""
        period = self.period_ns
        deadline = self._t0 + self._n * period
        woke = sleep_until_ns(deadline, self.spin_ns)
        late = woke - deadline
        if late > period:
            missed = late // period
            self._n += missed
            self.overruns += missed
            late -= missed * period
        n = self._n
        self._n += 1
        return n, woke, late


class AwakeTime:
    """How long a polling loop was running since :meth:`reset`, a stall of its own counted short.

    Each :meth:`tick` adds the time since the tick before, at most ``credit_ns``. A watchdog
    that judges a peer's silence by it forgives a stall of the loop itself (nothing could be
    received while it did not run) and still finds a dead peer on a machine that stalls again
    and again: a restart of the count at every late wake-up would never let it reach the
    watchdog there.

    Parameters
    ----------
    credit_ns : int
        The most one tick adds (ns), > 0: two periods of the loop.

    Attributes
    ----------
    ns : int
        The running time counted since the last :meth:`reset` (ns).
    """

    __slots__ = ("credit_ns", "ns", "_ticked_ns")

    def __init__(self, credit_ns: int) -> None:
        if credit_ns <= 0:
            raise ValueError(f"credit_ns: got {credit_ns!r}, expected an integer > 0")
        self.credit_ns = int(credit_ns)
        self.ns = 0
        self._ticked_ns: int | None = None

    def tick(self, now_ns: int) -> int:
        """Count a wake-up at ``now_ns``; returns :attr:`ns`."""
        if self._ticked_ns is not None:
            self.ns += min(now_ns - self._ticked_ns, self.credit_ns)
        self._ticked_ns = now_ns
        return self.ns

    def reset(self) -> None:
        """Count from zero again (the peer was heard); the next tick still adds its time since this one's."""
        self.ns = 0
