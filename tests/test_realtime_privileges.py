"""Real-time privileges (controller_service/realtime.py): the settings, the scenario keys and
options, what a run reports it got — with the privilege (root here), without it (capabilities
dropped with setpriv), and under two CPU hogs. No test asserts a latency or a wall-clock time.
"""

from __future__ import annotations

import gc
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.bench_realtime import cpu_hogs
from controller_service.realtime import (DEFAULT_PRIORITY, GcHold, RealtimeError, RealtimePrivileges, RealtimeSettings,
                                         fifo_allowed, observe, parse_cpu_list, service_arguments)
from orchestration.recorders.timeseries import COLUMNS, REALTIME_COLUMNS
from orchestration.recorders.csv import TimeseriesCsv
from orchestration.scenario import ScenarioError, load_scenario

#: run alone by make test (real-time runs and the scheduling of threads)
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parent.parent
C1 = ROOT / "scenarios" / "paper_c1.toml"
#: what a process started under it cannot have: the real-time scheduler and unlimited mlock
NO_PRIVILEGE = ["setpriv", "--bounding-set", "-sys_nice,-ipc_lock", "--inh-caps", "-sys_nice,-ipc_lock"]
WARNING = "real-time privileges not granted"


def _run(out: Path, *extra: str, prefix: tuple[str, ...] = (), duration: float = 1.0) -> subprocess.CompletedProcess:
    command = [*prefix, sys.executable, "-m", "wmr_cosim", "run", str(C1), "--out", str(out), "--mode",
               "realtime", "--no-figures", "--set", f"simulation.duration={duration:g}",
               # a generous watchdog: these tests check what the run got, not the machine's jitter
               "--set", "realtime.watchdog=0.5", *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=180,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture
def privileged():
    """These tests need the privilege they check (root or CAP_SYS_NICE; the CI runs as root)."""
    assert fifo_allowed(), "this test needs root or CAP_SYS_NICE: SCHED_FIFO is refused to this process"


@pytest.mark.parametrize("text, cpus", [("1", (1,)), ("0,2", (0, 2)), ("0-3", (0, 1, 2, 3)), ("3,0-1", (0, 1, 3))])
def test_cpu_lists_read_like_taskset(text, cpus):
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize("text", ["", "a", "2-1", "-1", "1,,2"])
def test_bad_cpu_lists_are_refused(text):
    with pytest.raises(RealtimeError, match=r"expected a CPU list like 0,2-3"):
        parse_cpu_list(text)


@pytest.mark.parametrize("kwargs, match", [
    ({"priority": 100}, r"priority: got 100, expected an integer in 0\.\.99"),
    ({"priority": -1}, r"priority: got -1"),
    ({"priority": True}, r"priority: got True"),
    ({"cpus": (-1,)}, r"cpus: got \(-1,\), expected CPU numbers >= 0"),
])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(RealtimeError, match=match):
        RealtimeSettings(**kwargs)


def test_the_embedded_service_gets_the_runs_settings():
    assert service_arguments(RealtimeSettings()) == ["--rt-priority", "0"]   # wmr-controller's default is 50
    assert service_arguments(RealtimeSettings(priority=80, cpus=(1, 0))) == ["--rt-priority", "80", "--cpu", "0,1"]
    assert service_arguments(RealtimeSettings(priority=50, lock_memory=False)) == ["--rt-priority", "50",
                                                                                   "--no-lock-memory"]


@pytest.mark.parametrize("text, match", [
    ("[realtime]\npriority = 100\n", r"s\.toml: realtime\.priority: got 100, expected an integer in \[0, 99\]"),
    ("[realtime]\npriority = 1.5\n", r"s\.toml: realtime\.priority: got 1\.5, expected an integer"),
    ("[realtime]\npriority = 'high'\n", r"realtime\.priority: got 'high', expected an integer"),
    ("[realtime]\ncpu = [4096]\n", r"s\.toml: realtime\.cpu: got \[4096\], expected a list of CPU numbers in 0\.\."),
    ("[realtime]\ncpu = 'x'\n", r"realtime\.cpu: got 'x', expected a list of CPU numbers"),
    ("[realtime]\ncpu = [true]\n", r"realtime\.cpu: got \[True\], expected a list of CPU numbers"),
    ("[realtime]\nlock_memory = 'yes'\n", r"s\.toml: realtime\.lock_memory: got 'yes', expected true or false"),
])
def test_scenario_keys_are_validated(tmp_path, text, match):
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError, match=match):
        load_scenario(path)


def test_scenario_keys_give_the_settings(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[realtime]\npriority = 70\ncpu = '0'\nlock_memory = false\n", encoding="utf-8")
    assert load_scenario(path).realtime_settings() == RealtimeSettings(priority=70, cpus=(0,), lock_memory=False)
    # as shipped: ros2_control's priority, memory locked
    assert load_scenario(C1).realtime_settings() == RealtimeSettings(priority=DEFAULT_PRIORITY) \
        == RealtimeSettings(priority=50, lock_memory=True)


@pytest.mark.parametrize("argv, match", [
    (["--rt-priority", "100"], r"--rt-priority: got '100', expected an integer in 0\.\.99"),
    (["--rt-priority", "x"], r"--rt-priority: got 'x'"),
    (["--cpu", "1-0"], r"--cpu: got '1-0', expected a CPU list"),
    (["--cpu", "4096"], r"realtime\.cpu: got \[4096\], expected a list of CPU numbers"),
])
def test_bad_options_exit_2_before_running(tmp_path, argv, match):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(C1), "--out", str(out),
                           "--link", "inproc", "--mode", "realtime", *argv], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2
    assert re.search(match, proc.stderr), proc.stderr
    assert not out.exists()


def test_the_collector_is_held_across_nested_loops_and_released_after_the_last():
    hold = GcHold()
    assert gc.isenabled()
    hold.acquire()
    hold.acquire()
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    hold.release()
    assert not gc.isenabled()                  # one loop still runs
    hold.release()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_a_stalled_csv_writer_does_not_block_the_loop_for_several_blocks(tmp_path):
    # A 200-row block of real-time rows (65,600 bytes) overflowed the default 64 KiB pipe, so
    # the loop blocked every 200 steps until the writer had formatted the previous block.
    import signal
    import threading

    columns = COLUMNS + REALTIME_COLUMNS
    csv = TimeseriesCsv(tmp_path / "t.csv", columns)
    rows = 800                                            # four blocks
    written = threading.Event()

    def loop() -> None:
        for k in range(rows):
            csv.write((float(k),) * len(columns))
        written.set()

    os.kill(csv._proc.pid, signal.SIGSTOP)                # the writer gets no CPU at all
    try:
        writer = threading.Thread(target=loop, daemon=True)
        writer.start()
        assert written.wait(30.0), "the loop blocked on the stalled CSV writer"
    finally:
        os.kill(csv._proc.pid, signal.SIGCONT)
    writer.join()
    csv.close()
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert len(lines) == rows + 1 and lines[-1].split(",")[0] == repr(float(rows - 1))


def test_privileges_reach_every_thread_and_are_given_back(privileged):
    import threading

    started = threading.Event()
    stop = threading.Event()
    worker = threading.Thread(target=lambda: (started.set(), stop.wait()), daemon=True)
    worker.start()
    started.wait()
    try:
        with RealtimePrivileges(RealtimeSettings(priority=60, cpus=(0,))) as privileges:
            got = privileges.report()
            assert (got["policy"], got["priority"], got["cpus"]) == ("SCHED_FIFO", 60, [0])
            assert os.sched_getscheduler(worker.native_id) == os.SCHED_FIFO   # not only the loop thread
            assert set(got["threads"]) == {"SCHED_FIFO 60"}
            assert got["memory_locked"] and got["memory_locked_kb"] > 0 and got["gc_enabled"] is False
        assert got["problems"] == []
        after = observe()
        assert after["policy"] == "SCHED_OTHER" and after["gc_enabled"] is True
        assert os.sched_getscheduler(worker.native_id) == os.SCHED_OTHER
        assert after["cpus"] == sorted(os.sched_getaffinity(0)) and len(after["cpus"]) == os.cpu_count()
    finally:
        stop.set()


@pytest.mark.parametrize("order", ["first_out_first", "last_out_first"])
def test_overlapping_holders_give_every_thread_back_its_scheduling_when_the_last_lets_go(privileged, order):
    """Two real-time runs in threads of one process overlap: neither's "before" is the other's "during"."""
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    cpus = os.sched_getaffinity(0)
    first = RealtimePrivileges(RealtimeSettings(priority=50, cpus=(0,), lock_memory=False)).apply()
    second = RealtimePrivileges(RealtimeSettings(priority=60, lock_memory=False)).apply()
    try:
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == (os.SCHED_FIFO, 60)
        (first if order == "first_out_first" else second).release()
        assert os.sched_getscheduler(0) == os.SCHED_FIFO   # the other still holds
    finally:
        first.release()
        second.release()
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == (os.SCHED_OTHER, 0)
    assert os.sched_getaffinity(0) == cpus
    first.release()   # again: changes nothing
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_a_run_with_rt_priority_reports_fifo_on_both_sides(tmp_path, privileged):
    out = tmp_path / "rt"
    proc = _run(out, "--rt-priority", "70", "--cpu", "0-1")
    assert proc.returncode == 0, proc.stderr
    assert WARNING not in proc.stderr
    m = _metrics(out)
    assert m["status"] == "ok"
    ours, service = m["timing"]["realtime"], m["timing"]["service_realtime"]
    assert ours["requested"] == {"priority": 70, "cpus": [0, 1], "lock_memory": True}
    assert list(ours["helpers"].values()) == ["SCHED_FIFO 69"]         # the CSV writer, below the loop
    for got in (ours, service):
        assert (got["policy"], got["priority"], got["cpus"]) == ("SCHED_FIFO", 70, [0, 1]), got
        assert set(got["threads"]) == {"SCHED_FIFO 70"}, got["threads"]   # message threads too
        assert got["memory_locked"] and got["gc_enabled"] is False and got["problems"] == []
    assert ours["spin_us"] == 200.0   # SCHED_FIFO: the message threads at its priority need the core


def test_a_run_as_shipped_takes_sched_fifo_50_where_it_may_and_says_so_first(tmp_path, privileged):
    out = tmp_path / "rt"
    proc = _run(out)
    assert proc.returncode == 0, proc.stderr
    assert WARNING not in proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == ("real time: asking for SCHED_FIFO priority 50 for the loop and its message threads, locked "
                        "memory (realtime.priority 50, default 50; --rt-priority 0 for the normal scheduler)")
    assert re.match(r"paper_c1: real time at SCHED_FIFO 50, \d+ MB locked \(service: SCHED_FIFO 50, \d+ MB locked\); "
                    r"\d+ deadline misses \(\d+\.\d\d%\), lateness p99 \d+ µs, \d+ stale commands, \d+ stalls of the "
                    r"loop longer than the watchdog$", lines[-2]), lines
    m = _metrics(out)
    ours, service = m["timing"]["realtime"], m["timing"]["service_realtime"]
    assert ours["requested"] == {"priority": 50, "cpus": None, "lock_memory": True}
    for got in (ours, service):
        assert (got["policy"], got["priority"]) == ("SCHED_FIFO", 50), got
        assert got["memory_locked"] and got["problems"] == []
    assert ours["spin_us"] == 200.0


def test_a_run_at_rt_priority_0_reports_normal_priority(tmp_path):
    out = tmp_path / "rt"
    proc = _run(out, "--rt-priority", "0")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == ("real time: the normal scheduler (realtime.priority 0; --rt-priority N "
                                           "for SCHED_FIFO)")
    m = _metrics(out)
    ours, service = m["timing"]["realtime"], m["timing"]["service_realtime"]
    assert ours["requested"]["priority"] == 0
    for got in (ours, service):
        assert (got["policy"], got["priority"]) == ("SCHED_OTHER", 0)
        assert got["gc_enabled"] is False         # the collector stays out of a real-time loop anyway
    for got in (ours, service):
        assert got["memory_locked"] is False and got["problems"] == []
    assert ours["spin_us"] == 800.0   # normal priority: spin 4/5 of the 1 ms period (spin_margin_ns)


def test_locked_memory_is_the_pages_the_run_touched_not_its_address_space(tmp_path, privileged):
    """mlockall with MCL_ONFAULT: what is pinned stays within 256 MB a process, while the locked
    address space (VmLck, every reservation) is several times that."""
    out = tmp_path / "rt"
    proc = _run(out)
    assert proc.returncode == 0, proc.stderr
    m = _metrics(out)
    for got in (m["timing"]["realtime"], m["timing"]["service_realtime"]):
        assert got["memory_locked"]
        assert 0 < got["memory_locked_kb"] <= 256 * 1024, got
        assert got["locked_address_space_kb"] > got["memory_locked_kb"], got


@pytest.mark.parametrize("options, priority", [(("--rt-priority", "80"), 80), ((), 50)], ids=["asked", "as shipped"])
def test_without_the_privilege_a_run_says_so_once_and_runs_at_normal_priority(tmp_path, options, priority):
    out = tmp_path / "rt"
    proc = _run(out, *options, prefix=tuple(NO_PRIVILEGE))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count(WARNING) == 1, proc.stderr
    line = next(line for line in proc.stderr.splitlines() if WARNING in line)
    # what it wanted, what it got, why, and how to grant it
    for part in (f"wanted SCHED_FIFO priority {priority}", "locked memory (mlockall)", "got SCHED_OTHER priority 0",
                 "Operation not permitted", "CAP_SYS_NICE", "rtprio", "limits.conf"):
        assert part in line, part
    m = _metrics(out)
    assert m["status"] == "ok"
    ours, service = m["timing"]["realtime"], m["timing"]["service_realtime"]
    for got in (ours, service):
        assert (got["policy"], got["priority"]) == ("SCHED_OTHER", 0), got
        assert got["requested"]["priority"] == priority
        assert any(f"SCHED_FIFO {priority}: Operation not permitted" in p for p in got["problems"]), got["problems"]
        assert any(p.startswith("mlockall:") for p in got["problems"]), got["problems"]
        assert got["memory_locked"] is False


def test_without_the_privilege_the_warning_comes_once_per_process():
    code = ("from controller_service.realtime import RealtimePrivileges, RealtimeSettings\n"
            "for _ in range(3):\n"
            "    with RealtimePrivileges(RealtimeSettings(priority=80)) as p:\n"
            "        assert p.problems\n")
    proc = subprocess.run([*NO_PRIVILEGE, sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count(WARNING) == 1, proc.stderr


def test_under_two_cpu_hogs_rt_priority_80_keeps_the_run_ok_with_fifo(tmp_path, privileged):
    out = tmp_path / "rt"
    with cpu_hogs(2) as pids:
        assert len(pids) == 2
        proc = _run(out, "--rt-priority", "80", duration=3.0)
    assert proc.returncode == 0, proc.stderr
    m = _metrics(out)
    assert m["status"] == "ok" and m["steps"] == 3000, m["message"]
    for got in (m["timing"]["realtime"], m["timing"]["service_realtime"]):
        assert (got["policy"], got["priority"]) == ("SCHED_FIFO", 80), got


@pytest.mark.parametrize("options, policy", [((), ("SCHED_FIFO", 50)), (("--rt-priority", "0"), ("SCHED_OTHER", 0))],
                         ids=["as-shipped", "opted-out"])
def test_wmr_controller_as_shipped_asks_for_sched_fifo_50_and_locked_memory(privileged, options, policy):
    """Like a real-time run: its sessions' ticks and a pool's moves then do not wait behind a
    real-time run's threads on the same machine (docs/realtime.md)."""
    from _zenoh_helpers import client_config
    from orchestration.links import ZenohLink, free_loopback_port, open_zenoh_session

    endpoint, sid = f"tcp/127.0.0.1:{free_loopback_port()}", f"shipped-{os.getpid()}"
    service = subprocess.Popen([sys.executable, "-m", "controller_service", "--service-id", sid, "--listen", endpoint,
                                "--no-pool-key", "--exit-on-stdin-eof", *options], cwd=ROOT, stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in service.stdout:
            if "wmr-controller ready" in line:
                break
        with open_zenoh_session(client_config(endpoint)) as session:
            got = ZenohLink(session, sid).request({"op": "health"})["realtime"]
    finally:
        service.stdin.close()
        service.wait(30)
    assert got["requested"]["priority"] == policy[1]
    assert (got["policy"], got["priority"]) == policy and got["memory_locked"] is bool(policy[1])
    assert got["problems"] == []


def test_wmr_controller_takes_the_options_and_reports_them_in_health(privileged):
    from _zenoh_helpers import client_config
    from orchestration.links import EmbeddedService, ZenohLink, open_zenoh_session

    with EmbeddedService(extra_args=["--rt-priority", "60", "--cpu", "0", "--no-lock-memory"]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        got = ZenohLink(session, service.service_id).request({"op": "health"})["realtime"]
    assert got["requested"] == {"priority": 60, "cpus": [0], "lock_memory": False}
    assert (got["policy"], got["priority"], got["cpus"]) == ("SCHED_FIFO", 60, [0])
    assert set(got["threads"]) == {"SCHED_FIFO 60"}, got["threads"]
    assert got["memory_locked"] is False and got["problems"] == []
