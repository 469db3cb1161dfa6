"""FC: dynamic feedback linearization of the car-like robot (De Luca, Oriolo, Samson; spec §5).

Output (x, y) of the rear axle with the dynamic extension v1 = ξ1, ξ̇1 = ξ2, ξ̇2 = a. The
map (a, v2) ↦ (x''', y''') is invertible while ξ1 ≠ 0, so each output error obeys
e''' + k_a e'' + k_v e' + k_p e = 0; the paper's 15/75/125 places all three poles at −5.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..robot import ReferenceSample, clamp, flat_state
from .base import NAN, ControlLaw, require_hurwitz_cubic

__all__ = ["FeedbackLinearizationGains", "FeedbackLinearizationController"]


@dataclass(frozen=True)
class FeedbackLinearizationGains:
    """Gains of FC (the paper's values by default) and the guard on the extended speed ξ1.

    ``xi1_min`` keeps |ξ1| ≥ xi1_min (m/s), away from the singularity at ξ1 = 0.
    """

    ka1: float = 15.0
    kv1: float = 75.0
    kp1: float = 125.0
    ka2: float = 15.0
    kv2: float = 75.0
    kp2: float = 125.0
    xi1_min: float = 0.05


class FeedbackLinearizationController(ControlLaw):
    """The paper's FC: e''' + k_a e'' + k_v e' + k_p e = 0 in x and in y (spec §5)."""

    kind = "fc"
    Gains = FeedbackLinearizationGains

    @classmethod
    def check_gains(cls, gains: FeedbackLinearizationGains) -> None:
        super().check_gains(gains)
        require_hurwitz_cubic(cls.kind, ("ka1", gains.ka1), ("kv1", gains.kv1), ("kp1", gains.kp1))
        require_hurwitz_cubic(cls.kind, ("ka2", gains.ka2), ("kv2", gains.kv2), ("kp2", gains.kp2))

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
