"""The scenario as an SSP, run by co-simulation masters that are not ours.

``wmr-cosim export ssp`` writes plant, sensor, controller (and disturbance) FMUs with their
connections and parameter sets. Ecos (ecospy, FMI 2 and FMI 3) and libcosim (libcosimpy,
FMI 2), both fixed-step Jacobi masters, must give the plant trajectory of the bench's own
``simulation.coupling = "jacobi"`` lockstep run of the same scenario, to 1e-9 over the whole
run; FMPy's ``simulate_ssp`` runs it too, with the differences docs/fmi.md states.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

import wmr_cosim
from benchmarks.bench_peers import ecos_scratch
from orchestration.export import ExportError, export_ssp
from orchestration.injectors import make_noise
from orchestration.scenario import load_scenario
from wmr_cosim.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
STATE = ("x", "y", "theta", "phi")
NS = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
      "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations"}


def ecos_trajectory(ssp: Path, n: int, h: float) -> np.ndarray:
    """The plant's pose at t_0 … t_n under Ecos."""
    from ecospy import EcosSimulation

    rows = []
    with ecos_scratch() as scratch, EcosSimulation(ssp_path=str(ssp), step_size=h) as sim:
        assert any(scratch.glob("ecos_ssp_*"))   # where Ecos unpacked the SSP: removed after
        sim.init(start_time=0.0, parameter_set="scenario")
        rows.append([sim.get_real(f"plant::{v}") for v in STATE])
        for _ in range(n):
            sim.step()
            rows.append([sim.get_real(f"plant::{v}") for v in STATE])
        sim.terminate()
    return np.array(rows)


def libcosim_trajectory(ssp: Path, n: int, h: float) -> np.ndarray:
    """The plant's pose at t_1 … t_n under libcosim (its observer reports after each step)."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)
    execution = CosimExecution.from_ssp_file(ssp_path=str(ssp), step_size=int(round(h * 1e9)))
    plant = execution.slave_index_from_instance_name("plant")
    references = {v.name.decode(): v.reference for v in execution.slave_variables(plant)}
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    rows = []
    for _ in range(n):
        execution.step(step_count=1)
        rows.append(observer.last_real_values(slave_index=plant, variable_references=[references[v] for v in STATE]))
    execution.stop()
    return np.array(rows)


def iae(trajectory: np.ndarray, run) -> np.ndarray:
    """Σ|e| per channel of a pose series at t_0 … t_{n−1} against the run's reference state."""
    from controller_service.robot import wrap_angle_block

    reference = np.stack([run[f"{v}_d"] for v in STATE], axis=1)
    e = trajectory - reference
    e[:, 2], e[:, 3] = wrap_angle_block(e[:, 2]), wrap_angle_block(e[:, 3])
    return np.abs(e).sum(axis=0)


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    """paper_c1 and paper_c2, 20 s: the bench's jacobi run and the exported SSPs (FMI 2 and 3)."""
    out = tmp_path_factory.mktemp("ssp")
    found = {}
    for name in ("paper_c1", "paper_c2"):
        scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml", {"simulation.coupling": "jacobi"})
        run = wmr_cosim.run(scenario, link="inproc")
        assert run.status == "ok"
        found[name] = (scenario, run, {fmi: export_ssp(scenario, out / f"{name}-{fmi}.ssp", fmi_version=fmi)
                                       for fmi in (2, 3)})
    return found


def _bench_pose(run) -> np.ndarray:
    return np.stack([run[v] for v in STATE], axis=1)


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name", ["paper_c1", "paper_c2"])
def test_ecos_gives_the_benchs_jacobi_trajectory(cases, name, fmi):
    scenario, run, ssps = cases[name]
    poses = ecos_trajectory(ssps[fmi], scenario.n_steps, scenario.step)[:scenario.n_steps]
    assert np.max(np.abs(poses - _bench_pose(run))) <= 1e-9
    assert np.allclose(iae(poses, run), iae(_bench_pose(run), run), rtol=1e-6, atol=0.0)


@pytest.mark.parametrize("name", ["paper_c1", "paper_c2"])
def test_libcosim_gives_the_benchs_jacobi_trajectory(cases, name):
    scenario, run, ssps = cases[name]
    poses = libcosim_trajectory(ssps[2], scenario.n_steps, scenario.step)   # t_1 … t_n
    bench = _bench_pose(run)
    assert np.max(np.abs(poses[:-1] - bench[1:])) <= 1e-9
    with_start = np.vstack([bench[:1], poses[:-1]])
    assert np.allclose(iae(with_start, run), iae(bench, run), rtol=1e-6, atol=0.0)


def test_the_feedthrough_run_is_not_what_a_jacobi_master_gives(cases):
    """The coupling matters: the bench's default run differs from the masters' (docs/reproduction.md)."""
    scenario, run, ssps = cases["paper_c1"]
    feedthrough = wmr_cosim.run(scenario.with_overrides({"simulation.coupling": "feedthrough"}), link="inproc")
    assert np.max(np.abs(_bench_pose(feedthrough) - _bench_pose(run))) > 1e-3


def test_fmpy_runs_it_with_the_differences_the_docs_state(cases):
    """FMPy's simulate_ssp: no parameter bindings (the FMUs' start values carry the scenario),
    connectors that start at 0 and no transfer after initialization, so the controller's first
    two inputs differ; from then on the same chain."""
    from fmpy.ssp.simulation import simulate_ssp

    scenario, run, ssps = cases["paper_c2"]
    h, n = scenario.step, scenario.n_steps
    result = simulate_ssp(str(ssps[2]), start_time=0.0, stop_time=n * h - h / 2, step_size=h)
    assert len(result) == n
    noise = make_noise(scenario.data["noise"], h, scenario.seed)
    # the sensor stepped at t_0 with its input still 0: its first output is the noise sample alone
    assert [result[0][f"sensor.{v}_meas"] for v in STATE] == list(noise.sample(0))
    # the plant held v = 0 over the first step from the scenario's initial state, as the bench did
    assert [result[0][f"plant.{v}"] for v in STATE] == list(_bench_pose(run)[1])
    poses = np.array([[row[f"plant.{v}"] for v in STATE] for row in result])
    assert np.all(np.isfinite(poses))
    assert np.max(np.abs(poses[:-1] - _bench_pose(run)[1:])) > 1e-6   # the two first inputs differ


def test_the_archive_holds_the_components_connections_and_parameter_sets(cases):
    scenario, _, ssps = cases["paper_c2"]
    with zipfile.ZipFile(ssps[2]) as archive:
        names = set(archive.namelist())
        ssd = ElementTree.fromstring(archive.read("SystemStructure.ssd"))
        plant_set = ElementTree.fromstring(archive.read("resources/plant.ssv"))
    assert {"SystemStructure.ssd", "resources/plant.fmu", "resources/sensor.fmu", "resources/controller.fmu",
            "resources/plant.ssv", "resources/sensor.ssv", "resources/controller.ssv"} <= names
    components = {c.get("name") for c in ssd.iter(f"{{{NS['ssd']}}}Component")}
    assert components == {"plant", "sensor", "controller"}
    connections = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
                   for c in ssd.iter(f"{{{NS['ssd']}}}Connection")}
    assert ("controller", "v1", "plant", "v1") in connections and ("sensor", "x_meas", "controller", "x") in connections
    assert len(connections) == 10
    step = next(ssd.iter(f"{{{NS['osp']}}}FixedStepAlgorithm")).get("baseStepSize")
    assert float(step) == scenario.step
    assert plant_set.get("name") == "scenario"
    values = {p.get("name"): float(p.find("ssv:Real", NS).get("value")) for p in plant_set.iter(f"{{{NS['ssv']}}}Parameter")}
    assert values["d1_bias"] == 0.1 and values["d2_phase"] == -math.pi / 2   # case C2's disturbance


def test_a_disturbance_step_travels_as_a_player(tmp_path):
    scenario = load_scenario(ROOT / "scenarios" / "circle_disturbance_step.toml",
                             {"simulation.duration": 3.0, "simulation.coupling": "jacobi"})
    ssp = export_ssp(scenario, tmp_path / "step.ssp", fmi_version=2)
    with zipfile.ZipFile(ssp) as archive:
        assert "resources/disturbance.fmu" in archive.namelist()
    run = wmr_cosim.run(scenario, link="inproc")
    poses = ecos_trajectory(ssp, scenario.n_steps, scenario.step)[:scenario.n_steps]
    assert np.max(np.abs(poses - _bench_pose(run))) <= 1e-9


@pytest.mark.parametrize("overrides, file, match", [
    ({}, ROOT / "examples" / "laws" / "lookahead.toml", r"controller\.kind: got 'wmr_example_laws.*a user law is Python"),
    ({"faults.measurement_drop": 0.1}, ROOT / "scenarios" / "paper_c1.toml", r"faults: got 'active faults', expected no faults"),
])
def test_what_cannot_be_exported_is_refused_by_name(tmp_path, capsys, overrides, file, match):
    with pytest.raises(ExportError, match=match):
        export_ssp(load_scenario(file, overrides), tmp_path / "x.ssp")
    argv = ["export", "ssp", str(file), "--out", str(tmp_path / "x.ssp")]
    for key, value in overrides.items():
        argv += ["--set", f"{key}={value}"]
    assert cli(argv) == 2
    assert "wmr-cosim:" in capsys.readouterr().err
    assert not (tmp_path / "x.ssp").exists()


@pytest.mark.parametrize("name", ["paper_c1", "paper_c2", "figure_eight_noise", "circle_disturbance_step",
                                  "waypoints_s_curve", "unmodeled_dynamics"])
def test_every_shipped_scenario_with_a_built_in_law_exports(tmp_path, name):
    """Each runs in Ecos to its bench jacobi run (1 s of it here; the paper cases in full above)."""
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml",
                             {"simulation.duration": 1.0, "simulation.coupling": "jacobi", "simulation.mode": "lockstep"})
    ssp = export_ssp(scenario, tmp_path / f"{name}.ssp", fmi_version=2)
    run = wmr_cosim.run(scenario, link="inproc")
    poses = ecos_trajectory(ssp, scenario.n_steps, scenario.step)[:scenario.n_steps]
    assert np.max(np.abs(poses - _bench_pose(run))) <= 1e-9
