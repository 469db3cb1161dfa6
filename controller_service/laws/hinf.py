"""HC: the paper's observer-based nonlinear H∞ tracking controller (spec §4).

Per channel i the decoupled error system ẋ_{2i−1} = x_{2i} + w, ẋ_{2i} = u_i + σ_i is driven by
u_i = −σ̂_i + u_2i, where σ̂_i comes from a super-twisting-like observer on e_i = x_{2i} − x_ci
(x_ci integrates the applied u_i) and u_2i = −(β x_{2i−1} + β' x_{2i}) / 2 is the H∞ state
feedback of Theorem 1. The input is reconstructed by ū = A(θ, φ)⁻¹ u, v̇ = ū, so the law is
dynamic: v is its own integrator state. The step is ``controller_service/native/laws/hc.c``.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import native
from .base import GainError
from .native_law import NativeLaw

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


class HInfController(NativeLaw):
    """Observer-based H∞ controller (the paper's HC), forward Euler at step h (spec §4)."""

    kind = "hc"
    Gains = HInfGains
    native_name = "hc"
    native_gains = native.HcGains
    native_state = native.HcState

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
