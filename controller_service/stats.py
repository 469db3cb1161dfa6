"""Bounded-memory statistics and log limiters of the service's sessions and nodes."""

from __future__ import annotations

import math
import time
from array import array

__all__ = ["RunningStats", "ErrorLogLimiter", "BurstLogLimiter"]


class RunningStats:
    """Mean over all samples and percentiles over the most recent ``window``, in bounded memory.

    Parameters
    ----------
    window : int, default 4096
        Size of the ring buffer of recent samples the percentiles are taken from.
    """

    def __init__(self, window: int = 4096) -> None:
        self.window = window
        self.count = 0
        self.total = 0.0
        self.maximum = -math.inf
        self._ring = array("d", bytes(8 * window))

    def add(self, value: float) -> None:
        """Record one sample."""
        self._ring[self.count % self.window] = value
        self.count += 1
        self.total += value
        if value > self.maximum:
            self.maximum = value

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def percentile(self, q: float) -> float:
        """The q-th percentile (0 < q ≤ 100, nearest rank) of the recent samples; NaN if none."""
        n = min(self.count, self.window)
        if n == 0:
            return math.nan
        recent = sorted(self._ring[:n])
        return recent[max(0, math.ceil(q / 100.0 * n) - 1)]

    def summary(self) -> dict:
        """``{"mean", "p99", "max", "n"}``; the numbers are None while there are no samples (JSON has no NaN)."""
        if not self.count:
            return {"mean": None, "p99": None, "max": None, "n": 0}
        return {"mean": self.mean, "p99": self.percentile(99.0), "max": self.maximum, "n": self.count}


class ErrorLogLimiter:
    """Decide which errors to log: the first ``first`` ones, then every ``every``-th.

    So a flood of garbage packets costs a few log lines, not one per packet.
    """

    def __init__(self, first: int = 10, every: int = 1000) -> None:
        self.first = first
        self.every = every
        self.count = 0

    def should_log(self) -> bool:
        """Count one error; True when this one is to be logged."""
        self.count += 1
        return self.count <= self.first or self.count % self.every == 0


class BurstLogLimiter:
    """Decide which dropped records to log: the first of each burst (after ``quiet`` s without one).

    Dropped records are answered with nothing, so this is their only trace besides the counters.
    """

    def __init__(self, quiet: float = 1.0) -> None:
        self.quiet_ns = int(quiet * 1e9)
        self.count = 0
        self._last_ns = -self.quiet_ns - 1

    def should_log(self) -> bool:
        """Count one drop; True when it starts a new burst."""
        self.count += 1
        now = time.perf_counter_ns()
        starts = now - self._last_ns > self.quiet_ns
        self._last_ns = now
        return starts
