"""Both directions together, in real time over loopback: ``wmr-controller --ros2`` drives
``wmr-cosim run --link ros2``, the plant FMU playing a ROS 2 robot.

Real-time numbers vary with the machine's load, so the closed loop is compared with the
in-process lockstep run of the same scenario within a tolerance (docs/ros2.md has measured
values), never with wall-clock limits.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wmr_cosim.cli import main as cosim
from orchestration.links import free_loopback_port

#: run alone by make test (real-time runs)
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "scenarios" / "paper_c1.toml")
DURATION = "2.0"
# A loaded test machine (other jobs on its two cores) stalls steps by tens, at times hundreds,
# of ms, natively as well: a stale command is held and counted rather than ending the run here;
# the safe stop is tested below with a controller that really dies.
COMMON = ["--set", f"simulation.duration={DURATION}", "--set", "realtime.watchdog=0.2",
          "--set", "realtime.on_stale=hold", "--no-figures"]


class ControllerProcess:
    """``wmr-controller --ros2`` as a subprocess listening on a free loopback port."""

    def __init__(self, *extra: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.lines: list[str] = []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "controller_service", "--ros2", "--scenario", SCENARIO, "--start", "stamp",
             "--listen", self.endpoint, "--exit-on-stdin-eof", *extra],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + 30
        while not any("wmr-controller ros2 ready" in line for line in self.lines):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise AssertionError("the ROS 2 controller did not start:\n" + self.output())
            time.sleep(0.05)

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.stdin.close()   # --exit-on-stdin-eof: a clean shutdown
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._reader.join(timeout=2)
        return self.process.returncode


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def test_ros2_controller_drives_the_bench_robot_like_the_native_link(tmp_path):
    # A stall of the loaded machine longer than the controller's watchdog makes it command
    # v = 0 (as it must); 0.5 s keeps such stalls from deciding this comparison.
    controller = ControllerProcess("--watchdog", "0.5")
    try:
        code = cosim(["run", SCENARIO, "--link", "ros2", "--connect", controller.endpoint, "--out",
                      str(tmp_path / "ros2"), *COMMON])
        time.sleep(1.0)   # the robot is silent now: the controller's watchdog must notice
    finally:
        controller.stop()
    ros2 = _metrics(tmp_path / "ros2")
    assert code == 0, ros2["message"]
    assert ros2["status"] == "ok" and ros2["link"] == "ros2" and ros2["mode"] == "realtime"
    assert ros2["steps"] == 2000
    assert cosim(["run", SCENARIO, "--link", "inproc", "--out", str(tmp_path / "inproc"), *COMMON]) == 0
    native = _metrics(tmp_path / "inproc")
    for axis in ("x", "y", "theta", "phi"):
        ratio = ros2["iae_paper"][axis] / native["iae_paper"][axis]
        # measured 0.90-1.10 against the native link on a loaded machine (docs/ros2.md); a wrong sign
        # or unit in the command mapping makes the robot diverge, far outside this band
        assert 0.67 < ratio < 1.5, f"IAE {axis}: ros2 {ros2['iae_paper'][axis]:.4g} vs native " \
                                    f"{native['iae_paper'][axis]:.4g}"
    # the same CSV as any run: the header and one row per step
    rows = (tmp_path / "ros2" / "timeseries.csv").read_text().splitlines()
    assert len(rows) == 2001 and rows[0].startswith("time,x,y,theta,phi")
    log = controller.output()
    assert "robot state is" in log and "commanding v = 0" in log, log
    assert "'odom_malformed': 0" in log


def test_bench_stops_safely_when_the_ros2_controller_dies(tmp_path):
    controller = ControllerProcess()
    killer = threading.Timer(2.0, controller.process.kill)   # SIGKILL: the node's tokens die with its session
    killer.start()
    try:
        code = cosim(["run", SCENARIO, "--link", "ros2", "--connect", controller.endpoint, "--out",
                      str(tmp_path / "run"), "--set", "simulation.duration=6.0", "--set", "realtime.watchdog=0.2",
                      "--no-figures"])
    finally:
        killer.cancel()
        controller.stop()
    metrics = _metrics(tmp_path / "run")
    assert code == 3 and metrics["status"] == "controller_stale", metrics["message"]
    assert 0 < metrics["steps"] < 6000
    assert "(watchdog 200 ms): safe stop, v = 0" in metrics["message"]


@pytest.mark.parametrize(("argv", "match"), [
    (["--mode", "lockstep"], "paper_c1.toml: simulation.mode (--mode): got 'lockstep', expected 'realtime' with --link ros2"),
])
def test_ros2_link_refuses_lockstep(tmp_path, capsys, argv, match):
    code = cosim(["run", SCENARIO, "--link", "ros2", "--out", str(tmp_path), *argv])
    assert code == 2
    assert match in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "match"), [
    ([], "--scenario or --path-topic: one is needed for the reference"),
    (["--scenario", str(ROOT / "scenarios" / "paper_c1.toml"), "--rate", "0"], "--rate: got '0', expected a number > 0"),
    (["--scenario", str(ROOT / "scenarios" / "paper_c1.toml"), "--ros2-domain", "300"],
     "--ros2-domain: got '300', expected an integer in 0..232"),
    (["--scenario", str(ROOT / "scenarios" / "paper_c1.toml"), "--ros2-namespace", "robot1"],
     "namespace: got 'robot1', expected an absolute namespace like /robot1"),
    (["--scenario", str(ROOT / "tests" / "no_such.toml")], "no_such.toml"),
])
def test_ros2_controller_command_line_errors(capsys, argv, match):
    from controller_service.cli import main as controller_main

    with pytest.raises(SystemExit) as exc:
        controller_main(["--ros2", "--listen", f"tcp/127.0.0.1:{free_loopback_port()}", *argv])
    assert exc.value.code == 2
    assert match in capsys.readouterr().err


@pytest.mark.parametrize(("table", "match"), [
    ("[robot]\nl = -0.5\n", "robot.l: got -0.5, expected a number > 0"),
    ("[robot]\nwheels = 4\n", "robot.wheels: got 4, expected a known key"),
    ("[reference]\nkind = \"spiral\"\n", "reference.kind: got 'spiral', expected one of"),
    ("[reference]\nkind = \"circle\"\nradius = \"big\"\n", "reference.radius: got 'big', expected a number"),
    ("[controller]\ngains = 3\n", "controller.gains: got 3, expected a table"),
])
def test_ros2_controller_refuses_a_bad_scenario_naming_file_and_key(tmp_path, capsys, table, match):
    """The node reads the scenario's [robot], [reference] and [controller] with the bench's checks."""
    from controller_service.cli import main as controller_main

    scenario = tmp_path / "node.toml"
    scenario.write_text(table + "[noise]\nkind = \"not checked by the node\"\n", encoding="utf-8")
    with pytest.raises(SystemExit) as exc:
        controller_main(["--ros2", "--scenario", str(scenario), "--listen", f"tcp/127.0.0.1:{free_loopback_port()}"])
    assert exc.value.code == 2
    assert f"{scenario}: {match}" in capsys.readouterr().err


def test_bench_refuses_a_bad_ros2_domain(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cosim(["run", SCENARIO, "--link", "ros2", "--ros2-domain", "-1", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "--ros2-domain: got '-1', expected an integer in 0..232" in capsys.readouterr().err


def test_ros2_controller_runs_a_user_law_its_operator_names():
    from controller_service.ros2.controller import _law_setup, build_parser

    parser = build_parser()
    args = parser.parse_args(["--scenario", SCENARIO, "--law", "wmr_example_laws.lookahead:LookAheadTracker",
                              "--law-path", str(ROOT / "examples" / "laws")])
    law, geometry, reference = _law_setup(args, parser, 1e-3)
    assert type(law).__name__ == "LookAheadTracker" and reference is not None
    v1, v2 = law.step(0, (-2.0, -1.0, 1.0, 0.0), reference.sample(0.0))
    assert math.isfinite(v1) and math.isfinite(v2)


def test_ros2_controller_refuses_a_law_that_does_not_resolve(capsys):
    from controller_service.cli import main as controller_main

    with pytest.raises(SystemExit) as exc:
        controller_main(["--ros2", "--scenario", SCENARIO, "--law", "no_such_module:Law",
                         "--listen", f"tcp/127.0.0.1:{free_loopback_port()}"])
    assert exc.value.code == 2
    assert "--law: controller.kind: got 'no_such_module:Law'" in capsys.readouterr().err
