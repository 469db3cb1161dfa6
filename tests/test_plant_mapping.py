"""Bring your own plant FMU: the [plant] table, its checks, every link and a sweep with a foreign FMU.

The foreign FMU is tests/fmus/kinematic_car: hand-written C and modelDescription.xml, other
variable names, compiled here with gcc (tests/_foreign_fmu.py), never by plant_fmu's build.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

import plant_fmu
from wmr_cosim.cli import main as cli_main
from orchestration.recorders.timeseries import COLUMNS, read_timeseries
from orchestration.scenario import ScenarioError, load_scenario
from orchestration.campaigns import run_sweep

from _foreign_fmu import KINEMATIC_CAR_VARIABLES, SOURCE, build_kinematic_car

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

pytestmark = pytest.mark.usefixtures("private_fmu_cache")

#: The scenario's [plant] for the foreign FMU, relative to the scenario file.
MAPPED_PLANT = """
[plant]
fmu = "models/KinematicCar.fmu"
[plant.variables]
""" + "\n".join(f'{role} = "{name}"' for role, name in KINEMATIC_CAR_VARIABLES.items()) + "\n"

C1 = SCENARIOS / "paper_c1.toml"


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """A user's folder: models/KinematicCar.fmu and c1_car.toml (paper C1 on the foreign FMU)."""
    root = tmp_path_factory.mktemp("lab")
    build_kinematic_car(root / "models")
    text = C1.read_text(encoding="utf-8") + MAPPED_PLANT
    (root / "c1_car.toml").write_text(text, encoding="utf-8")
    return root


def _scenario_text(plant: str, extra: str = "") -> str:
    return C1.read_text(encoding="utf-8") + extra + plant


def _write(root: Path, text: str, name: str = "s.toml") -> Path:
    path = root / name
    path.write_text(text, encoding="utf-8")
    return path


def _variables_without(*roles: str, **changes: str) -> str:
    mapping = {r: n for r, n in KINEMATIC_CAR_VARIABLES.items() if r not in roles} | changes
    return "\n".join(f'{role} = "{name}"' for role, name in mapping.items())


def _plant_with(variables: str, fmu: str = "models/KinematicCar.fmu", start: str = "") -> str:
    return f'\n[plant]\nfmu = "{fmu}"\n[plant.variables]\n{variables}\n' + (f"[plant.start]\n{start}\n" if start else "")


def _rewritten_fmu(lab: Path, name: str, edit) -> str:
    """A copy of the foreign FMU with its modelDescription.xml passed through ``edit``."""
    text = edit((SOURCE / "modelDescription.xml").read_text(encoding="utf-8"))
    build_kinematic_car(lab / "variants", description=text, name=name)
    return f"variants/{name}"


def _zip_without_binaries(lab: Path) -> str:
    path = lab / "variants" / "NoBinary.fmu"
    path.parent.mkdir(exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        archive.write(SOURCE / "modelDescription.xml", "modelDescription.xml")
    return "variants/NoBinary.fmu"


def _zip_without_description(lab: Path) -> str:
    path = lab / "variants" / "Empty.fmu"
    path.parent.mkdir(exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "not an FMU")
    return "variants/Empty.fmu"


def _not_a_zip(lab: Path) -> str:
    path = lab / "variants" / "Text.fmu"
    path.parent.mkdir(exist_ok=True)
    path.write_text("plain text", encoding="utf-8")
    return "variants/Text.fmu"


def _fmi3_fixed_step(lab: Path) -> str:
    """The built-in FMI 3 WMR.fmu, its description declaring fixedInternalStepSize = 0.002."""
    source = plant_fmu.fmu_path(3)
    path = lab / "variants" / "WMR3fixed.fmu"
    path.parent.mkdir(exist_ok=True)
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(path, "w") as new:
        for item in old.namelist():
            data = old.read(item)
            if item == "modelDescription.xml":
                data = data.replace(b'canHandleVariableCommunicationStepSize="true"',
                                    b'canHandleVariableCommunicationStepSize="true" fixedInternalStepSize="0.002"')
            new.writestr(item, data)
    return "variants/WMR3fixed.fmu"


# Each case: (the scenario's [plant] and extra keys, built from the lab) -> the message expected.
REFUSALS = {
    "missing-file": (lambda lab: _plant_with(_variables_without(), fmu="models/Nope.fmu"),
                     r"plant\.fmu: got '.*models/Nope\.fmu', expected an existing FMU file"),
    "not-a-zip": (lambda lab: _plant_with(_variables_without(), fmu=_not_a_zip(lab)),
                  r"plant\.fmu: got '.*Text\.fmu', expected an FMU \(a zip archive\)"),
    "no-model-description": (lambda lab: _plant_with(_variables_without(), fmu=_zip_without_description(lab)),
                             r"plant\.fmu: got '.*Empty\.fmu', expected an FMU \(a zip archive with modelDescription\.xml"),
    "fmi-1": (lambda lab: _plant_with(_variables_without(), fmu=_rewritten_fmu(
        lab, "Fmi1.fmu", lambda t: t.replace('fmiVersion="2.0"', 'fmiVersion="1.0"'))),
              r"plant\.fmu: got '.*Fmi1\.fmu', expected (an FMU of FMI 2\.0 or 3\.0|a readable modelDescription)"),
    "model-exchange-only": (lambda lab: _plant_with(_variables_without(), fmu=_rewritten_fmu(
        lab, "MeOnly.fmu", lambda t: re.sub(r"<CoSimulation[^>]*/>", '<ModelExchange modelIdentifier="KinematicCar"/>', t))),
                            r"plant\.fmu: got '.*MeOnly\.fmu', expected a co-simulation FMU"),
    "no-binary": (lambda lab: _plant_with(_variables_without(), fmu=_zip_without_binaries(lab)),
                  r"plant\.fmu: got '.*NoBinary\.fmu', expected an FMU with a binary for this platform "
                  r"\(binaries/linux64/KinematicCar\.so is missing\)"),
    "unknown-role": (lambda lab: _plant_with(_variables_without() + '\nspeed_limit = "steer_max"'),
                     r"plant\.variables\.speed_limit: got 'steer_max', expected a bench role \(one of: v1, v2"),
    "unknown-name": (lambda lab: _plant_with(_variables_without(theta="heading")),
                     r"plant\.variables\.theta: got 'heading', expected the output that is theta of FMU "
                     r"KinematicCar\.fmu, which has no variable 'heading' \(outputs: 'px', 'py', 'steer', 'yaw'\)"),
    "wrong-causality": (lambda lab: _plant_with(_variables_without(x="speed")),
                        r"plant\.variables\.x: got 'speed', expected the output that is x of FMU KinematicCar\.fmu: "
                        r"'speed' has causality 'input', expected 'output'"),
    "parameter-as-input": (lambda lab: _plant_with(_variables_without(v1="wheelbase", l="steer_max", phi_max="yaw0",
                                                                      theta0="py0", y0="px0", x0="steer0"),),
                           r"plant\.variables\.v1: got 'wheelbase', expected the input that is v1 .*"
                           r"'wheelbase' has causality 'parameter', expected 'input'"),
    "wrong-type": (lambda lab: _plant_with(_variables_without(l="substeps")),
                   r"plant\.variables\.l: got 'substeps', expected the parameter that is l of FMU KinematicCar\.fmu "
                   r"of type Real: 'substeps' is Integer"),
    "missing-required-role": (lambda lab: _plant_with(_variables_without("theta")),
                              r"plant\.variables\.theta: got no mapping, expected the name of the output of FMU "
                              r"KinematicCar\.fmu that is theta \(a required role; outputs: 'px', 'py', 'steer', 'yaw'\)"),
    "two-roles-one-name": (lambda lab: _plant_with(_variables_without(y="px")),
                           r"plant\.variables\.y: got 'px', expected a variable no other role maps "
                           r"\(plant\.variables\.x maps it too\)"),
    "start-unknown": (lambda lab: _plant_with(_variables_without(), start='"tire.stiffness" = 8.0e4'),
                      r"plant\.start\.tire\.stiffness: got 'tire\.stiffness', expected a parameter or input of FMU "
                      r"KinematicCar\.fmu, which has no variable 'tire\.stiffness'"),
    "start-of-an-output": (lambda lab: _plant_with(_variables_without(), start="px = 1.0"),
                           r"plant\.start\.px: got 'px', expected a parameter or input .*'px' has causality 'output', "
                           r"expected 'parameter' or 'input'"),
    "start-not-a-number": (lambda lab: _plant_with(_variables_without(), start='wheelbase = "long"'),
                           r"plant\.start\.wheelbase: got 'long', expected a finite number"),
    "fixed-step-fmu": (lambda lab: _plant_with(_variables_without()) + "",
                       r"simulation\.step: got 0\.002, expected 0\.001, the DefaultExperiment stepSize of FMU "
                       r"KinematicCar\.fmu, which cannot handle variable communication step sizes"),
    "fixed-internal-step": (lambda lab: _plant_with("\n".join(f'{r} = "{r}"' for r in ("v1", "v2", "x", "y", "theta", "phi")),
                                                    fmu=_fmi3_fixed_step(lab)),
                            r"simulation\.step: got 0\.001, expected a whole multiple of the fixedInternalStepSize "
                            r"= 0\.002 of FMU WMR3fixed\.fmu"),
    "builtin-h_int": (lambda lab: '\n[plant.start]\nh_int = 0.002\n',
                      r"simulation\.step: got 0\.001, expected a whole multiple of the internal step h_int = 0\.002 "
                      r"of the built-in wmr model"),
    "builtin-h_int-zero": (lambda lab: '\n[plant.start]\nh_int = 0.0\n',
                           r"plant\.start\.h_int: got 0\.0, expected an internal step > 0 s"),
    "profile-without-d_ext": (lambda lab: _plant_with(_variables_without()),
                              r"disturbance\.kind: got 'paper', expected a plant that takes d1: FMU KinematicCar\.fmu "
                              r"has no built-in disturbance profile, so the bench feeds d1 through an input; map "
                              r"plant\.variables\.d1_ext to it"),
    "step-without-d_ext": (lambda lab: _plant_with(_variables_without()),
                           r"disturbance\.step_value: got \[0\.0, 0\.0, 0\.3, 0\.0\], expected a plant that takes d3: "
                           r"FMU KinematicCar\.fmu maps no input to d3_ext"),
    "unknown-model": (lambda lab: '\n[plant]\nmodel = "tank"\n',
                      r"plant\.model: got 'tank', expected a built-in model \(one of: 'wmr', 'dynamic_car'\)"),
    "model-and-fmu": (lambda lab: '\n[plant]\nmodel = "dynamic_car"\nfmu = "models/KinematicCar.fmu"\n',
                      r"plant\.model: got 'dynamic_car', expected no plant\.model together with plant\.fmu"),
    "dynamic-car-profile-channel": (lambda lab: '\n[plant]\nmodel = "dynamic_car"\n[plant.variables]\n'
                                    'd1_ext = "d2_ext"\n',
                                    r"plant\.variables\.d2_ext: got 'd2_ext', expected a variable no other role maps "
                                    r"\(plant\.variables\.d1_ext maps it too\)"),
}
#: Overrides some refusals need besides their [plant] table.
REFUSAL_OVERRIDES = {
    "fixed-step-fmu": {"simulation.step": 0.002, "noise.sample_time": 0.002},
    "profile-without-d_ext": {"disturbance.kind": "paper"},
    "step-without-d_ext": {"disturbance.step_time": 1.0, "disturbance.step_value": [0.0, 0.0, 0.3, 0.0]},
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_a_bad_plant_is_refused_before_anything_runs(case, lab):
    plant, pattern = REFUSALS[case]
    path = _write(lab, _scenario_text(plant(lab)), f"{case}.toml")
    with pytest.raises(ScenarioError, match=rf"^{re.escape(str(path))}: {pattern}"):
        load_scenario(path, REFUSAL_OVERRIDES.get(case))


def test_validate_and_run_exit_2_on_a_bad_plant_and_leave_no_run(lab, capsys):
    path = _write(lab, _scenario_text(_plant_with(_variables_without("phi"))), "no_phi.toml")
    assert cli_main(["validate", str(path)]) == 2
    assert cli_main(["run", str(path), "--out", str(lab / "no_phi_run"), "--link", "inproc"]) == 2
    err = capsys.readouterr().err
    assert "plant.variables.phi: got no mapping, expected the name of the output" in err
    assert not (lab / "no_phi_run" / "metrics.json").exists()


def test_the_fmu_path_resolves_to_an_absolute_path_in_the_resolved_scenario(lab, tmp_path):
    scenario = load_scenario(lab / "c1_car.toml")
    assert scenario.data["plant"]["fmu"] == str((lab / "models" / "KinematicCar.fmu").resolve())
    # scenario.toml of a run, copied anywhere, still finds the FMU
    copied = _write(tmp_path, scenario.to_toml(), "resolved.toml")
    assert load_scenario(copied).data == scenario.data


def _run(scenario: Path, out: Path, *extra: str) -> dict:
    assert cli_main(["run", str(scenario), "--out", str(out), "--no-figures", *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


METRIC_KEYS = ("iae_paper", "isv_paper", "iae", "ise", "isv")


def _flat(metrics: dict) -> dict[str, float]:
    out = {}
    for key in METRIC_KEYS:
        value = metrics[key]
        out.update({f"{key}.{k}": v for k, v in value.items()} if isinstance(value, dict) else {key: value})
    return out


def test_a_foreign_fmu_runs_c1_with_hc_within_1_percent_of_the_built_in_plant(lab, tmp_path):
    builtin = _run(C1, tmp_path / "builtin", "--link", "inproc")
    foreign = _run(lab / "c1_car.toml", tmp_path / "foreign", "--link", "inproc")
    assert foreign["status"] == builtin["status"] == "ok" and foreign["steps"] == 20_000
    got, want = _flat(foreign), _flat(builtin)
    assert got.keys() == want.keys() and len(got) >= 10
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=0.01, abs=1e-12), key
    plant = foreign["model"]["plant"]
    assert plant["fmu"].endswith("models/KinematicCar.fmu") and plant["variables"]["theta"] == "yaw"
    assert plant["parameters"]["wheelbase"] == 0.5 and plant["parameters"]["px0"] == -2.0
    ts = read_timeseries(tmp_path / "foreign" / "timeseries.csv")
    assert list(ts) == list(COLUMNS) and np.all(ts["d1"] == 0.0)   # no d outputs, none sent


def test_the_foreign_fmu_gives_identical_numbers_over_zenoh(lab, tmp_path):
    common = ("--set", "simulation.duration=1")
    inproc = _run(lab / "c1_car.toml", tmp_path / "inproc", "--link", "inproc", *common)
    zenoh = _run(lab / "c1_car.toml", tmp_path / "zenoh", *common)
    assert zenoh["link"] == "zenoh" and inproc["link"] == "inproc"
    assert _flat(zenoh) == _flat(inproc)
    a = read_timeseries(tmp_path / "inproc" / "timeseries.csv")
    b = read_timeseries(tmp_path / "zenoh" / "timeseries.csv")
    for column in COLUMNS:
        if column != "rtt_us":
            assert np.array_equal(a[column], b[column], equal_nan=True), column


@pytest.mark.serial
def test_the_foreign_fmu_runs_in_real_time(lab, tmp_path):
    metrics = _run(lab / "c1_car.toml", tmp_path / "rt", "--mode", "realtime", "--set", "simulation.duration=0.5",
                   "--set", "realtime.watchdog=0.5")
    assert metrics["mode"] == "realtime" and metrics["status"] == "ok" and metrics["steps"] == 500


def test_a_sweep_over_a_mapped_fmu_runs_in_worker_processes(lab, tmp_path):
    sweep = _write(lab, 'base = "c1_car.toml"\n[set]\n"simulation.duration" = 1.0\n'
                        '[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc"]\n', "car_sweep.toml")
    result = run_sweep(sweep, tmp_path / "sweep", workers=2, progress=False)
    assert result.complete and result.failed == 0 and len(result.records) == 2
    direct = _run(lab / "c1_car.toml", tmp_path / "direct", "--link", "inproc", "--set", "simulation.duration=1")
    (hc,) = [r for r in result.records if r["values"]["controller.kind"] == "hc"]
    assert hc["metrics"]["iae"] == direct["iae"]
    assert hc["metrics"]["model"]["plant"]["fmu"] == str((lab / "models" / "KinematicCar.fmu").resolve())


def test_model_mismatch_is_recorded_for_each_side(lab, tmp_path):
    # The controller keeps robot.l = 0.5; the plant's wheelbase is 0.6 (plant.start wins).
    path = _write(lab, (lab / "c1_car.toml").read_text() + "[plant.start]\nwheelbase = 0.6\n", "mismatch.toml")
    metrics = _run(path, tmp_path / "mismatch", "--link", "inproc", "--set", "simulation.duration=2")
    model = metrics["model"]
    assert model["controller"] == {"l": 0.5, "delta": 0.3, "phi_max": 1.45}
    assert model["plant"]["parameters"]["wheelbase"] == 0.6
    matched = _run(lab / "c1_car.toml", tmp_path / "matched", "--link", "inproc", "--set", "simulation.duration=2")
    assert metrics["iae"]["theta"] != matched["iae"]["theta"]   # the mismatch changes the run


def test_an_fmi3_fmu_named_by_path_runs_like_the_built_in_build(lab, tmp_path):
    # The built-in FMI 3 WMR.fmu, given as a user FMU: identity mapping, d outputs and d_ext mapped.
    roles = ("v1", "v2", "x", "y", "theta", "phi", "l", "x0", "y0", "theta0", "phi0",
             "d1_ext", "d2_ext", "d3_ext", "d4_ext", "d1", "d2", "d3", "d4")
    fmu = plant_fmu.fmu_path(3)
    path = _write(lab, _scenario_text(_plant_with("\n".join(f'{r} = "{r}"' for r in roles), fmu=str(fmu))),
                  "fmi3_user.toml")
    common = ("--link", "inproc", "--set", "simulation.duration=2", "--set", "disturbance.step_time=1",
              "--set", "disturbance.step_value=[0.1,0,0,0]")
    user = _run(path, tmp_path / "user", *common)
    builtin = _run(C1, tmp_path / "builtin", *common, "--set", "simulation.fmi=3")
    assert user["model"]["plant"]["fmu"] == str(fmu) and builtin["model"]["plant"]["model"] == "wmr"
    assert _flat(user) == _flat(builtin)
    a = read_timeseries(tmp_path / "user" / "timeseries.csv")
    b = read_timeseries(tmp_path / "builtin" / "timeseries.csv")
    assert np.array_equal(a["d1"], b["d1"]) and a["d1"][-1] == 0.1
