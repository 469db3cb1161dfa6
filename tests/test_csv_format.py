"""The CSV text of a run: every number in a shortest form that reads back to the same double."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orchestration.recorders._csv_writer import format_rows


def _parse(text: bytes) -> list[list[float]]:
    return [[float(c) for c in line.split(",")] for line in text.decode("ascii").splitlines()]


def _same(a: float, b: float) -> bool:
    return (a != a and b != b) or (a == b and math.copysign(1.0, a) == math.copysign(1.0, b))


@pytest.mark.parametrize("with_inf", [False, True])
def test_format_rows_reads_back_bit_for_bit(with_inf):
    rng = np.random.default_rng(2)
    rows = rng.standard_normal((300, 7)) * 10.0 ** rng.integers(-30, 30, (300, 7))
    rows[0] = [0.0, -0.0, math.nan, 5e-324, 1.7976931348623157e308, 1e-5, 1e16]
    if with_inf:
        rows[1, 2], rows[2, 3] = math.inf, -math.inf
    parsed = _parse(format_rows(rows, rows.shape[1]))
    assert len(parsed) == 300
    for got, want in zip(parsed, rows.tolist()):
        assert all(_same(g, w) for g, w in zip(got, want)), (got, want)


def test_format_rows_uses_the_shortest_digits():
    text = format_rows(np.array([[0.1, 0.001, 2.5, 1.0 / 3.0]]), 4)
    assert text == b"0.1,0.001,2.5," + repr(1.0 / 3.0).encode() + b"\n"
    assert format_rows(np.empty((0, 3)), 3) == b""
