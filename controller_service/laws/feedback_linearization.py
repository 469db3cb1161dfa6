"""FC: dynamic feedback linearization of the car-like robot (De Luca, Oriolo, Samson; spec §5).

Output (x, y) of the rear axle with the dynamic extension v1 = ξ1, ξ̇1 = ξ2, ξ̇2 = a. The
map (a, v2) ↦ (x''', y''') is invertible while ξ1 ≠ 0, so each output error obeys
e''' + k_a e'' + k_v e' + k_p e = 0; the paper's 15/75/125 places all three poles at −5. The
step is ``controller_service/native/laws/fc.c``.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import native
from .base import require_hurwitz_cubic
from .native_law import NativeLaw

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


class FeedbackLinearizationController(NativeLaw):
    """The paper's FC: e''' + k_a e'' + k_v e' + k_p e = 0 in x and in y (spec §5)."""

    kind = "fc"
    Gains = FeedbackLinearizationGains
    native_name = "fc"
    native_gains = native.FcGains
    native_state = native.FcState

    @classmethod
    def check_gains(cls, gains: FeedbackLinearizationGains) -> None:
        super().check_gains(gains)
        require_hurwitz_cubic(cls.kind, ("ka1", gains.ka1), ("kv1", gains.kv1), ("kp1", gains.kp1))
        require_hurwitz_cubic(cls.kind, ("ka2", gains.ka2), ("kv2", gains.kv2), ("kp2", gains.kp2))
