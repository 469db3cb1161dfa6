"""Controller loss at the orchestrator level: ``wmr-cosim run --connect`` to a service the test owns.

The service is SIGKILLed (it vanishes: its liveliness token goes, ``ControllerLost``) or
SIGSTOPped (it hangs: the step timeout fires in lockstep, the watchdog in real time) in the
middle of a run. Each test measures how long the orchestrator takes to notice and end the run,
from the signal to the final metrics.json (status no longer ``running``) and to process exit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestration.links import EmbeddedService
from orchestration.recorders.timeseries import COLUMNS, REALTIME_COLUMNS, read_timeseries

#: run alone by make test (a lost controller is found within a time (1 s, the 20 ms watchdog))
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_c2.toml"


def start_run(out: Path, endpoint: str, service_id: str, *extra: str) -> subprocess.Popen:
    """Start ``wmr-cosim run`` of paper_c2 against a deployed service.

    Parameters
    ----------
    out : Path
        Output directory of the run.
    endpoint, service_id : str
        The service's Zenoh endpoint and id (``--connect``, ``--service-id``).
    *extra : str
        More command-line options (``--mode``, ``--set k=v``).

    Returns
    -------
    subprocess.Popen
        The orchestrator process (its output is discarded).
    """
    return subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIO), "--out", str(out),
                             "--no-figures", "--connect", endpoint, "--service-id", service_id, *extra],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def csv_rows(out: Path) -> int:
    """Number of complete data rows in ``out/timeseries.csv`` so far (0 if it does not exist yet)."""
    try:
        data = (out / "timeseries.csv").read_bytes()
    except FileNotFoundError:
        return 0
    return max(0, data.count(b"\n") - 1)


def wait_for_rows(out: Path, proc: subprocess.Popen, rows: int, timeout: float = 30.0) -> None:
    """Poll until the run has streamed at least ``rows`` rows; fail if it ends or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while csv_rows(out) < rows:
        assert proc.poll() is None, f"the run ended early ({proc.returncode}): {proc.stderr.read().decode()}"
        assert time.monotonic() < deadline, f"fewer than {rows} rows in {out / 'timeseries.csv'} after {timeout} s"
        time.sleep(0.01)


def metrics_status(out: Path) -> str | None:
    """The status in ``out/metrics.json``, None while it cannot be read."""
    try:
        return json.loads((out / "metrics.json").read_text(encoding="utf-8"))["status"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def wait_for_end(out: Path, proc: subprocess.Popen, since: float, timeout: float = 20.0) -> tuple[float, float, int]:
    """Poll until metrics.json leaves ``running`` and the process exits.

    Parameters
    ----------
    since : float
        ``time.monotonic()`` of the fault; the delays are measured from it.

    Returns
    -------
    (metrics_delay, exit_delay, returncode)
        Seconds from ``since`` to the final metrics.json and to process exit, and the exit status.
        A process still running after ``timeout`` is killed and the test fails.
    """
    deadline = since + timeout
    metrics_delay = exit_delay = None
    while metrics_delay is None or exit_delay is None:
        now = time.monotonic()
        if metrics_delay is None and metrics_status(out) not in (None, "running"):
            metrics_delay = now - since
        if exit_delay is None and proc.poll() is not None:
            exit_delay = now - since
        if now > deadline:
            proc.kill()
            proc.wait()
            pytest.fail(f"the run did not end within {timeout} s of the fault "
                        f"(metrics after {metrics_delay}, exit after {exit_delay})")
        time.sleep(0.005)
    return metrics_delay, exit_delay, proc.returncode


def check_whole_rows(out: Path, realtime: bool = False) -> dict:
    """Assert timeseries.csv holds whole rows only, as many as metrics.json says; returns metrics.json."""
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    text = (out / "timeseries.csv").read_text(encoding="utf-8")
    lines = text.splitlines()
    columns = COLUMNS + (REALTIME_COLUMNS if realtime else ())
    assert lines[0].split(",") == list(columns)
    assert text.endswith("\n")
    assert all(line.count(",") == len(columns) - 1 for line in lines)
    assert metrics["steps"] == len(lines) - 1 > 0
    return metrics


@pytest.fixture
def service():
    """A controller service subprocess of this test's own; stopped (SIGCONT first) and reaped at the end."""
    with EmbeddedService() as svc:
        yield svc


def _signal_mid_run(service: EmbeddedService, out: Path, sig: int, *extra: str):
    proc = start_run(out, service.endpoint, service.service_id, *extra)
    try:
        wait_for_rows(out, proc, 300)
        assert metrics_status(out) == "running"
        fault = time.monotonic()
        os.kill(service.pid, sig)
        metrics_delay, exit_delay, rc = wait_for_end(out, proc, fault)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if sig == signal.SIGSTOP:
            os.kill(service.pid, signal.SIGCONT)
    stderr = proc.stderr.read().decode()
    proc.stderr.close()
    print(f"{signal.Signals(sig).name} {' '.join(extra)}: metrics.json final after {metrics_delay:.3f} s, "
          f"process exit after {exit_delay:.3f} s, rc {rc}")
    return metrics_delay, exit_delay, rc, stderr


def test_sigkill_of_the_service_ends_a_lockstep_run_within_1_s(service, tmp_path):
    metrics_delay, exit_delay, rc, stderr = _signal_mid_run(service, tmp_path, signal.SIGKILL,
                                                            "--set", "simulation.duration=60")
    assert rc == 3, stderr
    metrics = check_whole_rows(tmp_path)
    assert metrics["status"] in ("controller_lost", "controller_timeout")
    assert metrics_delay < 1.0 and exit_delay < 1.0


def test_sigstop_of_the_service_times_a_lockstep_run_out_within_about_1_s(service, tmp_path):
    metrics_delay, exit_delay, rc, stderr = _signal_mid_run(service, tmp_path, signal.SIGSTOP,
                                                            "--set", "simulation.duration=60")
    assert rc == 3, stderr
    metrics = check_whole_rows(tmp_path)
    assert metrics["status"] == "controller_timeout"
    assert "within 0.5 s" in metrics["message"]
    # 0.5 s step timeout (+ up to 50 ms watchdog tick) + up to 0.5 s for the close request
    # ZenohLink.close sends to the stopped service, before the final metrics are written
    assert metrics_delay < 1.25
    assert exit_delay < 2.0


def test_sigstop_in_real_time_trips_the_watchdog_and_stops_safely(service, tmp_path):
    metrics_delay, exit_delay, rc, stderr = _signal_mid_run(service, tmp_path, signal.SIGSTOP,
                                                            "--mode", "realtime", "--set", "simulation.duration=30")
    assert rc == 3, stderr
    metrics = check_whole_rows(tmp_path, realtime=True)
    assert metrics["status"] == "controller_stale"
    assert "safe stop" in metrics["message"]
    assert metrics["timing"]["stale_commands"] >= 1
    assert metrics["steps"] < 29_000   # stopped, not run to the end
    assert metrics_delay < 1.0 and exit_delay < 1.5


def test_sigstop_in_real_time_with_hold_holds_the_last_command_to_the_end(service, tmp_path):
    out = tmp_path
    proc = start_run(out, service.endpoint, service.service_id, "--mode", "realtime",
                     "--set", "simulation.duration=4", "--set", "realtime.on_stale=hold")
    stopped = False
    try:
        wait_for_rows(out, proc, 300)
        os.kill(service.pid, signal.SIGSTOP)
        stopped = True
        rows_at_stop = csv_rows(out)
        # the plant keeps being stepped on the held command while the service is stopped
        deadline = time.monotonic() + 5.0
        while csv_rows(out) < rows_at_stop + 800:
            assert proc.poll() is None, "the run ended while the service was stopped"
            assert time.monotonic() < deadline, "the run did not go on while the service was stopped"
            time.sleep(0.01)
        os.kill(service.pid, signal.SIGCONT)
        stopped = False
        rc = proc.wait(timeout=20)
    finally:
        if stopped:
            os.kill(service.pid, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read().decode()
    proc.stderr.close()
    assert rc == 0, stderr
    metrics = check_whole_rows(out, realtime=True)
    assert metrics["status"] == "ok"
    assert metrics["steps"] == 4000
    # about 0.8 s at 1 kHz on a command older than the 20 ms watchdog (the recorded true age; the
    # watchdog's own count leaves out the steps just after a stall of the loop, which a loaded
    # machine brings), and the watchdog said so
    ages = read_timeseries(out / "timeseries.csv")["cmd_age_us"]
    assert (ages > 20_000).sum() > 500
    assert metrics["timing"]["stale_commands"] >= 1
    assert metrics["timing"]["cmd_age_us"]["max"] > 500_000
