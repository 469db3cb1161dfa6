"""A linear state-feedback tracker on the look-ahead point ζ, written as a user law.

The look-ahead point obeys ζ̇ = A(θ, φ) v (spec §3), and A is invertible (det A = δ / cos φ),
so the static feedback

    v = A(θ, φ)⁻¹ (ζ̇_d − K (ζ − ζ_d)),    ζ̇_d = A(θ_d, φ_d) v_d,    K = diag(k1, k2)

gives each coordinate of the error e = ζ − ζ_d the first-order dynamics ė_i = −k_i e_i
(disturbances aside). It has no observer and no integrator: a steady disturbance leaves a
steady error, which is what makes it a useful baseline beside the paper's HC.

Every formula (ζ, A, the flatness map, the 2×2 solve) comes from ``controller_service.robot``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from controller_service.laws import ControlLaw, GainError
from controller_service.robot import ReferenceSample, clamp, flat_state, output_map, solve_a

__all__ = ["LookAheadGains", "LookAheadTracker"]


@dataclass(frozen=True)
class LookAheadGains:
    """Error-decay rates of the look-ahead point in x and y (1/s); both > 0."""

    k1: float = 5.0
    k2: float = 5.0


class LookAheadTracker(ControlLaw):
    """v = A⁻¹ (ζ̇_d − K e) on the look-ahead point (module docstring)."""

    kind = "lookahead"
    Gains = LookAheadGains

    @classmethod
    def check_gains(cls, gains: LookAheadGains) -> None:
        super().check_gains(gains)   # refuses gains <= 0
        # One Euler step of ė = −k e must not overshoot: k h < 1 (h is not known here, so the
        # bound is for the finest step the bench allows, 1 ms).
        for name in ("k1", "k2"):
            if getattr(gains, name) >= 1000.0:
                raise GainError(f"gains.{name}: got {getattr(gains, name)!r}, expected < 1000 (k h < 1 at h = 1 ms)")

    def reset(self) -> None:
        pass   # static feedback: no state

    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        geom, g = self.geometry, self.gains
        x, y, theta, phi = q
        phi = clamp(phi, geom.phi_max)
        fs = flat_state(ref, geom.l)
        z1, z2, a11, a12, a21, a22 = output_map(x, y, theta, phi, geom)
        zd1, zd2, ad11, ad12, ad21, ad22 = output_map(fs.x, fs.y, fs.theta, fs.phi, geom)
        e1, e2 = z1 - zd1, z2 - zd2
        w1 = ad11 * fs.v1 + ad12 * fs.v2 - g.k1 * e1   # the wanted ζ̇
        w2 = ad21 * fs.v1 + ad22 * fs.v2 - g.k2 * e2
        v1, v2 = solve_a((a11, a12, a21, a22), w1, w2)
        self.diagnostics = self.make_diagnostics(x1=e1, x3=e2, u1=w1, u2=w2)
        return v1, v2
