"""The H∞ design check of HC (spec §4 "H∞ design check", paper §III.A, Theorem 1).

Per channel the H∞ part of HC closes the linear loop

    ẋ1 = x2 + w2,   ẋ2 = u21 + ẽ21,   u21 = −(β2 x1 + β3 x2) / 2,   z = [u21, ρ x1, ρ x2]

(channel 2: x3, x4, β5, β6, ρ2). This module answers three questions about it:

1. **The exact L2 gain.** The loop is linear, so its L2 gain from w = (w2, ẽ21) to z is its
   H∞ norm, computed by python-control (``control.linfnorm``, SLICOT ``ab13dd`` via slycot).
2. **The HJI certificate of Theorem 1.** With V = ½ xᵀPx, P = [[β1, β2], [β2, β3]], the left
   side of the HJI inequality (paper eq. 2) is the quadratic form xᵀ M x with

       M = sym(P A0) + P²/(4γ²) − P g2 g2ᵀ P / 4 + (ρ² + ε) I,   A0 = [[0, 1], [0, 0]], g2 = [0, 1]ᵀ

   whose entries are (spec §4; the paper's printed conditions (25)/(28) are garbled)

       c11 = (β1² + β2²)/(4γ²) − β2²/4 + ρ² + ε
       c22 = β2 + (β2² + β3²)/(4γ²) − β3²/4 + ρ² + ε
       c12 = β1 (1 + β2/(2γ²)) + β2 β3/(2γ²) − β2 β3 / 2     (coefficient of x1 x2; M12 = c12/2)

   The certificate holds for (γ, ρ, ε) if some β1 with β1 β3 > β2² (P > 0) makes M negative
   definite. β1 is free (the control law does not use it), so it is searched for: λ_max(M) is a
   convex function of β1 (M is affine in β1 plus β1² E11/(4γ²), and λ_max is convex and
   Loewner-monotone), so the best β1 — the one with the largest margin −λ_max(M) — is found
   reliably by a log-spaced grid over β1 − β2²/β3 followed by a bounded Brent refinement in
   the bracket around the best grid point.
3. **The smallest certified γ.** M decreases in γ (Loewner order: only the PSD term P²/(4γ²)
   depends on γ), so the certificate holds on an interval [γ_min, ∞) (open at γ_min); γ_min is
   found by bracketing (halving/doubling) and geometric bisection to a relative tolerance of
   1e-6. Theorem 1 makes the certificate sufficient for L2 gain ≤ γ, so γ_min ≥ the exact L2
   gain always; the report says whether that consistency check passes.

Defaults (the spec §9 leaves γ, ρ, ε "from the design check"): ρ = 1 and ε = 0.01 on both
channels (h1 weighs the tracking error as much as u21 in z; F is a small positive-definite
slack), and γ = 5. For the paper's gains (β2 = 700, β3 = 300, β5 = 1200, β6 = 300) at
ρ = 1, ε = 0.01:

    channel 1: poles −2.3708, −147.629; exact L2 gain 2.54529; smallest certified γ 2.57909
               (best β1 ≈ 1663.9 there)
    channel 2: poles −4.1128, −145.887; exact L2 gain 4.12978; smallest certified γ 4.23776
               (best β4 ≈ 4939.7 there)

so γ = 5 is the round value above both channels' smallest γ (margins ≈ 20.1 and 22.5 there,
best β1 ≈ 1749.7, β4 ≈ 4999.7). The smallest γ hardly depends on ρ and ε (the terms
containing them are small beside β²/4), and the certificate is only 1.3 % (channel 1) and
2.6 % (channel 2) above the exact L2 gain. ``python -m controller_service.design`` prints these.

Command line: ``wmr-cosim design [options]`` (the CLI calls :func:`main`) or
``python -m controller_service.design [options]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from .argtypes import positive_number
from .laws.hinf import HInfGains

if TYPE_CHECKING:
    import control

# python-control (and scipy.optimize) are imported where they are used: importing control
# takes seconds and tens of MB, and every run imports this module for its defaults alone.

__all__ = [
    "DEFAULT_GAMMA", "DEFAULT_RHO", "DEFAULT_EPSILON", "GAMMA_SEARCH_LIMIT", "GAMMA_RELATIVE_TOLERANCE",
    "ChannelDesign", "closed_loop", "l2_gain", "hji_form_coefficients", "hji_form_matrix",
    "hji_margin", "best_beta_outer", "smallest_gamma", "check_channel", "check_design", "main",
]

#: Default attenuation level γ; above both channels' smallest certified γ for the paper's gains.
DEFAULT_GAMMA = 5.0
#: Default weight ρ of the state in the performance output z = [u21, ρ x1, ρ x2].
DEFAULT_RHO = 1.0
#: Default weight ε of F(x) = ε (x1² + x2²) in the HJI inequality.
DEFAULT_EPSILON = 0.01
#: Largest γ the smallest-γ search tries before reporting that none exists.
GAMMA_SEARCH_LIMIT = 1e6
#: Relative tolerance of the smallest-γ bisection.
GAMMA_RELATIVE_TOLERANCE = 1e-6

_CHANNEL_NAMES = {1: ("beta1", "beta2", "beta3"), 2: ("beta4", "beta5", "beta6")}
_GRID_POINTS = 241
_BETA_OFFSET_FLOOR = 1e-9  # smallest β1 − β2²/β3 searched, relative to the gains' scale


@dataclass(frozen=True)
class ChannelDesign:
    """Result of the H∞ design check for one channel.

    Attributes
    ----------
    channel : int
        1 (x1, x2; β1, β2, β3) or 2 (x3, x4; β4, β5, β6).
    betas : tuple
        (β_outer, β_mid, β_inner) as given; β_outer is None when it was searched for.
    rho, epsilon : float
        Weights ρ of h1 and ε of F.
    poles : tuple of complex
        Poles of the closed loop s² + (β_inner/2) s + β_mid/2.
    stable : bool
        All poles strictly in the open left half plane.
    l2_gain : float
        Exact L2 gain (H∞ norm) from (w2, ẽ21) to z; ``inf`` for an unstable loop.
    gamma : float
        The attenuation level checked.
    certificate_holds : bool
        P > 0 and the HJI form is negative definite at ``gamma`` for ``beta_outer_found``.
    beta_outer_found : float or None
        The β_outer used (given, or the best one found); None when no β_outer gives P > 0.
    margin : float
        −λ_max of the HJI form matrix at ``gamma`` and ``beta_outer_found`` (> 0 when negative
        definite); ``-inf`` when no β_outer gives P > 0.
    gamma_min : float or None
        Smallest γ for which the certificate holds (with the given β_outer, or searching it),
        to a relative tolerance of 1e-6; None when none up to 1e6.
    reason : str
        Why the certificate fails ("" when it holds).
    """

    channel: int
    betas: tuple
    rho: float
    epsilon: float
    poles: tuple[complex, ...]
    stable: bool
    l2_gain: float
    gamma: float
    certificate_holds: bool
    beta_outer_found: float | None
    margin: float
    gamma_min: float | None
    reason: str = ""

    @property
    def gamma_min_consistent(self) -> bool | None:
        """Whether γ_min ≥ the exact L2 gain (it must be); None when there is no γ_min."""
        if self.gamma_min is None:
            return None
        return self.gamma_min >= self.l2_gain * (1.0 - 1e-9)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: poles as [re, im] pairs, non-finite numbers as None."""
        names = _CHANNEL_NAMES[self.channel]
        return {
            "channel": self.channel,
            "betas": {name: _finite_or_none(value) for name, value in zip(names, self.betas)},
            "rho": self.rho,
            "epsilon": self.epsilon,
            "poles": [[p.real, p.imag] for p in self.poles],
            "stable": self.stable,
            "l2_gain": _finite_or_none(self.l2_gain),
            "gamma": self.gamma,
            "certificate_holds": self.certificate_holds,
            "beta_outer_found": _finite_or_none(self.beta_outer_found),
            "margin": _finite_or_none(self.margin),
            "gamma_min": _finite_or_none(self.gamma_min),
            "gamma_min_at_least_l2_gain": self.gamma_min_consistent,
            "reason": self.reason,
        }


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def _require_finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name}: got {value!r}, expected a number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: got {value!r}, expected a finite number")
    return value


def _check_weights(gamma: float, rho: float, epsilon: float) -> tuple[float, float, float]:
    gamma = _require_finite("gamma", gamma)
    rho = _require_finite("rho", rho)
    epsilon = _require_finite("epsilon", epsilon)
    if gamma <= 0.0:
        raise ValueError(f"gamma: got {gamma:g}, expected γ > 0")
    if rho < 0.0:
        raise ValueError(f"rho: got {rho:g}, expected ρ ≥ 0")
    if epsilon <= 0.0:
        raise ValueError(f"epsilon: got {epsilon:g}, expected ε > 0 (F must be positive definite)")
    return gamma, rho, epsilon


# --------------------------------------------------------------------------- linear closed loop

def closed_loop(beta_mid: float, beta_inner: float, rho: float) -> control.StateSpace:
    """The linear closed loop of one channel as a StateSpace.

    States (x1, x2), inputs w = (w2, ẽ21), outputs z = [u21, ρ x1, ρ x2] with
    u21 = −(β_mid x1 + β_inner x2)/2.

    Parameters
    ----------
    beta_mid, beta_inner : float
        β2, β3 (channel 1) or β5, β6 (channel 2).
    rho : float
        Weight ρ of the state in z.

    Returns
    -------
    control.StateSpace
    """
    import control

    feedback = np.array([[-beta_mid / 2.0, -beta_inner / 2.0]])
    a = np.array([[0.0, 1.0], [0.0, 0.0]]) + np.array([[0.0], [1.0]]) @ feedback
    b = np.eye(2)
    c = np.vstack([feedback, rho * np.eye(2)])
    d = np.zeros((3, 2))
    return control.StateSpace(a, b, c, d)


def _is_stable(poles: np.ndarray) -> bool:
    return bool(np.all(poles.real < 0.0))


def l2_gain(beta_mid: float, beta_inner: float, rho: float) -> float:
    """Exact L2 gain (H∞ norm) of one channel's closed loop from (w2, ẽ21) to z.

    Uses ``control.linfnorm`` (SLICOT ab13dd through slycot, tolerance 1e-10); falls back to
    ``control.norm(..., p="inf", method="scipy")`` when slycot is missing.

    Parameters
    ----------
    beta_mid, beta_inner : float
        β2, β3 (channel 1) or β5, β6 (channel 2).
    rho : float
        Weight ρ of the state in z.

    Returns
    -------
    float
        The H∞ norm; ``inf`` when the loop is not asymptotically stable.
    """
    beta_mid = _require_finite("beta_mid", beta_mid)
    beta_inner = _require_finite("beta_inner", beta_inner)
    rho = _require_finite("rho", rho)
    import control

    system = closed_loop(beta_mid, beta_inner, rho)
    if not _is_stable(system.poles()):
        return math.inf
    try:
        peak_gain, _peak_frequency = control.linfnorm(system, tol=1e-10)
    except control.ControlSlycot:
        peak_gain = control.norm(system, p="inf", tol=1e-10, method="scipy")
    return float(peak_gain)


# --------------------------------------------------------------------------- HJI certificate

def hji_form_coefficients(beta_outer: float, beta_mid: float, beta_inner: float, *,
                          gamma: float, rho: float, epsilon: float) -> tuple[float, float, float]:
    """Coefficients (c11, c22, c12) of the HJI left side c11 x1² + c22 x2² + c12 x1 x2.

    Parameters
    ----------
    beta_outer, beta_mid, beta_inner : float
        The entries of P = [[β_outer, β_mid], [β_mid, β_inner]].
    gamma, rho, epsilon : float
        Attenuation level γ, output weight ρ, weight ε of F.

    Returns
    -------
    tuple of float
        (c11, c22, c12); c12 is the coefficient of x1 x2, i.e. twice the off-diagonal entry.
    """
    inv4g2 = 1.0 / (4.0 * gamma * gamma)
    weight = rho * rho + epsilon
    c11 = (beta_outer ** 2 + beta_mid ** 2) * inv4g2 - beta_mid ** 2 / 4.0 + weight
    c22 = beta_mid + (beta_mid ** 2 + beta_inner ** 2) * inv4g2 - beta_inner ** 2 / 4.0 + weight
    c12 = (beta_outer * (1.0 + 2.0 * beta_mid * inv4g2) + 2.0 * beta_mid * beta_inner * inv4g2
           - beta_mid * beta_inner / 2.0)
    return c11, c22, c12


def hji_form_matrix(beta_outer: float, beta_mid: float, beta_inner: float, *,
                    gamma: float, rho: float, epsilon: float) -> np.ndarray:
    """Symmetric 2×2 matrix M of the HJI left side xᵀ M x (see :func:`hji_form_coefficients`)."""
    c11, c22, c12 = hji_form_coefficients(beta_outer, beta_mid, beta_inner,
                                          gamma=gamma, rho=rho, epsilon=epsilon)
    return np.array([[c11, c12 / 2.0], [c12 / 2.0, c22]])


def hji_margin(beta_outer: float, beta_mid: float, beta_inner: float, *,
               gamma: float, rho: float, epsilon: float) -> float:
    """Margin −λ_max(M) of the HJI form; > 0 exactly when the form is negative definite."""
    c11, c22, c12 = hji_form_coefficients(beta_outer, beta_mid, beta_inner,
                                          gamma=gamma, rho=rho, epsilon=epsilon)
    half_sum = 0.5 * (c11 + c22)
    radius = math.hypot(0.5 * (c11 - c22), 0.5 * c12)
    return -(half_sum + radius)


def _p_positive_definite(beta_outer: float, beta_mid: float, beta_inner: float) -> bool:
    return beta_outer > 0.0 and beta_outer * beta_inner > beta_mid * beta_mid


def best_beta_outer(beta_mid: float, beta_inner: float, *, gamma: float, rho: float,
                    epsilon: float) -> tuple[float | None, float]:
    """The β_outer with P > 0 that maximizes the HJI margin at γ.

    Parameters
    ----------
    beta_mid, beta_inner : float
        β2, β3 (channel 1) or β5, β6 (channel 2).
    gamma, rho, epsilon : float
        Attenuation level γ, output weight ρ, weight ε of F.

    Returns
    -------
    beta_outer : float or None
        The best β_outer found (strictly inside P > 0); None when β_inner ≤ 0, so that no
        β_outer makes P positive definite.
    margin : float
        Its margin −λ_max(M); ``-inf`` when ``beta_outer`` is None.

    Notes
    -----
    λ_max(M) is convex in β_outer, so a log-spaced grid over the offset β_outer − β_mid²/β_inner
    and a bounded Brent search in the bracket around the best grid point find its minimum.
    """
    if beta_inner <= 0.0:
        return None, -math.inf
    lower = beta_mid * beta_mid / beta_inner          # P > 0  ⇔  β_outer > lower (≥ 0)
    scale = max(abs(beta_mid), abs(beta_inner), lower, 1.0)

    def neg_margin(offset: float) -> float:
        return -hji_margin(lower + offset, beta_mid, beta_inner, gamma=gamma, rho=rho, epsilon=epsilon)

    smallest_offset = _BETA_OFFSET_FLOOR * scale
    # Upper end of the bracket: by convexity, once λ_max rises from offset/2 to offset, the
    # minimizer lies below offset.
    largest_offset = scale
    for _ in range(400):
        if neg_margin(largest_offset) > neg_margin(largest_offset / 2.0):
            break
        largest_offset *= 2.0
    offsets = np.geomspace(smallest_offset, largest_offset, _GRID_POINTS)
    values = np.array([neg_margin(offset) for offset in offsets])
    best = int(np.argmin(values))
    best_offset, best_value = float(offsets[best]), float(values[best])
    left = float(offsets[max(best - 1, 0)])
    right = float(offsets[min(best + 1, len(offsets) - 1)])
    if right > left:
        from scipy import optimize

        refined = optimize.minimize_scalar(neg_margin, bounds=(left, right), method="bounded",
                                           options={"xatol": 1e-12 * max(right, 1.0), "maxiter": 500})
        if refined.success and float(refined.fun) < best_value:
            best_offset, best_value = float(refined.x), float(refined.fun)
    return lower + best_offset, -best_value


def _certificate(beta_outer: float | None, beta_mid: float, beta_inner: float, *, gamma: float,
                 rho: float, epsilon: float) -> tuple[bool, float | None, float]:
    """(holds, β_outer used, margin) for a given β_outer, or searching it when None."""
    if beta_outer is None:
        found, margin = best_beta_outer(beta_mid, beta_inner, gamma=gamma, rho=rho, epsilon=epsilon)
        return found is not None and margin > 0.0, found, margin
    margin = hji_margin(beta_outer, beta_mid, beta_inner, gamma=gamma, rho=rho, epsilon=epsilon)
    holds = _p_positive_definite(beta_outer, beta_mid, beta_inner) and margin > 0.0
    return holds, beta_outer, margin


def smallest_gamma(beta_mid: float, beta_inner: float, *, rho: float, epsilon: float,
                   beta_outer: float | None = None,
                   relative_tolerance: float = GAMMA_RELATIVE_TOLERANCE,
                   gamma_limit: float = GAMMA_SEARCH_LIMIT) -> float | None:
    """Smallest γ for which the HJI certificate holds.

    Parameters
    ----------
    beta_mid, beta_inner : float
        β2, β3 (channel 1) or β5, β6 (channel 2).
    rho, epsilon : float
        Output weight ρ, weight ε of F.
    beta_outer : float, optional
        Fixed β_outer; by default the best β_outer is searched at every γ.
    relative_tolerance : float, default 1e-6
        Bisection stops when upper/lower − 1 is below this.
    gamma_limit : float, default 1e6
        Largest γ tried.

    Returns
    -------
    float or None
        A γ at which the certificate holds, within ``relative_tolerance`` of the infimum
        (from above); None when it does not hold for any γ ≤ ``gamma_limit``.
    """
    def holds(gamma: float) -> bool:
        return _certificate(beta_outer, beta_mid, beta_inner, gamma=gamma, rho=rho, epsilon=epsilon)[0]

    if beta_outer is not None and not _p_positive_definite(beta_outer, beta_mid, beta_inner):
        return None
    upper = 1.0
    if holds(upper):
        lower = upper / 2.0
        while holds(lower):          # P²/(4γ²) ≻ 0 dominates as γ → 0, so this ends
            upper, lower = lower, lower / 2.0
            if lower < 1e-300:
                return 0.0
    else:
        lower = upper
        while not holds(upper):
            lower = upper
            if upper >= gamma_limit:
                return None
            upper = min(2.0 * upper, gamma_limit)
    while upper / lower - 1.0 > relative_tolerance:
        middle = math.sqrt(lower * upper)
        if holds(middle):
            upper = middle
        else:
            lower = middle
    return upper


# --------------------------------------------------------------------------- per channel / design

def check_channel(beta_mid: float, beta_inner: float, *, gamma: float, rho: float, epsilon: float,
                  channel: int = 1, beta_outer: float | None = None) -> ChannelDesign:
    """Run the H∞ design check on one channel.

    Parameters
    ----------
    beta_mid, beta_inner : float
        β2, β3 (channel 1) or β5, β6 (channel 2); the feedback u = −(β_mid x + β_inner ẋ)/2.
    gamma : float
        Attenuation level γ > 0 to certify.
    rho : float
        Weight ρ ≥ 0 of the state in z.
    epsilon : float
        Weight ε > 0 of F(x) = ε |x|².
    channel : {1, 2}, default 1
        Only labels the result.
    beta_outer : float, optional
        β1 (β4): when given, the certificate is checked with it only (and fails if P is not
        positive definite); by default the best one is searched for.

    Returns
    -------
    ChannelDesign

    Raises
    ------
    ValueError
        For a non-finite number, γ ≤ 0, ρ < 0, ε ≤ 0 or a channel other than 1 or 2.
    """
    if channel not in _CHANNEL_NAMES:
        raise ValueError(f"channel: got {channel!r}, expected 1 or 2")
    outer_name, mid_name, inner_name = _CHANNEL_NAMES[channel]
    beta_mid = _require_finite(mid_name, beta_mid)
    beta_inner = _require_finite(inner_name, beta_inner)
    if beta_outer is not None:
        beta_outer = _require_finite(outer_name, beta_outer)
    gamma, rho, epsilon = _check_weights(gamma, rho, epsilon)

    system = closed_loop(beta_mid, beta_inner, rho)
    poles = np.asarray(system.poles(), dtype=complex)
    stable = _is_stable(poles)
    gain = l2_gain(beta_mid, beta_inner, rho)
    holds, outer_used, margin = _certificate(beta_outer, beta_mid, beta_inner,
                                             gamma=gamma, rho=rho, epsilon=epsilon)
    gamma_min = smallest_gamma(beta_mid, beta_inner, rho=rho, epsilon=epsilon, beta_outer=beta_outer)

    p_text = f"P = [[{outer_name}, {mid_name}], [{mid_name}, {inner_name}]]"
    if holds:
        reason = ""
    elif beta_outer is not None and not _p_positive_definite(beta_outer, beta_mid, beta_inner):
        reason = (f"{p_text} is not positive definite (need {outer_name} > 0 and "
                  f"{outer_name}*{inner_name} > {mid_name}^2, got {beta_outer * beta_inner:g} "
                  f"<= {beta_mid * beta_mid:g} or {outer_name} <= 0)")
    elif outer_used is None:
        reason = f"no {outer_name} makes {p_text} positive definite ({inner_name} <= 0)"
    else:
        chosen = "the given" if beta_outer is not None else "the best"
        reason = (f"the HJI form is not negative definite at gamma = {gamma:g} with {chosen} "
                  f"{outer_name} = {outer_used:.6g} (margin {margin:.6g})")
    if not stable:
        reason = f"closed loop unstable (poles {_format_poles(poles)}); " + reason

    return ChannelDesign(
        channel=channel, betas=(beta_outer, beta_mid, beta_inner), rho=rho, epsilon=epsilon,
        poles=tuple(complex(p) for p in sorted(poles, key=lambda p: (-p.real, p.imag))),
        stable=stable, l2_gain=gain, gamma=gamma, certificate_holds=bool(holds and stable),
        beta_outer_found=outer_used, margin=margin, gamma_min=gamma_min, reason=reason)


def _gains_from(gains: HInfGains | Mapping[str, Any] | None) -> HInfGains:
    if gains is None:
        return HInfGains()
    if isinstance(gains, HInfGains):
        return gains
    if isinstance(gains, Mapping):
        known = {field.name for field in fields(HInfGains)}
        unknown = sorted(set(gains) - known)
        if unknown:
            raise ValueError(f"gains: unknown name(s) {', '.join(map(str, unknown))}; "
                             f"expected some of {', '.join(sorted(known))}")
        return HInfGains(**dict(gains))
    raise TypeError(f"gains: got {type(gains).__name__}, expected HInfGains, a mapping or None")


def check_design(gains: HInfGains | Mapping[str, Any] | None = None, *, gamma: float = DEFAULT_GAMMA,
                 rho: float = DEFAULT_RHO, epsilon: float = DEFAULT_EPSILON,
                 rho2: float | None = None, epsilon2: float | None = None
                 ) -> tuple[ChannelDesign, ChannelDesign]:
    """Run the H∞ design check on both channels of HC.

    Parameters
    ----------
    gains : HInfGains or Mapping[str, float], optional
        HC gains (only β1…β6 matter here); missing ones take the paper's values.
    gamma : float, default :data:`DEFAULT_GAMMA`
        Attenuation level γ certified on both channels.
    rho, epsilon : float
        ρ1, ε1 (and ρ2, ε2 unless those are given).
    rho2, epsilon2 : float, optional
        ρ2, ε2 of channel 2; default ``rho``, ``epsilon``.

    Returns
    -------
    tuple of ChannelDesign
        (channel 1, channel 2).
    """
    hc_gains = _gains_from(gains)
    rho2 = rho if rho2 is None else rho2
    epsilon2 = epsilon if epsilon2 is None else epsilon2
    first = check_channel(hc_gains.beta2, hc_gains.beta3, gamma=gamma, rho=rho, epsilon=epsilon,
                          channel=1, beta_outer=hc_gains.beta1)
    second = check_channel(hc_gains.beta5, hc_gains.beta6, gamma=gamma, rho=rho2, epsilon=epsilon2,
                           channel=2, beta_outer=hc_gains.beta4)
    return first, second


# --------------------------------------------------------------------------- command line

def _format_poles(poles: Sequence[complex]) -> str:
    parts = []
    for pole in poles:
        if abs(pole.imag) < 1e-12 * max(1.0, abs(pole.real)):
            parts.append(f"{pole.real:.6g}")
        else:
            parts.append(f"{pole.real:.6g}{pole.imag:+.6g}j")
    return ", ".join(parts)


def _build_parser() -> argparse.ArgumentParser:
    paper = HInfGains()
    parser = argparse.ArgumentParser(
        prog="wmr-cosim design",
        description="H-infinity design check of HC per channel: poles, exact L2 gain, the HJI "
                    "certificate of Theorem 1 at gamma, and the smallest certified gamma "
                    "(spec section 4). Exit 0 if the certificate holds on both channels, 1 if not.")
    parser.add_argument("--beta1", type=positive_number, default=None,
                        help="P1[0,0]; default: search the best one")
    parser.add_argument("--beta2", type=positive_number, default=paper.beta2, help="default %(default)g")
    parser.add_argument("--beta3", type=positive_number, default=paper.beta3, help="default %(default)g")
    parser.add_argument("--beta4", type=positive_number, default=None,
                        help="P2[0,0]; default: search the best one")
    parser.add_argument("--beta5", type=positive_number, default=paper.beta5, help="default %(default)g")
    parser.add_argument("--beta6", type=positive_number, default=paper.beta6, help="default %(default)g")
    parser.add_argument("--gamma", type=positive_number, default=DEFAULT_GAMMA,
                        help="attenuation level to certify; default %(default)g")
    parser.add_argument("--rho", type=positive_number, default=DEFAULT_RHO,
                        help="rho1 (and rho2 unless given); default %(default)g")
    parser.add_argument("--epsilon", type=positive_number, default=DEFAULT_EPSILON,
                        help="epsilon1 (and epsilon2 unless given); default %(default)g")
    parser.add_argument("--rho2", type=positive_number, default=None, help="default: --rho")
    parser.add_argument("--epsilon2", type=positive_number, default=None, help="default: --epsilon")
    parser.add_argument("--json", action="store_true", help="print a JSON document instead of the table")
    return parser


def _format_channel(design: ChannelDesign) -> list[str]:
    outer_name, mid_name, inner_name = _CHANNEL_NAMES[design.channel]
    _, beta_mid, beta_inner = design.betas
    consistent = design.gamma_min_consistent
    lines = [
        f"channel {design.channel}: {mid_name} = {beta_mid:g}, {inner_name} = {beta_inner:g}, "
        f"rho = {design.rho:g}, epsilon = {design.epsilon:g}",
        f"  poles                 {_format_poles(design.poles)}",
        f"  stable                {'yes' if design.stable else 'NO'}",
        f"  L2 gain (H-inf norm)  {design.l2_gain:.8g}",
        f"  certificate at gamma = {design.gamma:g}: {'HOLDS' if design.certificate_holds else 'FAILS'}",
        f"  {outer_name:<21} {'none' if design.beta_outer_found is None else format(design.beta_outer_found, '.8g')}"
        f"{' (given)' if design.betas[0] is not None else ' (best found)'}",
        f"  margin                {design.margin:.6g}",
        f"  smallest gamma        {'none up to %g' % GAMMA_SEARCH_LIMIT if design.gamma_min is None else format(design.gamma_min, '.8g')}",
        f"  smallest gamma >= L2 gain: "
        f"{'n/a' if consistent is None else ('yes' if consistent else 'NO (inconsistent)')}",
    ]
    if design.reason:
        lines.append(f"  reason                {design.reason}")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Body of ``wmr-cosim design``: run the design check and print it.

    Parameters
    ----------
    argv : list of str, optional
        Options (without the program/subcommand name); default ``sys.argv[1:]``.

    Returns
    -------
    int
        0 when the certificate holds on both channels, 1 when it fails on either. Bad arguments
        exit with status 2 through argparse (SystemExit), naming the option.
    """
    parser = _build_parser()
    args = parser.parse_args(argv)
    gains = HInfGains(beta1=args.beta1, beta2=args.beta2, beta3=args.beta3,
                      beta4=args.beta4, beta5=args.beta5, beta6=args.beta6)
    designs = check_design(gains, gamma=args.gamma, rho=args.rho, epsilon=args.epsilon,
                           rho2=args.rho2, epsilon2=args.epsilon2)
    all_hold = all(design.certificate_holds for design in designs)
    if args.json:
        document = {"gamma": args.gamma, "certificate_holds": all_hold,
                    "channels": [design.to_dict() for design in designs]}
        print(json.dumps(document, indent=2, allow_nan=False))
    else:
        for design in designs:
            print("\n".join(_format_channel(design)))
        print(f"certificate {'holds on both channels' if all_hold else 'FAILS'} at gamma = {args.gamma:g}")
    return 0 if all_hold else 1


if __name__ == "__main__":
    sys.exit(main())
