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
from orchestration.recorders.timeseries import COLUMNS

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

    def recording_save(fig, path, **kwargs):
        scales[path.name] = [ax.get_yscale() for ax in fig.axes]
        return save(fig, path, **kwargs)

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

    def recording_save(fig, path, **kwargs):
        texts.extend(t.get_text() for ax in fig.axes for t in ax.texts)
        return save(fig, path, **kwargs)

    monkeypatch.setattr(figures, "_save", recording_save)
    columns = figures.rows_to_columns(_rows(lambda k: 0.0))
    columns["l2_zz1"] = np.linspace(0.0, 1.0, len(columns["time"]))   # channel 1 positive, channel 2 not
    figures.l2_figure({"hc": columns}, tmp_path / "l2.png", gamma=5.0)
    assert texts == ["no positive values: linear scale"]


def _made_up_run(seed: int, n: int = 2001) -> list[tuple]:
    """Rows of a made-up run whose signals have their own scale (so their ticks differ)."""
    rng = np.random.default_rng(seed)
    data = {name: np.cumsum(rng.normal(size=n)) * 10.0 ** rng.integers(-4, 2) for name in COLUMNS}
    data["time"] = np.arange(n) * (1e-2 * (1 + seed % 3))
    return [tuple(row) for row in np.column_stack([data[name] for name in COLUMNS])]


def _pixels(path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(path)


@pytest.fixture
def kept_figures(monkeypatch):
    """Figures kept as in a drawing process of the reproduction, for this test only."""
    monkeypatch.setattr(figures, "_kept", None)
    figures.keep_figures()
    yield
    for fig, _, _ in figures._kept.values():
        figures._pyplot().close(fig)


def _paper_figures(out_dir, runs: dict) -> list:
    """The reproduction's figures of one case (Fig. 3, the paths, Fig. 5) into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    columns = {label: figures.rows_to_columns(rows) for label, rows in runs.items()}
    return [figures.compare_errors_figure(columns, out_dir / "fig3.png", title="Fig. 3"),
            figures.paths_figure(columns, out_dir / "paths.png", title="x–y paths"),
            figures.l2_figure({"C1": columns["hc"], "C2": columns["ftc"]}, out_dir / "fig5.png", gamma=5.0)]


def _all_figures(out_dir, seed: int, title: str) -> list:
    runs = {label: _made_up_run(seed + i) for i, label in enumerate(("hc", "ftc", "fc"))}
    runs["hc"][5] = tuple(math.nan for _ in COLUMNS)   # a hole in every line
    for rows in runs.values():   # L2 integrals grow from zero, as a run's do
        for k, row in enumerate(rows):
            rows[k] = tuple(abs(v) * k if name.startswith("l2_") else v for name, v in zip(COLUMNS, row))
    return (figures.run_figures(runs["hc"], out_dir / "run", title=title, gamma=5.0)
            + _paper_figures(out_dir / "paper", runs))


def test_a_kept_figure_draws_the_pixels_of_a_new_one(tmp_path, kept_figures):
    """Every figure drawn into the kept figure of another run equals the one drawn anew."""
    first = _all_figures(tmp_path / "first", 1, "HC C1")
    kept = _all_figures(tmp_path / "kept", 10, "HC C2")
    kinds = set(figures._kept)
    saved, figures._kept = figures._kept, None
    try:
        new = _all_figures(tmp_path / "new", 10, "HC C2")
    finally:
        figures._kept = saved
    # each drawn into the one the first made: run errors, commands, path, L2; Fig. 3, paths, Fig. 5
    assert len(kinds) == 7 and len(kept) == 7
    assert [p.name for p in kept] == [p.name for p in new]
    for a, b, c in zip(kept, new, first):
        assert np.array_equal(_pixels(a), _pixels(b)), a.name
        assert not np.array_equal(_pixels(a), _pixels(c)), a.name   # the data did change


def test_figures_are_closed_unless_kept(tmp_path, monkeypatch):
    plt = figures._pyplot()
    monkeypatch.setattr(figures, "_kept", None)
    before = len(plt.get_fignums())
    figures.run_figures(_made_up_run(3), tmp_path, title="HC C1", gamma=5.0)
    assert len(plt.get_fignums()) == before
    figures.keep_figures()
    figures.run_figures(_made_up_run(3), tmp_path, title="HC C1", gamma=5.0)
    figures.run_figures(_made_up_run(4), tmp_path, title="HC C2", gamma=5.0)
    assert len(plt.get_fignums()) == before + 4   # errors, commands, path, L2
    for fig, _, _ in figures._kept.values():
        plt.close(fig)


def test_the_drawing_pool_writes_the_figures_drawn_here(tmp_path, monkeypatch):
    """The reproduction's drawing processes keep figures and skip the interpreter's teardown at
    exit: what they drew is whole on disk once the pool is shut down, and the same pixels."""
    from orchestration.reproduce import figure_pool

    runs = [_made_up_run(seed) for seed in (5, 6, 7)]
    with figure_pool(workers=1) as pool:   # one process: the second and third reuse the first
        futures = [pool.submit(figures.run_figures, rows, tmp_path / "pool" / str(i), title=f"run {i}", gamma=5.0)
                   for i, rows in enumerate(runs)]
    monkeypatch.setattr(figures, "_kept", None)
    for i, (future, rows) in enumerate(zip(futures, runs)):
        here = figures.run_figures(rows, tmp_path / "here" / str(i), title=f"run {i}", gamma=5.0)
        for a, b in zip(future.result(), here, strict=True):
            assert np.array_equal(_pixels(a), _pixels(b)), a


def test_write_png_writes_the_pixels_savefig_writes_without_their_opaque_alpha(tmp_path, kept_figures, monkeypatch):
    """Every kind of figure, written as RGB: savefig's RGBA pixels with an alpha of 1 everywhere,
    so dropping it loses nothing. (Kept figures stay open, to be saved again here.)"""
    from PIL import Image

    written = []
    write_png = figures.write_png

    def recording_write_png(fig, path, **kwargs):
        written.append((fig, write_png(fig, path, **kwargs)))
        return written[-1][1]

    monkeypatch.setattr(figures, "write_png", recording_write_png)
    _all_figures(tmp_path / "rgb", 2, "HC C1")
    assert len(written) == 7 and len({id(fig) for fig, _ in written}) == 7
    for fig, path in written:
        fig.savefig(tmp_path / "savefig.png", dpi=110)
        rgba = _pixels(tmp_path / "savefig.png")
        with Image.open(path) as image:
            assert image.mode == "RGB" and image.info["dpi"] == pytest.approx((110, 110), abs=0.01), path.name   # pixels per metre
        assert rgba.shape[2] == 4 and np.all(rgba[..., 3] == 1.0), path.name
        assert np.array_equal(_pixels(path), rgba[..., :3]), path.name


def test_the_failover_figure_shades_the_steps_without_a_fresh_command(tmp_path):
    from PIL import Image

    n, k = 400, 200
    t = np.arange(n) * 1e-3
    stale = np.zeros(n)
    stale[k - 5:k + 9] = 1.0   # 14 steps on one command around the move
    columns = {"time": t, "v1": np.where(stale > 0, 1.0, 1.0 + 0.1 * np.sin(t * 50)),
               "v2": np.cos(t), "e_y": 0.01 * np.sin(t * 20), "stale": stale}
    failover = {"k": k, "from": "a", "to": "b", "reason": "lost", "gap_steps": 14}
    path = figures.failover_figure(columns, failover, tmp_path / "failover.png")
    pixels = np.asarray(Image.open(path).convert("RGB"), dtype=int)
    red, green, blue = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    shaded = (red > green + 30) & (red > blue + 30)   # tab:red at alpha 0.2 over white
    row = shaded[int(pixels.shape[0] * 0.8)]           # across the e_y panel, below the legend
    band = np.flatnonzero(row)
    assert band.size and np.all(np.diff(band) == 1)    # one band
    # 14 of the 150 steps shown: about a tenth of the panel's width, starting at the gap's first step
    assert 0.06 < band.size / pixels.shape[1] < 0.12
