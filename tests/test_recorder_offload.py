"""Blocks derived in the CSV writer's process give the numbers derived in the run's own, and a
writer that dies mid-run ends the run with a clear status and keeps its rows."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from orchestration.links import InprocLink
from orchestration.recorders import csv as csv_module
from orchestration.recorders import recorder as recorder_module
from orchestration.recorders.csv import TimeseriesCsv
from orchestration.recorders.recorder import Recorder
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.scenario import load_scenario

#: run alone by make test (real-time runs and a stalled writer)
pytestmark = pytest.mark.serial

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

#: the keys of metrics.json that describe when and how fast, not what
_CLOCK_KEYS = ("timing", "started", "finished")


def _numbers(metrics: dict) -> dict:
    return {key: value for key, value in metrics.items() if key not in _CLOCK_KEYS}


def _csv_without_rtt(path: Path) -> dict:
    columns = read_timeseries(path)
    columns.pop("rtt_us")   # a measured round trip, different every run
    return columns


class PythonLoopLink(InprocLink):
    """The in-process link as a link of its own: the Python loop steps the run, not the step
    kernel, and so the writer may derive (the kernel's runs derive here, ``fast_loop``)."""


@pytest.fixture
def writer_derives_short_runs(monkeypatch):
    """Short runs derived in the writer process too (normally from WRITER_DERIVES_FROM_STEPS on)."""
    monkeypatch.setattr(recorder_module, "WRITER_DERIVES_FROM_STEPS", 1)


@pytest.mark.parametrize("scenario_name,overrides", [
    ("paper_c2.toml", {"simulation.duration": 2.5}),                   # HC: L2 sums too
    ("circle_disturbance_step.toml", {"simulation.duration": 2.5}),
    ("paper_c1.toml", {"simulation.duration": 1.234, "controller.kind": "fc"}),   # a partial last block
])
def test_deriving_in_the_writer_process_gives_the_numbers_derived_here(tmp_path, scenario_name, overrides,
                                                                       writer_derives_short_runs):
    scenario = load_scenario(SCENARIOS / scenario_name, overrides)
    offloaded = run_scenario(scenario, tmp_path / "offloaded", PythonLoopLink(), keep_series=False)
    here = run_scenario(scenario, tmp_path / "here", InprocLink(), keep_series=True)
    bare = run_scenario(scenario, None, InprocLink(), keep_series=False)
    assert offloaded.status == here.status == bare.status == "ok"
    assert _numbers(offloaded.metrics) == _numbers(here.metrics)
    assert {k: v for k, v in _numbers(bare.metrics).items() if k != "service"} == \
        {k: v for k, v in _numbers(here.metrics).items() if k != "service"}
    assert offloaded.metrics["steps"] == scenario.n_steps
    rtt = offloaded.columns.index("rtt_us")
    figure_rows = [[row[:rtt] + row[rtt + 1:] for row in result.figure_rows] for result in (offloaded, here)]
    assert figure_rows[0] and np.array_equal(*figure_rows, equal_nan=True)
    a, b = _csv_without_rtt(tmp_path / "offloaded" / "timeseries.csv"), _csv_without_rtt(tmp_path / "here" / "timeseries.csv")
    assert list(a) == list(b)
    for name in a:
        assert np.array_equal(a[name], b[name], equal_nan=True), name
    on_disk = json.loads((tmp_path / "offloaded" / "metrics.json").read_text())
    assert on_disk["iae"] == here.metrics["iae"] and on_disk["status"] == "ok"


@pytest.mark.parametrize("out,keep_series,mode,duration,fast_loop,in_writer", [
    ("csv", False, "lockstep", 20.0, False, True),     # long: the writer derives
    ("csv", False, "lockstep", 19.999, False, False),  # short: the writer's start-up would cost more
    ("csv", False, "realtime", 0.1, False, True),      # real time: always the writer
    ("csv", True, "lockstep", 20.0, False, False),     # the series is kept here
    (None, False, "lockstep", 20.0, False, False),     # no CSV, no writer
    ("csv", False, "lockstep", 20.0, True, False),     # stepped in C: the writer is the slower side
])
def test_where_the_blocks_are_derived(tmp_path, out, keep_series, mode, duration, fast_loop, in_writer):
    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.duration": duration, "simulation.mode": mode})
    recorder = Recorder(scenario, tmp_path if out else None, realtime=mode == "realtime", keep_series=keep_series,
                        fast_loop=fast_loop)
    try:
        assert recorder._derive_here is not in_writer
        assert (getattr(recorder.csv, "derive", None) is not None) is in_writer
    finally:
        recorder.close()


def test_a_run_the_kernel_steps_derives_here_and_one_it_does_not_in_the_writer(tmp_path, monkeypatch):
    made = []
    real = Recorder.__init__

    def spy(self, *args, **kwargs):
        real(self, *args, **kwargs)
        made.append(self._derive_here)

    monkeypatch.setattr(Recorder, "__init__", spy)
    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.duration": 20.0})
    for name, link in (("kernel", InprocLink()), ("python", PythonLoopLink())):
        assert run_scenario(scenario, tmp_path / name, link).status == "ok"
    assert made == [True, False]


def _writer_children() -> list[int]:
    """Pids of this process's CSV writer children."""
    pids = []
    for task in os.listdir(f"/proc/{os.getpid()}/task"):
        with open(f"/proc/{os.getpid()}/task/{task}/children", encoding="ascii") as children:
            for pid in children.read().split():
                try:
                    with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
                        if b"_csv_writer" in cmdline.read():
                            pids.append(int(pid))
                except FileNotFoundError:
                    pass
    return pids


def test_a_writer_that_dies_mid_run_ends_the_run_with_its_rows_on_disk(tmp_path, writer_derives_short_runs):
    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.duration": 6.0})
    killed = []

    def kill_the_writer(k: int) -> None:
        if k >= 3000 and not killed:
            # once it has written some rows (it starts slower than the loop runs)
            csv_path = tmp_path / "timeseries.csv"
            deadline = time.monotonic() + 30.0
            while csv_path.read_bytes().count(b"\n") < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            killed.extend(_writer_children())
            for pid in killed:
                os.kill(pid, signal.SIGKILL)

    result = run_scenario(scenario, tmp_path, PythonLoopLink(), progress=kill_the_writer)
    assert killed, "no CSV writer child found to kill"
    assert result.status == "error"
    assert "CSV writer" in result.metrics["message"] and str(tmp_path / "timeseries.csv") in result.metrics["message"]
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["status"] == "error" and on_disk["message"] == result.metrics["message"]
    rows = read_timeseries(tmp_path / "timeseries.csv")["time"]
    assert 0 < len(rows) < scenario.n_steps
    assert np.array_equal(rows, np.arange(len(rows)) * scenario.step)   # whole rows, in order


def test_a_stalled_writer_holds_up_at_most_queued_bytes_here_and_then_gets_every_row(tmp_path, monkeypatch):
    """Past the bound the run waits for the writer instead of filling memory (a C loop outruns it)."""
    monkeypatch.setattr(csv_module, "QUEUED_BYTES", 1 << 20)
    columns = tuple(f"c{i}" for i in range(8))
    writer = TimeseriesCsv(tmp_path / "rows.csv", columns)
    os.kill(writer.writer_pid, signal.SIGSTOP)
    sent: list[int] = []

    def send() -> None:
        for i in range(100):   # 64 kB blocks, 6.4 MB in all: more than the pipe and the queue hold
            writer.write_block(np.arange(8000.0).reshape(1000, 8) + i)
            sent.append(i)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        time.sleep(1.0)
        assert sender.is_alive() and writer._queued <= 1 << 20
        # what is held: the queue's 1 MB, the block being written, the pipe's PIPE_BYTES
        assert len(sent) <= (2 * (1 << 20) + (1 << 20)) // 64_000 + 2
    finally:
        os.kill(writer.writer_pid, signal.SIGCONT)
    sender.join(30)
    writer.close()
    rows = np.loadtxt(tmp_path / "rows.csv", delimiter=",", skiprows=1)
    assert rows.shape == (100_000, 8)
    assert np.array_equal(rows[::1000, 0], np.arange(100) * 1.0) and rows[-1, -1] == 7999.0 + 99
