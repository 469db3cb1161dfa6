"""How fast the machine is today: the indicators a benchmark run's header reports.

The machines this project runs on are shared VMs whose speed varies from day to day, so every
table says what kind of day it was measured on, in figures that do not depend on the bench's
code: a fixed CPU-bound Python loop (:func:`reference_loop_ms`), a fixed loop of kernel
crossings (:func:`syscall_loop_ms`), the kernel's wake-up latency at normal priority
(``cyclictest``, :func:`wakeup_avg_us`), the CPU time stolen by the hypervisor and the load
average. The loops must never change: their times compare across days only while they are
the same loops.
"""

from __future__ import annotations

import os
import statistics
import time

__all__ = ["cpu_jiffies", "measure", "reference_loop_ms", "steal_fraction", "syscall_loop_ms", "wakeup_avg_us"]

#: iterations of the reference loop (fixed, see the module docstring)
_LOOP_N = 1_000_000
#: kernel crossings of the syscall loop (fixed)
_SYSCALL_N = 100_000


def _median_ms(work, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        work()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def reference_loop_ms(repeats: int = 5) -> float:
    """Median time of a fixed pure-Python integer loop (one core, no memory traffic), in ms."""
    def work() -> int:
        total = 0
        for i in range(_LOOP_N):
            total += i * i & 0xFF
        return total

    return _median_ms(work, repeats)


def syscall_loop_ms(repeats: int = 5) -> float:
    """Median time of a fixed number of ``getppid`` system calls (kernel crossings), in ms."""
    def work() -> None:
        getppid = os.getppid
        for _ in range(_SYSCALL_N):
            getppid()

    return _median_ms(work, repeats)


def wakeup_avg_us(seconds: float) -> float | None:
    """The average wake-up latency of ``cyclictest`` at normal priority, 1 ms period, in µs.

    None without ``cyclictest`` (Debian ``rt-tests``) or when it fails.
    """
    from benchmarks.bench_realtime import cyclictest

    found = cyclictest(0, 1000, seconds)
    return found.get("avg_us") if found else None


def cpu_jiffies() -> tuple[int, int] | None:
    """``(steal, total)`` of the ``cpu`` line of ``/proc/stat``, or None where there is none."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal guest guest_nice; guest time is in user's
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def steal_fraction(start: tuple[int, int] | None, end: tuple[int, int] | None) -> float | None:
    """The fraction of CPU time the hypervisor stole between two :func:`cpu_jiffies` readings."""
    if start is None or end is None or end[1] <= start[1]:
        return None
    return (end[0] - start[0]) / (end[1] - start[1])


def measure(quick: bool) -> dict:
    """The indicators now: ``reference_loop_ms``, ``syscall_loop_ms``, ``wakeup_avg_us``, ``loadavg``.

    Parameters
    ----------
    quick : bool
        A 1 s ``cyclictest`` instead of 5 s.
    """
    return {"reference_loop_ms": reference_loop_ms(), "syscall_loop_ms": syscall_loop_ms(),
            "wakeup_avg_us": wakeup_avg_us(1.0 if quick else 5.0), "loadavg": os.getloadavg()[0]}
