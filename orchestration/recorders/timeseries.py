"""``timeseries.csv``: its columns, and reading one back (whole rows only)."""

from __future__ import annotations

from pathlib import Path

from controller_service.laws import DIAGNOSTIC_FIELDS

__all__ = ["COLUMNS", "REALTIME_COLUMNS", "read_timeseries"]

#: Columns of ``timeseries.csv``; the first is ``time``.
COLUMNS: tuple[str, ...] = (
    "time",
    "x", "y", "theta", "phi",
    "x_meas", "y_meas", "theta_meas", "phi_meas",
    "x_d", "y_d", "theta_d", "phi_d",
    "v1", "v2",
    "e_x", "e_y", "e_theta", "e_phi",
    "d1", "d2", "d3", "d4",
    *DIAGNOSTIC_FIELDS,
    "l2_zz1", "l2_ww1", "l2_zz2", "l2_ww2",
    "rtt_us",
)
#: Extra columns in real-time mode.
REALTIME_COLUMNS: tuple[str, ...] = ("lateness_us", "cmd_age_us", "stale")


def read_timeseries(path: str | Path):
    """Read a ``timeseries.csv`` (whole rows only) into a dict of numpy columns."""
    import numpy as np

    with open(path, encoding="ascii") as f:
        header = f.readline().strip().split(",")
        rows = [line for line in f if line.endswith("\n") and line.count(",") == len(header) - 1]
    data = np.array([[float(c) for c in line.split(",")] for line in rows]) if rows else np.empty((0, len(header)))
    return {name: data[:, i] for i, name in enumerate(header)}
