"""Tests of the H∞ design check (controller_service/design.py, spec §4 "H∞ design check")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller_service import design
from controller_service.design import (
    ChannelDesign, check_channel, check_design, closed_loop, hji_form_coefficients,
    hji_form_matrix, hji_margin, l2_gain, main, smallest_gamma,
)
from controller_service.laws.hinf import HInfGains

PAPER_CHANNELS = [(1, 700.0, 300.0), (2, 1200.0, 300.0)]
RHO, EPSILON = design.DEFAULT_RHO, design.DEFAULT_EPSILON


def max_singular_value_sweep(beta_mid: float, beta_inner: float, rho: float) -> float:
    """Peak over frequency of σ_max(C (jωI − A)⁻¹ B), by a dense log sweep refined locally."""
    system = closed_loop(beta_mid, beta_inner, rho)
    a, b, c = system.A, system.B, system.C

    def sigma_max(omegas: np.ndarray) -> np.ndarray:
        resolvent = 1j * omegas[:, None, None] * np.eye(2) - a
        response = c @ np.linalg.solve(resolvent, np.broadcast_to(b, resolvent.shape))
        return np.linalg.svd(response, compute_uv=False)[:, 0]

    omegas = np.concatenate([[0.0], np.geomspace(1e-4, 1e6, 20001)])
    values = sigma_max(omegas)
    best = int(np.argmax(values))
    low, high = omegas[max(best - 1, 0)], omegas[min(best + 1, len(omegas) - 1)]
    return float(max(values[best], sigma_max(np.linspace(low, high, 20001)).max()))


# --------------------------------------------------------------------------- paper's gains

@pytest.mark.parametrize("channel, beta_mid, beta_inner", PAPER_CHANNELS)
def test_paper_gains_stable_with_characteristic_polynomial_poles(channel, beta_mid, beta_inner):
    result = check_channel(beta_mid, beta_inner, gamma=design.DEFAULT_GAMMA, rho=RHO,
                           epsilon=EPSILON, channel=channel)
    expected = np.sort(np.roots([1.0, beta_inner / 2.0, beta_mid / 2.0]).real)[::-1]
    assert result.stable
    assert np.allclose(sorted((p.real for p in result.poles), reverse=True), expected, rtol=1e-9)
    assert all(abs(p.imag) < 1e-9 for p in result.poles)


def test_paper_channel1_poles_match_spec_values():
    # s² + 150 s + 350 → −2.3708 and −147.629. The spec prints "≈ −2.43 and −147.6"; the
    # slow pole there is 2.5 % off (the sum of the poles must be −150).
    result = check_channel(700.0, 300.0, gamma=design.DEFAULT_GAMMA, rho=RHO, epsilon=EPSILON)
    slow, fast = result.poles
    assert slow.real == pytest.approx(-2.3708, abs=1e-4)
    assert fast.real == pytest.approx(-147.6, abs=0.05)
    assert slow.real + fast.real == pytest.approx(-150.0)


@pytest.mark.parametrize("rho", [0.0, 1.0, 3.0])
@pytest.mark.parametrize("channel, beta_mid, beta_inner", PAPER_CHANNELS + [(1, 2.0, 0.5)])
def test_l2_gain_matches_frequency_sweep(channel, beta_mid, beta_inner, rho):
    exact = l2_gain(beta_mid, beta_inner, rho)
    assert exact == pytest.approx(max_singular_value_sweep(beta_mid, beta_inner, rho), rel=1e-6)


def test_l2_gain_uses_slycot_backend():
    import control
    pytest.importorskip("slycot")
    system = closed_loop(700.0, 300.0, 1.0)
    assert l2_gain(700.0, 300.0, 1.0) == pytest.approx(control.linfnorm(system)[0], rel=1e-12)
    assert l2_gain(700.0, 300.0, 1.0) == pytest.approx(control.norm(system, p="inf"), rel=1e-6)


@pytest.mark.parametrize("channel, beta_mid, beta_inner", PAPER_CHANNELS)
def test_paper_gains_certificate_holds_at_default_gamma(channel, beta_mid, beta_inner):
    result = check_channel(beta_mid, beta_inner, gamma=design.DEFAULT_GAMMA, rho=RHO,
                           epsilon=EPSILON, channel=channel)
    assert result.certificate_holds
    assert result.margin > 0.0
    assert result.reason == ""
    beta_outer = result.beta_outer_found
    assert beta_outer * beta_inner > beta_mid ** 2
    assert np.all(np.linalg.eigvalsh(hji_form_matrix(beta_outer, beta_mid, beta_inner,
                                                     gamma=result.gamma, rho=RHO, epsilon=EPSILON)) < 0)
    assert result.gamma_min is not None and result.gamma_min < design.DEFAULT_GAMMA


def test_paper_gains_reported_numbers():
    first, second = check_design(gamma=design.DEFAULT_GAMMA)
    assert first.l2_gain == pytest.approx(2.54529, rel=1e-5)
    assert second.l2_gain == pytest.approx(4.12978, rel=1e-5)
    assert first.gamma_min == pytest.approx(2.57909, rel=1e-5)
    assert second.gamma_min == pytest.approx(4.23776, rel=1e-5)


def test_main_paper_gains_exit_zero(capsys):
    assert main([]) == 0
    output = capsys.readouterr().out
    assert output.count("HOLDS") == 2
    assert "certificate holds on both channels" in output
    assert main(["--beta2", "700", "--beta3", "300", "--beta5", "1200", "--beta6", "300",
                 "--gamma", "5", "--rho", "1", "--epsilon", "0.01"]) == 0


def test_main_json_document(capsys):
    assert main(["--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["certificate_holds"] is True
    assert [channel["channel"] for channel in document["channels"]] == [1, 2]
    first = document["channels"][0]
    assert first["stable"] is True
    assert first["l2_gain"] == pytest.approx(l2_gain(700.0, 300.0, 1.0))
    assert first["gamma_min_at_least_l2_gain"] is True
    assert first["poles"][0][0] == pytest.approx(-2.3708, abs=1e-4)


def test_python_dash_m_entry_point():
    import subprocess
    import sys
    completed = subprocess.run([sys.executable, "-m", "controller_service.design", "--gamma", "1"],
                               capture_output=True, text=True, check=False)
    assert completed.returncode == 1
    assert "FAILS" in completed.stdout


# --------------------------------------------------------------------------- destabilizing gains

@pytest.mark.parametrize("beta_mid, beta_inner", [(700.0, -300.0), (-700.0, 300.0), (0.0, 300.0)])
def test_destabilizing_gains_fail(beta_mid, beta_inner):
    # With positive gains s² + (β_inner/2)s + β_mid/2 is always Hurwitz, so only non-positive
    # gains (refused by the CLI) destabilize the loop.
    result = check_channel(beta_mid, beta_inner, gamma=design.DEFAULT_GAMMA, rho=RHO, epsilon=EPSILON)
    assert not result.stable
    assert result.l2_gain == math.inf
    assert not result.certificate_holds
    assert "unstable" in result.reason


@pytest.mark.parametrize("option", ["--beta1", "--beta2", "--beta3", "--beta4", "--beta5", "--beta6",
                                    "--gamma", "--rho", "--epsilon", "--rho2", "--epsilon2"])
@pytest.mark.parametrize("value", ["-300", "0", "abc", "nan", "inf"])
def test_main_bad_argument_exit_two_naming_option(option, value, capsys):
    with pytest.raises(SystemExit) as raised:
        main([option, value])
    assert raised.value.code == 2
    assert f"argument {option}:" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": 0.0}, "gamma"), ({"gamma": -1.0}, "gamma"), ({"epsilon": 0.0}, "epsilon"),
    ({"rho": -1.0}, "rho"), ({"gamma": math.nan}, "gamma"),
])
def test_check_channel_refuses_bad_weights(kwargs, match):
    arguments = {"gamma": 5.0, "rho": 1.0, "epsilon": 0.01} | kwargs
    with pytest.raises(ValueError, match=match):
        check_channel(700.0, 300.0, **arguments)


def test_check_design_refuses_unknown_gain_name():
    with pytest.raises(ValueError, match="unknown name.*beta7"):
        check_design({"beta7": 1.0}, gamma=5.0)


# --------------------------------------------------------------------------- γ below the L2 gain

@pytest.mark.parametrize("channel, beta_mid, beta_inner", PAPER_CHANNELS)
def test_gamma_below_l2_gain_fails(channel, beta_mid, beta_inner, capsys):
    gain = l2_gain(beta_mid, beta_inner, RHO)
    gamma = 0.9 * gain
    result = check_channel(beta_mid, beta_inner, gamma=gamma, rho=RHO, epsilon=EPSILON, channel=channel)
    assert result.stable
    assert not result.certificate_holds
    assert result.margin < 0.0
    assert "not negative definite" in result.reason
    assert main(["--gamma", repr(gamma)]) == 1
    assert "FAILS" in capsys.readouterr().out


# --------------------------------------------------------------------------- derivation check

def hji_left_side(x: np.ndarray, p: np.ndarray, *, gamma: float, rho: float, epsilon: float) -> float:
    """∂V/∂x f + γ² α1ᵀα1 − α2ᵀα2 + h1ᵀh1 + F at x for V = ½ xᵀPx, built from the definitions."""
    grad_v = p @ x                                   # (∂V/∂x)ᵀ
    f = np.array([x[1], 0.0])
    g1 = np.eye(2)                                   # first two columns of g11 (w2, ẽ21)
    g2 = np.array([0.0, 1.0])
    alpha1 = g1.T @ grad_v / (2.0 * gamma ** 2)
    alpha2 = -(g2 @ grad_v) / 2.0
    h1_squared = rho ** 2 * (x @ x)
    f_term = epsilon * (x @ x)
    return float(grad_v @ f + gamma ** 2 * alpha1 @ alpha1 - alpha2 ** 2 + h1_squared + f_term)


@pytest.mark.parametrize("seed", range(5))
def test_hji_quadratic_form_matches_definition(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        beta_outer, beta_mid, beta_inner = rng.uniform(-2000.0, 2000.0, size=3)
        gamma = rng.uniform(0.1, 20.0)
        rho = rng.uniform(0.0, 5.0)
        epsilon = rng.uniform(1e-3, 1.0)
        p = np.array([[beta_outer, beta_mid], [beta_mid, beta_inner]])
        c11, c22, c12 = hji_form_coefficients(beta_outer, beta_mid, beta_inner,
                                              gamma=gamma, rho=rho, epsilon=epsilon)
        matrix = hji_form_matrix(beta_outer, beta_mid, beta_inner, gamma=gamma, rho=rho, epsilon=epsilon)
        for x in rng.normal(size=(4, 2)) * rng.uniform(0.01, 10.0):
            expected = hji_left_side(x, p, gamma=gamma, rho=rho, epsilon=epsilon)
            form = c11 * x[0] ** 2 + c22 * x[1] ** 2 + c12 * x[0] * x[1]
            scale = max(1.0, abs(expected), float(np.abs(p).max() ** 2 * (x @ x)))
            assert form == pytest.approx(expected, abs=1e-12 * scale)
            assert float(x @ matrix @ x) == pytest.approx(expected, abs=1e-12 * scale)


@pytest.mark.parametrize("seed", range(3))
def test_margin_sign_matches_sylvester_conditions(seed):
    rng = np.random.default_rng(100 + seed)
    for _ in range(200):
        beta_outer, beta_mid, beta_inner = rng.uniform(0.0, 3000.0, size=3)
        kwargs = {"gamma": rng.uniform(0.5, 10.0), "rho": 1.0, "epsilon": 0.01}
        c11, c22, c12 = hji_form_coefficients(beta_outer, beta_mid, beta_inner, **kwargs)
        negative_definite = c11 < 0 and c22 < 0 and 4 * c11 * c22 - c12 ** 2 > 0
        margin = hji_margin(beta_outer, beta_mid, beta_inner, **kwargs)
        if abs(margin) > 1e-6:
            assert (margin > 0) == negative_definite
        eigenvalues = np.linalg.eigvalsh(hji_form_matrix(beta_outer, beta_mid, beta_inner, **kwargs))
        assert margin == pytest.approx(-eigenvalues.max(), abs=1e-9 * max(1.0, np.abs(eigenvalues).max()))


def test_best_beta_outer_beats_brute_force_grid():
    beta_mid, beta_inner, gamma = 700.0, 300.0, 5.0
    found, margin = design.best_beta_outer(beta_mid, beta_inner, gamma=gamma, rho=RHO, epsilon=EPSILON)
    lower = beta_mid ** 2 / beta_inner
    grid = lower + np.geomspace(1e-6, 1e8, 50001)
    brute = max(hji_margin(b, beta_mid, beta_inner, gamma=gamma, rho=RHO, epsilon=EPSILON) for b in grid)
    assert margin >= brute - 1e-9 * abs(brute)
    assert found > lower


# --------------------------------------------------------------------------- smallest γ

@pytest.mark.parametrize("channel, beta_mid, beta_inner, rho, epsilon", [
    (1, 700.0, 300.0, 1.0, 0.01), (2, 1200.0, 300.0, 1.0, 0.01),
    (1, 700.0, 300.0, 3.0, 0.5), (1, 2.0, 10.0, 0.5, 0.01), (2, 50.0, 20.0, 1.0, 0.1),
])
def test_smallest_gamma_brackets_certificate(channel, beta_mid, beta_inner, rho, epsilon):
    result = check_channel(beta_mid, beta_inner, gamma=1.0, rho=rho, epsilon=epsilon, channel=channel)
    gamma_min = result.gamma_min
    assert gamma_min is not None
    assert gamma_min >= result.l2_gain
    assert result.gamma_min_consistent is True
    above = check_channel(beta_mid, beta_inner, gamma=gamma_min * (1 + 1e-5), rho=rho,
                          epsilon=epsilon, channel=channel)
    below = check_channel(beta_mid, beta_inner, gamma=gamma_min * (1 - 1e-5), rho=rho,
                          epsilon=epsilon, channel=channel)
    assert above.certificate_holds
    assert not below.certificate_holds


def test_smallest_gamma_none_when_certificate_never_holds():
    # β_mid large against β_inner: c22 ≈ β_mid − β_inner²/4 + … > 0 for every γ.
    assert smallest_gamma(1000.0, 10.0, rho=1.0, epsilon=0.01) is None
    result = check_channel(1000.0, 10.0, gamma=1e3, rho=1.0, epsilon=0.01)
    assert result.stable and not result.certificate_holds and result.gamma_min is None


def test_smallest_gamma_with_given_beta_outer_is_not_below_searched_one():
    searched = smallest_gamma(700.0, 300.0, rho=RHO, epsilon=EPSILON)
    fixed = smallest_gamma(700.0, 300.0, rho=RHO, epsilon=EPSILON, beta_outer=1749.6857)
    assert fixed is not None and fixed >= searched * (1 - 1e-6)


# --------------------------------------------------------------------------- given β1 / β4

@pytest.mark.parametrize("option, name", [("--beta1", "beta1"), ("--beta4", "beta4")])
def test_given_beta_outer_not_positive_definite_fails_with_message(option, name, capsys):
    assert main([option, "100"]) == 1
    output = capsys.readouterr().out
    assert f"P = [[{name}," in output and "is not positive definite" in output


def test_check_channel_given_beta_outer_not_positive_definite():
    result = check_channel(700.0, 300.0, gamma=5.0, rho=RHO, epsilon=EPSILON, beta_outer=1000.0)
    assert not result.certificate_holds
    assert result.beta_outer_found == 1000.0
    assert result.gamma_min is None
    assert "not positive definite" in result.reason


def test_given_beta_outer_that_works_holds(capsys):
    assert main(["--beta1", "1749.6857", "--beta4", "4999.66"]) == 0
    assert "(given)" in capsys.readouterr().out


def test_check_design_accepts_gains_dataclass_and_mapping():
    from_mapping = check_design({"beta2": 700.0, "beta3": 300.0, "ko1": 50.0}, gamma=5.0)
    from_dataclass = check_design(HInfGains(), gamma=5.0)
    assert all(isinstance(result, ChannelDesign) for result in from_mapping)
    assert [r.certificate_holds for r in from_mapping] == [r.certificate_holds for r in from_dataclass]
    assert from_mapping[0].l2_gain == from_dataclass[0].l2_gain


def test_rho2_epsilon2_default_to_rho_epsilon():
    first, second = check_design(gamma=5.0, rho=2.0, epsilon=0.1)
    assert (second.rho, second.epsilon) == (2.0, 0.1)
    _, separate = check_design(gamma=5.0, rho=2.0, epsilon=0.1, rho2=0.5, epsilon2=0.2)
    assert (separate.rho, separate.epsilon) == (0.5, 0.2)
    assert first.rho == 2.0


@pytest.mark.parametrize("argv, code", [([], 0), (["--gamma", "1"], 1), (["--beta2", "oops"], 2)])
def test_wmr_cosim_design_subcommand_exit_status(argv, code):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "design", *argv], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == code, proc.stdout + proc.stderr
    if code < 2:
        assert "L2 gain" in proc.stdout
    else:
        assert "--beta2" in proc.stderr
