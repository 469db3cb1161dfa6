"""Reference trajectories given as flat outputs x_d(t), y_d(t) with exact derivatives.

Every reference returns, for a time t, a :class:`~controller_service.robot.ReferenceSample`:
x_d, y_d and their first three time derivatives (the laws need the third derivative for
v_d2, spec §2). The analytic references (sinusoid, circle, figure-eight) differentiate in
closed form; waypoints are interpolated by a quintic spline (C4, so the third derivative
is continuous) and differentiated exactly.

The samples are computed in C (``controller_service/native/references.c``), the one
implementation, which the controller FMU runs too: ``sample`` is one step, and the lockstep
loop draws a block of steps at once with :meth:`Reference.sample_steps` (the same function per
step, the same bits). The one-off feasibility check (:meth:`Reference.check_feasible`) calls
the same ``sample`` and the shared flatness map :func:`~controller_service.robot.flat_state`,
so what it checks is what the laws see. The classes here hold the parameters, check them and
build the waypoint spline (scipy).

Waypoint files are CSV with a *required* header row ``t,x,y``; blank lines and lines
starting with ``#`` are skipped. Error messages name the file and its 1-based line number.
"""

from __future__ import annotations

import csv
import ctypes
import functools
import inspect
import math
import numbers
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from . import native
from .robot import ReferenceSample, RobotGeometry, flat_state, flat_state_block

if TYPE_CHECKING:
    from scipy.interpolate import BSpline

__all__ = [
    "TrajectoryError",
    "Reference",
    "Sinusoid",
    "Circle",
    "FigureEight",
    "Waypoints",
    "make_reference",
    "reference_from_table",
    "REFERENCE_KINDS",
    "SPEED_FLOOR_RELATIVE",
    "WAYPOINT_HEADER",
]

#: A reference speed at or below this fraction of the largest speed on the checked grid
#: counts as a stop: heading and steering are undefined there (spec §2: forward motion).
SPEED_FLOOR_RELATIVE = 1e-6

#: The header row a waypoint CSV must start with.
WAYPOINT_HEADER = ("t", "x", "y")


class TrajectoryError(ValueError):
    """A reference the bench cannot use. The message names the problem and where (file, line, time)."""


def _number(name: str, value: Any) -> float:
    """Return ``value`` as a finite float, or raise TrajectoryError naming ``reference.<name>``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TrajectoryError(f"reference.{name}: got {value!r}, expected a number")
    result = float(value)
    if not math.isfinite(result):
        raise TrajectoryError(f"reference.{name}: got {value!r}, expected a finite number")
    return result


def _finite_time(what: str, value: Any) -> float:
    """Return a time argument of ``check_feasible`` as a finite float, or raise TrajectoryError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise TrajectoryError(f"reference: {what} got {value!r}, expected a finite number of seconds")
    return float(value)


def _format_phi(phi: float, phi_max: float) -> str:
    """Format φ_d with enough digits that it visibly differs from the limit it breaks."""
    for digits in (2, 4, 6, 9):
        text = f"{phi:.{digits}f}"
        if abs(float(text)) != round(phi_max, digits):
            return text
    return repr(phi)


def _steering_peak(times: np.ndarray, speeds: np.ndarray, phi: np.ndarray) -> str:
    """Describe the largest |φ_d| on the grid (where the car moves), so the user sees how far
    over the limit it goes."""
    magnitude = np.where((speeds != 0.0) & ~np.isnan(phi), np.abs(phi), 0.0)
    index = int(np.argmax(magnitude)) if magnitude.max() > 0.0 else 0
    return f" (peak |phi_d| = {magnitude[index]:.3f} rad at t = {times[index]:.3f} s)"


#: Grid samples :meth:`Reference.check_feasible` draws at once (its memory: ~100 bytes a sample).
_CHECK_CHUNK = 1 << 16

#: Analytic references :meth:`Reference.check_feasible` found feasible, by (type, parameters,
#: duration, step, geometry), at most ``_FEASIBLE_KEPT`` of them.
_FEASIBLE: set[tuple] = set()
_FEASIBLE_KEPT = 256


class Reference(ABC):
    """A reference trajectory in flat outputs, sampled at any time t.

    Subclasses set ``kind`` (the scenario's ``reference.kind``), hold and check their
    parameters, and build the C ``WmrReference`` that :meth:`sample` evaluates
    (:meth:`_native_reference`).
    """

    kind: ClassVar[str]

    @abstractmethod
    def _native_reference(self) -> native.Reference:
        """The C ``WmrReference`` of this reference (built once, by :meth:`native`)."""

    @property
    def native(self) -> native.Reference:
        """The C ``WmrReference`` the samples are computed from (and the controller FMU's parameters)."""
        reference = self.__dict__.get("_native")
        if reference is None:
            reference = self.__dict__["_native"] = self._native_reference()
            self.__dict__["_sample_out"] = (ctypes.c_double * 8)()
        return reference

    def sample(self, t: float) -> ReferenceSample:
        """Flat outputs and their first three derivatives at time ``t`` (s)."""
        reference = self.native
        out = self.__dict__["_sample_out"]
        if native.library().wmr_reference_sample(reference, t, out) != native.OK:
            raise self._outside(t)
        return _new_reference_sample(out[:])

    def _outside(self, t: float) -> TrajectoryError:
        return TrajectoryError(f"reference {self.kind}: t = {t:.6g} s is outside its time range")

    @abstractmethod
    def parameters(self) -> dict[str, Any]:
        """The parameters that define this reference, as the scenario would spell them."""

    def sample_steps(self, k0: int, n: int, h: float) -> list[ReferenceSample]:
        """``[sample(k * h) for k in range(k0, k0 + n)]``, the same bits, drawn at once.

        Parameters
        ----------
        k0 : int
            First step index.
        n : int
            Number of steps.
        h : float
            Step size in s (t_k = k·h: integer step counts, never a float sum).
        """
        return list(map(_new_reference_sample, self._sample_array(k0, n, h).tolist()))

    def __getstate__(self) -> dict:
        # the C struct holds pointers: built again where the reference is unpickled
        return {k: v for k, v in self.__dict__.items() if k not in ("_native", "_sample_out", "_native_arrays")}

    def __repr__(self) -> str:
        args = ", ".join(f"{name}={value!r}" for name, value in self.parameters().items())
        return f"{type(self).__name__}({args})"

    def check_feasible(self, duration: float, geometry: RobotGeometry, step: float = 1e-3) -> None:
        """Refuse a reference the robot cannot follow over [0, ``duration``].

        At every t_k = k·step in [0, duration] (plus ``duration`` itself), the speed
        sqrt(x_d'² + y_d'²) must exceed ``SPEED_FLOOR_RELATIVE`` times the largest speed on
        the grid, and the steering φ_d of :func:`flat_state` must satisfy |φ_d| < φ_max.

        Parameters
        ----------
        duration : float
            Simulated time in s, ≥ 0.
        geometry : RobotGeometry
            Supplies the wheelbase l and the steering limit φ_max.
        step : float, default 1e-3
            Grid spacing in s (the control step, so every sample a law will see is checked).

        Raises
        ------
        TrajectoryError
            At the first grid time where the speed is (near) zero, a value is not finite, or
            |φ_d| ≥ φ_max; the message gives the time.
        """
        duration = _finite_time("duration", duration)
        step = _finite_time("check step", step)
        if duration < 0.0:
            raise TrajectoryError(f"reference: duration {duration!r} s is negative")
        if step <= 0.0:
            raise TrajectoryError(f"reference: check step {step!r} s must be > 0")
        # The reproduction checks each of its two references three times (one per controller):
        # an analytic reference (numbers for parameters) found feasible is not checked again.
        parameters = self.parameters()
        known = ((type(self), tuple(sorted(parameters.items())), duration, step, geometry)
                 if all(isinstance(v, (int, float)) for v in parameters.values()) else None)
        if known is not None and known in _FEASIBLE:
            return
        # k*step rather than accumulating, so the grid is exactly the master's t_k; the grid is
        # sampled and mapped in C a chunk at a time (an hour's grid is 3.6 million samples)
        count = int(math.floor(duration / step + 1e-9)) + 1
        times = np.arange(count) * step
        if duration - times[-1] > 1e-9 * max(1.0, duration):
            times = np.append(times, duration)
        speeds, phi, finite = np.empty(len(times)), np.empty(len(times)), np.empty(len(times), dtype=bool)

        def take(start: int, chunk: np.ndarray) -> None:
            end = start + len(chunk)
            speeds[start:end] = np.hypot(chunk[:, 1], chunk[:, 5])
            finite[start:end] = np.isfinite(chunk).all(axis=1)
            with np.errstate(all="ignore"):
                phi[start:end] = flat_state_block(chunk.T, geometry.l).phi

        for start in range(0, count, _CHECK_CHUNK):
            take(start, self._sample_array(start, min(_CHECK_CHUNK, count - start), step))
        if len(times) > count:   # the end of the run, off the grid
            take(count, np.asarray(self.sample(duration), dtype=float)[np.newaxis, :])
        # the largest speed as a running max over the grid would find it (a NaN first gives none)
        typical_speed = 0.0 if math.isnan(speeds[0]) else float(np.nanmax(speeds))
        if not math.isfinite(typical_speed):
            typical_speed = 0.0
        speed_floor = SPEED_FLOOR_RELATIVE * typical_speed
        with np.errstate(invalid="ignore"):
            suspect = ~finite | (speeds <= speed_floor) | ~(np.abs(phi) < geometry.phi_max)
        # the first grid time that fails is reported by the one-sample checks, in their order
        for index in np.flatnonzero(suspect):
            t, speed = float(times[index]), float(speeds[index])
            ref = self.sample(t)
            if not all(math.isfinite(value) for value in ref):
                raise TrajectoryError(f"reference {self.kind}: non-finite value in {ref} at t = {t:.3f} s")
            if speed <= speed_floor:
                raise TrajectoryError(
                    f"reference {self.kind}: speed sqrt(dx²+dy²) = {speed:.3g} m/s at t = {t:.3f} s is "
                    f"(near) zero (largest speed {typical_speed:.3g} m/s); heading and steering are "
                    "undefined where the car stops, and it must move forward throughout")
            phi_t = flat_state(ref, geometry.l).phi
            if abs(phi_t) >= geometry.phi_max:
                raise TrajectoryError(
                    f"reference: steering phi_d = {_format_phi(phi_t, geometry.phi_max)} rad at t = {t:.3f} s "
                    f"exceeds robot.phi_max = {geometry.phi_max:g}{_steering_peak(times, speeds, phi)}")
        if known is not None and len(_FEASIBLE) < _FEASIBLE_KEPT:
            _FEASIBLE.add(known)

    def _sample_array(self, k0: int, n: int, h: float) -> np.ndarray:
        """The samples of steps ``k0 … k0+n-1`` (t_k = k·h) as an (n, 8) array, computed in C."""
        out = np.empty((n, 8))
        done = native.library().wmr_reference_sample_steps(self.native, k0, n, h,
                                                           out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        if done != n:
            raise self._outside((k0 + done) * h)
        return out


class Sinusoid(Reference):
    """The paper's sinusoid: x_d = x0 + speed·t, y_d = y0 + amplitude·sin(ω t).

    Parameters
    ----------
    amplitude : float, default 1.0
        Lateral amplitude in m.
    omega : float, default π
        Angular frequency ω in rad/s.
    speed : float, default 1.0
        Speed along x in m/s.
    x0, y0 : float, default 0.0
        Position at t = 0 in m (y0 is the centre line).
    """

    kind: ClassVar[str] = "sinusoid"

    def __init__(self, *, amplitude: float = 1.0, omega: float = math.pi, speed: float = 1.0,
                 x0: float = 0.0, y0: float = 0.0) -> None:
        self.amplitude = _number("amplitude", amplitude)
        self.omega = _number("omega", omega)
        self.speed = _number("speed", speed)
        self.x0 = _number("x0", x0)
        self.y0 = _number("y0", y0)

    def parameters(self) -> dict[str, Any]:
        return {"amplitude": self.amplitude, "omega": self.omega, "speed": self.speed,
                "x0": self.x0, "y0": self.y0}

    def _native_reference(self) -> native.Reference:
        return native.Reference(native.KINDS[self.kind], (ctypes.c_double * 5)(
            self.amplitude, self.omega, self.speed, self.x0, self.y0))


class Circle(Reference):
    """Circle of radius r about (cx, cy): x_d = cx + r cos(ω t + phase), y_d = cy + r sin(ω t + phase).

    Counter-clockwise for ω > 0, clockwise for ω < 0.

    Parameters
    ----------
    radius : float, default 2.0
        Radius in m, > 0.
    omega : float, default 0.5
        Angular rate in rad/s (speed is radius·|ω|).
    cx, cy : float, default 0.0
        Centre in m.
    phase : float, default 0.0
        Polar angle of the start point in rad.
    """

    kind: ClassVar[str] = "circle"

    def __init__(self, *, radius: float = 2.0, omega: float = 0.5, cx: float = 0.0, cy: float = 0.0,
                 phase: float = 0.0) -> None:
        self.radius = _number("radius", radius)
        if self.radius <= 0.0:
            raise TrajectoryError(f"reference.radius: got {radius!r}, expected > 0 m")
        self.omega = _number("omega", omega)
        self.cx = _number("cx", cx)
        self.cy = _number("cy", cy)
        self.phase = _number("phase", phase)

    def parameters(self) -> dict[str, Any]:
        return {"radius": self.radius, "omega": self.omega, "cx": self.cx, "cy": self.cy,
                "phase": self.phase}

    def _native_reference(self) -> native.Reference:
        return native.Reference(native.KINDS[self.kind], (ctypes.c_double * 5)(
            self.radius, self.omega, self.cx, self.cy, self.phase))


class FigureEight(Reference):
    """Lemniscate of Gerono: x_d = cx + a sin(ω t), y_d = cy + a sin(ω t) cos(ω t).

    The speed a|ω|·sqrt(cos²(ω t) + cos²(2ω t)) never vanishes: with c² = cos²(ω t) the
    radicand is 4c⁴ − 3c² + 1 ≥ 7/16, so the speed is at least a|ω|·√7/4 ≈ 0.661·a|ω|.

    Parameters
    ----------
    a : float, default 2.0
        Half-width of the eight in m (its height is a).
    omega : float, default 0.3
        Angular frequency in rad/s; one lap takes 2π/|ω|.
    cx, cy : float, default 0.0
        Centre (the crossing point) in m.
    """

    kind: ClassVar[str] = "figure_eight"

    def __init__(self, *, a: float = 2.0, omega: float = 0.3, cx: float = 0.0, cy: float = 0.0) -> None:
        self.a = _number("a", a)
        self.omega = _number("omega", omega)
        self.cx = _number("cx", cx)
        self.cy = _number("cy", cy)

    def parameters(self) -> dict[str, Any]:
        return {"a": self.a, "omega": self.omega, "cx": self.cx, "cy": self.cy}

    def _native_reference(self) -> native.Reference:
        return native.Reference(native.KINDS[self.kind], (ctypes.c_double * 5)(self.a, self.omega, self.cx, self.cy))


class Waypoints(Reference):
    """Timed waypoints (t, x, y) interpolated by quintic splines x(t), y(t).

    A quintic interpolating spline (``make_interp_spline``, k = 5, not-a-knot ends) is C4,
    so x_d''' — which v_d2 needs — is continuous. ``sample`` evaluates the spline's
    piecewise-polynomial form (``PPoly.from_spline``, its pieces handed to C): a binary search
    for the interval, Horner for the value and three derivatives.

    The reference is defined on [t0, tN] only; ``check_feasible`` refuses a simulation that
    starts before t0 or lasts past tN, and ``sample`` refuses times outside it.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Rows (t, x, y): time in s, strictly increasing, and position in m; N ≥ 6.
    source : str, default "<array>"
        Where the points came from, for error messages.

    Raises
    ------
    TrajectoryError
        For a badly shaped or non-finite array, fewer than 6 points, times not strictly
        increasing (naming the row), or a path the car cannot follow: the interpolated speed
        drops to zero or the heading turns by more than π/2 within 1 ms (a cusp, e.g. points
        that go out and come back along the same line).
    """

    kind: ClassVar[str] = "waypoints"
    #: Spline degree: 5 gives a C4 spline, so the third derivative is continuous.
    degree: ClassVar[int] = 5
    #: Grid spacing in s of the construction-time stop/cusp check.
    cusp_check_step: ClassVar[float] = 1e-3

    def __init__(self, points: Any, *, source: str = "<array>") -> None:
        self._build(points, source, line_numbers=None)

    @classmethod
    def from_csv(cls, path: str | Path) -> Waypoints:
        """Read waypoints from a CSV file with the required header row ``t,x,y``.

        Blank lines and lines whose first non-blank character is ``#`` are skipped. Further
        columns are not allowed.

        Raises
        ------
        TrajectoryError
            For a missing or unreadable file, a missing or wrong header, a row without
            exactly three cells, a non-numeric or non-finite cell (naming file, line and
            column), or any of the problems the constructor refuses.
        """
        path = Path(path)
        source = str(path)
        try:
            with path.open(newline="", encoding="utf-8") as handle:
                lines = list(enumerate(csv.reader(handle), start=1))
        except FileNotFoundError:
            raise TrajectoryError(f"reference.file: waypoint file {source} does not exist") from None
        except (OSError, UnicodeDecodeError, csv.Error) as error:
            raise TrajectoryError(f"reference.file: cannot read waypoint file {source}: {error}") from error

        rows = [(number, [cell.strip() for cell in cells]) for number, cells in lines
                if cells and any(cell.strip() for cell in cells) and not cells[0].lstrip().startswith("#")]
        expected_header = ",".join(WAYPOINT_HEADER)
        if not rows:
            raise TrajectoryError(f"{source}: waypoint file is empty; it needs a header row '{expected_header}' "
                                 "and data rows")
        header_line, header = rows[0]
        if tuple(cell.lower() for cell in header) != WAYPOINT_HEADER:
            raise TrajectoryError(
                f"{source}, line {header_line}: header is {','.join(header)!r}, expected '{expected_header}' "
                "(the header row is required)")

        points: list[tuple[float, float, float]] = []
        line_numbers: list[int] = []
        for number, cells in rows[1:]:
            if len(cells) != len(WAYPOINT_HEADER):
                raise TrajectoryError(f"{source}, line {number}: expected 3 cells t,x,y, got {len(cells)}: "
                                     f"{','.join(cells)!r}")
            values = []
            for column, cell in zip(WAYPOINT_HEADER, cells):
                try:
                    value = float(cell)
                except ValueError:
                    raise TrajectoryError(f"{source}, line {number}, column {column}: {cell!r} is not a number") \
                        from None
                if not math.isfinite(value):
                    raise TrajectoryError(f"{source}, line {number}, column {column}: {cell!r} is not finite")
                values.append(value)
            points.append((values[0], values[1], values[2]))
            line_numbers.append(number)

        waypoints = cls.__new__(cls)
        waypoints._build(points, source, line_numbers=line_numbers)
        return waypoints

    def _where(self, row: int) -> str:
        """Name data row ``row`` (0-based) as the user sees it: a file line or an array index."""
        if self._line_numbers is not None:
            return f"{self.source}, line {self._line_numbers[row]}"
        return f"{self.source}, row {row}"

    def _build(self, points: Any, source: str, line_numbers: list[int] | None) -> None:
        self.source = source
        self._line_numbers = line_numbers
        try:
            table = np.array(points, dtype=float)
        except (TypeError, ValueError) as error:
            raise TrajectoryError(f"{source}: waypoints are not a numeric (N, 3) table: {error}") from None
        if table.ndim != 2 or table.shape[1] != 3:
            raise TrajectoryError(f"{source}: waypoints must be an (N, 3) table of t, x, y; got shape {table.shape}")
        bad_rows = np.flatnonzero(~np.isfinite(table).all(axis=1))
        if bad_rows.size:
            row = int(bad_rows[0])
            raise TrajectoryError(f"{self._where(row)}: non-finite value in waypoint {table[row].tolist()}")
        minimum = self.degree + 1
        if len(table) < minimum:
            raise TrajectoryError(f"{source}: {len(table)} waypoints, need at least {minimum} for a "
                                 f"degree-{self.degree} spline")
        if np.ptp(table[:, 1]) == 0.0 and np.ptp(table[:, 2]) == 0.0:
            raise TrajectoryError(f"{source}: the waypoints do not move (all at x = {table[0, 1]:g}, "
                                 f"y = {table[0, 2]:g}); a reference must have non-zero speed")
        times = table[:, 0]
        not_increasing = np.flatnonzero(np.diff(times) <= 0.0)
        if not_increasing.size:
            row = int(not_increasing[0]) + 1
            raise TrajectoryError(
                f"{self._where(row)}: t = {times[row]:g} s is not greater than the previous t = "
                f"{times[row - 1]:g} s; waypoint times must be strictly increasing")

        self.points = table
        self.points.setflags(write=False)
        self.t_start = float(times[0])
        self.t_end = float(times[-1])
        # scipy.interpolate is imported here: only waypoint references need it (~50 MB)
        from scipy.interpolate import make_interp_spline

        self._x_spline = make_interp_spline(times, table[:, 1], k=self.degree)
        self._y_spline = make_interp_spline(times, table[:, 2], k=self.degree)
        self._compile_pieces()
        self._check_path()

    def _compile_pieces(self) -> None:
        """Precompute per-interval ascending polynomial coefficients for the scalar ``sample``."""
        from scipy.interpolate import PPoly

        x_pieces = PPoly.from_spline(self._x_spline)
        y_pieces = PPoly.from_spline(self._y_spline)
        breaks = x_pieces.x
        # The clamped end knots repeat, leaving zero-length intervals: keep the real ones.
        keep = np.flatnonzero(np.diff(breaks) > 0.0)
        # PPoly stores the highest power first; Horner here wants the lowest first.
        x_coeffs = x_pieces.c[::-1, keep].T
        y_coeffs = y_pieces.c[::-1, keep].T
        self._starts: list[float] = [float(value) for value in breaks[keep]]
        self._pieces: list[tuple[float, tuple[float, ...], tuple[float, ...]]] = [
            (start, tuple(map(float, xc)), tuple(map(float, yc)))
            for start, xc, yc in zip(self._starts, x_coeffs, y_coeffs)
        ]
        self._time_tolerance = 1e-9 * max(1.0, abs(self.t_start), abs(self.t_end))

    def _check_path(self) -> None:
        """Refuse stops and cusps of the interpolated path on a fine grid over [t0, tN]."""
        count = max(2, int(math.ceil((self.t_end - self.t_start) / self.cusp_check_step)) + 1)
        grid = np.linspace(self.t_start, self.t_end, count)
        dx = self._x_spline(grid, nu=1)
        dy = self._y_spline(grid, nu=1)
        speed = np.hypot(dx, dy)
        largest = float(speed.max())
        if largest == 0.0:
            raise TrajectoryError(f"{self.source}: the waypoints do not move; a reference must have non-zero speed")
        stopped = np.flatnonzero(speed <= SPEED_FLOOR_RELATIVE * largest)
        if stopped.size:
            t = float(grid[stopped[0]])
            raise TrajectoryError(
                f"{self._between(t)}: the interpolated speed drops to {speed[stopped[0]]:.3g} m/s at t = {t:.3f} s "
                "(the car would stop; it must move forward throughout)")
        # A turn of more than π/2 between neighbouring grid points means the velocity
        # direction flipped: a cusp, where the car would have to reverse.
        flipped = np.flatnonzero(dx[:-1] * dx[1:] + dy[:-1] * dy[1:] < 0.0)
        if flipped.size:
            k = int(flipped[0])
            t = 0.5 * float(grid[k] + grid[k + 1])
            turn = abs(math.remainder(math.atan2(dy[k + 1], dx[k + 1]) - math.atan2(dy[k], dx[k]), 2.0 * math.pi))
            raise TrajectoryError(
                f"{self._between(t)}: the interpolated path reverses near t = {t:.3f} s (heading turns by "
                f"{math.degrees(turn):.0f}° within {self.cusp_check_step * 1e3:g} ms): a cusp the car cannot "
                "follow moving forward; do the waypoints go out and come back along the same line?")

    def _between(self, t: float) -> str:
        """Name the pair of waypoint rows whose time interval holds ``t``."""
        times = self.points[:, 0]
        row = min(max(int(np.searchsorted(times, t, side="right")), 1), len(times) - 1)
        if self._line_numbers is not None:
            return f"{self.source}, between lines {self._line_numbers[row - 1]} and {self._line_numbers[row]}"
        return f"{self.source}, between rows {row - 1} and {row}"

    def parameters(self) -> dict[str, Any]:
        return {"file": self.source, "points": len(self.points), "t_start": self.t_start, "t_end": self.t_end}

    def pieces(self) -> list[tuple[float, tuple[float, ...], tuple[float, ...]]]:
        """The spline's pieces: (start time, ascending coefficients of x in t − start, of y)."""
        return list(self._pieces)

    @property
    def time_tolerance(self) -> float:
        """How far outside [t_start, t_end] (s) a time still samples the first or last piece."""
        return self._time_tolerance

    def _native_reference(self) -> native.Reference:
        starts = (ctypes.c_double * len(self._pieces))(*self._starts)
        coefficients = (ctypes.c_double * (12 * len(self._pieces)))(
            *(c for _, x_coeffs, y_coeffs in self._pieces for c in (*x_coeffs, *y_coeffs)))
        self.__dict__["_native_arrays"] = (starts, coefficients)   # kept alive with the struct
        return native.Reference(native.KINDS[self.kind], (ctypes.c_double * 5)(), len(self._pieces), starts,
                                coefficients, self.t_start, self.t_end, self._time_tolerance)

    def _outside(self, t: float) -> TrajectoryError:
        return TrajectoryError(f"{self.source}: t = {t:.6g} s is outside the waypoint time range "
                               f"[{self.t_start:g}, {self.t_end:g}] s")

    def spline(self, coordinate: str) -> BSpline:
        """The interpolating B-spline of ``coordinate`` ("x" or "y"), e.g. for plotting."""
        if coordinate == "x":
            return self._x_spline
        if coordinate == "y":
            return self._y_spline
        raise ValueError(f"coordinate: got {coordinate!r}, expected 'x' or 'y'")

    def check_feasible(self, duration: float, geometry: RobotGeometry, step: float = 1e-3) -> None:
        """As :meth:`Reference.check_feasible`, and first refuse [0, duration] outside [t0, tN]."""
        duration = _finite_time("duration", duration)
        if self.t_start > self._time_tolerance:
            raise TrajectoryError(f"{self.source}: the first waypoint is at t = {self.t_start:g} s, after the "
                                 "simulation start t = 0 s; the reference is undefined before it")
        if duration > self.t_end + self._time_tolerance:
            raise TrajectoryError(f"{self.source}: duration {duration:g} s exceeds the last waypoint time "
                                 f"t = {self.t_end:g} s; the reference is undefined after it")
        super().check_feasible(duration, geometry, step)


#: ReferenceSample from a tuple without its Python-level __new__ (half the cost a sample)
_new_reference_sample = functools.partial(tuple.__new__, ReferenceSample)


REFERENCE_KINDS: dict[str, type[Reference]] = {
    cls.kind: cls for cls in (Sinusoid, Circle, FigureEight, Waypoints)
}


def _keyword_names(cls: type[Reference]) -> tuple[str, ...]:
    """Keyword-only parameter names of an analytic reference's constructor."""
    return tuple(name for name, parameter in inspect.signature(cls.__init__).parameters.items()
                 if parameter.kind is inspect.Parameter.KEYWORD_ONLY)


def reference_from_table(table: Mapping[str, Any], *, base_dir: Path | None = None) -> Reference:
    """The reference a scenario's ``[reference]`` table describes (``kind`` defaults to ``sinusoid``)."""
    return make_reference(table.get("kind", "sinusoid"), {k: v for k, v in table.items() if k != "kind"},
                          base_dir=base_dir)


def make_reference(kind: str, params: Mapping[str, Any], *, base_dir: Path | None = None) -> Reference:
    """Build a reference from a scenario's ``[reference]`` table.

    Parameters
    ----------
    kind : str
        One of ``REFERENCE_KINDS``.
    params : Mapping[str, Any]
        The table without ``kind`` (a ``kind`` equal to the argument is tolerated). For the
        analytic kinds, the constructor's keyword names; missing ones take their defaults.
        For ``waypoints``, exactly ``file``: a CSV path, relative to ``base_dir``.
    base_dir : Path, optional
        Directory relative waypoint paths are resolved against (the scenario file's
        directory); the working directory if omitted.

    Raises
    ------
    TrajectoryError
        For an unknown kind, an unknown parameter (naming ``reference.<name>`` and the
        allowed names), a wrong type (``reference.<name>: got X, expected a number``), or
        whatever the reference's constructor refuses.
    """
    if kind not in REFERENCE_KINDS:
        raise TrajectoryError(f"reference.kind: got {kind!r}, expected one of {', '.join(sorted(REFERENCE_KINDS))}")
    params = dict(params)
    if "kind" in params:
        if params.pop("kind") != kind:
            raise TrajectoryError(f"reference.kind: params name a different kind than {kind!r}")
    cls = REFERENCE_KINDS[kind]

    if cls is Waypoints:
        allowed: tuple[str, ...] = ("file",)
    else:
        allowed = _keyword_names(cls)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise TrajectoryError(f"reference.{unknown[0]}: unknown parameter for kind {kind!r}; "
                             f"allowed: {', '.join(allowed)}")

    if cls is Waypoints:
        if "file" not in params:
            raise TrajectoryError("reference.file: missing; kind 'waypoints' needs a CSV file with header 't,x,y'")
        file = params["file"]
        if not isinstance(file, (str, Path)) or not str(file):
            raise TrajectoryError(f"reference.file: got {file!r}, expected a path string")
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return Waypoints.from_csv(path)

    for name, value in params.items():
        _number(name, value)
    return cls(**params)
