"""Fault injection (the scenario's ``[faults]`` table): manipulators between plant and controller.

``FaultyLink`` wraps any ``ControllerLink`` and, deterministically from the scenario seed:

* drops measurements (the controller gets the last delivered one again) and commands (the
  plant holds the last delivered one), each with a probability per step;
* delays measurements and commands by a fixed time plus a uniform jitter, in whole steps,
  never reordering them (a sample is never delivered before an older one);
* freezes the sensor over [freeze_start, freeze_end) (the measurement sticks at its value at
  freeze_start);
* adds a noise burst of standard deviation ``burst_std`` over [burst_start, burst_end);
* crashes the controller at ``controller_crash_time``: a hook kills the real service where the
  run owns one (the embedded service), else the link raises ``ControllerLost``.

Counts of what was injected go to ``metrics.json`` under ``faults``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

__all__ = ["FAULT_DEFAULTS", "FaultyLink", "faults_active"]

#: Keys of the ``[faults]`` table and their defaults (no fault).
FAULT_DEFAULTS: dict = {
    "measurement_drop": 0.0,      # probability per step
    "measurement_delay": 0.0,     # s
    "measurement_jitter": 0.0,    # s, uniform extra delay in [0, jitter]
    "command_drop": 0.0,
    "command_delay": 0.0,
    "command_jitter": 0.0,
    "freeze_start": None,         # s
    "freeze_end": None,           # s
    "burst_start": None,          # s
    "burst_end": None,            # s
    "burst_std": [0.0, 0.0, 0.0, 0.0],
    "controller_crash_time": None,   # s
}


def faults_active(faults: dict) -> bool:
    """True when the table asks for any fault."""
    return any(faults.get(k) != v for k, v in FAULT_DEFAULTS.items())


def _steps(seconds: float, h: float) -> int:
    return int(round(seconds / h))


def _window(faults: dict, start: str, end: str, h: float) -> tuple[int, int] | None:
    if faults[start] is None:
        return None
    return _steps(faults[start], h), _steps(faults[end], h)


class _DelayLine:
    """Delivers item k−n_k at step k, n_k = fixed + U{0…jitter}, never going back in time."""

    def __init__(self, fixed: int, jitter: int, drop: float, rng: np.random.Generator) -> None:
        self.fixed, self.jitter, self.drop = fixed, jitter, drop
        self.rng = rng
        self.buffer: deque = deque(maxlen=fixed + jitter + 1)
        self.delivered_index = -1
        self.delivered = None
        self.drops = 0
        self.delayed = 0

    def push(self, k: int, item):
        """Add item k and return (what is delivered at step k, or None before the first)."""
        self.buffer.append((k, item))
        delay = self.fixed + (int(self.rng.integers(0, self.jitter + 1)) if self.jitter else 0)
        if self.drop and self.rng.random() < self.drop:
            self.drops += 1
            return self.delivered
        want = k - delay
        if want > self.delivered_index:
            for index, candidate in reversed(self.buffer):
                if index <= want:
                    self.delivered_index, self.delivered = index, candidate
                    break
        if self.delivered_index < k:
            self.delayed += 1
        return self.delivered


class FaultyLink:
    """A ``ControllerLink`` with the faults of a scenario applied around it.

    Parameters
    ----------
    link : ControllerLink
        The real link.
    faults : dict
        The scenario's validated ``[faults]`` table.
    h : float
        Step in s.
    seed : int
        Scenario seed; faults draw from their own stream, independent of the noise.
    on_crash : callable, optional
        Called at the crash time to kill the controller for real. Without it the link raises
        ``ControllerLost`` at that step.
    """

    def __init__(self, link, faults: dict, h: float, seed: int, on_crash: Callable[[], None] | None = None) -> None:
        self.link = link
        self.h = h
        rng = np.random.Generator(np.random.PCG64([seed, 0xFA17]))
        self._meas = _DelayLine(_steps(faults["measurement_delay"], h), _steps(faults["measurement_jitter"], h),
                                faults["measurement_drop"], rng)
        self._cmd = _DelayLine(_steps(faults["command_delay"], h), _steps(faults["command_jitter"], h),
                               faults["command_drop"], rng)
        self._freeze = _window(faults, "freeze_start", "freeze_end", h)
        self._burst = _window(faults, "burst_start", "burst_end", h)
        self._burst_std = list(faults["burst_std"])
        self._rng = rng
        crash = faults["controller_crash_time"]
        self._crash_step = _steps(crash, h) if crash is not None else None
        self._on_crash = on_crash
        self._crashed = False
        self._frozen_value = None
        self.frozen_steps = 0
        self.burst_steps = 0

    # -- the ControllerLink interface -------------------------------------------------------

    def open(self, **kwargs) -> None:
        self.link.open(**kwargs)

    def close(self) -> None:
        self.link.close()

    def step(self, k: int, q, ref, *, reset: bool = False):
        self._maybe_crash(k)
        v1, v2, diag = self.link.step(k, q, ref, reset=reset)
        delivered = self._cmd.push(k, (v1, v2, diag))
        if delivered is None:
            return 0.0, 0.0, (math.nan,) * len(diag)
        return delivered

    def publish(self, k: int, q, ref) -> None:
        self._maybe_crash(k)
        self.link.publish(k, q, ref)

    @property
    def warmup_periods(self) -> int:
        return self.link.warmup_periods

    def warm_up(self, q, ref, start_ns: int, period_ns: int, spin_ns: int) -> None:
        self.link.warm_up(q, ref, start_ns, period_ns, spin_ns)   # before the run: no faults

    def latest(self):
        latest = self.link.latest()
        if latest is None:
            return None
        return self._cmd.push(latest[0].seq, latest)

    # -- faults -----------------------------------------------------------------------------

    def measurement_injector(self, noise) -> "_FaultyMeasurement":
        """The noise injector followed by this link's sensor faults, so the recorded q̂ is what
        the controller is sent."""
        return _FaultyMeasurement(noise, self)

    def measure(self, k: int, q):
        """Apply the sensor faults (burst, freeze, drop, delay) to the measurement of step k."""
        if self._burst is not None and self._burst[0] <= k < self._burst[1]:
            n = self._rng.standard_normal(4)
            q = tuple(c + s * float(x) for c, s, x in zip(q, self._burst_std, n))
            self.burst_steps += 1
        if self._freeze is not None and self._freeze[0] <= k < self._freeze[1]:
            if self._frozen_value is None:
                self._frozen_value = q
            self.frozen_steps += 1
            q = self._frozen_value
        delivered = self._meas.push(k, q)
        return delivered if delivered is not None else q

    def _maybe_crash(self, k: int) -> None:
        if self._crash_step is not None and k >= self._crash_step and not self._crashed:
            self._crashed = True
            if self._on_crash is not None:
                self._on_crash()
            else:
                from .links.base import ControllerLost

                raise ControllerLost(f"injected controller crash at t = {k * self.h:.3f} s")

    def summary(self) -> dict:
        return {
            "measurement_drops": self._meas.drops,
            "measurement_delayed_steps": self._meas.delayed,
            "command_drops": self._cmd.drops,
            "command_delayed_steps": self._cmd.delayed,
            "frozen_steps": self.frozen_steps,
            "burst_steps": self.burst_steps,
            "controller_crashed": self._crashed,
        }


class _FaultyMeasurement:
    def __init__(self, noise, faulty: FaultyLink) -> None:
        self._noise, self._faulty = noise, faulty

    def apply(self, k: int, q):
        return self._faulty.measure(k, self._noise.apply(k, q))
