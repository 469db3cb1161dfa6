"""Figures draw quietly: a log axis with nothing positive to draw becomes a linear one.

A real-time run whose commands all arrive late records L2-gain integrals that stay 0 and then
NaN; matplotlib warned "Data has no positive values, and therefore cannot be log-scaled".
Warnings are errors here, so any warning a figure emits fails the test.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from orchestration import figures
from orchestration.observers import COLUMNS

L2 = ("l2_zz1", "l2_ww1", "l2_zz2", "l2_ww2")


def _rows(l2_value, n: int = 200) -> list[tuple]:
    """Recorded rows: a straight-line path, and every L2 integral given by ``l2_value(k)``."""
    rows = []
    for k in range(n):
        t = k * 1e-3
        row = dict.fromkeys(COLUMNS, 0.0)
        row.update(time=t, x=t, x_d=t, y=0.01 * k, y_d=0.01 * k, e_x=0.1, v1=1.0)
        row.update(dict.fromkeys(L2, l2_value(k)))
        rows.append(tuple(row[name] for name in COLUMNS))
    return rows


CASES = {
    # (L2 integral at step k, the y scales expected on the two panels)
    "zeros then NaN (late real-time commands)": (lambda k: 0.0 if k < 3 else math.nan, ["linear", "linear"]),
    "all zero": (lambda k: 0.0, ["linear", "linear"]),
    "all NaN": (lambda k: math.nan, ["linear", "linear"]),
    "growing from zero": (lambda k: 1e-4 * k, ["log", "log"]),
}


@pytest.fixture
def y_scales(monkeypatch):
    """Record the y scales of every figure saved, by file name."""
    scales: dict[str, list[str]] = {}
    save = figures._save

    def recording_save(fig, path):
        scales[path.name] = [ax.get_yscale() for ax in fig.axes]
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", recording_save)
    return scales


@pytest.mark.parametrize("l2_value, expected", CASES.values(), ids=CASES.keys())
def test_run_figures_emit_no_warning_and_log_only_what_is_positive(tmp_path, y_scales, l2_value, expected):
    rows = _rows(l2_value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        l2_png = figures.l2_figure({"hc": figures.rows_to_columns(rows)}, tmp_path / "l2_gain.png", gamma=5.0)
        written = figures.run_figures(rows, tmp_path / "figures", title="HC test", gamma=5.0)
    assert l2_png.stat().st_size > 1000
    assert y_scales["l2_gain.png"] == expected
    assert {p.name for p in written} >= {"errors.png", "path.png", "commands.png"}


def test_a_panel_with_nothing_positive_says_why_it_is_linear(tmp_path, monkeypatch):
    texts: list[str] = []
    save = figures._save

    def recording_save(fig, path):
        texts.extend(t.get_text() for ax in fig.axes for t in ax.texts)
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", recording_save)
    columns = figures.rows_to_columns(_rows(lambda k: 0.0))
    columns["l2_zz1"] = np.linspace(0.0, 1.0, len(columns["time"]))   # channel 1 positive, channel 2 not
    figures.l2_figure({"hc": columns}, tmp_path / "l2.png", gamma=5.0)
    assert texts == ["no positive values: linear scale"]
