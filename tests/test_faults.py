"""Fault injection: each fault of ``[faults]`` has its effect and the run still ends cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestration.links import InprocLink
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.scenario import ScenarioError, scenario_from_dict

ROOT = Path(__file__).resolve().parent.parent


def run(tmp_path, faults, duration=4.0, name="run"):
    scenario = scenario_from_dict({"simulation": {"duration": duration, "seed": 2}, "faults": faults})
    result = run_scenario(scenario, tmp_path / name, InprocLink())
    return result, read_timeseries(tmp_path / name / "timeseries.csv")


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    return run(tmp_path_factory.mktemp("base"), {})


@pytest.mark.parametrize("faults, counter, expected", [
    ({"measurement_drop": 0.2}, "measurement_drops", (600, 1000)),
    ({"command_drop": 0.2}, "command_drops", (600, 1000)),
    ({"measurement_delay": 0.01, "measurement_jitter": 0.005}, "measurement_delayed_steps", (3900, 4000)),
    ({"command_delay": 0.02}, "command_delayed_steps", (3999, 4000)),
    ({"freeze_start": 1.0, "freeze_end": 1.5}, "frozen_steps", (500, 500)),
    ({"burst_start": 1.0, "burst_end": 1.2, "burst_std": [0.2, 0.2, 0.05, 0.05]}, "burst_steps", (200, 200)),
])
def test_each_fault_has_its_effect_and_the_run_ends_cleanly(tmp_path, baseline, faults, counter, expected):
    result, series = run(tmp_path, faults)
    base_result, base_series = baseline
    assert result.status == "ok" and result.metrics["steps"] == 4000
    assert expected[0] <= result.metrics["faults"][counter] <= expected[1]
    assert base_result.metrics["faults"] is None
    # the fault changed the closed loop
    assert result.metrics["iae_paper"] != base_result.metrics["iae_paper"]
    assert not np.array_equal(series["v1"], base_series["v1"])
    m = json.loads((result.out_dir / "metrics.json").read_text())
    assert m["faults"][counter] == result.metrics["faults"][counter]


def test_faults_are_deterministic_for_a_seed(tmp_path):
    faults = {"measurement_drop": 0.1, "command_jitter": 0.003}
    a, _ = run(tmp_path, faults, name="a")
    b, _ = run(tmp_path, faults, name="b")
    assert a.metrics["iae_paper"] == b.metrics["iae_paper"] and a.metrics["faults"] == b.metrics["faults"]


def test_frozen_sensor_holds_the_measurement(tmp_path):
    result, series = run(tmp_path, {"freeze_start": 1.0, "freeze_end": 1.5})
    frozen = series["x_meas"][1000:1500]
    assert (frozen == frozen[0]).all() and series["x_meas"][1500] != frozen[0]
    assert (series["x"][1000:1500] != frozen[0]).any()      # the robot kept moving


def test_a_delayed_command_is_the_one_computed_earlier(tmp_path, baseline):
    result, series = run(tmp_path, {"command_delay": 0.005})
    # before the first delayed command arrives the plant holds v = 0
    assert (series["v1"][:5] == 0.0).all() and series["v1"][5] != 0.0


def test_injected_crash_in_process_ends_with_controller_lost(tmp_path):
    result, series = run(tmp_path, {"controller_crash_time": 1.0})
    assert result.status == "controller_lost" and result.exit_code == 3
    assert result.metrics["steps"] == 1000 and len(series["time"]) == 1000
    assert "injected controller crash" in result.metrics["message"]


def test_real_crash_of_the_embedded_service_ends_the_run_with_status_3(tmp_path):
    scenario = tmp_path / "crash.toml"
    scenario.write_text("[simulation]\nduration = 5.0\n[faults]\ncontroller_crash_time = 1.0\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(scenario), "--out", str(out),
                           "--no-figures"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] in ("controller_lost", "controller_timeout")
    assert 1000 <= m["steps"] <= 1001
    assert len(read_timeseries(out / "timeseries.csv")["time"]) == m["steps"]


@pytest.mark.parametrize("faults, match", [
    ({"measurement_drop": 1.5}, r"faults\.measurement_drop: got 1\.5, expected a number in \[0, 1\]"),
    ({"command_delay": -0.1}, r"faults\.command_delay: got -0\.1, expected a number >= 0"),
    ({"freeze_start": 1.0}, r"faults\.freeze_end: got None, expected a time in s, given together with faults\.freeze_start"),
    ({"burst_start": 2.0, "burst_end": 1.0}, r"faults\.burst_end: got 1\.0, expected a number > 2"),
    ({"burst_std": [1, 2]}, r"faults\.burst_std"),
    ({"crash": 1.0}, r"faults\.crash: got 1\.0, expected a known key"),
])
def test_bad_fault_values_are_refused(faults, match):
    with pytest.raises(ScenarioError, match=match):
        scenario_from_dict({"faults": faults})
