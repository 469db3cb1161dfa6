"""Cost of one control-law step in CPython (target ≤ 15 µs for HC, benchmarks/__main__.py).

Each law steps along the paper's closed loop (a plain RK4 plant) so its branches are the real
ones; the figure is the best of several repetitions of the law calls alone.
"""

from __future__ import annotations

import math
import sys
import time

from controller_service.laws import LAWS, make_law
from controller_service.robot import ReferenceSample


def _reference(k: int, h: float) -> ReferenceSample:
    t = k * h
    s, c = math.sin(math.pi * t), math.cos(math.pi * t)
    return ReferenceSample(t, 1.0, 0.0, 0.0, s, math.pi * c, -math.pi ** 2 * s, -math.pi ** 3 * c)


def _inputs(kind: str, n: int, h: float) -> list[tuple]:
    """Measurements and references of a real closed-loop run, to replay."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent / "tests"))
    from _plant_rk4 import closed_loop

    return [(k, q, ref) for k, q, ref, _, _ in closed_loop(make_law(kind), n, reference=lambda t: _reference(round(t / h), h))]


def step_us(kind: str, n: int, repetitions: int) -> float:
    inputs = _inputs(kind, n, 1e-3)
    best = math.inf
    for _ in range(repetitions):
        law = make_law(kind)
        step = law.step
        t0 = time.perf_counter_ns()
        for k, q, ref in inputs:
            step(k, q, ref)
        best = min(best, (time.perf_counter_ns() - t0) / n / 1000.0)
    return best


def run(quick: bool = False) -> dict:
    n, reps = (5000, 3) if quick else (20000, 5)
    return {f"{kind}_step_us": step_us(kind, n, reps) for kind in LAWS}


if __name__ == "__main__":
    for key, value in run("--quick" in sys.argv).items():
        print(f"{key:14s} {value:8.2f} µs")
