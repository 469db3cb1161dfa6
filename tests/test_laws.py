"""Closed-loop verification of the three control laws (spec §4–§6) against an RK4 plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller_service.laws import (DIAGNOSTIC_FIELDS, LAWS, FeedbackLinearizationController,
                                     GainError, HInfController, make_law)
from controller_service.robot import ReferenceSample, RobotGeometry

from _plant_rk4 import PAPER_Q0, closed_loop, paper_reference

H = 1e-3


def position_errors(law, steps, **kwargs):
    out = []
    for k, q, ref, v, diag in closed_loop(law, steps, **kwargs):
        out.append(math.hypot(q[0] - ref.x, q[1] - ref.y))
    return np.array(out)


def test_fc_c1_position_error_below_1mm_by_10s():
    err = position_errors(make_law("fc"), 20_000)
    assert err[0] > 2.0
    assert err[10_000] < 1e-3
    # What remains is the O(h) error of the 1 ms discretization (Euler ξ, held v2): a
    # periodic ripple that peaks at the reference's sharp turns and halves with h.
    assert err[10_000:].max() < 2.5e-3


def test_hc_c1_position_error_below_1mm_by_10s_when_observer_gain_bounds_sigma_rate():
    # The observer's theory (spec §4, paper ref. [21]) needs |dσ/dt| <= l_o. For the paper's
    # sinusoid σ changes faster than the paper's l_o = 1, see the next test; with l_o = 300
    # the assumption holds and the error goes below 1 mm.
    err = position_errors(make_law("hc", {"lo1": 300.0, "lo2": 300.0}), 20_000)
    assert err[10_000] < 1e-3
    assert err[10_000:].mean() < 1e-3
    assert err[10_000:].max() < 2.5e-3


def test_hc_c1_with_paper_gains_settles_to_a_bounded_periodic_error():
    err = position_errors(make_law("hc"), 20_000)
    assert err[10_000:].max() < 1e-2
    # periodic: the error over the last two reference periods repeats
    assert np.allclose(err[16_000:18_000], err[18_000:20_000], atol=1e-5)


def test_fc_error_follows_the_analytic_s_plus_5_cubed_response():
    # From q(0) = paper's, FC starts with ξ = (v_d1(0), v̇_d1(0)), so e(0) = (−2, −1) and
    # e'(0) = e''(0) = 0 in both channels: e(t) = e0 (1 + 5t + 12.5 t²) e^{−5t}.
    ex, ey, t = [], [], []
    for k, q, ref, v, diag in closed_loop(make_law("fc"), 3_000):
        ex.append(q[0] - ref.x)
        ey.append(q[1] - ref.y)
        t.append(k * H)
    t = np.array(t)
    shape = (1.0 + 5.0 * t + 12.5 * t * t) * np.exp(-5.0 * t)
    assert np.max(np.abs(np.array(ex) - (-2.0) * shape)) < 5e-3
    assert np.max(np.abs(np.array(ey) - (-1.0) * shape)) < 5e-3


def test_hc_linearized_error_dynamics_have_the_spec_poles():
    # Fit u21 = a x1 + b x2 and u22 = c x3 + d x4 from the law's own diagnostics at random
    # states; the closed loop of ẋ1 = x2, ẋ2 = u21 is s² − b s − a.
    rng = np.random.default_rng(1)
    rows1, rows2 = [], []
    for _ in range(20):
        law = make_law("hc")
        q = tuple(np.array(PAPER_Q0) + rng.normal(0, 0.1, 4))
        law.step(0, q, paper_reference(0.0))
        law.step(1, tuple(np.array(q) + rng.normal(0, 0.01, 4)), paper_reference(H))
        x1, x2, x3, x4, s1, s2, u1, u2, u21, u22 = law.diagnostics
        rows1.append((x1, x2, u21))
        rows2.append((x3, x4, u22))
    g = make_law("hc").gains
    # s² + (β3/2) s + β2/2: −2.371 and −147.63 for channel 1 (the spec's "≈ −2.43" is a slip)
    spec1 = np.roots([1.0, g.beta3 / 2, g.beta2 / 2])
    spec2 = np.roots([1.0, g.beta6 / 2, g.beta5 / 2])
    assert sorted(spec1) == pytest.approx([-147.629, -2.371], abs=1e-3)
    for rows, expected in ((rows1, spec1.real), (rows2, spec2.real)):
        m = np.array(rows)
        (a, b), *_ = np.linalg.lstsq(m[:, :2], m[:, 2], rcond=None)
        poles = np.sort(np.roots([1.0, -b, -a]).real)
        assert poles == pytest.approx(sorted(expected), rel=1e-3)
    # and the loop decays at the slow pole: a straight line with a longitudinal offset needs
    # no steering, so σ = 0, the observer stays at rest and channel 1 is exactly linear
    law = make_law("hc")
    straight = lambda t: ReferenceSample(t, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    x1 = np.array([d[0] for _, _, _, _, d in closed_loop(law, 4_000, q0=(-0.01, 0.0, 0.0, 0.0),
                                                          reference=straight)])
    slope = np.polyfit(np.arange(2_000, 3_000) * H, np.log(np.abs(x1[2_000:3_000])), 1)[0]
    assert slope == pytest.approx(max(spec1.real), rel=0.01)


def test_ftc_converges_in_c1():
    err = position_errors(make_law("ftc"), 20_000)
    assert np.all(np.isfinite(err))
    # from 2.24 m to a small neighbourhood: the fractional powers chatter at 1 ms, so the
    # error settles to a discretization-limited ripple of about 1.5 cm instead of zero
    assert err[0] > 2.0
    assert err[-2000:].max() < 2e-2
    assert err[-2000:].max() < err[8_000:10_000].max() / 10


def test_ftc_x_error_converges_in_finite_time():
    ex = np.array([q[0] - ref.x for _, q, ref, _, _ in closed_loop(make_law("ftc"), 2_000)])
    # ė = −5 sig(e)^½ from −2 reaches 0 at t = 2·sqrt(2)/5 ≈ 0.566 s
    assert abs(ex[700]) < 1e-3
    assert np.sum(np.abs(ex)) == pytest.approx(2 ** 1.5 / 7.5 / H, rel=0.02)


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_every_law_stays_finite_under_spec_noise(kind):
    rng = np.random.default_rng(7)
    sigma = math.sqrt(1e-4 / 1e-3)
    noise_table = rng.normal(0.0, sigma, (20_000, 4))
    paper_d = lambda t: (0.1 + 0.1 * math.sin(2 * t), -0.1 - 0.1 * math.cos(2 * t), 0.1, -0.1)
    for k, q, ref, v, diag in closed_loop(make_law(kind), 20_000, noise=lambda k: noise_table[k],
                                          disturbance=paper_d):
        assert math.isfinite(v[0]) and math.isfinite(v[1]), (kind, k)
        assert all(math.isfinite(c) for c in q), (kind, k)


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_laws_are_deterministic_and_reset(kind):
    def run(law):
        return [(v, d) for _, _, _, v, d in closed_loop(law, 500)]
    law = make_law(kind)
    first = run(law)
    law.reset()
    again = run(law)
    assert repr(first) == repr(again)
    assert repr(first) == repr(run(make_law(kind)))
    assert len(first[0][1]) == len(DIAGNOSTIC_FIELDS)


@pytest.mark.parametrize("kind, gains, match", [
    ("hc", {"beta2": -700.0}, r"gains\.beta2: got -700\.0, expected > 0"),
    ("hc", {"ko1": 0.0}, r"gains\.ko1: got 0\.0, expected > 0"),
    ("hc", {"beta1": 1000.0}, r"gains\.beta1: P = .* not positive definite"),
    ("hc", {"beta4": 1.0}, r"gains\.beta4: P = .* not positive definite"),
    ("hc", {"gamma": 1.0}, r"gains\.gamma: unknown gain for hc"),
    ("hc", {"beta3": "300"}, r"gains\.beta3: got '300', expected a finite number"),
    ("hc", {"beta3": float("nan")}, r"gains\.beta3: got nan"),
    ("fc", {"kp1": 2000.0}, r"gains\.ka1, gains\.kv1, gains\.kp1: .* not Hurwitz"),
    ("fc", {"kv2": -75.0}, r"gains\.kv2: got -75\.0, expected > 0"),
    ("ftc", {"k1": 10.0}, r"gains\.k3, gains\.k2, gains\.k1: .* not Hurwitz"),
    ("ftc", {"alpha": 1.5}, r"gains\.alpha: got 1\.5, expected in \(0, 1\)"),
    ("ftc", {"k4": -5.0}, r"gains\.k4: got -5\.0, expected > 0"),
    ("mpc", {}, r"controller\.kind: got 'mpc', expected one of 'hc', 'fc', 'ftc', an import path"),
])
def test_invalid_gains_are_refused_naming_the_gain(kind, gains, match):
    with pytest.raises(GainError, match=match):
        make_law(kind, gains)


def test_valid_p_matrix_is_accepted():
    law = make_law("hc", {"beta1": 2000.0, "beta4": 5000.0})
    assert law.gains.beta1 == 2000.0


@pytest.mark.parametrize("field, value, match", [
    ("l", 0.0, r"robot\.l: got 0\.0, expected > 0"),
    ("delta", 0.0, r"robot\.delta"),
    ("phi_max", 1.6, r"robot\.phi_max: got 1\.6, expected in \(0, pi/2\)"),
])
def test_invalid_geometry_is_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        RobotGeometry(**{field: value})


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_measured_phi_beyond_phi_max_is_clamped_before_use(kind):
    ref = paper_reference(0.0)
    at_limit, beyond = make_law(kind), make_law(kind)
    q = (-2.0, -1.0, 1.2, 1.45)
    assert at_limit.step(0, q, ref) == beyond.step(0, (-2.0, -1.0, 1.2, 1.5), ref)


def test_fc_guards_the_singularity_at_zero_speed():
    law = FeedbackLinearizationController()
    stop = ReferenceSample(0.0, 1e-9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    law._started = True      # a state with ξ1 = 0, as after braking to a stop
    law._xi1 = law._xi2 = 0.0
    v1, v2 = law.step(0, (0.0, 0.0, 0.0, 0.3), stop)
    assert math.isfinite(v2)
    assert abs(v1) == pytest.approx(law.gains.xi1_min)


def test_hc_first_tick_starts_at_reference_velocity():
    law = HInfController()
    ref = paper_reference(0.0)
    law.step(0, PAPER_Q0, ref)
    x1, x2, x3, x4 = law.diagnostics[:4]
    # x2, x4 are (A v − ζ̇_d) with v = v_d(0): at θ = θ_d, φ = φ_d they vanish
    assert (x2, x4) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert (x1, x3) == pytest.approx((-2.0, -1.0), abs=1e-12)


def test_bad_step_is_refused():
    with pytest.raises(GainError, match=r"h: got 0\.0, expected a step > 0 s"):
        make_law("hc", h=0.0)
