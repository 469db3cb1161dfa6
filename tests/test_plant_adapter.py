"""Tests of orchestration.plant.FmuPlant, the adapter the orchestrator steps."""

from __future__ import annotations

import logging
import math

import pytest

import plant_fmu
from orchestration.plant import FmuPlant, PlantError, extract_fmu

FMI_VERSIONS = (2, 3)
DEFAULT_STATE = (-2.0, -1.0, math.atan(math.pi), 0.0)


# the FMU is built into a private cache for this module (conftest.private_fmu_cache)
pytestmark = pytest.mark.usefixtures("private_fmu_cache")


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_initial_outputs_are_the_initial_state_and_disturbance(fmi):
    with FmuPlant(fmi=fmi, parameters={"d1_bias": 0.25, "d2_amp": 1.0, "d2_phase": math.pi / 2}) as plant:
        assert plant.fmi == fmi
        assert plant.k == 0 and plant.time == 0.0
        assert plant.state() == DEFAULT_STATE
        assert plant.disturbance() == pytest.approx((0.25, 1.0, 0.0, 0.0), abs=1e-15)
        assert plant.outputs() == plant.state() + plant.disturbance()


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_step_advances_time_by_integer_steps_and_returns_the_outputs(fmi):
    with FmuPlant(fmi=fmi, step=1e-3) as plant:
        for _ in range(1000):
            outputs = plant.step(1.0, 0.0)
        assert plant.k == 1000 and plant.time == 1.0
        assert len(outputs) == 8 and outputs == plant.outputs()
        x, y, theta, phi = plant.state()
        # Straight line along the initial heading at 1 m/s for 1 s.
        assert (x, y) == pytest.approx((-2.0 + math.cos(DEFAULT_STATE[2]), -1.0 + math.sin(DEFAULT_STATE[2])), abs=1e-12)
        assert (theta, phi) == (DEFAULT_STATE[2], 0.0)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_d_ext_is_held_until_changed(fmi):
    with FmuPlant(fmi=fmi) as plant:
        plant.step(0.0, 0.0, d_ext=(0.1, -0.2, 0.0, 0.3))
        assert plant.disturbance() == (0.1, -0.2, 0.0, 0.3)
        for _ in range(9):
            plant.step(0.0, 0.0)  # no d_ext given: the last one stays in force
        x, y, theta, phi = plant.state()
        assert (x, y, theta, phi) == pytest.approx((-2.0 + 0.001, -1.0 - 0.002, DEFAULT_STATE[2], 0.003), abs=1e-15)
        plant.step(0.0, 0.0, d_ext=(0.0, 0.0, 0.0, 0.0))
        assert plant.disturbance() == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_step_size_that_is_a_multiple_of_h_int(fmi):
    with FmuPlant(fmi=fmi, step=0.01, parameters={"h_int": 0.002}) as plant:
        plant.step(1.0, 0.0)
        assert plant.k == 1 and plant.time == 0.01
    with pytest.raises(PlantError, match="is not a whole multiple of h_int = 0.004") as caught:
        with FmuPlant(fmi=fmi, step=0.01, parameters={"h_int": 0.004}) as plant:
            plant.step(1.0, 0.0)
    assert caught.value.function == f"fmi{fmi}DoStep"


def test_unknown_parameter_name_is_a_value_error():
    with pytest.raises(ValueError, match="unknown plant parameter 'wheelbase'"):
        FmuPlant(parameters={"wheelbase": 0.5})


def test_non_parameter_name_is_a_value_error():
    with pytest.raises(ValueError, match="'v1' is a plant input, not a parameter"):
        FmuPlant(parameters={"v1": 1.0})


def test_nonpositive_step_is_a_value_error():
    with pytest.raises(ValueError, match="step must be"):
        FmuPlant(step=0.0)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
@pytest.mark.parametrize(
    ("parameters", "message"),
    [
        ({"l": -0.5}, r"l = -0.5 is invalid"),
        ({"phi_max": 2.0}, r"phi_max = 2 is invalid: must lie in the open interval \(0, pi/2\)"),
        ({"h_int": 0.0}, r"h_int = 0 is invalid: must be > 0"),
    ],
)
def test_invalid_parameter_raises_plant_error_naming_it(fmi, parameters, message):
    with pytest.raises(PlantError, match=message) as caught:
        FmuPlant(fmi=fmi, parameters=parameters)
    assert caught.value.function == f"fmi{fmi}ExitInitializationMode"
    assert caught.value.status == 3
    assert isinstance(caught.value, RuntimeError)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
@pytest.mark.parametrize(("v1", "v2", "message"), [(math.nan, 0.0, r"v1 = -?nan"), (0.0, -math.inf, r"v2 = -inf")])
def test_non_finite_command_raises_plant_error_naming_it(fmi, v1, v2, message):
    with FmuPlant(fmi=fmi) as plant:
        plant.step(1.0, 0.0)
        with pytest.raises(PlantError, match=message + " is not finite") as caught:
            plant.step(v1, v2)
        assert caught.value.function == ("fmi2SetReal" if fmi == 2 else "fmi3SetFloat64")
        assert plant.k == 1, "a refused step must not count"
        assert any("is not finite" in m for m in caught.value.messages)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_restore_with_the_wrong_step_count_is_refused(fmi):
    with FmuPlant(fmi=fmi) as plant:
        for _ in range(5):
            plant.step(1.0, 0.1)
        saved = plant.save_state()
        plant.restore_state(saved, 4)
        with pytest.raises(PlantError, match=r"expected currentCommunicationPoint = 0.005000 but was 0.004000"):
            plant.step(1.0, 0.1)


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_restore_returns_to_the_saved_outputs(fmi):
    with FmuPlant(fmi=fmi) as plant:
        plant.step(1.0, 0.1, d_ext=(0.5, 0.0, 0.0, 0.0))
        saved, k, outputs = plant.save_state(), plant.k, plant.outputs()
        for _ in range(10):
            plant.step(2.0, -0.3, d_ext=(0.0, 0.0, 0.0, 0.0))
        plant.restore_state(saved, k)
        assert plant.outputs() == outputs
        # d_ext of the snapshot is in force again; giving the old value again must reach the FMU.
        plant.step(1.0, 0.1, d_ext=(0.0, 0.0, 0.0, 0.0))
        assert plant.disturbance() == (0.0, 0.0, 0.0, 0.0)


def test_garbage_state_bytes_raise_plant_error():
    with FmuPlant() as plant:
        with pytest.raises(PlantError, match="is not the size of a state"):
            plant.restore_state(b"not a state", 0)


def test_close_is_idempotent_and_context_manager_closes():
    plant = FmuPlant()
    plant.close()
    plant.close()
    with FmuPlant() as other:
        other.step(1.0, 0.0)
    assert other._fmu is None


def test_logger_callable_receives_the_fmu_messages():
    received = []
    with FmuPlant(logger=lambda status, message: received.append((status, message))) as plant:
        with pytest.raises(PlantError):
            plant.step(math.inf, 0.0)
    assert received == [(3, "fmi2SetReal: v1 = inf is not finite")]


def test_logging_logger_receives_errors_at_error_level(caplog):
    logger = logging.getLogger("test.plant")
    with caplog.at_level(logging.ERROR, logger="test.plant"):
        with pytest.raises(PlantError):
            FmuPlant(logger=logger, parameters={"phi_max": -1.0})
    assert [r.levelno for r in caplog.records] == [logging.ERROR]
    assert "phi_max = -1 is invalid" in caplog.records[0].getMessage()


@pytest.mark.parametrize("fmi", FMI_VERSIONS)
def test_explicit_fmu_path_and_cached_extraction(fmi):
    path = plant_fmu.fmu_path(fmi)
    assert extract_fmu(path) == extract_fmu(path)
    with FmuPlant(fmu_path=path) as plant:
        assert plant.fmi == fmi
        assert plant.step(1.0, 0.0)[:2] != DEFAULT_STATE[:2]


def test_plants_loaded_by_many_threads_at_once_leave_the_working_directory_alone(tmp_path, monkeypatch):
    """fmpy chdirs into an FMU's folder while it loads the library: two threads at once could
    leave the process there for good (seen as a `make reproduce` whose relative --out vanished)."""
    import os
    import sys
    import threading

    monkeypatch.chdir(tmp_path)
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)   # threads switch at almost every bytecode: the race shows at once
    seen: set[str] = set()
    errors: list[BaseException] = []

    def load(fmi: int) -> None:
        try:
            for _ in range(10):
                with FmuPlant(fmi=fmi, step=1e-3):
                    pass
        except BaseException as exc:  # noqa: BLE001 - reported by the assert below
            errors.append(exc)

    threads = [threading.Thread(target=load, args=(2 if i % 2 else 3,)) for i in range(8)]
    for thread in threads:
        thread.start()
    try:
        while any(thread.is_alive() for thread in threads):
            seen.add(os.getcwd())
        for thread in threads:
            thread.join()
    finally:
        sys.setswitchinterval(switch_interval)
    assert not errors
    assert os.getcwd() == str(tmp_path)
    # a load changes it only while it holds the lock, and puts it back
    assert len(seen) <= 3, seen
