"""Robot geometry and reference math shared by the control laws and the orchestrator.

The formulas of ``WMR-SPEC.md`` §1–§3 — the look-ahead output ζ, the decoupling matrix A(θ, φ)
and its inverse, the disturbance map Γ1, angle wrapping, and the flatness map from a reference
sample (flat outputs x_d, y_d and their derivatives) to the reference state q_d, inputs v_d and
v̇_d1 — are written once, in C (``controller_service/native/robot.c``), which the laws' steps
and the controller FMU call directly. These functions are their Python face: one value per
call, and the ``*_block`` forms over float64 arrays of a block of steps (the recorder's metrics),
which run the same C function per element and so give the same bits.
"""

from __future__ import annotations

import ctypes
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

from . import native

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "RobotGeometry",
    "ReferenceSample",
    "FlatState",
    "wrap_angle",
    "clamp",
    "output_map",
    "zeta",
    "a_matrix",
    "solve_a",
    "gamma1",
    "flat_state",
    "native_geometry",
    "wrap_angle_block",
    "output_map_block",
    "gamma1_block",
    "flat_state_block",
]


@dataclass(frozen=True)
class RobotGeometry:
    """Geometry of the car-like robot.

    Parameters
    ----------
    l : float, default 0.5
        Wheelbase in m (rear axle to front axle), > 0.
    delta : float, default 0.3
        Look-ahead distance δ of the output ζ beyond the front axle in m, ≠ 0.
    phi_max : float, default 1.45
        Steering hard stop in rad, in (0, π/2).
    """

    l: float = 0.5
    delta: float = 0.3
    phi_max: float = 1.45

    def __post_init__(self) -> None:
        for name in ("l", "delta", "phi_max"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"robot.{name}: got {value!r}, expected a finite number")
        if self.l <= 0.0:
            raise ValueError(f"robot.l: got {self.l!r}, expected > 0")
        if self.delta == 0.0:
            raise ValueError(f"robot.delta: got {self.delta!r}, expected a non-zero look-ahead")
        if not 0.0 < self.phi_max < math.pi / 2:
            raise ValueError(f"robot.phi_max: got {self.phi_max!r}, expected in (0, pi/2)")


class ReferenceSample(NamedTuple):
    """Flat outputs of the reference at one instant, with derivatives to third order.

    This is what travels on the wire with each measurement (8 doubles); ``flat_state``
    turns it into q_d, v_d.
    """

    x: float
    dx: float
    ddx: float
    dddx: float
    y: float
    dy: float
    ddy: float
    dddy: float


class FlatState(NamedTuple):
    """Reference state, inputs and v̇_d1 obtained from a reference sample (spec §2)."""

    x: float
    y: float
    theta: float
    phi: float
    v1: float
    v2: float
    dv1: float


@functools.lru_cache(maxsize=256)
def native_geometry(geom: RobotGeometry) -> native.Geometry:
    """The C ``WmrGeometry`` of a geometry (built once per geometry)."""
    return native.Geometry(geom.l, geom.delta, geom.phi_max)


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (−π, π]."""
    return native.library().wmr_wrap_angle(angle)


def clamp(value: float, limit: float) -> float:
    """Clamp ``value`` into [−limit, limit]."""
    return native.library().wmr_clamp(value, limit)


def output_map(x: float, y: float, theta: float, phi: float,
               geom: RobotGeometry) -> tuple[float, float, float, float, float, float]:
    """The look-ahead output ζ and the decoupling matrix A(θ, φ) of ζ̇ = A v + Γ1 (spec §3).

    Returns (ζ1, ζ2, a11, a12, a21, a22). Both share their sines and cosines, and the laws
    and metrics need both at once, so they are computed together.
    """
    out = (ctypes.c_double * 6)()
    native.library().wmr_output_map(x, y, theta, phi, native_geometry(geom), out)
    return tuple(out[:])


def zeta(x: float, y: float, theta: float, phi: float, geom: RobotGeometry) -> tuple[float, float]:
    """Look-ahead output ζ (spec §3): a point δ beyond the front axle along the steered wheel."""
    return output_map(x, y, theta, phi, geom)[:2]


def a_matrix(theta: float, phi: float, geom: RobotGeometry) -> tuple[float, float, float, float]:
    """Decoupling matrix A(θ, φ) of ζ̇ = A v + Γ1, row-major (a11, a12, a21, a22)."""
    return output_map(0.0, 0.0, theta, phi, geom)[2:]


def solve_a(a: tuple[float, float, float, float], b1: float, b2: float) -> tuple[float, float]:
    """Solve A · u = b for u (2×2, by Cramer's rule; det A = δ / cos φ never vanishes)."""
    u = (ctypes.c_double * 2)()
    native.library().wmr_solve_a((ctypes.c_double * 4)(*a), b1, b2, u)
    return u[0], u[1]


def gamma1(theta: float, phi: float, d: tuple[float, float, float, float], geom: RobotGeometry) -> tuple[float, float]:
    """Disturbance part Γ1(d) of ζ̇ (spec §3)."""
    out = (ctypes.c_double * 2)()
    native.library().wmr_gamma1(theta, phi, (ctypes.c_double * 4)(*d), native_geometry(geom), out)
    return out[0], out[1]


def flat_state(ref: ReferenceSample, l: float) -> FlatState:
    """Map a reference sample to q_d, v_d and v̇_d1 by differential flatness (spec §2).

    Parameters
    ----------
    ref : ReferenceSample
        Flat outputs and derivatives at one instant; the speed must be non-zero.
    l : float
        Wheelbase in m.

    Raises
    ------
    ValueError
        If the reference speed is zero, where heading and steering are undefined.
    """
    out = (ctypes.c_double * 7)()
    if native.library().wmr_flat_state((ctypes.c_double * 8)(*ref), l, out) != native.OK:
        raise ValueError(f"reference: speed is zero at x={ref[0]!r}, y={ref[4]!r}; heading is undefined")
    return tuple.__new__(FlatState, out[:])


# -- the same over blocks of steps: float64 arrays, one C call a block --------------------------------

def _column(values) -> np.ndarray:
    import numpy as np

    return np.ascontiguousarray(values, dtype=float)


def _pointer(array: np.ndarray):
    return array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _pointers(arrays) -> ctypes.Array:
    return (ctypes.POINTER(ctypes.c_double) * len(arrays))(*map(_pointer, arrays))


def _outputs(rows: int, n: int) -> np.ndarray:
    import numpy as np

    return np.empty((rows, n))


def wrap_angle_block(angle) -> np.ndarray:
    """:func:`wrap_angle` of every element of a float64 array."""
    angle = _column(angle)
    out = _outputs(1, len(angle))[0]
    native.library().wmr_wrap_angle_n(len(angle), _pointer(angle), _pointer(out))
    return out


def output_map_block(x, y, theta, phi, geom: RobotGeometry) -> np.ndarray:
    """:func:`output_map` of every step: rows ζ1, ζ2, a11, a12, a21, a22 of shape (6, n)."""
    x, y, theta, phi = map(_column, (x, y, theta, phi))
    out = _outputs(6, len(x))
    native.library().wmr_output_map_n(len(x), _pointer(x), _pointer(y), _pointer(theta), _pointer(phi),
                                      native_geometry(geom), _pointers(out))
    return out


def gamma1_block(theta, phi, d, geom: RobotGeometry) -> np.ndarray:
    """:func:`gamma1` of every step (``d``: 4 arrays): rows of shape (2, n)."""
    theta, phi = _column(theta), _column(phi)
    d = [_column(column) for column in d]
    out = _outputs(2, len(theta))
    native.library().wmr_gamma1_n(len(theta), _pointer(theta), _pointer(phi), _pointers(d), native_geometry(geom),
                                  _pointers(out))
    return out


def flat_state_block(ref, l: float) -> FlatState:
    """:func:`flat_state` of every step (``ref``: 8 arrays): a FlatState of arrays.

    A sample of zero speed is not refused here: its values are what IEEE arithmetic gives
    (inf, NaN), as a diverged run's rows are recorded.
    """
    ref = [_column(column) for column in ref]
    out = _outputs(7, len(ref[0]))
    native.library().wmr_flat_state_n(len(ref[0]), _pointers(ref), l, _pointers(out))
    return FlatState(*out)
