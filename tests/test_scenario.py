"""Scenario files: defaults, every shipped scenario, overrides, and each kind of error."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from wmr_cosim.cli import main as cli_main
from orchestration.scenario import (DEFAULTS, PAPER_DISTURBANCE, ScenarioError, load_scenario, parse_override,
                                    scenario_from_dict)

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_the_spec_defaults():
    s = scenario_from_dict({})
    assert s.n_steps == 20_000 and s.step == 1e-3
    assert (s.geometry.l, s.geometry.delta, s.geometry.phi_max) == (0.5, 0.3, 1.45)
    assert s.initial_state() == (-2.0, -1.0, math.atan(math.pi), 0.0)
    assert s.controller_kind == "hc" and s.mode == "lockstep"


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_scenario_validates(path):
    s = load_scenario(path)
    assert s.n_steps > 0


def test_paper_c2_has_the_paper_disturbance_and_noise():
    s = load_scenario(SCENARIOS / "paper_c2.toml")
    assert s.disturbance_profiles() == PAPER_DISTURBANCE
    assert s.data["noise"]["kind"] == "band_limited"
    assert s.data["noise"]["power"] == [1e-4] * 4
    d2 = PAPER_DISTURBANCE["d2"]
    t = 0.37   # the d2 profile is −0.1 − 0.1 cos 2t
    assert d2["bias"] + d2["amp"] * math.sin(d2["omega"] * t + d2["phase"]) == pytest.approx(-0.1 - 0.1 * math.cos(2 * t))


def test_overrides_use_dotted_keys_and_toml_values():
    s = load_scenario(SCENARIOS / "paper_c1.toml", dict(map(parse_override, [
        "controller.kind=fc", "simulation.duration=5", "controller.gains.kp1=100", "robot.l=0.6"])))
    assert s.controller_kind == "fc" and s.n_steps == 5000
    assert s.gains == {"kp1": 100} and s.geometry.l == 0.6


def test_resolved_scenario_round_trips_through_toml(tmp_path):
    s = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.seed": 9})
    again = load_scenario(write(tmp_path, s.to_toml()))
    assert again.data == s.data


@pytest.mark.parametrize("text, match", [
    ("[simulation]\nstpe = 1\n", r"s\.toml: simulation\.stpe: got 1, expected a known key"),
    ("[simulaton]\n", r"s\.toml: simulaton: got a table, expected a known key"),
    ("[simulation]\nduration = 'long'\n", r"simulation\.duration: got 'long', expected a number > 0"),
    ("[simulation]\nduration = -1.0\n", r"simulation\.duration: got -1\.0, expected a number > 0"),
    ("[simulation]\nstep = 0.0\n", r"simulation\.step: got 0\.0, expected a number in \(0, 1\)"),
    ("[simulation]\nduration = 1.0005\n", r"simulation\.duration: got 1\.0005, expected a whole multiple"),
    ("[simulation]\nmode = 'fast'\n", r"simulation\.mode: got 'fast', expected one of 'lockstep', 'realtime'"),
    ("[simulation]\nseed = 1.5\n", r"simulation\.seed: got 1\.5, expected an integer"),
    ("[simulation]\nseed = -1\n", r"simulation\.seed: got -1, expected an integer"),
    ("[robot]\nl = 0\n", r"robot\.l: got 0, expected a number > 0"),
    ("[robot]\ndelta = 0.0\n", r"robot\.delta: got 0\.0, expected a non-zero"),
    ("[robot]\nphi_max = 2.0\n", r"robot\.phi_max: got 2\.0, expected a number in \(0, 1\.5708"),
    ("[robot]\nphi0 = 1.5\n", r"robot\.phi0: got 1\.5, expected \|phi0\| <= robot\.phi_max"),
    ("[controller]\nkind = 'pid'\n", r"controller\.kind: got 'pid', expected one of 'hc', 'fc', 'ftc'"),
    ("[controller.gains]\nbeta2 = -700\n", r"controller\.gains\.beta2: got -700\.0, expected > 0"),
    ("[controller.gains]\nbeta9 = 1\n", r"controller\.gains\.beta9: unknown gain for hc"),
    ("[controller]\nkind = 'fc'\n[controller.gains]\nkp1 = 5000\n", r"controller\.gains\.ka1.*not Hurwitz"),
    ("[reference]\nkind = 'spiral'\n", r"reference\.kind: got 'spiral', expected one of"),
    ("[reference]\namplitude = 3.0\n", r"reference: steering phi_d = .* exceeds robot\.phi_max"),
    ("[reference]\nradius = 3.0\n", r"reference\.radius"),
    ("[disturbance]\nkind = 'wind'\n", r"disturbance\.kind: got 'wind', expected one of"),
    ("[disturbance]\nkind = 'sinusoid'\nd1 = {bias = 0.1, freq = 2}\n", r"disturbance\.d1\.freq: got 2"),
    ("[disturbance]\nstep_value = [1, 2]\n", r"disturbance\.step_value: got \[1, 2\], expected a list of 4"),
    ("[disturbance]\nstep_time = -1.0\n", r"disturbance\.step_time: got -1\.0, expected a time >= 0"),
    ("[noise]\nkind = 'pink'\n", r"noise\.kind: got 'pink'"),
    ("[noise]\npower = -1e-4\n", r"noise\.power: got -0\.0001, expected values >= 0"),
    ("[noise]\nsample_time = 0.0015\n", r"noise\.sample_time: got 0\.0015, expected a whole multiple"),
    ("[noise]\nstd = [0.1, 0.1]\n", r"noise\.std: got \[0\.1, 0\.1\], expected a number or a list of 4"),
    ("[metrics]\ngamma = 0\n", r"metrics\.gamma: got 0, expected a number > 0"),
    ("[controller]\nkind = 'ftc'\n[reference]\nkind = 'circle'\n", r"controller\.kind: got 'ftc', expected a reference with dx_d/dt > 0"),
    ("simulation = 3\n", r"simulation: got 3, expected a table"),
    ("[simulation\n", r"file: got 'invalid TOML', expected valid TOML"),
])
def test_scenario_errors_name_file_key_value_and_expectation(tmp_path, text, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(write(tmp_path, text))


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(ScenarioError, match=r"nothere\.toml: file: .* expected a readable TOML file"):
        load_scenario(tmp_path / "nothere.toml")


def test_missing_waypoint_file_names_it(tmp_path):
    with pytest.raises(ScenarioError, match=r"gone\.csv"):
        load_scenario(write(tmp_path, "[reference]\nkind = 'waypoints'\nfile = 'gone.csv'\n"))


@pytest.mark.parametrize("argv, match", [
    (["--set", "simulation.step=-1"], r"simulation\.step: got -1, expected a number in \(0, 1\)"),
    (["--set", "controller.kind=mpc"], r"controller\.kind: got 'mpc'"),
    (["--set", "nonsense"], r"--set: nonsense: got 'nonsense', expected key=value"),
])
def test_cli_refuses_bad_values_with_status_2_before_running(tmp_path, capsys, argv, match):
    out = tmp_path / "out"
    code = cli_main(["run", str(SCENARIOS / "paper_c1.toml"), "--out", str(out), "--link", "inproc", *argv])
    assert code == 2
    assert re.search(match, capsys.readouterr().err)
    assert not out.exists()     # nothing ran


@pytest.mark.parametrize("argv", [["--seed", "-3"], ["--mode", "sometimes"], ["--connect", "not-an-endpoint"]])
def test_cli_argument_errors_exit_2(tmp_path, argv):
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIOS / "paper_c1.toml"),
                           "--out", str(tmp_path / "o"), *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    assert argv[0] in proc.stderr


def test_validate_command_prints_the_resolved_scenario(capsys):
    assert cli_main(["validate", str(SCENARIOS / "paper_c2.toml"), "--print", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    assert "seed = 4" in out and 'kind = "band_limited"' in out


def test_defaults_live_in_one_table():
    # the spec §9 defaults are in DEFAULTS and nowhere else in the scenario layer
    assert DEFAULTS["robot"]["phi_max"] == 1.45 and DEFAULTS["robot"]["delta"] == 0.3
