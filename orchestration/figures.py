"""Figures of a run and of the paper reproduction (matplotlib, headless Agg backend).

Figures are drawn from the decimated rows the recorder kept (at most a few thousand per
run), so drawing costs the same for a 20 s and a 10-minute run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .recorders.timeseries import COLUMNS

__all__ = ["keep_figures", "run_figures", "compare_errors_figure", "l2_figure", "paths_figure",
           "rows_to_columns", "write_png", "failover_figure"]

_ERRORS = (("e_x", "$e_x$ [m]"), ("e_y", "$e_y$ [m]"), ("e_theta", r"$e_\theta$ [rad]"),
           ("e_phi", r"$e_\phi$ [rad]"))
_COMMANDS = (("v1", "$v_1$ [m/s]"), ("v2", "$v_2$ [rad/s]"))
_COLORS = {"hc": "tab:blue", "ftc": "tab:orange", "fc": "tab:green"}

#: Figures kept for the next one of their kind, by kind (:func:`keep_figures`); None: none kept.
_kept: dict[tuple, tuple] | None = None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def keep_figures() -> None:
    """Make this a drawing process: matplotlib imported now, and each figure kept for the next.

    Creating the axes' ticks and laying out their labels is most of a figure's cost; a kept
    figure given the next figure's lines keeps its ticks and its text layouts, and draws the
    same pixels as a new one (tests/test_figures.py) in about half the time. For processes
    that draw many runs' figures (the reproduction's drawing pool, which calls this as they
    start, so that their imports run while the runs go on); off by default, since each kept
    figure holds its memory for the life of the process.
    """
    global _kept
    _pyplot()
    if _kept is None:
        _kept = {}


def rows_to_columns(rows: Sequence[tuple], columns: Sequence[str] = COLUMNS) -> dict[str, np.ndarray]:
    """Turn recorded rows into named numpy columns (only the first ``len(columns)`` fields)."""
    data = np.array([row[: len(columns)] for row in rows], dtype=float) if rows else np.empty((0, len(columns)))
    return {name: data[:, i] for i, name in enumerate(columns)}


#: Margins of every figure in inches (left, right, top, bottom, between panels). Fixed instead
#: of ``tight_layout``, which draws a figure once more only to measure it: half a figure's
#: drawing time (0.37 against 0.19 s for the L2 figure). The left margin holds a y label and
#: tick labels of up to seven characters (``−0.0025``).
_MARGINS_IN = {"left": 0.95, "right": 0.2, "top": 0.4, "bottom": 0.55, "between": 0.25}


def _save(fig, path: str | Path) -> Path:
    """Lay out ``fig`` with fixed margins and write it to ``path``; close it unless it is kept
    (:func:`keep_figures`)."""
    width, height = fig.get_size_inches()
    m = _MARGINS_IN
    rows, cols = fig.axes[0].get_subplotspec().get_gridspec().get_geometry()
    panel_w = (width - m["left"] - m["right"] - (cols - 1) * m["left"]) / cols
    panel_h = (height - m["top"] - m["bottom"] - (rows - 1) * m["between"]) / rows
    # wspace/hspace are fractions of the mean panel size; beside each other, a panel needs room
    # for the y labels of the next one: the left margin
    fig.subplots_adjust(left=m["left"] / width, right=1 - m["right"] / width, top=1 - m["top"] / height,
                        bottom=m["bottom"] / height, wspace=m["left"] / panel_w, hspace=m["between"] / panel_h)
    path = write_png(fig, path, dpi=110)
    if _kept is None:
        _pyplot().close(fig)
    return path


def write_png(fig, path: str | Path, *, dpi: float) -> Path:
    """Draw ``fig`` at ``dpi`` and write it to ``path`` as an RGB PNG; returns the path.

    The pixels of ``fig.savefig(path, dpi=dpi)`` without its alpha channel, which is opaque
    everywhere on these figures' white face (tests/test_figures.py), at zlib level 3 instead of
    6: about the same file size in markedly less encoding time.
    """
    import matplotlib
    from PIL import Image, PngImagePlugin

    path = Path(path)
    fig.set_dpi(dpi)
    fig.canvas.draw()
    # convert() drops the alpha cheaply; a strided [..., :3] view is far dearer to hand to PIL
    rgb = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    rgb.save(path, format="png", compress_level=3, pnginfo=info, dpi=(dpi, dpi))
    return path


def _figure(kind: tuple, make, data) -> tuple:
    """``(figure, axes, lines)`` of ``kind``: the one kept from the last figure of that kind with
    its lines given ``data`` (their (x, y) in order) and its axes rescaled, else ``make()``'s.

    A figure is kept only after :func:`keep_figures`; ``kind`` holds everything ``make`` builds
    from the data other than the lines' points (panels, line styles, scales): what differs from
    figure to figure besides those (titles, labels, legends) is set by the caller each time.
    """
    if _kept is None:
        return make()
    if kind not in _kept:
        _kept[kind] = make()
        return _kept[kind]
    fig, axes, lines = _kept[kind]
    for line, (x, y) in zip(lines, data, strict=True):
        line.set_data(x, y)
    for ax in axes:
        ax.relim()
        ax.autoscale_view()
    return fig, axes, lines


def _stacked(c: Mapping[str, np.ndarray], signals, title: str, path: Path, *, height: float) -> Path:
    """One run's signals over time, one panel each, sharing the time axis."""
    def make():
        fig, axes = _pyplot().subplots(len(signals), 1, figsize=(8, height), sharex=True)
        lines = []
        for ax, (name, label) in zip(axes, signals):
            lines += ax.plot(c["time"], c[name], lw=0.8)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel("t [s]")
        return fig, axes, lines

    fig, axes, _ = _figure(("stacked", signals, height), make, [(c["time"], c[name]) for name, _ in signals])
    axes[0].set_title(title, y=1.0)   # y given: matplotlib need not lay out the ticks to place it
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
    def make():
        fig, axes = _pyplot().subplots(4, 1, figsize=(8, 9), sharex=True)
        lines = [ax.plot(c["time"], c[name], lw=0.8, label=label.upper(), color=_COLORS.get(label))[0]
                 for label, c in runs.items() for ax, (name, _) in zip(axes, _ERRORS)]
        for ax, (_, ylabel) in zip(axes, _ERRORS):
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="upper right", ncol=len(runs))
        axes[-1].set_xlabel("t [s]")
        return fig, axes, lines

    fig, axes, _ = _figure(("compare", tuple(runs)), make,
                           [(c["time"], c[name]) for c in runs.values() for name, _ in _ERRORS])
    axes[0].set_title(title, y=1.0)
    return _save(fig, path)


def l2_figure(runs: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, *, gamma: float) -> Path:
    """The paper's Fig. 5: ∫ zᵀz against γ² ∫ wᵀw, per channel."""
    channels = (1, 2)
    curves = {(label, ch): (c["time"], c[f"l2_zz{ch}"], gamma ** 2 * c[f"l2_ww{ch}"])
              for label, c in runs.items() for ch in channels}
    positive = tuple(any(bool(np.any(zz > 0) or np.any(ww > 0))   # NaN > 0 is False
                         for (_, of), (_, zz, ww) in curves.items() if of == ch) for ch in channels)

    def make():
        fig, axes = _pyplot().subplots(1, len(channels), figsize=(10, 4))
        lines = []
        for (_, ch), (t, zz, ww) in curves.items():
            ax = axes[channels.index(ch)]
            zz_line, = ax.plot(t, zz, lw=1.0)
            lines += [zz_line, *ax.plot(t, ww, lw=1.0, ls="--", color=zz_line.get_color())]
        for ax, log in zip(axes, positive):
            if log:
                ax.set_yscale("log")
                # no minor ticks: a hundred of them over the decades, each made and laid out, were
                # a third of the figure's time; the decades' grid is enough to read Fig. 5 by
                ax.yaxis.set_minor_locator(_null_locator())
            else:
                # A log axis of nothing but zeros and NaN (e.g. a real-time run whose commands all
                # came late) makes matplotlib warn; draw it linear and say so on the figure instead.
                ax.text(0.5, 0.5, "no positive values: linear scale", transform=ax.transAxes,
                        ha="center", va="center", fontsize=8, color="0.4")
            ax.set_xlabel("t [s]")
            ax.grid(True, alpha=0.3)
        return fig, axes, lines

    fig, axes, lines = _figure(("l2", len(runs), positive), make,
                               [(t, y) for t, zz, ww in curves.values() for y in (zz, ww)])
    for (label, ch), zz_line, ww_line in zip(curves, lines[::2], lines[1::2]):
        zz_line.set_label(rf"$\int z_{ch}^T z_{ch}$ {label}")
        ww_line.set_label(rf"$\gamma^2 \int w_{ch}^T w_{ch}$ {label}")
    for ax, ch in zip(axes, channels):
        ax.set_title(f"L2 gain, channel {ch} (γ = {gamma:g})", y=1.0)
        ax.legend(fontsize=7)
    return _save(fig, path)


def paths_figure(runs: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, *, title: str) -> Path:
    """x–y paths of one or more runs against the reference."""
    first = next(iter(runs.values()))
    colors = tuple(_COLORS.get(label) for label in runs)

    def make():
        fig, ax = _pyplot().subplots(figsize=(8, 5))
        lines = ax.plot(first["x_d"], first["y_d"], "k--", lw=1.0, label="reference")
        lines += [ax.plot(c["x"], c["y"], lw=0.9, color=color)[0] for c, color in zip(runs.values(), colors)]
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
        ax.grid(True, alpha=0.3)
        return fig, [ax], lines

    fig, (ax,), lines = _figure(("paths", colors), make,
                                [(first["x_d"], first["y_d"]), *((c["x"], c["y"]) for c in runs.values())])
    for line, label in zip(lines[1:], runs):
        line.set_label(label.upper() if label in _COLORS else label)
    ax.set_title(title, y=1.0)
    ax.legend()
    return _save(fig, path)


def _null_locator():
    from matplotlib.ticker import NullLocator

    return NullLocator()


def failover_figure(columns: Mapping[str, np.ndarray], failover: Mapping, path: str | Path, *,
                    before_s: float = 0.06, after_s: float = 0.09, title: str = "") -> Path:
    """One session's move to another instance, in real time: v1, v2 and e_y around it, the gap shaded.

    Parameters
    ----------
    columns : mapping of str to array
        A real-time run's timeseries (``recorders.timeseries.read_timeseries``): ``time``, ``v1``,
        ``v2``, ``e_y`` and ``stale`` (1 where the step had no fresh command).
    failover : mapping
        The move, as metrics.json's ``failovers`` records it (``k``, ``from``, ``to``, ``reason``,
        ``gap_steps``).
    path : path
        The PNG to write.
    before_s, after_s : float
        Seconds shown before and after the move's step.
    title : str
        The figure's title (default: what moved, from where to where).

    Returns
    -------
    Path
        ``path``.
    """
    plt = _pyplot()
    t, stale = columns["time"], columns["stale"] > 0
    k = int(failover["k"])
    h = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    window = (t >= t[k] - before_s) & (t <= t[k] + after_s)
    # the gap: the run of steps without a fresh command that holds the move's step (or ends just before it)
    start = k
    while start > 0 and not stale[start]:
        start -= 1
    while start > 0 and stale[start - 1]:
        start -= 1
    end = start
    while end + 1 < len(stale) and stale[end + 1]:
        end += 1
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 6.0), sharex=True)
    for ax, (name, label) in zip(axes, (*_COMMANDS, ("e_y", "$e_y$ [m]"))):
        ax.plot(t[window], columns[name][window], color="tab:blue", linewidth=1.0, drawstyle="steps-post")
        ax.axvspan(t[start], t[end] + h, color="tab:red", alpha=0.2, linewidth=0)
        ax.set_ylabel(label)
    axes[0].legend([plt.Line2D([], [], color="tab:red", alpha=0.4, linewidth=6)],
                   [f"{end - start + 1} steps without a fresh command"], loc="upper right", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(title or f"instance {failover['from']} lost ({failover['reason']}); the session moved to "
                               f"{failover['to']}", y=1.0)
    return _save(fig, path)
