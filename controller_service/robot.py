"""Robot geometry and reference math shared by the control laws and the orchestrator.

Everything here is the single home of a formula of ``WMR-SPEC.md`` §1–§3: the look-ahead
output ζ, the decoupling matrix A(θ, φ) and its inverse, the disturbance map Γ1, angle
wrapping, and the flatness map from a reference sample (flat outputs x_d, y_d and their
derivatives) to the reference state q_d, inputs v_d and v̇_d1.

All functions use scalar ``math`` on floats: they run once or twice per 1 ms tick, where
building numpy arrays would cost more than the arithmetic. The orchestrator's recorder needs the
same formulas over blocks of steps; :func:`elementwise` gives it the same function bound to
element-wise array math instead of writing the formula a second time (see there).
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass
from typing import Callable, NamedTuple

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
    "elementwise",
]

TWO_PI = 2.0 * math.pi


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


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (−π, π]."""
    wrapped = math.fmod(angle + math.pi, TWO_PI)
    # branch-free (adds exactly 0.0 or 2π), so the same line serves arrays (elementwise)
    wrapped += TWO_PI * (wrapped <= 0.0)
    return wrapped - math.pi


def clamp(value: float, limit: float) -> float:
    """Clamp ``value`` into [−limit, limit]."""
    if value > limit:
        return limit
    if value < -limit:
        return -limit
    return value


def output_map(x: float, y: float, theta: float, phi: float,
               geom: RobotGeometry) -> tuple[float, float, float, float, float, float]:
    """The look-ahead output ζ and the decoupling matrix A(θ, φ) of ζ̇ = A v + Γ1 (spec §3).

    Returns (ζ1, ζ2, a11, a12, a21, a22). Both share their sines and cosines, and the laws
    and metrics need both at once, so they are computed together.
    """
    ct, st = math.cos(theta), math.sin(theta)
    tp = theta + phi
    ctp, stp = math.cos(tp), math.sin(tp)
    tphi = math.tan(phi)
    l, delta = geom.l, geom.delta
    ratio = delta / l
    return (
        x + l * ct + delta * ctp,
        y + l * st + delta * stp,
        ct - tphi * (st + ratio * stp),
        -delta * stp,
        st + tphi * (ct + ratio * ctp),
        delta * ctp,
    )


def zeta(x: float, y: float, theta: float, phi: float, geom: RobotGeometry) -> tuple[float, float]:
    """Look-ahead output ζ (spec §3): a point δ beyond the front axle along the steered wheel."""
    return output_map(x, y, theta, phi, geom)[:2]


def a_matrix(theta: float, phi: float, geom: RobotGeometry) -> tuple[float, float, float, float]:
    """Decoupling matrix A(θ, φ) of ζ̇ = A v + Γ1, row-major (a11, a12, a21, a22)."""
    return output_map(0.0, 0.0, theta, phi, geom)[2:]


def solve_a(a: tuple[float, float, float, float], b1: float, b2: float) -> tuple[float, float]:
    """Solve A · u = b for u (2×2, by Cramer's rule; det A = δ / cos φ never vanishes)."""
    a11, a12, a21, a22 = a
    det = a11 * a22 - a12 * a21
    return ((a22 * b1 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det)


def gamma1(theta: float, phi: float, d: tuple[float, float, float, float], geom: RobotGeometry) -> tuple[float, float]:
    """Disturbance part Γ1(d) of ζ̇ (spec §3)."""
    d1, d2, d3, d4 = d
    tp = theta + phi
    d34 = d3 + d4
    return (
        d1 - geom.l * math.sin(theta) * d3 - geom.delta * math.sin(tp) * d34,
        d2 + geom.l * math.cos(theta) * d3 + geom.delta * math.cos(tp) * d34,
    )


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
    x, dx, ddx, dddx, y, dy, ddy, dddy = ref
    speed_sq = dx * dx + dy * dy
    v1 = math.sqrt(speed_sq)
    n = dx * ddy - dy * ddx
    v1_cubed = v1 * speed_sq
    along = dx * ddx + dy * ddy
    try:
        # zero speed makes the denominator 0 (n = 0 too): Python floats raise, which costs
        # nothing on the way through and keeps the body valid for arrays (elementwise)
        v2 = l * v1 * ((dx * dddy - dy * dddx) * speed_sq - 3.0 * n * along) / (v1_cubed * v1_cubed + l * l * n * n)
        dv1 = along / v1
    except ZeroDivisionError:
        raise ValueError(f"reference: speed is zero at x={x!r}, y={y!r}; heading is undefined") from None
    # positional: keyword construction of a named tuple is dearer, and this runs once per law step
    return FlatState(x, y, math.atan2(dy, dx), math.atan(l * n / v1_cubed), v1, v2, dv1)


class _ElementwiseMath:
    """``math`` for float64 arrays, bit-identical to ``math`` on each element.

    Each function is chosen on its first use: numpy's own where it gives libm's bits over a
    few thousand probe arguments (arithmetic, ``sqrt`` and ``fmod`` are correctly rounded
    everywhere; ``sin`` and ``cos`` match on this project's machines), otherwise the very libm
    function ``math`` calls, one element at a time (~45 ns each). numpy's SIMD versions differ
    from libm in the last bit for some arguments: ``arctan2``, ``arctan`` and ``tan`` here,
    ``sin`` and ``cos`` too on AVX-512 machines.
    """

    pi = math.pi
    _NUMPY_NAMES = {"atan": "arctan", "atan2": "arctan2"}
    _ARITY = {"atan2": 2, "fmod": 2}

    def __getattr__(self, name: str) -> Callable:
        chosen = self._choose(name)
        setattr(self, name, chosen)   # found directly from now on
        return chosen

    def _choose(self, name: str) -> Callable:
        import numpy as np   # here, not at the top: the service never needs numpy

        scalar = getattr(math, name)
        vectorized = getattr(np, self._NUMPY_NAMES.get(name, name))
        rng = np.random.default_rng(20261216)
        probes = [np.concatenate([rng.uniform(-4.0, 4.0, 4096), rng.uniform(0.0, 1e4, 1024),
                                  rng.standard_normal(1024) * 1e-3]) for _ in range(self._ARITY.get(name, 1))]
        if name == "sqrt":
            probes = [np.abs(p) for p in probes]
        expected = np.fromiter(map(scalar, *(p.tolist() for p in probes)), dtype=float)
        if np.array_equal(vectorized(*probes), expected, equal_nan=True):
            return vectorized

        def each(*arrays):
            columns = [np.asarray(a, dtype=float).tolist() for a in arrays]
            return np.fromiter(map(scalar, *columns), dtype=float, count=len(columns[0]))

        return each


_ELEMENTWISE_MATH = _ElementwiseMath()


def elementwise(function: Callable) -> Callable:
    """The same formula over float64 arrays: ``function`` with its ``math`` bound to arrays.

    One formula lives in one place: the recorder evaluates ζ, A, Γ1, the flatness map and
    angle wrapping over blocks of steps with the very code the laws run per step, and gets
    the same bits (see ``_ElementwiseMath``). Only for the branch-free functions of this
    module (a Python ``if`` on an array is an error, never a silent difference).
    """
    namespace = dict(function.__globals__, math=_ELEMENTWISE_MATH)
    vectorized = types.FunctionType(function.__code__, namespace, function.__name__, function.__defaults__,
                                    function.__closure__)
    vectorized.__doc__ = f"Element-wise over float64 arrays: {function.__name__}. " + (function.__doc__ or "")
    return vectorized
