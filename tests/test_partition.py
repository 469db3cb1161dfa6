"""Network partition between the orchestrator and the controller service.

The service runs in a network namespace of its own, joined to the root namespace by a veth
pair carrying a private /30 (10.231.7.1 root side, 10.231.7.2 service side); nothing else is
ever a traffic target. A lockstep run from the root namespace goes across it, the link is
taken down mid-run (the TCP connection stalls: no RST, no FIN), the run must end on its step
timeout, then the link comes back up and a new run must succeed.

Needs root and ``ip netns`` (iproute2); skipped, saying which, when either is missing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from orchestration.recorders.timeseries import COLUMNS

from _deployment import stop_process

#: run alone by make test (the partition is found within a time; its namespaces are the machine's)
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_c2.toml"

ROOT_ADDR, SERVICE_ADDR, PREFIX_LEN = "10.231.7.1", "10.231.7.2", 30
PORT = 7447
_NAME = re.compile(r"^wp(\d+)[rs]$|^wmrpart(\d+)$")


def _ip(*args: str, netns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    """Run one ``ip`` command (inside ``netns`` if given), bounded to 10 s."""
    command = ["ip", "netns", "exec", netns, "ip", *args] if netns else ["ip", *args]
    result = subprocess.run(command, capture_output=True, text=True, timeout=10)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}): {result.stderr.strip()}")
    return result


def _why_no_netns() -> str | None:
    """Why this test cannot build a namespace here, or None if it can."""
    if os.geteuid() != 0:
        return f"needs root to create network namespaces (running as uid {os.geteuid()})"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` (apt-get install -y iproute2); `ip` is not on PATH"
    result = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        return f"`ip netns` is unavailable: `ip netns list` exited {result.returncode}: {result.stderr.strip()}"
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_leftovers() -> None:
    """Delete namespaces and veths of this test left behind by runs whose process is gone."""
    for line in _ip("netns", "list").stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        match = _NAME.match(name)
        if match and not _pid_alive(int(match.group(2) or match.group(1))):
            _ip("netns", "del", name, check=False)
    for line in _ip("-o", "link", "show").stdout.splitlines():
        fields = line.split(": ")
        if len(fields) > 1:
            name = fields[1].split("@")[0]
            match = _NAME.match(name)
            if match and not _pid_alive(int(match.group(1) or match.group(2))):
                _ip("link", "del", name, check=False)


class Partition:
    """A namespace holding the service's end of a veth pair; the root end can be taken down.

    Attributes
    ----------
    netns : str
        Namespace name (``wmrpart<pid>``).
    root_if, service_if : str
        The veth ends in the root namespace and in ``netns``.
    """

    def __init__(self) -> None:
        pid = os.getpid()
        self.netns = f"wmrpart{pid}"
        self.root_if = f"wp{pid}r"
        self.service_if = f"wp{pid}s"

    def create(self) -> "Partition":
        """Create the namespace, the veth pair and the /30, and bring everything up (lo too)."""
        _remove_stale_leftovers()
        _ip("netns", "add", self.netns)
        _ip("link", "add", self.root_if, "type", "veth", "peer", "name", self.service_if)
        _ip("link", "set", self.service_if, "netns", self.netns)
        _ip("addr", "add", f"{ROOT_ADDR}/{PREFIX_LEN}", "dev", self.root_if)
        _ip("addr", "add", f"{SERVICE_ADDR}/{PREFIX_LEN}", "dev", self.service_if, netns=self.netns)
        _ip("link", "set", "lo", "up", netns=self.netns)
        _ip("link", "set", self.service_if, "up", netns=self.netns)
        self.up()
        return self

    def down(self) -> None:
        """Take the root end down: the service becomes unreachable, no packet says so."""
        _ip("link", "set", self.root_if, "down")

    def up(self) -> None:
        _ip("link", "set", self.root_if, "up")

    def destroy(self) -> None:
        """Delete the namespace (which deletes the veth pair) and the root end if it survived."""
        _ip("netns", "del", self.netns, check=False)
        if _ip("link", "show", self.root_if, check=False).returncode == 0:
            _ip("link", "del", self.root_if, check=False)


class NetnsService:
    """``python -m controller_service`` inside the namespace, listening on the service address."""

    def __init__(self, partition: Partition) -> None:
        self.service_id = f"partition-{os.getpid()}"
        self.endpoint = f"tcp/{SERVICE_ADDR}:{PORT}"
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.process = subprocess.Popen(
            ["ip", "netns", "exec", partition.netns, sys.executable, "-m", "controller_service",
             "--listen", self.endpoint, "--service-id", self.service_id],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            if "wmr-controller ready" in line:
                self._ready.set()

    def wait_ready(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.05):
            assert self.process.poll() is None, "the service exited:\n" + "\n".join(self.lines)
            assert time.monotonic() < deadline, "the service did not get ready:\n" + "\n".join(self.lines)

    def stop(self) -> None:
        stop_process(self.process)
        self._reader.join(timeout=2.0)


@pytest.fixture(scope="module")
def partition():
    """The namespace, veth pair and a service inside; always torn down, even on failure."""
    reason = _why_no_netns()
    if reason is not None:
        pytest.skip(reason)
    net = Partition()
    service = None
    try:
        net.create()
        service = NetnsService(net)
        service.wait_ready()
        yield net, service
    finally:
        if service is not None:
            service.stop()
        net.destroy()


def _run(out: Path, service: NetnsService, duration: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIO), "--out", str(out),
                             "--no-figures", "--connect", service.endpoint, "--service-id", service.service_id,
                             "--set", f"simulation.duration={duration}"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _rows(out: Path) -> int:
    try:
        return max(0, (out / "timeseries.csv").read_bytes().count(b"\n") - 1)
    except FileNotFoundError:
        return 0


def _status(out: Path) -> str | None:
    try:
        return json.loads((out / "metrics.json").read_text(encoding="utf-8"))["status"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def _poll(predicate, timeout: float, what: str) -> float:
    """Poll ``predicate`` every 5 ms; returns the seconds it took, fails after ``timeout``."""
    start = time.monotonic()
    while not predicate():
        assert time.monotonic() - start < timeout, f"{what} not within {timeout} s"
        time.sleep(0.005)
    return time.monotonic() - start


def _partition_mid_run(net: Partition, service: NetnsService, out: Path) -> tuple[subprocess.Popen, float]:
    """Start a long run, wait until it streams, take the link down; returns (process, monotonic time of the cut)."""
    proc = _run(out, service, 60)
    _poll(lambda: _rows(out) >= 300 or proc.poll() is not None, 30, "300 rows of the run")
    assert proc.poll() is None, f"the run ended before the partition: {proc.stderr.read().decode()}"
    assert _status(out) == "running"
    net.down()
    return proc, time.monotonic()


def _reap(proc: subprocess.Popen, timeout: float) -> None:
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    proc.stderr.close()


def test_partition_ends_the_run_within_about_1_s_and_the_next_run_succeeds(partition, tmp_path):
    net, service = partition
    out = tmp_path / "cut"
    proc, cut = _partition_mid_run(net, service, out)
    try:
        _poll(lambda: _status(out) not in (None, "running"), 5.0, "a final metrics.json")
        detected = time.monotonic() - cut
        print(f"partition: metrics.json final {detected:.3f} s after the link went down")
        metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        assert metrics["status"] in ("controller_timeout", "controller_lost"), metrics["message"]
        # 0.5 s step timeout (+ ≤ 50 ms watchdog tick) + ≤ 0.5 s for ZenohLink.close's close request
        assert detected < 1.25
        text = (out / "timeseries.csv").read_text(encoding="utf-8")
        lines = text.splitlines()
        assert lines[0].split(",") == list(COLUMNS) and text.endswith("\n")
        assert all(line.count(",") == len(COLUMNS) - 1 for line in lines)
        assert metrics["steps"] == len(lines) - 1 >= 300
    finally:
        net.up()
        _reap(proc, 20)

    again = tmp_path / "again"
    second = _run(again, service, 2)
    try:
        rc = second.wait(60)
    finally:
        if second.poll() is None:
            second.kill()
            second.wait()
    stderr = second.stderr.read().decode()
    second.stderr.close()
    assert rc == 0, stderr
    metrics = json.loads((again / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["status"] == "ok" and metrics["steps"] == 2000


def test_partitioned_run_exits_3_promptly(partition, tmp_path):
    net, service = partition
    out = tmp_path / "cut"
    proc, cut = _partition_mid_run(net, service, out)
    try:
        exited = _poll(lambda: proc.poll() is not None, 20.0, "the orchestrator's exit")
        print(f"partition: orchestrator exited {exited:.3f} s after the link went down, rc {proc.returncode}")
        assert proc.returncode == 3, proc.stderr.read().decode()
        assert exited < 2.0
    finally:
        net.up()
        _reap(proc, 20)
