"""Rounds: how a figure measured several times is reported and judged.

A figure timed in rounds is stored in the results twice: ``KEY`` is the median of its rounds
and ``KEY_rounds`` the per-round values in the order they were taken. A ratio measured per
round (``RATIO_KEYS`` in ``benchmarks/__main__.py``) is stored the same way under its own key.
The rule of a target is :func:`judge`: met when the median meets it and at most one round in
five misses it, so that one disturbed round cannot fail a figure and one lucky round cannot
pass it.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Iterable, Sequence

__all__ = ["QUICK_ROUNDS", "ROUNDS", "allowed_misses", "judge", "put", "rounds_for", "spread"]

#: rounds of a full run (``python -m benchmarks``)
ROUNDS = 5
#: rounds of ``--quick`` (a smoke test, never a verdict)
QUICK_ROUNDS = 2


def rounds_for(quick: bool) -> int:
    """The number of rounds of a full or a ``--quick`` run."""
    return QUICK_ROUNDS if quick else ROUNDS


def allowed_misses(n: int) -> int:
    """How many of ``n`` rounds may miss a target that is met: one in five (none of fewer than five)."""
    return n // 5


def put(results: dict, key: str, values: Iterable[float]) -> None:
    """Store a figure's rounds: ``results[key]`` their median, ``results[key + "_rounds"]`` the list."""
    values = [float(v) for v in values]
    results[key] = statistics.median(values)
    results[f"{key}_rounds"] = values


def spread(values: Sequence[float] | None) -> tuple[float, float] | None:
    """``(min, max)`` of a figure's rounds, or None without rounds."""
    return (min(values), max(values)) if values else None


def judge(check: Callable[[float, float | None], bool], value: float, ratio: float | None,
          value_rounds: Sequence[float] | None = None,
          ratio_rounds: Sequence[float] | None = None) -> dict:
    """Whether a row meets its target, by the median and by the rounds.

    Parameters
    ----------
    check : callable
        ``check(value, ratio) -> bool``, the row's target (``TABLE``).
    value, ratio : float
        The medians (``ratio`` None for a row without one).
    value_rounds, ratio_rounds : sequence of float, optional
        The per-round values; a row with neither is judged by ``check(value, ratio)`` alone.
        Where only one of them has rounds, the other's median stands in every round.

    Returns
    -------
    dict
        ``met`` (bool), ``rounds`` (how many rounds, 0 without), ``passed`` (how many of them
        meet the check on their own) and ``median_met`` (the check on the medians). With
        rounds, ``met`` is ``median_met`` and at most :func:`allowed_misses` rounds missing.

    Raises
    ------
    ValueError
        If both have rounds but not as many.
    """
    median_met = bool(check(value, ratio))
    if not value_rounds and not ratio_rounds:
        return {"met": median_met, "median_met": median_met, "rounds": 0, "passed": 0}
    n = len(value_rounds or ratio_rounds)
    if value_rounds and ratio_rounds and len(ratio_rounds) != n:
        raise ValueError(f"{len(value_rounds)} rounds of the value but {len(ratio_rounds)} of the ratio")
    values = value_rounds or [value] * n
    ratios = ratio_rounds or [ratio] * n
    passed = sum(bool(check(v, r)) for v, r in zip(values, ratios))
    return {"met": median_met and n - passed <= allowed_misses(n), "median_met": median_met,
            "rounds": n, "passed": passed}
