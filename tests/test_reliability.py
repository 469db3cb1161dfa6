"""Nothing lost: a run killed at any moment leaves whole rows and a metrics.json that says so."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestration.recorders.timeseries import COLUMNS, read_timeseries

ROOT = Path(__file__).resolve().parent.parent


# long enough that even a fast in-process run is still going when the kill comes (up to 2.5 s in)
def _start(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", str(ROOT / "scenarios/paper_c2.toml"),
                             "--out", str(out), "--set", "simulation.duration=1000", "--no-figures", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_for(path: Path, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.02)


@pytest.mark.parametrize("link", ["inproc", "zenoh"])
def test_sigkill_of_the_orchestrator_at_random_moments_leaves_a_readable_run(tmp_path, link):
    rng = random.Random(2026)
    for attempt in range(3):
        out = tmp_path / f"{link}-{attempt}"
        proc = _start(out, "--link", link)
        _wait_for(out / "timeseries.csv")
        time.sleep(rng.uniform(0.0, 2.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while json.loads((out / "metrics.json").read_text())["status"] == "running":
            assert time.monotonic() < deadline, "metrics.json still says running"
            time.sleep(0.05)
        metrics = json.loads((out / "metrics.json").read_text())
        text = (out / "timeseries.csv").read_text()
        lines = text.splitlines()
        assert lines[0].split(",") == list(COLUMNS)
        assert text.endswith("\n")
        assert all(line.count(",") == len(COLUMNS) - 1 for line in lines)
        series = read_timeseries(out / "timeseries.csv")
        n = len(series["time"])
        assert metrics["status"] == "killed" and metrics["steps"] == n
        # rows are consecutive steps from 0: nothing missing, nothing torn
        assert list(series["time"][:3]) == [0.0, 0.001, 0.002][:n]
        if n > 1:
            assert (abs(series["time"][1:] - series["time"][:-1] - 1e-3) < 1e-9).all()



def test_an_embedded_service_does_not_outlive_a_killed_orchestrator(tmp_path):
    out = tmp_path / "run"
    proc = _start(out, "--link", "zenoh")
    _wait_for(out / "timeseries.csv")
    children = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "controller_service"], capture_output=True,
                              text=True).stdout.split()
    assert len(children) == 1
    service_pid = int(children[0])
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 10
    while True:
        try:
            with open(f"/proc/{service_pid}/status") as f:
                state = next(line for line in f if line.startswith("State:"))
            if "Z" in state.split()[1]:
                break          # exited, waiting to be reaped by init
        except FileNotFoundError:
            break              # exited and reaped
        assert time.monotonic() < deadline, "the embedded service outlived its orchestrator"
        time.sleep(0.05)
