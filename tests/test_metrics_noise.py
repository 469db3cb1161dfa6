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


# -- block updates (the recorder's path) against the per-step ones -----------------------------

def _random_run(n: int, seed: int = 3):
    """Steps of a wobbly run around a sinusoid: true states, reference, commands, d, diagnostics."""
    rng = np.random.default_rng(seed)
    geom = RobotGeometry()
    steps = []
    for k in range(n):
        t = k * H
        s, c = math.sin(math.pi * t), math.cos(math.pi * t)
        ref = ReferenceSample(t, 1.0, 0.0, 0.0, s, math.pi * c, -math.pi ** 2 * s, -math.pi ** 3 * c)
        fs = flat_state(ref, geom.l)
        q = (fs.x + rng.normal(0, 0.1), fs.y + rng.normal(0, 0.1), fs.theta + rng.normal(0, 4.0),
             fs.phi + rng.normal(0, 0.2))
        v = (fs.v1 + rng.normal(0, 0.5), fs.v2 + rng.normal(0, 0.5))
        d = tuple(rng.normal(0, 0.1, 4).tolist())
        diag = tuple(rng.normal(0, 1.0, 10).tolist())
        steps.append((q, ref, fs, v, d, diag))
    return geom, steps


@pytest.mark.parametrize("block", [1, 7, 250, 1000])
def test_block_updates_are_bit_identical_to_per_step_updates(block):
    from controller_service.robot import flat_state_block
    from orchestration.metrics import tracking_errors_block

    geom, steps = _random_run(600)
    scalar_t, scalar_l2 = TrackingMetrics(H), L2GainMetrics(H, geom, rho=0.7)
    running = []
    for q, ref, fs, v, d, diag in steps:
        scalar_t.update(tracking_errors(q, fs), *v)
        scalar_l2.update(q, fs, v, d, diag)
        running.append((scalar_l2.zz[0], scalar_l2.ww[0], scalar_l2.zz[1], scalar_l2.ww[1]))

    block_t, block_l2 = TrackingMetrics(H), L2GainMetrics(H, geom, rho=0.7)
    columns = []
    for start in range(0, len(steps), block):
        part = steps[start:start + block]
        q = np.array([s[0] for s in part]).T
        ref = np.array([s[1] for s in part]).T
        v1, v2 = np.array([s[3] for s in part]).T
        d = np.array([s[4] for s in part]).T
        diag = np.array([s[5] for s in part]).T
        fs = flat_state_block(ref, geom.l)
        block_t.update_block(tracking_errors_block(q, fs), v1, v2)
        columns.append(np.array(block_l2.update_block(q, fs, v1, v2, d, diag)).T)
    assert block_t.summary() == scalar_t.summary()          # == on floats: bit for bit
    assert block_l2.zz == scalar_l2.zz and block_l2.ww == scalar_l2.ww
    assert np.array_equal(np.concatenate(columns), np.array(running))


def test_block_robot_formulas_match_the_scalar_ones_bit_for_bit():
    from controller_service.robot import flat_state_block, gamma1, gamma1_block, output_map, output_map_block, \
        wrap_angle, wrap_angle_block

    rng = np.random.default_rng(11)
    geom = RobotGeometry(l=0.7, delta=-0.2, phi_max=1.2)
    a = rng.uniform(-3, 3, (8, 2000))
    fs = flat_state_block(a, geom.l)
    om = output_map_block(*a[:4], geom)
    g = gamma1_block(a[2], a[3], a[4:8], geom)
    w = wrap_angle_block(a[0] * 7.0)
    for i in range(a.shape[1]):
        assert tuple(c[i] for c in fs) == flat_state(ReferenceSample(*a[:, i]), geom.l)
        assert tuple(c[i] for c in om) == output_map(*a[:4, i], geom)
        assert tuple(c[i] for c in g) == gamma1(a[2, i], a[3, i], tuple(a[4:8, i]), geom)
        assert w[i] == wrap_angle(a[0, i] * 7.0)


def test_wrap_angle_matches_the_branching_definition():
    from controller_service.robot import wrap_angle

    TWO_PI = 2.0 * math.pi

    def branching(angle):
        wrapped = math.fmod(angle + math.pi, TWO_PI)
        if wrapped <= 0.0:
            wrapped += TWO_PI
        return wrapped - math.pi

    values = [0.0, -0.0, math.pi, -math.pi, TWO_PI, -TWO_PI, 3 * math.pi, 1e-300, -1e-300, 1e9]
    values += np.random.default_rng(5).uniform(-50, 50, 5000).tolist()
    for angle in values:
        assert math.copysign(1.0, wrap_angle(angle)) == math.copysign(1.0, branching(angle))
        assert wrap_angle(angle) == branching(angle)


@pytest.mark.parametrize("hold", [1, 3, 7])
def test_a_block_of_noise_samples_is_the_samples_of_its_steps(hold):
    """samples(k0, n) (the step kernel's draw) equals sample(k) step by step, across the 4096-interval blocks."""
    from orchestration.injectors import _HeldGaussianNoise

    by_block, by_step = (_HeldGaussianNoise([0.1, 0.2, 0.3, 0.4], hold, 5) for _ in range(2))
    lengths = np.random.default_rng(0).integers(1, 3000, size=40)
    k = 0
    for n in map(int, lengths):
        expected = np.array([by_step.sample(j) for j in range(k, k + n)])
        assert np.array_equal(by_block.samples(k, n), expected), (k, n)
        k += n
    assert k > 4096 * hold   # the draws crossed blocks
