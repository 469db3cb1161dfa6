"""The controller FMU: the bench's own law as an FMI 2.0 / 3.0 co-simulation component.

Exported from a scenario (``wmr-cosim export controller``), it must pass FMPy's validation and,
fed a bench run's measured poses step by step, return that run's commands; its parameters are
the scenario's values, checked when initialization ends, and it steps only at its period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

import wmr_cosim
from orchestration.export import ExportError, export_controller
from orchestration.plant import fmi2_callbacks, release_fmi2_callbacks
from orchestration.scenario import load_scenario
from wmr_cosim.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
INPUTS = ("x", "y", "theta", "phi")


class ControllerSlave:
    """One instance of a controller FMU through FMPy's classes, FMI 2 or 3; the log kept."""

    def __init__(self, fmu: Path, start: dict | None = None) -> None:
        self.description = read_model_description(fmu)
        self.fmi = int(self.description.fmiVersion[0])
        self.vr = {v.name: v.valueReference for v in self.description.modelVariables}
        self.messages: list[str] = []
        cls = FMU2Slave if self.fmi == 2 else FMU3Slave
        self.slave = cls(guid=self.description.guid, unzipDirectory=extract(fmu),
                         modelIdentifier=self.description.coSimulation.modelIdentifier, instanceName="controller")
        self._log_key = None
        if self.fmi == 2:
            callbacks, self._log_key = fmi2_callbacks(lambda status, message: self.messages.append(message.decode()))
            self.slave.instantiate(callbacks=callbacks)
            self.slave.setupExperiment(startTime=0.0)
            self.slave.enterInitializationMode()
        else:
            self.slave.instantiate(
                logMessage=lambda env, status, category, message: self.messages.append(message.decode()))
            self.slave.enterInitializationMode(startTime=0.0)
        self._setter = self.slave.setReal if self.fmi == 2 else self.slave.setFloat64
        self._getter = self.slave.getReal if self.fmi == 2 else self.slave.getFloat64
        for name, value in (start or {}).items():
            self.set(name, value)

    def set(self, name: str, value: float) -> None:
        self._setter([self.vr[name]], [value])

    def get(self, *names: str) -> list[float]:
        return list(self._getter([self.vr[n] for n in names]))

    def initialize(self) -> None:
        self.slave.exitInitializationMode()

    def step(self, t: float, h: float, q) -> list[float]:
        self._setter([self.vr[n] for n in INPUTS], list(q))
        self.slave.doStep(t, h)
        return self.get("v1", "v2")

    def close(self, terminate: bool = True) -> None:
        if terminate:
            self.slave.terminate()
        self.slave.freeInstance()
        if self._log_key is not None:
            release_fmi2_callbacks(self._log_key)


@pytest.fixture(scope="module")
def bench_runs(tmp_path_factory):
    """In-process runs of paper C2 (the three laws) and the waypoint scenario, 3 s each: (scenario, CSV columns)."""
    from orchestration.recorders.timeseries import read_timeseries

    runs = {}
    for name, kinds in (("paper_c2.toml", ("hc", "fc", "ftc")), ("waypoints_s_curve.toml", ("hc", "fc"))):
        for kind in kinds:
            out = tmp_path_factory.mktemp(f"{name.split('.')[0]}-{kind}")
            result = wmr_cosim.run(ROOT / "scenarios" / name, link="inproc", out=out, figures=False,
                                   overrides={"controller.kind": kind, "simulation.duration": 3.0})
            runs[name, kind] = (result.scenario, read_timeseries(out / "timeseries.csv"))
    return runs


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("case", [("paper_c2.toml", "hc"), ("paper_c2.toml", "fc"), ("paper_c2.toml", "ftc"),
                                  ("waypoints_s_curve.toml", "hc"), ("waypoints_s_curve.toml", "fc")],
                         ids=lambda case: f"{case[0].split('.')[0]}-{case[1]}")
def test_fed_a_bench_runs_measurements_the_fmu_returns_its_commands(bench_runs, tmp_path, fmi, case):
    scenario, csv = bench_runs[case]
    fmu = export_controller(scenario, tmp_path / "controller.fmu", fmi_version=fmi)
    controller = ControllerSlave(fmu)
    controller.initialize()
    h = scenario.step
    measured = np.stack([csv[f"{name}_meas"] for name in INPUTS], axis=1)
    commands = np.array([controller.step(k * h, h, q) for k, q in enumerate(measured)])
    controller.close()
    expected = np.stack([csv["v1"], csv["v2"]], axis=1)
    assert np.max(np.abs(commands - expected) / np.maximum(np.abs(expected), 1e-300)) <= 1e-12
    assert np.array_equal(commands, expected)   # today: bit for bit


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_fmu_passes_fmpys_validation_and_names_its_variables_as_the_csv(tmp_path, fmi):
    from fmpy.validation import validate_fmu

    fmu = export_controller(load_scenario(ROOT / "scenarios" / "paper_c1.toml"), tmp_path / "hc.fmu", fmi_version=fmi)
    assert validate_fmu(str(fmu)) == []
    description = read_model_description(fmu)
    by_causality = {}
    for variable in description.modelVariables:
        by_causality.setdefault(variable.causality, []).append(variable.name)
    assert by_causality["input"] == list(INPUTS)
    assert by_causality["output"] == ["v1", "v2", "x1", "x2", "x3", "x4", "sigma_hat1", "sigma_hat2", "u1", "u2",
                                      "u21", "u22"]
    assert {"ko1", "beta2", "l", "delta", "phi_max", "h", "reference_amplitude", "reference_omega"} <= set(
        by_causality["parameter"])
    assert description.coSimulation.canHandleVariableCommunicationStepSize is False
    assert description.defaultExperiment.stepSize == "0.001" or float(description.defaultExperiment.stepSize) == 1e-3


def test_the_scenarios_values_are_the_start_values(tmp_path):
    scenario = load_scenario(ROOT / "scenarios" / "circle_disturbance_step.toml",
                             {"controller.gains.kp1": 77.0, "robot.delta": 0.25})
    description = read_model_description(export_controller(scenario, tmp_path / "c.fmu"))
    start = {v.name: float(v.start) for v in description.modelVariables if v.start is not None}
    assert start["kp1"] == 77.0 and start["delta"] == 0.25
    reference = scenario.reference().parameters()
    assert all(start[f"reference_{name}"] == value for name, value in reference.items())


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name, value, message", [
    ("ko1", -1.0, "ko1 = -1 is invalid: expected > 0"),
    ("phi_max", 2.0, "phi_max = 2 is invalid: expected in (0, pi/2)"),
    ("delta", 0.0, "delta = 0 is invalid: expected a non-zero look-ahead distance"),
])
def test_a_bad_parameter_is_refused_when_initialization_ends_naming_it(tmp_path, fmi, name, value, message):
    fmu = export_controller(load_scenario(ROOT / "scenarios" / "paper_c1.toml"), tmp_path / "hc.fmu", fmi_version=fmi)
    controller = ControllerSlave(fmu, start={name: value})
    with pytest.raises(FMICallException, match="ExitInitializationMode"):
        controller.initialize()
    controller.close(terminate=False)
    assert any(message in line for line in controller.messages), controller.messages


@pytest.mark.parametrize("fmi", [2, 3])
def test_another_step_size_is_refused_naming_both(tmp_path, fmi):
    fmu = export_controller(load_scenario(ROOT / "scenarios" / "paper_c1.toml"), tmp_path / "hc.fmu", fmi_version=fmi)
    controller = ControllerSlave(fmu)
    controller.initialize()
    with pytest.raises(FMICallException, match="DoStep"):
        controller.step(0.0, 2e-3, (-2.0, -1.0, 1.26, 0.0))
    controller.close(terminate=False)
    assert any("communicationStepSize = 0.002 is not the controller's period h = 0.001" in line
               for line in controller.messages), controller.messages


def test_a_user_law_is_refused_naming_it(tmp_path, capsys):
    with pytest.raises(ExportError, match=r"controller\.kind: got 'wmr_example_laws\.lookahead:LookAheadTracker', "
                                          r"expected a built-in law \(fc, ftc, hc\)"):
        export_controller(load_scenario(ROOT / "examples" / "laws" / "lookahead.toml"), tmp_path / "user.fmu")
    assert cli(["export", "controller", str(ROOT / "examples" / "laws" / "lookahead.toml"),
                "--out", str(tmp_path / "user.fmu")]) == 2
    assert "a user law is Python and cannot run inside an FMU" in capsys.readouterr().err
    assert not (tmp_path / "user.fmu").exists()


def test_the_command_line_writes_the_fmu(tmp_path, capsys):
    out = tmp_path / "deep" / "fc.fmu"
    assert cli(["export", "controller", str(ROOT / "scenarios" / "paper_c2.toml"), "--out", str(out),
                "--fmi-version", "3", "--set", "controller.kind=fc"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    description = read_model_description(out)
    assert description.fmiVersion == "3.0" and "ka1" in {v.name for v in description.modelVariables}
