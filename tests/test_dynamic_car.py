"""The second built-in plant, dynamic_car: actuator lags and lateral slip (docs/plant.md).

Checked against the closed forms of its parts (a first-order lag's step response, the slip's
steady state), against scipy's solve_ivp on the documented equations, against the wmr model in
its kinematic limit, FMI 2 against FMI 3, and through a scenario (plant.model).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

import plant_fmu
from wmr_cosim.cli import main as cli_main
from orchestration.links import InprocLink
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.plant import FmuPlant, PlantError
from orchestration.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

pytestmark = pytest.mark.usefixtures("private_fmu_cache")


def _car(fmi: int = 2, **parameters: float) -> FmuPlant:
    return FmuPlant(fmu_path=plant_fmu.fmu_path(fmi, model="dynamic_car"), parameters=parameters)


@pytest.mark.parametrize("fmi", (2, 3))
def test_the_fmu_validates_and_maps_onto_the_bench_by_its_names(fmi):
    path = plant_fmu.fmu_path(fmi, model="dynamic_car")
    assert path.name == "DynamicCar.fmu" and validate_fmu(str(path)) == []
    with _car(fmi) as car:
        assert set(car.variables) == {"v1", "v2", "x", "y", "theta", "phi", "d1_ext", "d2_ext", "d3_ext", "d4_ext"}
        assert car.outputs() == (-2.0, -1.0, math.atan(math.pi), 0.0, 0.0, 0.0, 0.0, 0.0)


def test_drive_and_steering_follow_first_order_lags():
    tau_v, tau_w = 0.05, 0.08
    with _car(tau_v=tau_v, tau_w=tau_w, phi_max=1.4) as car:
        for _ in range(50):                       # t = tau_v
            car.step(1.0, 0.2)
        speed, rate = car.read("speed", "steering_rate")
    # RK4 at h = tau/50: a global error of ~5e-10 on the exact 1 - exp(-t/tau)
    assert speed == pytest.approx(1.0 - math.exp(-1.0), abs=2e-9)
    assert rate == pytest.approx(0.2 * (1.0 - math.exp(-0.05 / tau_w)), abs=2e-9)


def test_lateral_slip_settles_at_minus_k_slip_u_squared_r():
    k_slip, l, phi = 0.02, 0.5, 0.3
    with _car(k_slip=k_slip, l=l, phi0=phi) as car:
        for _ in range(4000):                     # 4 s: 40 lag and slip time constants
            car.step(1.5, 0.0)
        (slip,) = car.read("slip")
    r = 1.5 * math.tan(phi) / l
    assert slip == pytest.approx(-k_slip * 1.5 ** 2 * r, rel=1e-9)


def _oracle(t, q, v1, v2, p):
    """The equations of docs/plant.md (dynamic_car), for solve_ivp."""
    x, y, theta, phi, u, w, s = q
    r = u * math.tan(phi) / p["l"]
    return [u * math.cos(theta) - s * math.sin(theta), u * math.sin(theta) + s * math.cos(theta), r, w,
            (v1 - u) / p["tau_v"], (v2 - w) / p["tau_w"], (-p["k_slip"] * u * u * r - s) / p["tau_slip"]]


def test_the_fmu_integrates_the_documented_equations():
    p = {"l": 0.5, "tau_v": 0.05, "tau_w": 0.05, "k_slip": 0.01, "tau_slip": 0.1}
    h, n = 1e-3, 3000
    q = np.array([-2.0, -1.0, math.atan(math.pi), 0.0, 0.0, 0.0, 0.0])
    worst = 0.0
    with _car(**p) as car:
        for k in range(n):
            v1, v2 = 1.0 + 0.5 * math.sin(k * h), 0.4 * math.cos(2 * k * h)
            out = car.step(v1, v2)
            q = solve_ivp(_oracle, (k * h, (k + 1) * h), q, args=(v1, v2, p), method="DOP853",
                          rtol=1e-12, atol=1e-12).y[:, -1]
            worst = max(worst, float(np.max(np.abs(np.array(out[:4]) - q[:4]))))
    assert worst < 1e-8


def test_fmi2_and_fmi3_builds_are_bit_identical():
    runs = []
    for fmi in (2, 3):
        with _car(fmi) as car:
            runs.append([car.step(1.0 + 0.1 * math.sin(k * 1e-3), 0.3) for k in range(2000)])
    assert runs[0] == runs[1]


@pytest.mark.parametrize(("parameter", "value", "message"), [
    ("tau_v", 0.0005, r"tau_v = 0\.0005 is invalid: must be >= h_int = 0\.001"),
    ("tau_w", 0.0, r"tau_w = 0 is invalid: must be >= h_int = 0\.001"),
    ("tau_slip", -1.0, r"tau_slip = -1 is invalid: must be >= h_int = 0\.001"),
    ("k_slip", -0.1, r"k_slip = -0\.1 is invalid: must be >= 0"),
    ("l", 0.0, r"l = 0 is invalid: the wheelbase must be > 0"),
])
def test_bad_parameters_are_refused_by_name(parameter, value, message):
    with pytest.raises(PlantError, match=message):
        _car(**{parameter: value})


def test_in_its_kinematic_limit_it_tracks_like_the_wmr_model():
    limit = {"plant.model": "dynamic_car", "plant.start": {"tau_v": 1e-3, "tau_w": 1e-3, "k_slip": 0.0,
                                                          "tau_slip": 1e-3}}
    kinematic = run_scenario(load_scenario(SCENARIOS / "paper_c1.toml"), None, InprocLink()).metrics
    car = run_scenario(load_scenario(SCENARIOS / "paper_c1.toml", limit), None, InprocLink()).metrics
    assert car["status"] == kinematic["status"] == "ok"
    for channel in ("x", "y", "theta", "phi"):
        assert car["iae"][channel] == pytest.approx(kinematic["iae"][channel], rel=0.06), channel
    assert car["model"]["plant"]["model"] == "dynamic_car"


def test_the_unmodeled_dynamics_scenario_runs_hc_against_it(tmp_path):
    out = tmp_path / "unmodeled"
    assert cli_main(["run", str(SCENARIOS / "unmodeled_dynamics.toml"), "--out", str(out), "--link", "inproc",
                     "--set", "simulation.duration=4", "--no-figures"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "ok" and metrics["controller"] == "hc"
    assert metrics["model"]["plant"]["parameters"]["tau_v"] == 0.05
    assert metrics["model"]["controller"]["l"] == 0.5


def test_a_disturbance_profile_reaches_it_through_d_ext_sampled_each_step(tmp_path):
    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"plant.model": "dynamic_car", "simulation.duration": 0.5})
    result = run_scenario(scenario, tmp_path, InprocLink())
    assert result.status == "ok"
    assert result.metrics["model"]["plant"]["disturbance_profile"] == "bench_d_ext"
    ts = read_timeseries(tmp_path / "timeseries.csv")
    t_prev = ts["time"][1:] - 1e-3      # row k shows the d_ext held over the step before it
    assert np.allclose(ts["d1"][1:], 0.1 + 0.1 * np.sin(2 * t_prev), atol=1e-12)
    assert np.allclose(ts["d2"][1:], -0.1 - 0.1 * np.cos(2 * t_prev), atol=1e-12)
    assert np.all(ts["d3"][1:] == 0.1) and np.all(ts["d4"][1:] == -0.1)
    assert ts["d1"][0] == 0.0


def test_the_shipped_actuator_lag_sweep_pairs_each_tau_with_the_three_laws():
    from orchestration.campaigns import load_sweep, resolve_runs

    runs = resolve_runs(load_sweep(SCENARIOS / "sweeps" / "actuator_lag.toml"))
    assert len(runs) == 18
    pairs = {(r.data["plant"]["start"]["tau_v"], r.data["plant"]["start"]["tau_w"], r.data["controller"]["kind"])
             for r in runs}
    taus = (0.001, 0.01, 0.02, 0.05, 0.1, 0.2)
    assert pairs == {(tau, tau, kind) for tau in taus for kind in ("hc", "fc", "ftc")}
    assert {r.data["plant"]["model"] for r in runs} == {"dynamic_car"}
