"""HC: the paper's observer-based nonlinear H∞ tracking controller (spec §4).

Per channel i the decoupled error system ẋ_{2i−1} = x_{2i} + w, ẋ_{2i} = u_i + σ_i is driven by
u_i = −σ̂_i + u_2i, where σ̂_i comes from a super-twisting-like observer on e_i = x_{2i} − x_ci
(x_ci integrates the applied u_i) and u_2i = −(β x_{2i−1} + β' x_{2i}) / 2 is the H∞ state
feedback of Theorem 1. The input is reconstructed by ū = A(θ, φ)⁻¹ u, v̇ = ū, so the law is
dynamic: v is its own integrator state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..robot import ReferenceSample, clamp, flat_state, output_map, solve_a
from .base import ControlLaw, GainError

__all__ = ["HInfGains", "HInfController"]


@dataclass(frozen=True)
class HInfGains:
    """Gains of HC; defaults are the paper's.

    ``beta1`` and ``beta4`` are not used by the control law; when given they complete the
    Lyapunov matrices P1 = [[β1, β2], [β2, β3]] and P2 = [[β4, β5], [β5, β6]], which must
    then be positive definite.
    """

    ko1: float = 100.0
    ko2: float = 100.0
    lo1: float = 1.0
    lo2: float = 1.0
    beta2: float = 700.0
    beta3: float = 300.0
    beta5: float = 1200.0
    beta6: float = 300.0
    beta1: float | None = None
    beta4: float | None = None


class HInfController(ControlLaw):
    """Observer-based H∞ controller (the paper's HC), forward Euler at step h (spec §4)."""

    kind = "hc"
    Gains = HInfGains

    @classmethod
    def check_gains(cls, gains: HInfGains) -> None:
        super().check_gains(gains)
        for b_outer, b_mid, b_inner, name in ((gains.beta1, gains.beta2, gains.beta3, "beta1"),
                                               (gains.beta4, gains.beta5, gains.beta6, "beta4")):
            if b_outer is not None and not b_outer * b_inner > b_mid * b_mid:
                mid, inner = ("beta2", "beta3") if name == "beta1" else ("beta5", "beta6")
                raise GainError(
                    f"gains.{name}: P = [[{name}, {mid}], [{mid}, {inner}]] is not positive definite "
                    f"(need {name}*{inner} > {mid}^2, got {b_outer * b_inner:g} <= {b_mid * b_mid:g})")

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


