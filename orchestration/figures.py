"""Figures of a run and of the paper reproduction (matplotlib, headless Agg backend).

Figures are drawn from the decimated rows the recorder kept (at most a few thousand per
run), so drawing costs the same for a 20 s and a 10-minute run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .observers import COLUMNS

__all__ = ["warm_up", "run_figures", "compare_errors_figure", "l2_figure", "paths_figure", "rows_to_columns"]

_ERRORS = (("e_x", "$e_x$ [m]"), ("e_y", "$e_y$ [m]"), ("e_theta", r"$e_\theta$ [rad]"),
           ("e_phi", r"$e_\phi$ [rad]"))
_COMMANDS = (("v1", "$v_1$ [m/s]"), ("v2", "$v_2$ [rad/s]"))
_COLORS = {"hc": "tab:blue", "ftc": "tab:orange", "fc": "tab:green"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def warm_up() -> None:
    """Draw a throwaway figure: imports, fonts and mathtext loaded before the first real one.

    For drawing processes started ahead of the figures they will draw (a third of a second
    of the first figure's time otherwise).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([1.0, 2.0], [1.0, 10.0])
    ax.set_yscale("log")
    ax.set_ylabel(r"$e_\theta$ [rad]")
    fig.canvas.draw()
    plt.close(fig)


def rows_to_columns(rows: Sequence[tuple], columns: Sequence[str] = COLUMNS) -> dict[str, np.ndarray]:
    """Turn recorded rows into named numpy columns (only the first ``len(columns)`` fields)."""
    data = np.array([row[: len(columns)] for row in rows], dtype=float) if rows else np.empty((0, len(columns)))
    return {name: data[:, i] for i, name in enumerate(columns)}


#: Margins of every figure in inches (left, right, top, bottom, between panels). Fixed instead
#: of ``tight_layout``, which draws a figure once more only to measure it: half a figure's
#: drawing time (0.37 against 0.19 s for the L2 figure). The left margin holds a y label and
#: tick labels of up to seven characters (``−0.0025``).
_MARGINS_IN = {"left": 0.95, "right": 0.2, "top": 0.4, "bottom": 0.55, "between": 0.25}


def _save(fig, path: Path) -> Path:
    width, height = fig.get_size_inches()
    m = _MARGINS_IN
    rows, cols = fig.axes[0].get_subplotspec().get_gridspec().get_geometry()
    panel_w = (width - m["left"] - m["right"] - (cols - 1) * m["left"]) / cols
    panel_h = (height - m["top"] - m["bottom"] - (rows - 1) * m["between"]) / rows
    # wspace/hspace are fractions of the mean panel size; beside each other, a panel needs room
    # for the y labels of the next one: the left margin
    fig.subplots_adjust(left=m["left"] / width, right=1 - m["right"] / width, top=1 - m["top"] / height,
                        bottom=m["bottom"] / height, wspace=m["left"] / panel_w, hspace=m["between"] / panel_h)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def _stacked(c: Mapping[str, np.ndarray], signals, title: str, path: Path, *, height: float) -> Path:
    """One run's signals over time, one panel each, sharing the time axis."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(signals), 1, figsize=(8, height), sharex=True)
    for ax, (name, label) in zip(axes, signals):
        ax.plot(c["time"], c[name], lw=0.8)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def run_figures(rows: Sequence[tuple], out_dir: str | Path, *, title: str, gamma: float) -> list[Path]:
    """Errors over time, x–y path against the reference, commands, and (HC) L2-gain integrals."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    c = rows_to_columns(rows)
    written = [
        _stacked(c, _ERRORS, f"Tracking errors — {title}", out_dir / "errors.png", height=8),
        paths_figure({title: c}, out_dir / "path.png", title=f"Path — {title}"),
        _stacked(c, _COMMANDS, f"Commands — {title}", out_dir / "commands.png", height=5),
    ]
    if len(c["time"]) and np.isfinite(c["l2_zz1"]).any():
        written.append(l2_figure({title: c}, out_dir / "l2_gain.png", gamma=gamma))
    return written


def compare_errors_figure(runs: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, *, title: str) -> Path:
    """The paper's Fig. 3 / Fig. 4: the four errors of several controllers, overlaid."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for label, c in runs.items():
        for ax, (name, _) in zip(axes, _ERRORS):
            ax.plot(c["time"], c[name], lw=0.8, label=label.upper(), color=_COLORS.get(label))
    for ax, (_, ylabel) in zip(axes, _ERRORS):
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", ncol=len(runs))
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, Path(path))


def l2_figure(runs: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, *, gamma: float) -> Path:
    """The paper's Fig. 5: ∫ zᵀz against γ² ∫ wᵀw, per channel."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    positive = [False] * len(axes)
    for label, c in runs.items():
        for ch, ax in enumerate(axes, start=1):
            zz, ww = c[f"l2_zz{ch}"], gamma ** 2 * c[f"l2_ww{ch}"]
            line, = ax.plot(c["time"], zz, lw=1.0, label=rf"$\int z_{ch}^T z_{ch}$ {label}")
            ax.plot(c["time"], ww, lw=1.0, ls="--", color=line.get_color(),
                    label=rf"$\gamma^2 \int w_{ch}^T w_{ch}$ {label}")
            positive[ch - 1] |= bool(np.any(zz > 0) or np.any(ww > 0))   # NaN > 0 is False
    for ch, ax in enumerate(axes, start=1):
        if positive[ch - 1]:
            ax.set_yscale("log")
        else:
            # A log axis of nothing but zeros and NaN (e.g. a real-time run whose commands all
            # came late) makes matplotlib warn; draw it linear and say so on the figure instead.
            ax.text(0.5, 0.5, "no positive values: linear scale", transform=ax.transAxes,
                    ha="center", va="center", fontsize=8, color="0.4")
        ax.set_xlabel("t [s]")
        ax.set_title(f"L2 gain, channel {ch} (γ = {gamma:g})")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=7)
    return _save(fig, Path(path))


def paths_figure(runs: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, *, title: str) -> Path:
    """x–y paths of one or more runs against the reference."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    first = next(iter(runs.values()))
    ax.plot(first["x_d"], first["y_d"], "k--", lw=1.0, label="reference")
    for label, c in runs.items():
        ax.plot(c["x"], c["y"], lw=0.9, label=label.upper() if label in _COLORS else label,
                color=_COLORS.get(label))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.axis("equal")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(fig, Path(path))
