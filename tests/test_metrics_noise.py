"""Metrics against hand-computed cases, and the band-limited white noise of spec §7."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller_service.robot import ReferenceSample, RobotGeometry, flat_state
from orchestration.injectors import BandLimitedWhiteNoise, GaussianNoise, NoNoise, make_noise
from orchestration.metrics import L2GainMetrics, TimingStats, TrackingMetrics, tracking_errors

H = 1e-3


def test_tracking_metrics_hand_computed():
    m = TrackingMetrics(H)
    m.update((1.0, -2.0, 0.5, 0.0), 3.0, 4.0)
    m.update((-1.0, 2.0, -0.5, 0.25), 0.0, 1.0)
    s = m.summary()
    assert s["iae_paper"] == {"x": 2.0, "y": 4.0, "theta": 1.0, "phi": 0.25}
    assert s["isv_paper"] == 26.0
    assert s["iae"]["y"] == pytest.approx(4.0 * H)
    assert s["ise"] == pytest.approx({"x": 2.0 * H, "y": 8.0 * H, "theta": 0.5 * H, "phi": 0.0625 * H})
    assert s["isv"] == pytest.approx(26.0 * H)
    assert s["final_position_error"] == pytest.approx(math.hypot(-1.0, 2.0))


def test_tracking_errors_wrap_angles():
    fs = flat_state(ReferenceSample(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0.5)
    e = tracking_errors((0.0, 0.0, 2 * math.pi + 0.1, -2 * math.pi), fs)
    assert e[2] == pytest.approx(0.1) and e[3] == pytest.approx(0.0, abs=1e-12)
    assert tracking_errors((0.0, 0.0, math.pi, 0.0), fs)[2] == pytest.approx(math.pi)   # (−π, π]


def _straight(t: float) -> ReferenceSample:
    return ReferenceSample(t, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_l2_integrals_hand_computed_unmatched_disturbance_only():
    # the robot exactly on a straight reference, the controller exactly right about it: only
    # the unmatched term w = Γ1(d) = (d1, d2) (θ = φ = 0, d3 = d4 = 0) is left in w
    geom = RobotGeometry()
    m = L2GainMetrics(H, geom, rho=1.0)
    n = 100
    for k in range(n):
        fs = flat_state(_straight(k * H), geom.l)
        m.update((fs.x, 0.0, 0.0, 0.0), fs, (1.0, 0.0), (0.1, 0.2, 0.0, 0.0), (0.0,) * 10)
    # sample k is accumulated when k+1 arrives: n − 1 samples
    assert m.ww == pytest.approx([H * (n - 1) * 0.01, H * (n - 1) * 0.04])
    assert m.zz == pytest.approx([0.0, 0.0], abs=1e-20)
    s = m.summary(gamma=5.0)["channel1"]
    assert s["ratio"] == pytest.approx(0.0, abs=1e-12) and s["holds"]


def test_l2_integrals_hand_computed_z_and_observer_error():
    geom = RobotGeometry()
    m = L2GainMetrics(H, geom, rho=2.0)
    n = 50
    # controller reports u21 = 1 (so z1 = [1, 0, 0]), u1 = 0 and σ̂1 = 0.5 while the true σ1 = 0:
    # ẽ21 = −0.5 in w1
    diag = (0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0, 0.0)
    for k in range(n):
        fs = flat_state(_straight(k * H), geom.l)
        m.update((fs.x, 0.0, 0.0, 0.0), fs, (1.0, 0.0), (0.0, 0.0, 0.0, 0.0), diag)
    assert m.zz[0] == pytest.approx(H * (n - 1) * 1.0)
    assert m.ww[0] == pytest.approx(H * (n - 1) * 0.25)
    assert m.summary(gamma=1.0)["channel1"]["ratio"] == pytest.approx(4.0)
    assert m.summary(gamma=1.0)["channel1"]["holds"] is False


def test_l2_true_states_use_rho():
    geom = RobotGeometry()
    m = L2GainMetrics(H, geom, rho=3.0)
    # a constant lateral offset of 0.1 in ζ2 (the robot 0.1 m to the left), nothing else
    for k in range(11):
        fs = flat_state(_straight(k * H), geom.l)
        m.update((fs.x, 0.1, 0.0, 0.0), fs, (1.0, 0.0), (0.0,) * 4, (0.0, 0.0, 0.1, 0.0) + (0.0,) * 6)
    assert m.zz[1] == pytest.approx(H * 10 * 9.0 * 0.01)
    assert m.ww[1] == pytest.approx(0.0, abs=1e-20)   # the controller's x3 equals the true one


def test_timing_percentiles():
    t = TimingStats()
    t.rtt_us.extend(range(1, 101))
    s = t.summary(wall_s=2.0, steps=100)
    assert s["steps_per_s"] == 50.0
    assert s["rtt_us"]["max"] == 100.0 and s["rtt_us"]["p50"] == pytest.approx(50.5)
    assert s["rtt_us"]["p99"] == pytest.approx(99.01)
    assert s["lateness_us"] is None


def test_band_limited_noise_variance_is_power_over_sample_time():
    n = BandLimitedWhiteNoise([1e-4] * 4, 1e-3, 1e-3, seed=11)
    samples = np.array([n.sample(k) for k in range(100_000)])
    assert samples.var(axis=0) == pytest.approx([1e-4 / 1e-3] * 4, rel=0.03)
    assert np.abs(samples.mean(axis=0)).max() < 0.01
    corr = np.corrcoef(samples.T)
    assert np.abs(corr - np.eye(4)).max() < 0.02          # independent channels


def test_noise_repeats_exactly_for_a_seed_and_differs_across_seeds():
    a = BandLimitedWhiteNoise([1e-4] * 4, 1e-3, 1e-3, seed=3)
    b = BandLimitedWhiteNoise([1e-4] * 4, 1e-3, 1e-3, seed=3)
    c = BandLimitedWhiteNoise([1e-4] * 4, 1e-3, 1e-3, seed=4)
    sa = [a.sample(k) for k in range(10_000)]
    assert sa == [b.sample(k) for k in range(10_000)]
    assert sa != [c.sample(k) for k in range(10_000)]


def test_noise_is_held_for_its_sample_time():
    n = BandLimitedWhiteNoise([1e-4, 2e-4, 0.0, 1e-4], 2e-3, 1e-3, seed=5)
    s = [n.sample(k) for k in range(2000)]
    assert all(s[2 * j] == s[2 * j + 1] for j in range(1000))
    assert s[0] != s[2]
    arr = np.array(s[::2])
    assert arr[:, 2].max() == 0.0                                      # zero power: no noise
    assert arr.var(axis=0)[1] == pytest.approx(2e-4 / 2e-3, rel=0.15)


def test_gaussian_noise_std_and_make_noise():
    g = GaussianNoise([0.01, 0.02, 0.0, 0.0], seed=1)
    arr = np.array([g.sample(k) for k in range(50_000)])
    assert arr.std(axis=0)[:2] == pytest.approx([0.01, 0.02], rel=0.03)
    assert isinstance(make_noise({"kind": "none"}, H, 0), NoNoise)
    q = (1.0, 2.0, 3.0, 0.1)
    assert make_noise({"kind": "none"}, H, 0).apply(0, q) == q
