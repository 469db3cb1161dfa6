"""Cost of one control-law step in CPython (target ≤ 15 µs for HC, benchmarks/__main__.py).

Each law steps along the paper's closed loop (a plain RK4 plant) so its branches are the real
ones; the figure is the median of several rounds of the law calls alone (one replay each).
"""

from __future__ import annotations

import math
import pathlib
import sys
import time

if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from benchmarks.rounds import put, rounds_for
from controller_service.laws import LAWS, make_law
from controller_service.robot import ReferenceSample


def _reference(k: int, h: float) -> ReferenceSample:
    t = k * h
    s, c = math.sin(math.pi * t), math.cos(math.pi * t)
    return ReferenceSample(t, 1.0, 0.0, 0.0, s, math.pi * c, -math.pi ** 2 * s, -math.pi ** 3 * c)


def _inputs(kind: str, n: int, h: float) -> list[tuple]:
    """Measurements and references of a real closed-loop run, to replay."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "tests"))
    from _plant_rk4 import closed_loop

    return [(k, q, ref) for k, q, ref, _, _ in closed_loop(make_law(kind), n, reference=lambda t: _reference(round(t / h), h))]


def step_us_rounds(kind: str, n: int, rounds: int) -> list[float]:
    """µs per law step of ``rounds`` replays of ``n`` steps, each with a fresh law."""
    inputs = _inputs(kind, n, 1e-3)
    found = []
    for _ in range(rounds):
        law = make_law(kind)
        step = law.step
        t0 = time.perf_counter_ns()
        for k, q, ref in inputs:
            step(k, q, ref)
        found.append((time.perf_counter_ns() - t0) / n / 1000.0)
    return found


def step_us(kind: str, n: int, repetitions: int) -> float:
    """The best of ``repetitions`` replays (:func:`step_us_rounds`), in µs per step."""
    return min(step_us_rounds(kind, n, repetitions))


def run(quick: bool = False) -> dict:
    """``<kind>_step_us`` of every law: the median of its rounds (after one warm-up replay) and ``_rounds``."""
    n = 5000 if quick else 20000
    results: dict = {}
    for kind in LAWS:
        put(results, f"{kind}_step_us", step_us_rounds(kind, n, rounds_for(quick) + 1)[1:])
    return results


if __name__ == "__main__":
    for key, value in run("--quick" in sys.argv).items():
        print(f"{key:20s} {value}")
