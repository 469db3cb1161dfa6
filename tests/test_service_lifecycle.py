"""The controller service's life: real time, shutdown, a frozen or killed service, the CLI.

Each test that kills or stops the service starts its own.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from controller_service.zenoh_config import ZenohConfigError, configured_low_latency, make_config, parse_endpoint
from orchestration.links import (ControllerLost, ControllerTimeout, LinkError, ZenohLink, open_zenoh_session)

from _zenoh_helpers import GEOMETRY, H, START, client_config, closed_loop, reference, running_service, wait_until

#: run alone by make test (a 1 kHz session for 5 s, and timeouts within a time)
pytestmark = pytest.mark.serial


def test_realtime_session_sustains_1_khz_for_5_s():
    with running_service() as service, open_zenoh_session(client_config(service.endpoint)) as session:
        with ZenohLink(session, service.service_id) as link:
            link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H, timing="realtime")
            time.sleep(0.05)
            assert link.latest() is None   # nothing is published before the first measurement
            started = time.monotonic()
            k = 0
            seen_seqs = []
            while time.monotonic() - started < 5.0:
                link.publish(k, START, reference(k * H))
                k += 1
                latest = link.latest()
                if latest is not None:
                    seen_seqs.append(latest[0].seq)
                time.sleep(0.001)
            report = link.request({"op": "health"})["sessions"][link.sid[:8]]
            command, received_ns = link.latest()
    assert report["timing"] == "realtime" and report["kind"] == "hc"
    assert 3000 <= report["ticks"] <= 5500, report   # ~5000 at 1 kHz (sanity, not a timing bound)
    assert 0 < report["steps"] <= report["ticks"]
    assert isinstance(report["overruns"], int) and report["overruns"] >= 0
    assert isinstance(report["no_new_measurement"], int) and report["no_new_measurement"] >= 0
    for stats in (report["period_error_us"], report["exec_us"]):
        assert math.isfinite(stats["mean"]) and math.isfinite(stats["p99"]) and stats["p99"] >= 0
    assert report["errors"] == 0
    # Commands: seq is the tick number (increasing), k the step of the measurement used.
    assert seen_seqs == sorted(seen_seqs) and seen_seqs[-1] > seen_seqs[0]
    assert 0 <= command.k < k and received_ns <= time.perf_counter_ns()
    assert all(math.isfinite(value) for value in command.v)


def test_sigterm_during_a_run_closes_sessions_and_exits_0():
    with running_service() as service, open_zenoh_session(client_config(service.endpoint)) as session:
        links = [ZenohLink(session, service.service_id, step_timeout=0.5) for _ in range(2)]
        for link in links:
            link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        sessions = [(link.sid, link.slot) for link in links]
        outcome: dict = {}

        def drive() -> None:
            k = 0
            try:
                while True:
                    links[0].step(k, START, reference(k * H))
                    k += 1
            except LinkError as exc:
                outcome["error"] = exc
                outcome["steps"] = k

        thread = threading.Thread(target=drive)
        thread.start()
        time.sleep(0.3)
        exit_code = service.stop()
        thread.join(timeout=10)
        for link in links:
            link.close()
    assert exit_code == 0, service.output()
    assert outcome["steps"] > 0
    # The driver noticed: the service's token vanished (or its last step timed out).
    assert isinstance(outcome["error"], (ControllerLost, ControllerTimeout))
    log = service.output()
    for sid, slot in sessions:
        assert f"session closed session={sid[:8]} slot={slot} reason=shutdown" in log
    assert "received SIGTERM" in log and "wmr-controller stopped" in log


def test_stopped_service_raises_controller_timeout():
    with running_service() as service, open_zenoh_session(client_config(service.endpoint)) as session:
        with ZenohLink(session, service.service_id, step_timeout=0.3) as link:
            link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            closed_loop(link, 20)
            os.kill(service.pid, signal.SIGSTOP)
            try:
                started = time.monotonic()
                with pytest.raises(ControllerTimeout, match="no command for seq") as caught:
                    link.step(20, START, reference(0.02))
                waited = time.monotonic() - started
            finally:
                os.kill(service.pid, signal.SIGCONT)
            assert caught.value.code == "timeout"
            assert 0.25 <= waited < 2.0
            # After SIGCONT the late command of the abandoned step is discarded as stale and
            # the session goes on.
            v1, v2, diagnostics = link.step(21, START, reference(0.021))
            assert math.isfinite(v1) and math.isfinite(v2) and len(diagnostics) == 10
    assert service.stop() == 0


def test_killed_service_raises_controller_lost_quickly():
    with running_service() as service, open_zenoh_session(client_config(service.endpoint)) as session:
        with ZenohLink(session, service.service_id, step_timeout=5.0) as link:
            link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            killed_at: list[float] = []

            def kill_soon() -> None:
                time.sleep(0.3)
                killed_at.append(time.monotonic())
                os.kill(service.pid, signal.SIGKILL)

            killer = threading.Thread(target=kill_soon)
            killer.start()
            q, k = START, 0
            with pytest.raises(ControllerLost, match="is gone") as caught:
                while True:
                    link.step(k, q, reference(k * H))
                    k += 1
            raised_at = time.monotonic()
            killer.join()
            assert k > 0
            assert raised_at - killed_at[0] < 2.0   # well before the 5 s step timeout
            assert caught.value.code == "lost" and link.lost
            with pytest.raises(ControllerLost):
                link.step(k, q, reference(k * H))
    assert service.stop() == -signal.SIGKILL


@pytest.mark.parametrize("args, option", [
    (["--listen", "not-an-endpoint"], "--listen"),
    (["--connect", "tcp/127.0.0.1:99999"], "--connect"),
    (["--zenoh-mode", "router"], "--zenoh-mode"),
    (["--zenoh-config", "/nonexistent/zenoh.json5"], "--zenoh-config"),
    (["--service-id", "a/b"], "--service-id"),
    # the old spellings still check their values the same way
    (["--mode", "router"], "--mode"),
    (["--config", "/nonexistent/zenoh.json5"], "--config"),
    (["--id", "a/b"], "--id"),
    (["--log-level", "loud"], "--log-level"),
    (["--idle-timeout", "0"], "--idle-timeout"),
    (["--idle-timeout", "soon"], "--idle-timeout"),
    (["--idle-timeout", "inf"], "--idle-timeout"),
])
def test_bad_cli_values_exit_2_naming_the_option(args, option):
    completed = subprocess.run([sys.executable, "-m", "controller_service", *args], capture_output=True, text=True,
                               timeout=30)
    assert completed.returncode == 2
    assert option in completed.stderr


def test_bad_config_file_exits_2(tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text("{ mode: ")
    completed = subprocess.run([sys.executable, "-m", "controller_service", "--zenoh-config", str(config)],
                               capture_output=True, text=True, timeout=30)
    assert completed.returncode == 2
    assert "--zenoh-config" in completed.stderr


def test_config_file_is_applied_with_cli_options_on_top(tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7000"] } }')
    conf = make_config(mode=None, config_file=config, listen=["tcp/127.0.0.1:7001"])
    assert "client" in str(conf.get_json("mode"))
    assert "7000" in str(conf.get_json("connect/endpoints"))
    assert "7001" in str(conf.get_json("listen/endpoints"))
    assert "false" in str(conf.get_json("scouting/multicast/enabled")).lower()
    conf = make_config(mode="peer", config_file=config, connect=["tcp/127.0.0.1:7002"], scouting=True)
    assert "peer" in str(conf.get_json("mode")) and "7002" in str(conf.get_json("connect/endpoints"))
    with pytest.raises(ZenohConfigError, match="^--listen: "):
        make_config(listen=["bogus"])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/10.0.0.2:7447#iface=eth0",
                                      "unixsock-stream//tmp/wmr.sock", "unixsock-stream/relative.sock",
                                      "tls/host.example:7447?prio=1"])
def test_zenoh_endpoints_are_accepted(endpoint):
    assert parse_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint, match", [
    ("127.0.0.1:7447", "is not a Zenoh endpoint"), ("tcp//127.0.0.1:7447", "is not a Zenoh endpoint"),
    ("tcp/", "is not a Zenoh endpoint"), ("unixsock-stream/", "is not a Zenoh endpoint"),
    ("tcp/127.0.0.1:70000", "port 70000 is out of range"), ("http/host:80", "is not a Zenoh endpoint"),
])
def test_malformed_zenoh_endpoints_are_refused(endpoint, match):
    with pytest.raises(ValueError, match=match):
        parse_endpoint(endpoint)


def test_low_latency_sets_zenohs_low_latency_transport_and_turns_qos_off():
    conf = make_config(low_latency=True)
    assert conf.get_json("transport/unicast/lowlatency") in (True, "true")
    assert conf.get_json("transport/unicast/qos/enabled") in (False, "false")
    plain = make_config()
    assert plain.get_json("transport/unicast/lowlatency") in (False, "false")
    assert configured_low_latency(conf) is True and configured_low_latency(plain) is False


def test_a_config_file_that_sets_low_latency_is_seen_as_low_latency(tmp_path):
    config = tmp_path / "z.json5"
    config.write_text("{transport: {unicast: {lowlatency: true, qos: {enabled: false}}}}", encoding="utf-8")
    assert configured_low_latency(make_config(config_file=config)) is True


def test_service_with_low_latency_serves_a_low_latency_client():
    with running_service(extra_args=["--zenoh-low-latency"]) as service, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint], low_latency=True)) as session, \
            ZenohLink(session, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        assert len(closed_loop(link, 10)) == 10
        health = link.request({"op": "health"})
        assert health["open_sessions"] == 1 and health["low_latency"] is True


def test_service_serves_over_a_unix_socket_at_an_absolute_path(tmp_path):
    endpoint = f"unixsock-stream/{tmp_path / 'wmr.sock'}"
    with running_service(extra_args=["--listen", endpoint]) as service, \
            open_zenoh_session(client_config(endpoint)) as session, ZenohLink(session, service.service_id) as link:
        link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        assert len(closed_loop(link, 10)) == 10


def test_service_with_id_and_config_file_serves(tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text('{ mode: "peer" }')
    with running_service(service_id="bench-a", extra_args=["--zenoh-config", str(config)]) as service:
        assert service.service_id == "bench-a"
        with open_zenoh_session(client_config(service.endpoint)) as session:
            with ZenohLink(session, "bench-a") as link:
                link.open(kind="ftc", gains=None, geometry=GEOMETRY, h=H)
                assert len(closed_loop(link, 10)) == 10
            assert wait_until(lambda: "session closed" in service.output())
        assert re.search(rf"wmr-controller ready id=bench-a instance={service.instance_id} pool_key=none "
                         rf"listen={re.escape(service.endpoint)}", service.output())


def test_closing_a_link_while_another_thread_waits_in_step_ends_that_step():
    with running_service() as service, open_zenoh_session(client_config(service.endpoint)) as session:
        link = ZenohLink(session, service.service_id, step_timeout=30.0)
        link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        closed_loop(link, 5)
        outcome: dict = {}

        def wait_in_step() -> None:
            try:
                link.step(5, START, reference(0.005))
                outcome["result"] = "returned"
            except BaseException as exc:   # noqa: BLE001 - the test checks what escaped
                outcome["result"] = exc

        os.kill(service.pid, signal.SIGSTOP)   # the step's command never comes
        try:
            thread = threading.Thread(target=wait_in_step)
            thread.start()
            assert wait_until(lambda: link._waiting_since != 0)
            time.sleep(0.05)
            started = time.monotonic()
            link.close()   # must neither raise nor leave the waiter blocked
            thread.join(timeout=5)
            elapsed = time.monotonic() - started
        finally:
            os.kill(service.pid, signal.SIGCONT)
    assert not thread.is_alive()
    assert isinstance(outcome["result"], LinkError) and "closed" in str(outcome["result"])
    assert elapsed < 2.0
