"""The one pacing implementation (controller_service.pacing) every paced loop uses."""

from __future__ import annotations

import os
import threading
import time

import pytest

from controller_service import pacing
from controller_service.pacing import (FIFO_SPIN_MAX_NS, AwakeTime, Ticker, grid_ns, sleep_until_ns, spin_margin_ns,
                                       thread_is_fifo)


@pytest.mark.parametrize("period_us, fifo, spin_us", [
    (1000, False, 800), (500, False, 400), (200, False, 160),   # normal priority: 4/5 of the period
    (1000, True, 200), (500, True, 100), (200, True, 40),       # SCHED_FIFO: 1/5, at most 200 µs
    (20_000, True, 200), (20_000, False, 16_000),
])
def test_the_loop_spins_longer_at_normal_priority_than_under_sched_fifo(period_us, fifo, spin_us):
    assert spin_margin_ns(period_us * 1000, fifo=fifo) == spin_us * 1000


def test_sleep_until_returns_at_or_after_the_deadline():
    deadline = time.perf_counter_ns() + 2_000_000
    woke = sleep_until_ns(deadline, spin_ns=500_000)
    assert woke >= deadline


def test_a_ticker_woken_periods_late_skips_the_missed_ticks_instead_of_catching_up(monkeypatch):
    # the wake-ups given, not slept: a machine that stalls between two waits must not decide it
    period = 1_000_000
    asked, wakes = [], iter([3 * period + period // 2, 4 * period + 10])
    monkeypatch.setattr(pacing, "sleep_until_ns", lambda deadline, spin: asked.append(deadline) or next(wakes))
    ticker = Ticker(period, spin_ns=0, start_ns=0)
    # woken 3.5 periods after the first deadline: ticks 0, 1, 2 are missed, tick 3 is half a period late
    assert ticker.wait() == (3, 3 * period + period // 2, period // 2) and ticker.overruns == 3
    # the next deadline is tick 4's, not tick 1's
    assert ticker.wait() == (4, 4 * period + 10, 10) and ticker.overruns == 3
    assert asked == [0, 4 * period]


def test_a_ticker_refuses_a_period_that_is_not_positive():
    with pytest.raises(ValueError, match="period_ns: got 0, expected an integer > 0"):
        Ticker(0)


def test_a_ticker_spins_as_its_threads_policy_asks():
    assert Ticker(1_000_000).spin_ns == spin_margin_ns(1_000_000, fifo=thread_is_fifo())
    assert Ticker(1_000_000, spin_ns=5).spin_ns == 5


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_a_ticker_built_on_a_fifo_thread_spins_the_fifo_margin():
    seen = {}

    def on_fifo_thread():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        seen["fifo"], seen["spin"] = thread_is_fifo(), Ticker(1_000_000).spin_ns

    thread = threading.Thread(target=on_fifo_thread)
    thread.start()
    thread.join()
    assert seen == {"fifo": True, "spin": FIFO_SPIN_MAX_NS}
    assert not thread_is_fifo()   # the policy was the other thread's alone


@pytest.mark.parametrize("after, phase, expected", [
    (1_000_000, 0.0, 1_000_000), (1_000_001, 0.0, 2_000_000), (999_999, 0.0, 1_000_000),
    (1_000_000, 0.5, 1_500_000), (1_600_000, 0.5, 2_500_000), (1_500_000, 0.5, 1_500_000),
])
def test_grid_ns_is_the_first_instant_on_the_grid_not_before_after(after, phase, expected):
    # the loop's steps (phase 0) and a session's ticks (phase 0.5) keep one phase to each other
    assert grid_ns(1_000_000, phase=phase, after_ns=after) == expected


def test_awake_time_counts_each_tick_at_most_its_credit_and_starts_again_at_reset():
    awake = AwakeTime(2_000)
    assert awake.tick(10_000) == 0   # the first tick has nothing before it
    assert awake.tick(11_000) == 1_000
    assert awake.tick(61_000) == 3_000   # a stall of 50 µs counts the credit of 2 µs
    awake.reset()
    assert awake.ns == 0 and awake.tick(61_500) == 500


@pytest.mark.parametrize("credit", [0, -1])
def test_awake_time_refuses_a_credit_that_is_not_positive(credit):
    with pytest.raises(ValueError, match=r"credit_ns: got -?\d+, expected an integer > 0"):
        AwakeTime(credit)
