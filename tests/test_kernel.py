"""The step kernel (orchestration/kernel): a lockstep run it takes gives the Python loop's
numbers bit for bit, and ends where and as the Python loop ends it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orchestration import kernel
from orchestration.links import InprocLink
from orchestration.recorders.timeseries import read_timeseries
from orchestration.run import run_scenario
from orchestration.scenario import load_scenario

from _foreign_fmu import KINEMATIC_CAR_VARIABLES, build_kinematic_car

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

#: the loop's own time (us per step): the round trip in Python, the law's step in C
TIMED = {"rtt_us"}


def _run(scenario, out_dir: Path, *, use_kernel: bool, monkeypatch, link=None, live=None,
         expect_kernel: bool | None = None, progress=None):
    """Run with the kernel on or off; assert it took the run (by default: when on)."""
    taken = []
    real_loop = kernel.kernel_loop

    def spy(*args, **kwargs):
        taken.append(True)
        return real_loop(*args, **kwargs)

    monkeypatch.setattr(kernel, "ENABLED", use_kernel)
    monkeypatch.setattr(kernel, "kernel_loop", spy)
    result = run_scenario(scenario, out_dir, link or InprocLink(), link_name="inproc", keep_series=True, live=live,
                          progress=progress)
    expected = use_kernel if expect_kernel is None else expect_kernel
    assert bool(taken) == expected, "the kernel took the run" if taken else "the kernel did not take the run"
    return result


def _assert_same(kernel_result, python_result, kernel_dir: Path, python_dir: Path) -> None:
    assert kernel_result.status == python_result.status
    assert kernel_result.columns == python_result.columns
    assert kernel_result.series.shape == python_result.series.shape
    for j, name in enumerate(kernel_result.columns):
        if name not in TIMED:
            assert np.array_equal(kernel_result.series[:, j], python_result.series[:, j], equal_nan=True), name
    # the files too: the CSV number for number, the metrics but for the loop's timing
    a, b = read_timeseries(kernel_dir / "timeseries.csv"), read_timeseries(python_dir / "timeseries.csv")
    for name in a:
        if name not in TIMED:
            assert np.array_equal(a[name], b[name], equal_nan=True), name
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (kernel_dir, python_dir))
    for key in set(ma) | set(mb):
        if key not in ("timing", "started", "finished"):   # the clock, not the numbers
            assert ma.get(key) == mb.get(key), key


def _both(scenario, tmp_path: Path, monkeypatch, **kwargs):
    results = {}
    for use_kernel in (True, False):
        out = tmp_path / ("kernel" if use_kernel else "python")
        results[use_kernel] = (_run(scenario, out, use_kernel=use_kernel, monkeypatch=monkeypatch, **kwargs), out)
    (k_result, k_dir), (p_result, p_dir) = results[True], results[False]
    _assert_same(k_result, p_result, k_dir, p_dir)
    return k_result, p_result


@pytest.mark.parametrize("coupling", ["feedthrough", "jacobi"])
@pytest.mark.parametrize("name", ["paper_c1", "paper_c2", "figure_eight_noise", "circle_disturbance_step",
                                  "unmodeled_dynamics", "waypoints_s_curve"])
def test_every_shipped_scenario_gives_the_python_loops_numbers(name, coupling, tmp_path, monkeypatch):
    scenario = load_scenario(SCENARIOS / f"{name}.toml", {"simulation.duration": 1.5, "simulation.coupling": coupling})
    result, _ = _both(scenario, tmp_path, monkeypatch)
    assert result.status == "ok" and result.series.shape[0] == scenario.n_steps


@pytest.mark.parametrize("law", ["hc", "fc", "ftc"])
def test_every_built_in_law_gives_the_python_loops_numbers(law, tmp_path, monkeypatch):
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0, "controller.kind": law})
    result, _ = _both(scenario, tmp_path, monkeypatch)
    assert result.status == "ok"


def test_a_run_longer_than_a_block_with_a_disturbance_step_inside_gives_the_same_numbers(tmp_path, monkeypatch):
    """Several recorder blocks; the disturbance switches on mid-block, the FMU is set d_ext only then."""
    scenario = load_scenario(SCENARIOS / "circle_disturbance_step.toml",
                             {"simulation.duration": 3.0, "disturbance.step_time": 1.234})
    result, _ = _both(scenario, tmp_path, monkeypatch)
    d2 = result.series[:, result.columns.index("d2")]
    assert d2[0] == 0.0 and d2[-1] == 0.2   # the step happened inside the run


@pytest.fixture(scope="module")
def faulty_cars(tmp_path_factory) -> Path:
    """Paper C1 on the hand-written car (four outputs, no d), plain and with a planted fault at 0.4 s."""
    root = tmp_path_factory.mktemp("cars")
    for name, fault in (("Plain", None), ("Refuses", (1, 0.4)), ("Diverges", (2, 0.4))):
        build_kinematic_car(root / "models", name=f"{name}.fmu", fault=fault)
        plant = "\n[plant]\nfmu = \"models/%s.fmu\"\n[plant.variables]\n" % name + "\n".join(
            f'{role} = "{var}"' for role, var in KINEMATIC_CAR_VARIABLES.items()) + "\n"
        (root / f"{name}.toml").write_text((SCENARIOS / "paper_c1.toml").read_text(encoding="utf-8") + plant,
                                           encoding="utf-8")
    return root


@pytest.mark.usefixtures("private_fmu_cache")
def test_a_plant_without_d_outputs_gives_the_same_numbers(faulty_cars, tmp_path, monkeypatch):
    scenario = load_scenario(faulty_cars / "Plain.toml", {"simulation.duration": 1.0})
    result, _ = _both(scenario, tmp_path, monkeypatch)
    assert result.status == "ok"


@pytest.mark.usefixtures("private_fmu_cache")
def test_a_refused_do_step_ends_the_run_as_the_python_loop_ends_it(faulty_cars, tmp_path, monkeypatch):
    scenario = load_scenario(faulty_cars / "Refuses.toml", {"simulation.duration": 1.0})
    result, python = _both(scenario, tmp_path, monkeypatch)
    assert result.status != "ok"
    assert "DoStep" in result.metrics["message"] and result.metrics["message"] == python.metrics["message"]
    assert result.metrics["steps"] == python.metrics["steps"] == 401   # step 400 recorded, then refused


@pytest.mark.usefixtures("private_fmu_cache")
def test_a_state_gone_nan_ends_the_run_diverged_at_the_same_step(faulty_cars, tmp_path, monkeypatch):
    scenario = load_scenario(faulty_cars / "Diverges.toml", {"simulation.duration": 1.0})
    result, python = _both(scenario, tmp_path, monkeypatch)
    assert result.status == "diverged"
    assert result.metrics["message"] == python.metrics["message"]
    assert "plant state is not finite at step 401" in result.metrics["message"]


def test_a_law_that_refuses_the_reference_ends_the_run_as_the_python_loop_ends_it(tmp_path, monkeypatch):
    """A reference standing still (which a scenario refuses up front, so put in after it): the
    heading is undefined, the law refuses step 0."""
    from controller_service.references import Sinusoid
    from orchestration.scenario.model import Scenario

    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 0.5})
    monkeypatch.setattr(Scenario, "reference", lambda self: Sinusoid(speed=0.0, amplitude=0.0))
    result, python = _both(scenario, tmp_path, monkeypatch)
    assert result.status == "law_error"
    assert "speed is zero" in result.metrics["message"] and result.metrics["message"] == python.metrics["message"]


def test_progress_is_called_at_the_steps_the_python_loop_calls_it(tmp_path, monkeypatch):
    """After step k is done, not after the block (a caller may wait in it, as the live tests do)."""
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 2.5})
    calls = {}
    for use in (True, False):
        seen = calls[use] = []
        _run(scenario, tmp_path / str(use), use_kernel=use, monkeypatch=monkeypatch, progress=seen.append)
    assert calls[True] == calls[False] == list(range(0, 2500, 25))


class _EveryTenth:
    """A live stream's interface (orchestration.live.LiveStream): samples every 10th step."""

    def __init__(self):
        self.next_k, self.last_k, self.samples = 0, -1, []

    def offer(self, k, raw, timing):
        self.samples.append((k, np.frombuffer(bytes(raw), dtype=float)[:-1]))   # the row but its rtt
        self.last_k, self.next_k = k, k + 10

    def publish_end(self, *args, **kwargs):
        pass

    def __getattr__(self, name):   # the stream's other calls (start, status, close): nothing to do
        return lambda *args, **kwargs: None


def test_the_live_stream_is_offered_the_same_steps_and_values(tmp_path, monkeypatch):
    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.duration": 1.2})
    streams = {use: _EveryTenth() for use in (True, False)}
    for use, stream in streams.items():
        _run(scenario, tmp_path / str(use), use_kernel=use, monkeypatch=monkeypatch, live=stream)
    a, b = streams[True].samples, streams[False].samples
    assert [k for k, _ in a] == [k for k, _ in b] and len(a) >= 120
    assert all(np.array_equal(x, y, equal_nan=True) for (_, x), (_, y) in zip(a, b))


class _PythonStep(InprocLink):
    """An in-process link whose step is Python code of its own: the kernel must not go round it."""

    def step(self, k, q, ref, *, reset=False):
        return super().step(k, q, ref, reset=reset)


@pytest.mark.parametrize("case", ["link of its own", "faults", "burst noise"])
def test_a_run_the_kernel_cannot_take_takes_the_python_loop(case, tmp_path, monkeypatch):
    overrides, link = {"simulation.duration": 0.3}, None
    if case == "link of its own":
        link = _PythonStep()
    elif case == "faults":
        overrides["faults.command_drop"] = 0.1
    else:
        overrides.update({"faults.burst_start": 0.1, "faults.burst_end": 0.2, "faults.burst_std": [0.01] * 4})
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", overrides)
    result = _run(scenario, tmp_path, use_kernel=True, expect_kernel=False, monkeypatch=monkeypatch, link=link)
    assert result.status == "ok" and result.series.shape[0] == scenario.n_steps
