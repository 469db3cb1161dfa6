"""The figures of a sweep: each headline metric against each swept value, per controller."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..scenario import is_number
from .results import finite_values, summary_groups
from .spec import HEADLINE_METRICS, SweepSpec

__all__ = ["write_figures"]


_COLORS = {"hc": "tab:blue", "ftc": "tab:orange", "fc": "tab:green"}
_LABELS = {"iae_paper.x": "IAE $e_x$", "iae_paper.y": "IAE $e_y$", "iae_paper.theta": r"IAE $e_\theta$",
           "iae_paper.phi": r"IAE $e_\phi$", "isv_paper": "ISV", "final_position_error": "final |e_pos| [m]"}


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", key)


def write_figures(fig_dir: Path, spec: SweepSpec, records: Sequence[dict], base_controller: str) -> list[Path]:
    """Each headline metric against each swept axis; bands for numeric axes, box plots for all.

    Bands: the median across the other axes and seeds, and the p5–p95 band, one line per
    controller (log-x for log axes, log-y when every value is > 0). Box plots: the spread at
    each value per controller. Without a summarized axis: box plots per controller.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    groups = summary_groups(spec, records, base_controller)
    controllers = list(dict.fromkeys(g.controller for g in groups))
    axes = list(dict.fromkeys(g.axis for g in groups))
    written = []
    for axis_key in axes:
        axis = next((a for a in spec.axes if a.key == axis_key), None)
        mine = [g for g in groups if g.axis == axis_key]
        if axis is not None and axis.numeric and len(axis.values) > 1:
            fig, panels = plt.subplots(2, 3, figsize=(12, 6.5), sharex=True)
            for panel, metric in zip(panels.flat, HEADLINE_METRICS):
                positive = True
                for controller in controllers:
                    xs, med, lo, hi = [], [], [], []
                    for g in (g for g in mine if g.controller == controller):
                        v = finite_values(g.records, metric)
                        if v.size:
                            xs.append(g.value)
                            med.append(np.median(v))
                            lo.append(np.percentile(v, 5))
                            hi.append(np.percentile(v, 95))
                            positive = positive and bool(np.all(v > 0))
                    if not xs:
                        continue
                    color = _COLORS.get(controller)
                    panel.fill_between(xs, lo, hi, color=color, alpha=0.2, lw=0)
                    panel.plot(xs, med, "o-", color=color, ms=3, lw=1.2, label=controller.upper())
                if metric == "final_position_error":
                    panel.axhline(spec.divergence_threshold, color="k", ls="--", lw=0.8, label="diverged above")
                if axis.log:
                    panel.set_xscale("log")
                if positive and panel.has_data():
                    panel.set_yscale("log")
                panel.set_title(_LABELS.get(metric, metric), fontsize=10)
                panel.grid(True, alpha=0.3, which="both")
            for panel in panels[-1]:
                panel.set_xlabel(axis_key)
            panels.flat[0].legend(fontsize=8)
            fig.suptitle(f"{spec.name}: median and p5–p95 across runs vs {axis_key}", fontsize=11)
            written.append(_save(fig, fig_dir / f"bands_{_safe_name(axis_key)}.png", plt))

        fig, panels = plt.subplots(2, 3, figsize=(12, 6.5))
        values = list(dict.fromkeys(json.dumps(g.value) for g in mine))
        width = 0.8 / max(1, len(controllers))
        for panel, metric in zip(panels.flat, HEADLINE_METRICS):
            positive = True
            for c_index, controller in enumerate(controllers):
                data, positions = [], []
                for v_index, value in enumerate(values):
                    g = next(g for g in mine if g.controller == controller and json.dumps(g.value) == value)
                    v = finite_values(g.records, metric)
                    if v.size:
                        data.append(v)
                        positions.append(v_index + (c_index - (len(controllers) - 1) / 2) * width)
                        positive = positive and bool(np.all(v > 0))
                if data:
                    color = _COLORS.get(controller, "tab:gray")
                    panel.boxplot(data, positions=positions, widths=width * 0.85, patch_artist=True,
                                  boxprops={"facecolor": color, "alpha": 0.5}, medianprops={"color": "k"},
                                  flierprops={"markersize": 2}, manage_ticks=False)
                    panel.plot([], [], "s", color=color, alpha=0.5, label=controller.upper())
            panel.set_xticks(range(len(values)))
            panel.set_xticklabels([_tick(json.loads(v)) for v in values] if axis_key else ["all runs"],
                                  fontsize=8, rotation=30 if len(values) > 6 else 0)
            if positive and panel.has_data():
                panel.set_yscale("log")
            panel.set_title(_LABELS.get(metric, metric), fontsize=10)
            panel.grid(True, alpha=0.3, axis="y")
        for panel in panels[-1]:
            panel.set_xlabel(axis_key or "controller")
        panels.flat[0].legend(fontsize=8)
        fig.suptitle(f"{spec.name}: spread across runs" + (f" per {axis_key}" if axis_key else ""), fontsize=11)
        written.append(_save(fig, fig_dir / f"box_{_safe_name(axis_key or 'controller')}.png", plt))
    return written


def _tick(value: Any) -> str:
    return f"{value:g}" if is_number(value) else str(value)


def _save(fig, path: Path, plt) -> Path:
    from ..figures import write_png

    fig.tight_layout()
    write_png(fig, path, dpi=90)
    plt.close(fig)
    return path
