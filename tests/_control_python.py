"""The oracle: the control math as the project wrote it in Python before it moved to C.

The robot's formulas, the references' samples and the three laws' steps, exactly as they ran
(controller_service/robot.py, references.py and laws/ before controller_service/native/):
tests/test_native.py checks the C implementation against them, over the paper's six runs and
the shipped scenarios. Not used by the product.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

from controller_service.laws.base import NAN, ControlLaw, sig
from controller_service.laws.feedback_linearization import FeedbackLinearizationGains
from controller_service.laws.finite_time import FiniteTimeGains
from controller_service.laws.hinf import HInfGains
from controller_service.robot import FlatState, ReferenceSample, RobotGeometry

TWO_PI = 2.0 * math.pi
#: Exponent of FTC's x-subsystem law.
X_EXPONENT = 0.5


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
    """The flatness map (spec §2); ValueError at zero speed."""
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


# -- references: each kind's sample(t), given its parameters ------------------------------------

class Sinusoid:
    def __init__(self, amplitude=1.0, omega=math.pi, speed=1.0, x0=0.0, y0=0.0):
        self.amplitude, self.omega, self.speed, self.x0, self.y0 = amplitude, omega, speed, x0, y0

    def sample(self, t: float) -> ReferenceSample:
        w = self.omega
        a_sin = self.amplitude * math.sin(w * t)
        aw_cos = self.amplitude * w * math.cos(w * t)
        return ReferenceSample(
            self.x0 + self.speed * t, self.speed, 0.0, 0.0,
            self.y0 + a_sin, aw_cos, -w * w * a_sin, -w * w * aw_cos,
        )


class Circle:
    def __init__(self, radius=2.0, omega=0.5, cx=0.0, cy=0.0, phase=0.0):
        self.radius, self.omega, self.cx, self.cy, self.phase = radius, omega, cx, cy, phase

    def sample(self, t: float) -> ReferenceSample:
        w = self.omega
        angle = w * t + self.phase
        r_cos = self.radius * math.cos(angle)
        r_sin = self.radius * math.sin(angle)
        w2 = w * w
        return ReferenceSample(
            self.cx + r_cos, -w * r_sin, -w2 * r_cos, w2 * w * r_sin,
            self.cy + r_sin, w * r_cos, -w2 * r_sin, -w2 * w * r_cos,
        )


class FigureEight:
    def __init__(self, a=2.0, omega=0.3, cx=0.0, cy=0.0):
        self.a, self.omega, self.cx, self.cy = a, omega, cx, cy

    def sample(self, t: float) -> ReferenceSample:
        w = self.omega
        a = self.a
        u = w * t
        sin_u, cos_u = math.sin(u), math.cos(u)
        # sin u cos u = sin(2u)/2 makes y's derivatives one-liners.
        sin_2u, cos_2u = 2.0 * sin_u * cos_u, cos_u * cos_u - sin_u * sin_u
        w2 = w * w
        return ReferenceSample(
            self.cx + a * sin_u, a * w * cos_u, -a * w2 * sin_u, -a * w2 * w * cos_u,
            self.cy + 0.5 * a * sin_2u, a * w * cos_2u, -2.0 * a * w2 * sin_2u, -4.0 * a * w2 * w * cos_2u,
        )


def _quintic_derivatives(coeffs: tuple[float, ...], s: float) -> tuple[float, float, float, float]:
    """Value and first three derivatives of b0 + b1 s + … + b5 s⁵ by Horner's rule."""
    b0, b1, b2, b3, b4, b5 = coeffs
    return (
        b0 + s * (b1 + s * (b2 + s * (b3 + s * (b4 + s * b5)))),
        b1 + s * (2.0 * b2 + s * (3.0 * b3 + s * (4.0 * b4 + s * 5.0 * b5))),
        2.0 * b2 + s * (6.0 * b3 + s * (12.0 * b4 + s * 20.0 * b5)),
        6.0 * b3 + s * (24.0 * b4 + s * 60.0 * b5),
    )


class Waypoints:
    """The piecewise-quintic evaluation of a waypoint reference's spline (the pieces of a built one)."""

    def __init__(self, reference):
        self._starts, self._pieces = reference._starts, reference._pieces
        self.t_start, self.t_end, self._time_tolerance = reference.t_start, reference.t_end, reference._time_tolerance
        self.source = reference.source

    def sample(self, t: float) -> ReferenceSample:
        if t < self.t_start - self._time_tolerance or t > self.t_end + self._time_tolerance:
            raise ValueError(f"{self.source}: t = {t:.6g} s is outside the waypoint time range "
                                 f"[{self.t_start:g}, {self.t_end:g}] s")
        index = bisect.bisect_right(self._starts, t) - 1
        start, x_coeffs, y_coeffs = self._pieces[index if index >= 0 else 0]
        s = t - start
        x, dx, ddx, dddx = _quintic_derivatives(x_coeffs, s)
        y, dy, ddy, dddy = _quintic_derivatives(y_coeffs, s)
        return ReferenceSample(x, dx, ddx, dddx, y, dy, ddy, dddy)


# -- the laws ---------------------------------------------------------------------------------------

class HInfController(ControlLaw):
    """Observer-based H∞ controller (the paper's HC), forward Euler at step h (spec §4)."""

    kind = "hc"
    Gains = HInfGains


    def reset(self) -> None:
        self._started = False
        self._v1 = self._v2 = 0.0
        self._xc1 = self._xc2 = 0.0
        self._ehat1 = self._ehat2 = 0.0
        self._sig1 = self._sig2 = 0.0

    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        geom, h, g = self.geometry, self.h, self.gains
        x, y, theta, phi = q
        phi = clamp(phi, geom.phi_max)
        xd, yd, thetad, phid, vd1, vd2, _ = flat_state(ref, geom.l)
        z1, z2, a11, a12, a21, a22 = output_map(x, y, theta, phi, geom)
        zd1, zd2, ad11, ad12, ad21, ad22 = output_map(xd, yd, thetad, phid, geom)
        if not self._started:
            self._v1, self._v2 = vd1, vd2
        v1, v2 = self._v1, self._v2
        x1 = z1 - zd1
        x2 = a11 * v1 + a12 * v2 - (ad11 * vd1 + ad12 * vd2)
        x3 = z2 - zd2
        x4 = a21 * v1 + a22 * v2 - (ad21 * vd1 + ad22 * vd2)
        if not self._started:
            self._xc1, self._xc2 = x2, x4
            self._started = True

        sig1, sig2 = self._sig1, self._sig2
        u21 = -0.5 * (g.beta2 * x1 + g.beta3 * x2)
        u22 = -0.5 * (g.beta5 * x3 + g.beta6 * x4)
        u1 = u21 - sig1
        u2 = u22 - sig2

        et1 = x2 - self._xc1 - self._ehat1
        et2 = x4 - self._xc2 - self._ehat2
        self._ehat1 += h * (g.ko1 * et1 + sig1)
        self._ehat2 += h * (g.ko2 * et2 + sig2)
        # sign(0) = 0, as the spec asks: copysign alone would give ±1.
        self._sig1 = sig1 + h * g.lo1 * (math.copysign(1.0, et1) if et1 != 0.0 else 0.0)
        self._sig2 = sig2 + h * g.lo2 * (math.copysign(1.0, et2) if et2 != 0.0 else 0.0)
        self._xc1 += h * u1
        self._xc2 += h * u2

        ub1, ub2 = solve_a((a11, a12, a21, a22), u1, u2)
        self._v1 = v1 + h * ub1
        self._v2 = v2 + h * ub2
        self.diagnostics = (x1, x2, x3, x4, sig1, sig2, u1, u2, u21, u22)
        return self._v1, self._v2


class FeedbackLinearizationController(ControlLaw):
    """The paper's FC: e''' + k_a e'' + k_v e' + k_p e = 0 in x and in y (spec §5)."""

    kind = "fc"
    Gains = FeedbackLinearizationGains


    def reset(self) -> None:
        self._started = False
        self._xi1 = self._xi2 = 0.0

    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        geom, h, g = self.geometry, self.h, self.gains
        l = geom.l
        x, y, theta, phi = q
        phi = clamp(phi, geom.phi_max)
        if not self._started:
            fs = flat_state(ref, l)
            self._xi1, self._xi2 = fs.v1, fs.dv1
            self._started = True
        xi1, xi2 = self._xi1, self._xi2
        if abs(xi1) < g.xi1_min:
            xi1 = math.copysign(g.xi1_min, xi1)
        ct, st = math.cos(theta), math.sin(theta)
        tphi = math.tan(phi)
        turn = xi1 * xi1 * tphi / l          # ξ1 θ̇, the lateral acceleration
        dx, dy = xi1 * ct, xi1 * st
        ddx = xi2 * ct - turn * st
        ddy = xi2 * st + turn * ct
        u1 = ref.dddx + g.ka1 * (ref.ddx - ddx) + g.kv1 * (ref.dx - dx) + g.kp1 * (ref.x - x)
        u2 = ref.dddy + g.ka2 * (ref.ddy - ddy) + g.kv2 * (ref.dy - dy) + g.kp2 * (ref.y - y)
        accel = u1 * ct + u2 * st + xi1 * xi1 * xi1 * tphi * tphi / (l * l)
        cphi = math.cos(phi)
        v2 = -3.0 * xi2 * math.sin(phi) * cphi / xi1 + l * cphi * cphi * (u2 * ct - u1 * st) / (xi1 * xi1)
        v1 = xi1
        self._xi1 = xi1 + h * xi2
        self._xi2 = xi2 + h * accel
        self.diagnostics = (NAN, NAN, NAN, NAN, NAN, NAN, u1, u2, NAN, NAN)
        return v1, v2


class FiniteTimeController(ControlLaw):
    """Finite-time chained-form tracking (see the module docstring for the source and exponents)."""

    kind = "ftc"
    Gains = FiniteTimeGains


    def reset(self) -> None:
        alpha = self.gains.alpha
        self._alpha1 = alpha / (3.0 - 2.0 * alpha)
        self._alpha2 = alpha / (2.0 - alpha)
        self._alpha3 = alpha

    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        geom, g = self.geometry, self.gains
        l = geom.l
        x, y, theta, phi = q
        phi = clamp(phi, geom.phi_max)
        # wrapped first: the chained form needs θ in (−π/2, π/2) modulo 2π, not the raw angle
        theta = clamp(wrap_angle(theta), g.theta_max)
        ct, st = math.cos(theta), math.sin(theta)
        tphi = math.tan(phi)
        z2 = tphi / (l * ct * ct * ct)
        z3 = st / ct

        w1 = ref.dx - g.k4 * sig(x - ref.x, X_EXPONENT)
        if abs(w1) < g.w1_min:
            w1 = math.copysign(g.w1_min, w1)
        xi1 = y - ref.y
        xi2 = w1 * z3 - ref.dy
        xi3 = ref.ddx * z3 + w1 * w1 * z2 - ref.ddy
        y3 = (ref.dddy - g.k1 * sig(xi1, self._alpha1) - g.k2 * sig(xi2, self._alpha2)
              - g.k3 * sig(xi3, self._alpha3))
        w2 = (y3 - ref.dddx * z3 - 3.0 * ref.ddx * w1 * z2) / (w1 * w1)

        v1 = w1 / ct
        # ż2 = v2 / (l cos³θ cos²φ) + 3 tan²φ sinθ v1 / (l² cos⁴θ), solved for v2.
        cphi = math.cos(phi)
        v2 = (w2 - 3.0 * tphi * tphi * st * v1 / (l * l * ct ** 4)) * l * ct ** 3 * cphi * cphi
        self.diagnostics = (NAN, NAN, NAN, NAN, NAN, NAN, w1, w2, NAN, NAN)
        return v1, v2


ORACLE_LAWS = {"hc": HInfController, "fc": FeedbackLinearizationController, "ftc": FiniteTimeController}
