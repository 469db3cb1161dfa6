"""A Zenoh config with connect endpoints, ``--connect`` or ``--service-id`` means a
DEPLOYED service, never an embedded one; the run's output and metrics.json say which service
answered; when none answers the message names the id, the endpoints tried and the likely causes."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from wmr_cosim.cli import main as cli_main

from _zenoh_helpers import running_service

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_c2.toml"
SHORT = ["--set", "simulation.duration=0.3", "--no-figures"]
CAUSES = ("likely causes: the service is not running, a wrong endpoint, or its TLS certificate or credentials "
          "were refused")


def _unused_endpoint() -> str:
    """A loopback TCP endpoint nothing listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("naming, service_id, tried", [
    ("config_client_and_id", "lab", "DEAD"),
    ("config_peer_alone", "default", "DEAD"),
    ("connect_alone", "default", "DEAD"),
    ("config_and_connect_on_top", "lab", "OTHER"),
    ("service_id_alone", "lab", "none (scouting)"),
])
def test_a_named_service_that_does_not_answer_is_never_replaced_by_an_embedded_one(
        tmp_path, capsys, embedded_started, naming, service_id, tried):
    dead, other = _unused_endpoint(), _unused_endpoint()
    client = _write(tmp_path / "client.json5", f'{{ mode: "client", connect: {{ endpoints: ["{dead}"] }} }}')
    peer = _write(tmp_path / "peer.json5", f'{{ connect: {{ endpoints: ["{dead}"] }} }}')
    argv = {
        "config_client_and_id": ["--zenoh-config", str(client), "--service-id", "lab"],
        "config_peer_alone": ["--zenoh-config", str(peer)],
        "connect_alone": ["--connect", dead],
        "config_and_connect_on_top": ["--zenoh-config", str(client), "--connect", other, "--service-id", "lab"],
        "service_id_alone": ["--service-id", "lab"],
    }[naming]
    out = tmp_path / "run"
    code = cli_main(["run", str(SCENARIO), "--out", str(out), "--control-timeout", "0.5", *argv, *SHORT])
    captured = capsys.readouterr()
    tried = {"DEAD": dead, "OTHER": other}.get(tried, tried)
    expected = (f"no controller service '{service_id}' answered on wmr/ctl/{service_id}/control within 0.5 s "
                f"(endpoints tried: {tried}; {CAUSES})")
    assert code == 3
    assert f"wmr-cosim: {expected}\n" in captured.err
    assert embedded_started == []                     # no embedded service stood in for the named one
    assert "controller:" not in captured.out and not out.exists()   # nothing ran


def test_the_issue_command_line_exits_3_with_the_message(tmp_path):
    """``wmr-cosim run --zenoh-config client.json5 --service-id lab``, as a user types it."""
    dead = _unused_endpoint()
    client = _write(tmp_path / "client.json5", f'{{ mode: "client", connect: {{ endpoints: ["{dead}"] }} }}')
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIO), "--out",
                           str(tmp_path / "run"), "--zenoh-config", str(client), "--service-id", "lab",
                           "--control-timeout", "1", *SHORT], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert re.search(rf"^wmr-cosim: no controller service 'lab' answered on wmr/ctl/lab/control within 1 s "
                     rf"\(endpoints tried: {re.escape(dead)}; {re.escape(CAUSES)}\)$", proc.stderr, re.MULTILINE)
    assert "embedded" not in proc.stdout + proc.stderr


@pytest.mark.parametrize("mode, give_id", [("client", True), ("peer", False)])
def test_a_deployed_service_reached_through_a_config_file_runs_and_metrics_name_it(
        tmp_path, capsys, embedded_started, mode, give_id):
    # Without --service-id a deployed service is 'default'; this module's service has that id then.
    with running_service(**({} if give_id else {"service_id": "default"})) as service:
        config = _write(tmp_path / "lab.json5",
                        f'{{ mode: "{mode}", connect: {{ endpoints: ["{service.endpoint}"] }} }}')
        out = tmp_path / "run"
        argv = ["--zenoh-config", str(config)] + (["--service-id", service.service_id] if give_id else [])
        code = cli_main(["run", str(SCENARIO), "--out", str(out), *argv, *SHORT])
        log = service.output()
    stdout = capsys.readouterr().out.splitlines()
    assert code == 0
    assert embedded_started == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "ok" and metrics["link"] == "zenoh"
    block = metrics["service"]
    assert {k: v for k, v in block.items() if k not in ("uptime_s", "no_failover")} == {
        "id": service.service_id, "embedded": False, "endpoints": [service.endpoint], "mode": mode,
        "low_latency": False, "config_file": str(config),   # a deployed service: the ordinary transport
        "instances": [service.instance_id], "instance": service.instance_id, "served_by": [service.instance_id],
        "checkpoint_every": 50}
    assert block["uptime_s"] > 0                       # the service's own answer to `health`
    assert "has no pool key" in block["no_failover"]   # a pool of one without a key: nowhere to move
    assert stdout[0] == (f"controller: deployed service {service.service_id!r} answered on {service.endpoint} "
                         f"({mode}; config {config})")
    assert "session opened" in log and "kind=hc" in log   # the run's session was on that service


@pytest.mark.parametrize("config_text", [None, '{ mode: "peer" }'])
def test_with_nothing_naming_a_service_the_embedded_one_runs_and_says_so(tmp_path, capsys, embedded_started,
                                                                         config_text):
    argv = []
    if config_text is not None:   # a config file without connect endpoints names no service
        argv = ["--zenoh-config", str(_write(tmp_path / "local.json5", config_text))]
    out = tmp_path / "run"
    assert cli_main(["run", str(SCENARIO), "--out", str(out), *argv, *SHORT]) == 0
    stdout = capsys.readouterr().out.splitlines()
    assert len(embedded_started) == 1
    embedded = embedded_started[0]
    block = json.loads((out / "metrics.json").read_text())["service"]
    assert block["id"] == embedded.service_id and block["embedded"] is True
    assert block["endpoints"] == [embedded.endpoint] and embedded.endpoint.startswith("tcp/127.0.0.1:")
    assert block["config_file"] == (argv[1] if argv else None)
    # lockstep on the low-latency transport unless a config file is given (docs/protocol.md §9)
    assert block["low_latency"] is (config_text is None)
    transport = ", low-latency" if config_text is None else f"; config {argv[1]}"
    assert stdout[0] == (f"controller: embedded service {embedded.service_id!r} answered on {embedded.endpoint} "
                         f"(peer{transport})")
    assert stdout[-1] == str(out)


def test_the_in_process_link_says_so_and_refuses_service_options(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli_main(["run", str(SCENARIO), "--out", str(out), "--link", "inproc", *SHORT]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "controller: in process (no service)"
    assert json.loads((out / "metrics.json").read_text())["service"] is None
    config = _write(tmp_path / "c.json5", "{}")
    assert cli_main(["run", str(SCENARIO), "--out", str(tmp_path / "x"), "--link", "inproc",
                     "--zenoh-config", str(config), *SHORT]) == 2
    assert re.search(r"^wmr-cosim: --zenoh-config: got '.*c\.json5', expected nothing with --link inproc",
                     capsys.readouterr().err, re.MULTILINE)
