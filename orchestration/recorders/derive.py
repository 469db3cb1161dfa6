"""Blocks of raw step values turned into the run's rows, metric sums and figure rows.

The step loop only packs what a step produced (:data:`RAW_WIDTH` doubles: q, q̂, the reference
sample, v, d, the diagnostics, the round trip, then the real-time columns); a
:class:`BlockDeriver` derives a block of them at once with array math, bit-identical to the
per-step formulas (``orchestration.metrics``): the reference's flat state, the tracking errors,
the metric sums, the L2 integrals, the ``timeseries.csv`` rows and the figure rows.

It runs in the run's process, or, for a run that writes a CSV and keeps no series, in the CSV
writer's process on the other core (``orchestration.recorders._csv_writer``), which hands its
state back when the run closes (:meth:`BlockDeriver.result`). Either way the same code derives
the same bits. The parameters travel as :meth:`DeriveParameters.to_json`. The figure rows are
every few steps' rows (:class:`FigureBuffer`), the figures' decimated copy of the run.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from controller_service.robot import RobotGeometry, flat_state_block

from ..metrics import L2GainMetrics, TrackingMetrics, tracking_errors_block
from .timeseries import COLUMNS, REALTIME_COLUMNS

__all__ = ["RAW_WIDTH", "RAW_RTT", "DeriveParameters", "BlockDeriver", "FigureBuffer"]

#: Raw values the loop packs per step: q, q̂, the reference sample, v, d, the diagnostics and
#: the round trip (the real-time columns follow when recorded).
RAW_WIDTH = 4 + 4 + 8 + 2 + 4 + 10 + 1
#: index of the round trip (µs) in a raw row
RAW_RTT = RAW_WIDTH - 1


class FigureBuffer:
    """Keeps every ``stride``-th row (at most about ``max_points`` rows) for the figures.

    Blocks keep their kept rows as arrays; ``rows`` turns them into tuples once, when the
    figures ask for them.
    """

    def __init__(self, n_steps: int, max_points: int = 4000) -> None:
        self.stride = max(1, math.ceil(n_steps / max_points))
        self._rows: list[tuple] = []
        self._blocks: list = []

    @property
    def rows(self) -> list[tuple]:
        """The kept rows, in step order."""
        if self._blocks:
            for block in self._blocks:
                self._rows.extend(map(tuple, block.tolist()))
            self._blocks.clear()
        return self._rows

    def record(self, k: int, row: tuple) -> None:
        if k % self.stride == 0:
            self.rows.append(row)

    def record_block(self, k0: int, rows) -> None:
        """Keep the rows of steps k0, k0 + 1, … (an array) whose step is a multiple of the stride."""
        kept = rows[-k0 % self.stride::self.stride]
        if len(kept):
            self._blocks.append(kept.copy())   # a copy: the block's array is reused


@dataclass(frozen=True)
class DeriveParameters:
    """What deriving a run's blocks needs: the step, the geometry, the metric parameters.

    Parameters
    ----------
    h : float
        Step size in s (t_k = k·h).
    geometry : dict
        ``RobotGeometry`` fields (the controller's model: the errors are the laws').
    rho : float
        The L2 metrics' ρ.
    l2 : bool
        Whether the run has the L2 metrics (HC runs).
    n_steps : int
        Steps of the run (the figures' decimation).
    realtime : bool
        Whether raw rows carry the real-time columns.
    """

    h: float
    geometry: dict
    rho: float
    l2: bool
    n_steps: int
    realtime: bool

    @property
    def columns(self) -> tuple[str, ...]:
        return COLUMNS + (REALTIME_COLUMNS if self.realtime else ())

    @property
    def raw_width(self) -> int:
        return RAW_WIDTH + (len(REALTIME_COLUMNS) if self.realtime else 0)

    @classmethod
    def for_scenario(cls, scenario, *, realtime: bool) -> "DeriveParameters":
        """The parameters of a run of ``scenario`` (real time or not)."""
        return cls(h=scenario.step, geometry=asdict(scenario.geometry), rho=scenario.data["metrics"]["rho"],
                   l2=scenario.controller_kind == "hc", n_steps=scenario.n_steps, realtime=realtime)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "DeriveParameters":
        return cls(**json.loads(text))


class BlockDeriver:
    """Derives raw blocks in order (steps 0, 1, 2, …) and keeps the metric sums and figure rows.

    Parameters
    ----------
    parameters : DeriveParameters
        The run's step, geometry and metric parameters.
    """

    def __init__(self, parameters: DeriveParameters) -> None:
        self.parameters = parameters
        self.h = parameters.h
        geometry = RobotGeometry(**parameters.geometry)
        self.l = geometry.l
        self.ncols = len(parameters.columns)
        self.tracking = TrackingMetrics(parameters.h)
        self.l2 = L2GainMetrics(parameters.h, geometry, parameters.rho) if parameters.l2 else None
        self.figures = FigureBuffer(parameters.n_steps)
        self.steps = 0

    def derive(self, raw: np.ndarray) -> np.ndarray:
        """The rows of a block: ``raw`` is (n, raw_width) float64; returns (n, ncols), fresh.

        Updates the metric sums and keeps the figure rows of the block.
        """
        n = len(raw)
        raw = raw.T
        q, qm, ref = raw[0:4], raw[4:8], raw[8:16]
        v1, v2, d, diag, rtt = raw[16], raw[17], raw[18:22], raw[22:32], raw[32]
        with np.errstate(all="ignore"):   # a diverging run's NaN and inf are recorded as they are
            fs = flat_state_block(ref, self.l)
            e = tracking_errors_block(q, fs)
            self.tracking.update_block(e, v1, v2)
            l2_cols = self.l2.update_block(q, fs, v1, v2, d, diag) if self.l2 is not None \
                else (np.full(n, math.nan),) * 4
        k0 = self.steps
        time_column = np.arange(k0, k0 + n) * self.h     # t_k = k·h, as the loops compute it
        # columns written into one fresh row-major array (a third of vstack(...).T.copy()'s
        # time); fresh, not reused: the CSV pump may still hold the previous block
        rows = np.empty((n, self.ncols))
        columns = rows.T
        i = 0
        for values in (time_column, q, qm, fs.x, fs.y, fs.theta, fs.phi, v1, v2, *e, d, diag, *l2_cols, rtt,
                       raw[RAW_WIDTH:]):
            width = 1 if values.ndim == 1 else len(values)
            columns[i:i + width] = values
            i += width
        self.steps = k0 + n
        self.figures.record_block(k0, rows)
        return rows

    def result(self) -> dict:
        """What the run needs back at its end (picklable): metric sums, figure blocks, steps."""
        return {"tracking": self.tracking, "l2": self.l2, "figures": self.figures, "steps": self.steps}

    def adopt(self, result: dict) -> None:
        """Take over the state of another deriver's :meth:`result` (the writer process's)."""
        self.tracking, self.l2, self.figures, self.steps = (result[key] for key in ("tracking", "l2", "figures", "steps"))
