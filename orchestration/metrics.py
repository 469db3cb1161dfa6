"""Streaming metrics of a run (spec §8): IAE, ISE, ISV, the L2-gain integrals, timing.

Nothing here keeps the run in memory except the per-step timing samples (one float each),
so a 10-minute run costs a few MB. Sample k is the true state at t_k = k·h before the step
and the command applied over [t_k, t_k+1).
"""

from __future__ import annotations

import math
from array import array

import numpy as np

from controller_service.robot import FlatState, RobotGeometry, gamma1, output_map, wrap_angle

__all__ = ["TrackingMetrics", "L2GainMetrics", "TimingStats", "tracking_errors"]


def tracking_errors(q, fs: FlatState) -> tuple[float, float, float, float]:
    """e = q − q_d with the angle components wrapped to (−π, π] (spec §8)."""
    return (q[0] - fs.x, q[1] - fs.y, wrap_angle(q[2] - fs.theta), wrap_angle(q[3] - fs.phi))


class TrackingMetrics:
    """Sample sums of |e|, e² and |v|², in the paper's units (sums) and SI (h times the sums)."""

    def __init__(self, h: float) -> None:
        self.h = h
        self.steps = 0
        self._abs = [0.0, 0.0, 0.0, 0.0]
        self._sq = [0.0, 0.0, 0.0, 0.0]
        self._v_sq = 0.0
        self.last_error: tuple[float, float, float, float] | None = None

    def update(self, e: tuple[float, float, float, float], v1: float, v2: float) -> None:
        a, s = self._abs, self._sq
        ex, ey, et, ep = e          # unrolled: this runs every step
        a[0] += abs(ex)
        a[1] += abs(ey)
        a[2] += abs(et)
        a[3] += abs(ep)
        s[0] += ex * ex
        s[1] += ey * ey
        s[2] += et * et
        s[3] += ep * ep
        self._v_sq += v1 * v1 + v2 * v2
        self.steps += 1
        self.last_error = e

    def summary(self) -> dict:
        names = ("x", "y", "theta", "phi")
        h = self.h
        e = self.last_error
        return {
            "iae_paper": dict(zip(names, self._abs)),
            "isv_paper": self._v_sq,
            "iae": {n: h * v for n, v in zip(names, self._abs)},
            "ise": {n: h * v for n, v in zip(names, self._sq)},
            "isv": h * self._v_sq,
            "final_position_error": math.hypot(e[0], e[1]) if e is not None else None,
        }


class L2GainMetrics:
    """The integrals of paper Fig. 5 for HC, per channel (spec §8).

    z_i = [u_2i, ρ x_{2i−1}, ρ x_{2i}] with the *true* tracking states, and
    w_i = [w (the d-part of ζ̇, Γ1), ẽ_2i = σ_i − σ̂_i, the controller's errors on x_{2i−1}
    and x_{2i}]. The true σ_i = ẋ_{2i} − u_i is known one step later (a forward difference of
    the true x_{2i}), so sample k is accumulated when sample k+1 arrives.

    The true x2, x4 use the velocity the robot holds at t_k, the command of the previous step
    (v_d(0) before the first), as the controller's own x2, x4 do.
    """

    def __init__(self, h: float, geometry: RobotGeometry, rho: float) -> None:
        self.h = h
        self.geometry = geometry
        self.rho_sq = rho * rho
        self.zz = [0.0, 0.0]
        self.ww = [0.0, 0.0]
        self._prev: tuple | None = None
        self._v_held: tuple[float, float] | None = None

    def update(self, q, fs: FlatState, v: tuple[float, float], d, diag) -> None:
        geom = self.geometry
        theta, phi = q[2], q[3]
        v_held = self._v_held if self._v_held is not None else (fs.v1, fs.v2)
        z1, z2, a11, a12, a21, a22 = output_map(q[0], q[1], theta, phi, geom)
        zd1, zd2, ad11, ad12, ad21, ad22 = output_map(fs.x, fs.y, fs.theta, fs.phi, geom)
        x1 = z1 - zd1
        x2 = a11 * v_held[0] + a12 * v_held[1] - (ad11 * fs.v1 + ad12 * fs.v2)
        x3 = z2 - zd2
        x4 = a21 * v_held[0] + a22 * v_held[1] - (ad21 * fs.v1 + ad22 * fs.v2)
        w_unmatched = gamma1(theta, phi, d, geom)
        current = (x1, x2, x3, x4, w_unmatched, diag)
        prev = self._prev
        if prev is not None:
            self._accumulate(prev, x2, x4)
        self._prev = current
        self._v_held = v

    def _accumulate(self, prev, x2_next: float, x4_next: float) -> None:
        x1, x2, x3, x4, w_unmatched, diag = prev
        cx1, cx2, cx3, cx4, sig1, sig2, u1, u2, u21, u22 = diag
        h, rho_sq = self.h, self.rho_sq
        self._channel(0, x1, x2, x2_next, cx1, cx2, sig1, u1, u21, w_unmatched[0], h, rho_sq)
        self._channel(1, x3, x4, x4_next, cx3, cx4, sig2, u2, u22, w_unmatched[1], h, rho_sq)

    def _channel(self, ch: int, xa: float, xb: float, xb_next: float, ca: float, cb: float, sig_hat: float,
                 u: float, u2i: float, w: float, h: float, rho_sq: float) -> None:
        sigma = (xb_next - xb) / h - u          # true σ = ẋ_b − u, by a forward difference
        e_tilde = sigma - sig_hat
        wa, wb = ca - xa, cb - xb
        self.zz[ch] += h * (u2i * u2i + rho_sq * (xa * xa + xb * xb))
        self.ww[ch] += h * (w * w + e_tilde * e_tilde + wa * wa + wb * wb)

    def summary(self, gamma: float) -> dict:
        out = {}
        for ch in range(2):
            zz, ww = self.zz[ch], self.ww[ch]
            out[f"channel{ch + 1}"] = {
                "int_zz": zz,
                "int_ww": ww,
                "ratio": zz / ww if ww > 0.0 else None,
                "gamma_sq_int_ww": gamma * gamma * ww,
                "holds": zz <= gamma * gamma * ww,
            }
        return out


class TimingStats:
    """Per-step timing samples (µs) and counters; percentiles at the end."""

    def __init__(self) -> None:
        self.rtt_us = array("d")
        self.lateness_us = array("d")
        self.cmd_age_us = array("d")
        self.deadline_misses = 0
        self.stale_commands = 0

    @staticmethod
    def _percentiles(samples: array) -> dict | None:
        if not samples:
            return None
        a = np.frombuffer(samples, dtype=float)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max()), "mean": float(a.mean())}

    def summary(self, wall_s: float, steps: int) -> dict:
        return {
            "wall_s": wall_s,
            "steps_per_s": steps / wall_s if wall_s > 0 else None,
            "rtt_us": self._percentiles(self.rtt_us),
            "lateness_us": self._percentiles(self.lateness_us),
            "cmd_age_us": self._percentiles(self.cmd_age_us),
            "deadline_misses": self.deadline_misses,
            "stale_commands": self.stale_commands,
        }
