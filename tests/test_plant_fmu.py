"""Tests of WMR.fmu through fmpy: accuracy, FMI 2/3 agreement, FMU state, the clamp,
error behaviour, validation, the build command and the build cache."""

from __future__ import annotations

import ctypes
import gc
import math
import pathlib
import re
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy import fmi2, fmi3
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

import plant_fmu
from plant_fmu import build as plant_build
from orchestration.plant import FmuPlant, fmi2_callbacks, release_fmi2_callbacks

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
FMI_VERSIONS = (2, 3)

# The paper's disturbance, case C2 (WMR-SPEC section 1); d2 = -0.1 - 0.1 cos 2t = -0.1 + 0.1 sin(2t - pi/2).
PAPER_DISTURBANCE = {
    "d1_bias": 0.1, "d1_amp": 0.1, "d1_omega": 2.0, "d1_phase": 0.0,
    "d2_bias": -0.1, "d2_amp": 0.1, "d2_omega": 2.0, "d2_phase": -math.pi / 2,
    "d3_bias": 0.1,
    "d4_bias": -0.1,
}
WHEELBASE = 0.5
INITIAL_STATE = (-2.0, -1.0, math.atan(math.pi), 0.0)


# the FMU is built into a private cache for this module (conftest.private_fmu_cache)
pytestmark = pytest.mark.usefixtures("private_fmu_cache")


@pytest.fixture(scope="module")
def extracted(private_fmu_cache):
    """Extracted FMU directory per FMI version."""
    return {fmi: extract(str(plant_fmu.fmu_path(fmi)), str(private_fmu_cache / f"unzipped{fmi}")) for fmi in FMI_VERSIONS}


class RawFmu:
    """An fmpy slave of WMR.fmu with the FMU's log messages captured in ``messages``."""

    def __init__(self, fmi: int, unzip_dir: str):
        self.fmi = fmi
        self.messages: list[str] = []
        description = read_model_description(unzip_dir)
        self.vr = {v.name: v.valueReference for v in description.modelVariables}
        kwargs = dict(guid=description.guid, unzipDirectory=unzip_dir, modelIdentifier="WMR", instanceName="test")
        if fmi == 2:
            self.fmu = fmi2.FMU2Slave(**kwargs)
            self._callbacks, self._log_key = fmi2_callbacks(
                lambda status, message: self.messages.append(message.decode())
            )
            self.fmu.instantiate(callbacks=self._callbacks)
        else:
            self.fmu = fmi3.FMU3Slave(**kwargs)
            self.fmu.instantiate(
                logMessage=lambda env, status, category, message: self.messages.append(message.decode())
            )

    def set(self, **values: float) -> None:
        refs = [self.vr[name] for name in values]
        if self.fmi == 2:
            self.fmu.setReal(refs, list(values.values()))
        else:
            self.fmu.setFloat64(refs, list(values.values()))

    def get(self, *names: str) -> list[float]:
        refs = [self.vr[name] for name in names]
        return self.fmu.getReal(refs) if self.fmi == 2 else self.fmu.getFloat64(refs)

    def enter_initialization(self) -> None:
        if self.fmi == 2:
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=0.0)

    def initialize(self, **parameters: float) -> None:
        if parameters:
            self.set(**parameters)
        self.enter_initialization()
        self.fmu.exitInitializationMode()

    def free(self) -> None:
        self.fmu.freeInstance()
        if self.fmi == 2:
            release_fmi2_callbacks(self._log_key)


@pytest.fixture
def raw_fmu(extracted):
    instances = []

    def open_fmu(fmi: int) -> RawFmu:
        instance = RawFmu(fmi, extracted[fmi])
        instances.append(instance)
        return instance

    yield open_fmu
    for instance in instances:
        instance.free()


# -- 1. accuracy against solve_ivp ---------------------------------------------------------


def disturbance(t: float) -> tuple[float, float, float, float]:
    return (0.1 + 0.1 * math.sin(2 * t), -0.1 - 0.1 * math.cos(2 * t), 0.1, -0.1)


def kinematics(t: float, q: np.ndarray, v1: float, v2: float) -> list[float]:
    d1, d2, d3, d4 = disturbance(t)
    return [
        math.cos(q[2]) * v1 + d1,
        math.sin(q[2]) * v1 + d2,
        math.tan(q[3]) / WHEELBASE * v1 + d3,
        v2 + d4,
    ]


def commanded_input(t: float) -> tuple[float, float]:
    # v2 carries +0.1 against d4 = -0.1 so that phi stays near 0.15 sin 2t, far from the clamp.
    return 1.0 + 0.5 * math.sin(t), 0.3 * math.cos(2 * t) + 0.1


@pytest.mark.parametrize(
    ("communication_step", "h_int"),
    [(1e-3, 1e-3), (1e-2, 1e-3)],
    ids=["1ms-steps", "10ms-steps-of-10-internal"],
)
def test_state_agrees_with_solve_ivp_over_20s(communication_step, h_int):
    n_steps = round(20.0 / communication_step)
    parameters = dict(PAPER_DISTURBANCE, l=WHEELBASE, h_int=h_int)
    q_reference = np.array(INITIAL_STATE)
    worst_error = 0.0
    max_abs_phi = 0.0
    with FmuPlant(fmi=2, step=communication_step, parameters=parameters) as plant:
        assert plant.state() == pytest.approx(INITIAL_STATE, abs=0.0)
        for k in range(n_steps):
            t_k = k * communication_step
            v1, v2 = commanded_input(t_k)
            outputs = plant.step(v1, v2)
            solution = solve_ivp(
                kinematics, (t_k, t_k + communication_step), q_reference, method="DOP853",
                rtol=1e-12, atol=1e-12, args=(v1, v2),
            )
            assert solution.success
            q_reference = solution.y[:, -1]
            worst_error = max(worst_error, float(np.max(np.abs(np.array(outputs[:4]) - q_reference))))
            max_abs_phi = max(max_abs_phi, abs(outputs[3]))
        assert plant.disturbance() == pytest.approx(disturbance(20.0), abs=1e-12)
    assert max_abs_phi < 0.5, "the test input must keep phi away from the clamp"
    assert worst_error < 1e-8
    assert worst_error > 0.0, "RK4 and DOP853 cannot agree exactly; zero means the comparison is broken"


# -- 2. FMI 2 and FMI 3 agree bit for bit ----------------------------------------------------


def run_plant(fmi: int, n_steps: int = 20000) -> np.ndarray:
    rows = []
    with FmuPlant(fmi=fmi, parameters=PAPER_DISTURBANCE) as plant:
        for k in range(n_steps):
            v1, v2 = commanded_input(k * 1e-3)
            d_ext = (0.01 * math.sin(k), 0.0, 0.0, 0.0) if k % 1000 == 0 else None
            rows.append(plant.step(v1, v2, d_ext))
    return np.array(rows)


def test_fmi2_and_fmi3_builds_are_bit_identical():
    fmi2_run = run_plant(2)
    fmi3_run = run_plant(3)
    assert fmi2_run.shape == (20000, 8)
    assert fmi2_run.tobytes() == fmi3_run.tobytes()


# -- 3. FMU state: get/set and serialize/deserialize -----------------------------------------


def drive(plant: FmuPlant, k_start: int, k_stop: int) -> np.ndarray:
    return np.array([plant.step(*commanded_input(k * 1e-3)) for k in range(k_start, k_stop)])


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_serialized_state_at_10s_reproduces_the_rest_of_the_run(fmi):
    with FmuPlant(fmi=fmi, parameters=PAPER_DISTURBANCE) as plant:
        drive(plant, 0, 10000)
        saved = plant.save_state()
        reference = drive(plant, 10000, 20000)
        plant.restore_state(saved, 10000)
        assert plant.k == 10000
        replay = drive(plant, 10000, 20000)
    assert replay.tobytes() == reference.tobytes()
    # A fresh instance continues identically from the bytes alone.
    with FmuPlant(fmi=fmi, parameters=PAPER_DISTURBANCE) as other:
        other.restore_state(saved, 10000)
        assert drive(other, 10000, 20000).tobytes() == reference.tobytes()


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_get_and_set_fmu_state_at_10s_reproduces_the_rest_of_the_run(fmi, raw_fmu):
    fmu = raw_fmu(fmi)
    fmu.initialize(**PAPER_DISTURBANCE)

    def advance(k_start, k_stop):
        rows = []
        for k in range(k_start, k_stop):
            fmu.set(**dict(zip(("v1", "v2"), commanded_input(k * 1e-3))))
            fmu.fmu.doStep(k * 1e-3, 1e-3)
            rows.append(fmu.get("x", "y", "theta", "phi", "d1", "d2", "d3", "d4"))
        return np.array(rows)

    advance(0, 10000)
    state = fmu.fmu.getFMUState()
    reference = advance(10000, 20000)
    fmu.fmu.setFMUState(state)
    replay = advance(10000, 20000)
    fmu.fmu.freeFMUState(state)
    assert replay.tobytes() == reference.tobytes()


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_corrupt_serialized_state_is_refused(fmi, raw_fmu):
    fmu = raw_fmu(fmi)
    fmu.initialize()
    state = fmu.fmu.getFMUState()
    data = fmu.fmu.serializeFMUState(state)
    fmu.fmu.freeFMUState(state)
    with pytest.raises(FMICallException):
        if fmi == 2:
            fmu.fmu.deSerializeFMUstate(data[:-8])
        else:
            fmu.fmu.deserializeFMUState(data[:-8])
    assert any("is not the size of a state" in message for message in fmu.messages)


# -- 4. the steering clamp -------------------------------------------------------------------


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
@pytest.mark.parametrize(("steering_rate", "phi_max"), [(2.0, 1.45), (-2.0, 1.45), (1.0, 0.3)])
def test_steering_clamp_holds(fmi, steering_rate, phi_max):
    with FmuPlant(fmi=fmi, parameters={"phi_max": phi_max}) as plant:
        phis = [plant.step(1.0, steering_rate)[3] for _ in range(3000)]
    assert max(abs(phi) for phi in phis) <= phi_max
    # 3 s at |v2| >= 1 rad/s drives phi far past the stop: it must sit exactly on it.
    assert phis[-1] == math.copysign(phi_max, steering_rate)


# -- 5. bad input ----------------------------------------------------------------------------


def _set_nan_input(fmu):
    fmu.initialize()
    fmu.set(v1=float("nan"))


def _set_inf_input(fmu):
    fmu.initialize()
    fmu.set(v2=float("inf"))


def _set_nan_parameter(fmu):
    fmu.set(d3_amp=float("nan"))


def _wrong_communication_point(fmu):
    fmu.initialize()
    fmu.fmu.doStep(0.0, 1e-3)
    fmu.fmu.doStep(0.0, 1e-3)  # the FMU is at t = 0.001 now


def _nonpositive_wheelbase(fmu):
    fmu.initialize(l=0.0)


def _phi_max_at_half_pi(fmu):
    fmu.initialize(phi_max=math.pi / 2)


def _phi_max_zero(fmu):
    fmu.initialize(phi_max=0.0)


def _nonpositive_h_int(fmu):
    fmu.initialize(h_int=-1e-3)


def _step_not_multiple_of_h_int(fmu):
    fmu.initialize()
    fmu.fmu.doStep(0.0, 1.5e-3)


def _parameter_after_initialization(fmu):
    fmu.initialize()
    fmu.set(l=0.7)


def _phi0_beyond_the_stop(fmu):
    fmu.initialize(phi0=1.5)


BAD_INPUT_CASES = {
    "nan-input": (_set_nan_input, "SetReal|SetFloat64", r"v1 = -?nan is not finite"),
    "inf-input": (_set_inf_input, "SetReal|SetFloat64", r"v2 = inf is not finite"),
    "nan-parameter": (_set_nan_parameter, "SetReal|SetFloat64", r"d3_amp = -?nan is not finite"),
    "wrong-communication-point": (
        _wrong_communication_point, "DoStep",
        r"expected currentCommunicationPoint = 0\.001000 but was 0\.000000",
    ),
    "l-zero": (_nonpositive_wheelbase, "ExitInitializationMode", r"l = 0 is invalid: the wheelbase must be > 0"),
    "phi_max-half-pi": (
        _phi_max_at_half_pi, "ExitInitializationMode",
        r"phi_max = 1\.5707963267948966 is invalid: must lie in the open interval \(0, pi/2\)",
    ),
    "phi_max-zero": (_phi_max_zero, "ExitInitializationMode", r"phi_max = 0 is invalid"),
    "h_int-negative": (_nonpositive_h_int, "ExitInitializationMode", r"h_int = -0\.001 is invalid: must be > 0"),
    "non-multiple-step": (
        _step_not_multiple_of_h_int, "DoStep",
        r"communicationStepSize = 0\.0015 is not a whole multiple of h_int = 0\.001",
    ),
    "parameter-after-init": (
        _parameter_after_initialization, "SetReal|SetFloat64",
        r"parameter l has variability fixed and cannot be set after initialization",
    ),
    "phi0-beyond-stop": (_phi0_beyond_the_stop, "ExitInitializationMode", r"phi0 = 1\.5 is invalid"),
}


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
@pytest.mark.parametrize("case", list(BAD_INPUT_CASES))
def test_bad_input_is_refused_with_a_message_naming_it(fmi, case, raw_fmu):
    action, function_pattern, message_pattern = BAD_INPUT_CASES[case]
    fmu = raw_fmu(fmi)
    with pytest.raises(FMICallException, match=rf"fmi{fmi}({function_pattern}) failed with status 3") as caught:
        action(fmu)
    assert caught.value.status == 3
    matching = [m for m in fmu.messages if re.search(message_pattern, m)]
    assert matching, f"no log message matching {message_pattern!r} in {fmu.messages}"
    assert matching[-1].startswith(caught.value.function + ": ")


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_after_an_error_the_fmu_refuses_to_step_until_its_state_is_restored(fmi, raw_fmu):
    fmu = raw_fmu(fmi)
    fmu.initialize()
    state = fmu.fmu.getFMUState()
    with pytest.raises(FMICallException):
        fmu.set(v1=float("nan"))
    with pytest.raises(FMICallException):
        fmu.fmu.doStep(0.0, 1e-3)
    assert fmu.messages[-1].endswith("must not be called in mode Error")
    assert fmu.get("x") == [-2.0]  # getters stay available for diagnosis
    fmu.fmu.setFMUState(state)
    fmu.fmu.freeFMUState(state)
    fmu.fmu.doStep(0.0, 1e-3)
    assert fmu.get("time") == [1e-3]


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_wrong_instantiation_token_is_refused(fmi, extracted):
    kwargs = dict(guid="{not-the-token}", unzipDirectory=extracted[fmi], modelIdentifier="WMR")
    messages: list[str] = []
    fmu = fmi2.FMU2Slave(**kwargs) if fmi == 2 else fmi3.FMU3Slave(**kwargs)
    with pytest.raises(Exception, match="Failed to instantiate"):
        if fmi == 2:
            callbacks, key = fmi2_callbacks(lambda status, message: messages.append(message.decode()))
            try:
                fmu.instantiate(callbacks=callbacks)
            finally:
                release_fmi2_callbacks(key)
        else:
            fmu.instantiate(logMessage=lambda env, status, category, message: messages.append(message.decode()))
    fmu.freeLibrary()
    assert any(re.search(r"expected \S+ = \{.*\} but was \{not-the-token\}", m) for m in messages), messages


def test_fmi2_messages_reach_their_own_instance_and_survive_a_collected_handler(extracted, caplog):
    """fmpy's native log proxy forwards every FMI 2 message to one process-wide logger: each
    instance must still get only its own messages, and a handler collected with its instance
    must not leave the proxy calling freed memory (fmpy's default callbacks log through it)."""
    first, second = RawFmu(2, extracted[2]), RawFmu(2, extracted[2])
    first.initialize()
    with pytest.raises(FMICallException):
        first.set(v1=float("nan"))
    assert first.messages and not second.messages
    second.free()
    del second
    gc.collect()
    # fmpy's default callbacks carry no handler of ours: the message goes to the module's logger
    fmu = fmi2.FMU2Slave(guid="{not-the-token}", unzipDirectory=extracted[2], modelIdentifier="WMR")
    with caplog.at_level("ERROR", logger="orchestration.plant"), pytest.raises(Exception, match="Failed to instantiate"):
        fmu.instantiate()
    fmu.freeLibrary()
    assert any("but was {not-the-token}" in record.getMessage() for record in caplog.records)
    first.free()


# -- 6. validation and archive contents ------------------------------------------------------


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_fmu_validates_and_carries_its_sources(fmi):
    path = plant_fmu.fmu_path(fmi)
    assert validate_fmu(str(path)) == []
    names = set(zipfile.ZipFile(path).namelist())
    expected_sources = {f"sources/{name}" for name in plant_build.source_files(fmi)}
    assert expected_sources <= names
    binary = "binaries/linux64/WMR.so" if fmi == 2 else f"binaries/{plant_build._machine()}-linux/WMR.so"
    assert binary in names
    description = read_model_description(str(path))
    assert description.coSimulation.canGetAndSetFMUstate
    assert description.coSimulation.canSerializeFMUstate
    if fmi == 3:
        assert "sources/buildDescription.xml" in names
    # fmpy reads FMI 2 <SourceFiles> and FMI 3 buildDescription.xml into the same structure.
    (configuration,) = description.buildConfigurations
    assert configuration.modelIdentifier == "WMR"
    assert configuration.sourceFileSets[0].sourceFiles == ["model.c", "instance.c", f"fmi{fmi}.c"]


def test_fmi2_and_fmi3_declare_the_same_variables():
    descriptions = {fmi: read_model_description(str(plant_fmu.fmu_path(fmi))) for fmi in FMI_VERSIONS}
    assert descriptions[2].guid == descriptions[3].guid
    rows = {
        fmi: [(v.name, v.valueReference, v.causality, v.variability, v.unit, v.start) for v in d.modelVariables]
        for fmi, d in descriptions.items()
    }
    assert rows[2] == rows[3]
    variables = {v.name: v for v in descriptions[3].modelVariables}
    assert {name for name, v in variables.items() if v.causality == "input"} == {
        "v1", "v2", "d1_ext", "d2_ext", "d3_ext", "d4_ext"}
    assert [v.name for v in descriptions[3].modelVariables if v.causality == "output"] == [
        "x", "y", "theta", "phi", "d1", "d2", "d3", "d4"]
    defaults = {"l": 0.5, "phi_max": 1.45, "x0": -2.0, "y0": -1.0, "theta0": 1.2626272556789118,
                "phi0": 0.0, "h_int": 1e-3, "d4_phase": 0.0}
    for name, value in defaults.items():
        assert variables[name].causality == "parameter" and variables[name].variability == "fixed"
        assert float(variables[name].start) == value
    assert variables["theta0"].start == repr(math.atan(math.pi))
    experiment = descriptions[3].defaultExperiment
    assert (float(experiment.startTime), float(experiment.stopTime), float(experiment.stepSize)) == (0.0, 20.0, 1e-3)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_archive_sources_rebuild_without_the_package(fmi, tmp_path):
    with zipfile.ZipFile(plant_fmu.fmu_path(fmi)) as archive:
        archive.extractall(tmp_path)
    sources = tmp_path / "sources"
    command = [
        "gcc", *plant_build.COMPILER_FLAGS, f"-I{plant_build.fmi_include_directory()}", f"-I{sources}",
        *(str(sources / name) for name in [*plant_build.COMMON_SOURCES, plant_build.GLUE_SOURCE[fmi]]),
        "-o", str(tmp_path / "rebuilt.so"), "-lm",
    ]
    subprocess.run(command, check=True, capture_output=True)
    library = ctypes.CDLL(str(tmp_path / "rebuilt.so"))
    assert hasattr(library, f"fmi{fmi}DoStep")


# -- 7. the build command and the cache ------------------------------------------------------


def test_build_command_prints_the_fmu_path_last(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "plant_fmu", "build", "--out", str(tmp_path / "out"), "--fmi", "3"],
        capture_output=True, text=True, check=True, cwd=REPO_ROOT,
    )
    path = pathlib.Path(result.stdout.strip().splitlines()[-1])
    assert path.is_file()
    assert path == (tmp_path / "out" / "WMR.fmu").resolve()
    assert read_model_description(str(path)).fmiVersion == "3.0"
    assert not [p for p in (tmp_path / "out").iterdir() if p.name != "WMR.fmu"], "temporary files left behind"


def test_fmu_path_reuses_the_cache_and_rebuilds_when_a_source_changes(tmp_path, monkeypatch):
    monkeypatch.setenv("WMR_COSIM_CACHE", str(tmp_path / "cache"))
    first = plant_fmu.fmu_path(2)
    assert first.parent.parent == tmp_path / "cache"
    assert first.parent.name == plant_build.source_hash(2)
    mtime = first.stat().st_mtime_ns
    assert plant_fmu.fmu_path(2) == first
    assert first.stat().st_mtime_ns == mtime, "a cached FMU must not be rebuilt"

    changed_sources = tmp_path / "models"
    shutil.copytree(plant_build.MODELS_DIR, changed_sources)
    with open(changed_sources / "wmr" / "model.c", "a", encoding="utf-8") as model:
        model.write("\n/* a change that alters the source hash */\n")
    monkeypatch.setattr(plant_build, "MODELS_DIR", changed_sources)
    rebuilt = plant_fmu.fmu_path(2)
    assert rebuilt != first and rebuilt.is_file()
    assert zipfile.ZipFile(rebuilt).read("sources/model.c").endswith(b"alters the source hash */\n")
    assert plant_build.source_hash(3) != plant_build.source_hash(2)


def test_compile_errors_carry_the_compiler_stderr(tmp_path, monkeypatch):
    broken = tmp_path / "models"
    shutil.copytree(plant_build.MODELS_DIR, broken)
    with open(broken / "wmr" / "model.c", "a", encoding="utf-8") as model:
        model.write("\nint wmr_unused_and_broken(void) { return undeclared_name; }\n")
    monkeypatch.setattr(plant_build, "MODELS_DIR", broken)
    with pytest.raises(plant_fmu.PlantBuildError, match="undeclared_name"):
        plant_build.build_fmu(tmp_path / "out", 2)


# -- 8. no compiler --------------------------------------------------------------------------


@pytest.mark.parametrize("cc", ["/nonexistent/bin/cc", None])
def test_missing_compiler_raises_compiler_not_found(cc, tmp_path, monkeypatch):
    monkeypatch.setenv("WMR_COSIM_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("PATH", "")
    if cc is None:
        monkeypatch.delenv("CC", raising=False)
    else:
        monkeypatch.setenv("CC", cc)
    with pytest.raises(plant_fmu.CompilerNotFoundError, match="apt-get install gcc") as caught:
        plant_fmu.fmu_path(3)
    assert isinstance(caught.value, RuntimeError)
    assert "no C compiler found" in str(caught.value)
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").rglob("WMR.fmu"))
