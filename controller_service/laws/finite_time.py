"""FTC: a finite-time tracking law for the car-like robot in chained form (spec §6).

The paper gives only the four gains of its FTC (k1 = k2 = k3 = 3, k4 = 5), not the law (its
reference [22]). This is our documented choice of a published construction:

* **Chained form** of the car-like robot (Murray & Sastry, IEEE TAC 38(5), 1993):
  z1 = x, z2 = tan φ / (l cos³θ), z3 = tan θ, z4 = y, with ż1 = w1, ż2 = w2, ż3 = z2 w1,
  ż4 = z3 w1, where w1 = v1 cos θ.
* **Cascade** of finite-time chained-form tracking (Hong, Wang & Xi, IEEE TAC 50(5), 2005):
  the x-subsystem first, in finite time,
      w1 = ẋ_d − k4 sig(x − x_d)^(1/2),
  then the third-order chain of y = z4, driven by w2.
* **Homogeneous finite-time law** for that chain (Bhat & Bernstein, Math. Control Signals
  Systems 17, 2005, Prop. 8.1) on ξ = (y − y_d, ẏ − ẏ_d, ÿ − ÿ_d):
      y''' = y_d''' − k1 sig(ξ1)^α1 − k2 sig(ξ2)^α2 − k3 sig(ξ3)^α3,
  finite-time stable for α close enough to 1 because s³ + k3 s² + k2 s + k1 = s³ + 3s² + 3s + 3
  is Hurwitz, with α3 = α, α2 = α/(2 − α), α1 = α/(3 − 2α). Default α = 0.75:
  α1 = 0.5, α2 = 0.6, α3 = 0.75.

Why k4 drives x with exponent ½: that x-law alone gives Σ|e_x| = h⁻¹·|e_x(0)|^1.5 / (1.5 k4) =
377 for the paper's initial error of 2 m, against the paper's 378.1 for FTC in C1; no other
assignment of the paper's gains comes close. The y part is our choice (see
``docs/reproduction.md``).

With the model ẏ = w1 z3 and ÿ = ẍ_d z3 + w1² z2 (taking ẇ1 = ẍ_d, exact once x has converged),
y''' = x_d''' z3 + 3 ẍ_d w1 z2 + w1² w2 gives w2; then v1 = w1 / cos θ and v2 follows from ż2.
Valid for references with ẋ_d > 0 (x is the chained form's independent variable) and
|θ| < π/2: the measured θ is kept within ±theta_max, and |w1| ≥ w1_min. The fractional
powers have unbounded gain near zero error, so this law amplifies measurement noise most
(the paper's C2 finding). The step is ``controller_service/native/laws/ftc.c``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .. import native
from .base import GainError, require_hurwitz_cubic
from .native_law import NativeLaw

__all__ = ["FiniteTimeGains", "FiniteTimeController"]

@dataclass(frozen=True)
class FiniteTimeGains:
    """Gains of FTC: the paper's k1…k4, the homogeneity degree α ∈ (0, 1), and two guards.

    k4 drives the x-subsystem; k1, k2, k3 the y chain (module docstring). ``theta_max`` (rad)
    bounds the measured heading used by the chained form; ``w1_min`` (m/s) bounds |w1| away from 0.
    """

    k1: float = 3.0
    k2: float = 3.0
    k3: float = 3.0
    k4: float = 5.0
    alpha: float = 0.75
    theta_max: float = 1.5
    w1_min: float = 0.05


class FiniteTimeController(NativeLaw):
    """Finite-time chained-form tracking (see the module docstring for the source and exponents)."""

    kind = "ftc"
    Gains = FiniteTimeGains
    native_name = "ftc"
    native_gains = native.FtcGains
    native_state = native.FtcState

    @classmethod
    def check_gains(cls, gains: FiniteTimeGains) -> None:
        super().check_gains(gains)
        if not gains.alpha < 1.0:
            raise GainError(f"gains.alpha: got {gains.alpha!r}, expected in (0, 1)")
        if not gains.theta_max < math.pi / 2:
            raise GainError(f"gains.theta_max: got {gains.theta_max!r}, expected in (0, pi/2)")
        require_hurwitz_cubic(cls.kind, ("k3", gains.k3), ("k2", gains.k2), ("k1", gains.k1))
