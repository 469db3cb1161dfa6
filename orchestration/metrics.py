"""Streaming metrics of a run (spec §8): IAE, ISE, ISV, the L2-gain integrals, timing.

Nothing here keeps the run in memory except the per-step timing samples (one float each),
so a 10-minute run costs a few MB. Sample k is the true state at t_k = k·h before the step
and the command applied over [t_k, t_k+1).

The recorder hands over blocks of steps (``update_block``: columns as float64 arrays), so a
step costs no Python work here. The block forms evaluate the robot formulas with their block
forms (``controller_service.robot``: the same C function per step) and sum strictly in step
order (a running ``cumsum`` seeded with the total so far), so every sum is bit-identical to
adding the samples one step at a time with the scalar ``update`` (tests/test_metrics_noise.py
checks both).
"""

from __future__ import annotations

import math
from array import array

import numpy as np

from controller_service.robot import (FlatState, RobotGeometry, gamma1, gamma1_block, output_map, output_map_block,
                                      wrap_angle, wrap_angle_block)

__all__ = ["TrackingMetrics", "L2GainMetrics", "TimingStats", "tracking_errors", "tracking_errors_block",
           "running_sums"]

def tracking_errors(q, fs: FlatState, wrap=wrap_angle) -> tuple[float, float, float, float]:
    """e = q − q_d with the angle components wrapped to (−π, π] (spec §8).

    ``q`` and ``fs`` may hold float64 arrays (a block of steps) with ``wrap`` the block form
    :func:`~controller_service.robot.wrap_angle_block`, as :func:`tracking_errors_block` passes.
    """
    return (q[0] - fs.x, q[1] - fs.y, wrap(q[2] - fs.theta), wrap(q[3] - fs.phi))


def tracking_errors_block(q, fs: FlatState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`tracking_errors` over a block: ``q`` 4 arrays, ``fs`` a FlatState of arrays."""
    return tracking_errors(q, fs, wrap_angle_block)


def running_sums(total: float, values: np.ndarray) -> np.ndarray:
    """``total + v0``, ``total + v0 + v1``, …: summed strictly left to right, as ``+=`` per step."""
    seeded = np.empty(len(values) + 1)
    seeded[0] = total
    seeded[1:] = values
    return np.cumsum(seeded)[1:]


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

    def update_block(self, e, v1: np.ndarray, v2: np.ndarray) -> None:
        """:meth:`update` for a block of steps (``e``: 4 arrays, ``v1``, ``v2``: arrays)."""
        n = len(v1)
        if n == 0:
            return
        for i in range(4):
            self._abs[i] = float(running_sums(self._abs[i], np.abs(e[i]))[-1])
            self._sq[i] = float(running_sums(self._sq[i], e[i] * e[i])[-1])
        self._v_sq = float(running_sums(self._v_sq, v1 * v1 + v2 * v2)[-1])
        self.steps += n
        self.last_error = tuple(float(c[-1]) for c in e)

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

    def update_block(self, q, fs: FlatState, v1: np.ndarray, v2: np.ndarray, d, diag) -> tuple[np.ndarray, ...]:
        """:meth:`update` for a block of steps; returns the running (zz1, ww1, zz2, ww2) per row.

        ``q``, ``d``: 4 arrays each, ``fs`` a FlatState of arrays, ``diag`` 10 arrays. Row r's
        totals are those after step r, as the scalar path leaves them: they include sample
        r − 1, whose true σ needs row r.
        """
        geom = self.geometry
        n = len(v1)
        theta, phi = q[2], q[3]
        held1, held2 = np.empty(n), np.empty(n)
        held1[1:], held2[1:] = v1[:-1], v2[:-1]
        held1[0], held2[0] = self._v_held if self._v_held is not None else (fs.v1[0], fs.v2[0])
        z1, z2, a11, a12, a21, a22 = output_map_block(q[0], q[1], theta, phi, geom)
        zd1, zd2, ad11, ad12, ad21, ad22 = output_map_block(fs.x, fs.y, fs.theta, fs.phi, geom)
        x1 = z1 - zd1
        x2 = a11 * held1 + a12 * held2 - (ad11 * fs.v1 + ad12 * fs.v2)
        x3 = z2 - zd2
        x4 = a21 * held1 + a22 * held2 - (ad21 * fs.v1 + ad22 * fs.v2)
        w1, w2 = gamma1_block(theta, phi, d, geom)
        # sample j is summed with row j + 1: prepend the previous block's last sample, if any
        current = (x1, x2, x3, x4, w1, w2, *diag)
        prev = self._prev
        if prev is not None:
            flat_prev = (*prev[:4], *prev[4], *prev[5])
            samples = [np.concatenate(([p], c[:-1])) for p, c in zip(flat_prev, current)]
            x2_next, x4_next = x2, x4
        else:
            samples = [c[:-1] for c in current]
            x2_next, x4_next = x2[1:], x4[1:]
        sx1, sx2, sx3, sx4, sw1, sw2, cx1, cx2, cx3, cx4, sig1, sig2, u1, u2, u21, u22 = samples
        h, rho_sq = self.h, self.rho_sq
        columns = []
        for ch, (xa, xb, xb_next, ca, cb, sig_hat, u, u2i, w) in enumerate((
                (sx1, sx2, x2_next, cx1, cx2, sig1, u1, u21, sw1),
                (sx3, sx4, x4_next, cx3, cx4, sig2, u2, u22, sw2))):
            sigma = (xb_next - xb) / h - u
            e_tilde = sigma - sig_hat
            wa, wb = ca - xa, cb - xb
            zz = running_sums(self.zz[ch], h * (u2i * u2i + rho_sq * (xa * xa + xb * xb)))
            ww = running_sums(self.ww[ch], h * (w * w + e_tilde * e_tilde + wa * wa + wb * wb))
            if prev is None:   # row 0 of the run has no sample before it
                zz = np.concatenate(([self.zz[ch]], zz))
                ww = np.concatenate(([self.ww[ch]], ww))
            if len(zz):
                self.zz[ch], self.ww[ch] = float(zz[-1]), float(ww[-1])
            columns += [zz, ww]
        last = [float(c[-1]) for c in current]   # kept in the scalar path's form: either may follow
        self._prev = (*last[:4], (last[4], last[5]), tuple(last[6:]))
        self._v_held = (float(v1[-1]), float(v2[-1]))
        return tuple(columns)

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
        #: real-time stalls of the loop longer than the watchdog (this process, or the machine, was not running)
        self.loop_stalls = 0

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
            "loop_stalls": self.loop_stalls,
        }
