"""The live stream (``--live``), tested as a Foxglove client would use it.

A client of our own (``benchmarks.live_client``, the ``websockets`` package speaking the
Foxglove WebSocket protocol) connects to a live run, reads the server info and the channel
advertisements, subscribes, and decodes every message with the schema its channel advertised;
the values are checked against the run's timeseries.csv at the step of each message's stamp.
A run's numbers are the same with and without the stream; a client that stalls, a server
process that stalls and bad client messages never end or block the run; the shipped layout
names only advertised channels. No timing is asserted.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import wmr_cosim
from benchmarks.live_client import SUBPROTOCOL, FoxgloveClient
from orchestration.links import InprocLink, free_loopback_port
from orchestration.live import RUN_TOPICS, LiveError, LiveStream
from orchestration.live.layout import LAYOUT_PATH, build, to_json, topics_named
from orchestration.recorders.timeseries import read_timeseries
from orchestration.run import run_scenario
from orchestration.scenario import load_scenario

#: run alone by make test (the stream's real-time runs, and a stalled client must not slow a run)
pytestmark = pytest.mark.serial

ROOT = Path(__file__).resolve().parents[1]
C2 = ROOT / "scenarios" / "paper_c2.toml"
#: the columns a wall clock writes: they differ between any two runs, streamed or not
TIMING_COLUMNS = {"rtt_us", "lateness_us", "cmd_age_us"}
#: the metrics.json blocks that hold wall-clock figures, or the stream's own counters
TIMING_KEYS = {"timing", "live", "started", "finished"}


def _run_in_thread(out: Path, port: int | None, *, mode: str, duration: float, rate: float = 50.0, progress=None):
    """``wmr_cosim.run`` of C2 in process on a thread; ``holder["result"]`` once it is done."""
    holder: dict = {}

    def target() -> None:
        holder["result"] = wmr_cosim.run(C2, link="inproc", mode=mode, out=out, figures=False, keep_series=False,
                                         overrides={"simulation.duration": duration}, progress=progress,
                                         live=("127.0.0.1", port) if port is not None else None, live_rate=rate)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, holder


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def _numbers(out: Path) -> dict:
    """A run's numbers: every CSV column but the wall-clock ones (as text), metrics.json but its timing."""
    header, *rows = (out / "timeseries.csv").read_text().splitlines()
    names = header.split(",")
    kept = [i for i, name in enumerate(names) if name not in TIMING_COLUMNS]
    columns = [[row.split(",")[i] for i in kept] for row in rows]
    return {"csv": columns, "metrics": {k: v for k, v in _metrics(out).items() if k not in TIMING_KEYS}}


def _check_against_csv(messages, csv: dict, h: float) -> dict[str, int]:
    """Every message equals the CSV row of its stamp's step; returns how many were checked per topic."""
    period_ns = round(h * 1e9)
    checked: dict[str, int] = {}
    f32 = np.float32
    for m in messages:
        if m.topic not in RUN_TOPICS or m.topic in ("/wmr/metadata", "/wmr/status"):
            continue
        k, rest = divmod(m.log_time, period_ns)
        assert rest == 0, m
        msg = m.message
        if m.topic in ("/wmr/odom/true", "/wmr/odom/measured"):
            suffix = "" if m.topic.endswith("true") else "_meas"
            pose = msg.pose.pose
            assert (pose.position.x, pose.position.y) == (csv["x" + suffix][k], csv["y" + suffix][k])
            theta = csv["theta" + suffix][k]
            assert (pose.orientation.z, pose.orientation.w) == (math.sin(theta / 2), math.cos(theta / 2))
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == m.log_time
            if suffix == "":
                assert msg.twist.twist.linear.x == csv["v1"][k]
        elif m.topic == "/wmr/tracking_error":
            assert list(msg.data) == [csv[n][k] for n in ("e_x", "e_y", "e_theta", "e_phi")]
            assert msg.layout.dim[0].label == "e_x,e_y,e_theta,e_phi"
        elif m.topic == "/wmr/command":   # AckermannDrive's fields are float32
            assert (msg.drive.speed, msg.drive.steering_angle_velocity) == (f32(csv["v1"][k]), f32(csv["v2"][k]))
        elif m.topic == "/wmr/reference":
            assert (msg.pose.position.x, msg.pose.position.y) == (csv["x_d"][k], csv["y_d"][k])
        elif m.topic == "/wmr/joint_states":
            assert list(msg.name) == ["steering", "steering_measured"]
            assert list(msg.position) == [csv["phi"][k], csv["phi_meas"][k]]
        elif m.topic == "/wmr/disturbance":
            assert list(msg.data) == [csv[f"d{i}"][k] for i in range(1, 5)]
        elif m.topic == "/wmr/timing":
            assert msg["t"] == csv["time"][k]
            for name in ("rtt_us", "lateness_us", "cmd_age_us"):
                if name in csv and math.isfinite(csv[name][k]):
                    assert msg[name] == csv[name][k], (name, k)
                else:   # the mode has no such figure
                    assert name not in msg, (name, k)
        checked[m.topic] = checked.get(m.topic, 0) + 1
    return checked


@pytest.fixture(scope="module")
def lockstep_live(tmp_path_factory):
    """One lockstep run streamed to a subscribed client (the run waits at its first step for it)."""
    out = tmp_path_factory.mktemp("lockstep_live")
    port = free_loopback_port()
    subscribed = threading.Event()
    thread, holder = _run_in_thread(out / "live", port, mode="lockstep", duration=3.0, rate=400.0,
                                    progress=lambda k: subscribed.wait(60) if k == 0 else None)
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    client.subscribe()
    # every channel replays its newest message once its subscription is in place: the run goes
    # on when all of them have
    messages = []
    while len({m.topic for m in messages}) < len(client.topics):
        messages.append(client.receive(timeout=60))
    subscribed.set()
    messages += client.messages()
    thread.join(120)
    return {"out": out, "client": client, "messages": messages, "result": holder["result"]}


def test_the_server_says_who_it_is_and_advertises_every_topic_with_its_schema(lockstep_live):
    client = lockstep_live["client"]
    assert client.server_info["op"] == "serverInfo" and client.server_info["name"] == "wmr-cosim run paper_c2"
    advertised = {topic: channel["schemaName"] for topic, channel in client.topics.items()}
    assert advertised == RUN_TOPICS
    for topic, channel in client.topics.items():
        if topic in ("/wmr/status", "/wmr/timing"):
            assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
            assert json.loads(channel["schema"])["title"] == RUN_TOPICS[topic]
        else:   # the whole definition, with the types it uses, as rosbag2's MCAP files carry it
            assert (channel["encoding"], channel["schemaEncoding"]) == ("cdr", "ros2msg")
    assert "MSG: geometry_msgs/Pose" in client.topics["/wmr/odom/true"]["schema"]


def test_every_streamed_message_is_the_csv_row_of_its_step(lockstep_live):
    result, messages = lockstep_live["result"], lockstep_live["messages"]
    assert result.status == "ok"
    csv = read_timeseries(lockstep_live["out"] / "live" / "timeseries.csv")
    checked = _check_against_csv(messages, csv, result.scenario.step)
    assert set(checked) == set(RUN_TOPICS) - {"/wmr/metadata", "/wmr/status"}
    assert min(checked.values()) >= 2
    states = [m.log_time for m in messages if m.topic == "/wmr/odom/true"]
    assert states == sorted(states) and states[0] == 0
    assert states[-1] == (result.metrics["steps"] - 1) * round(result.scenario.step * 1e9)   # where it ended
    live = result.metrics["live"]
    # every state the run offered reached the server process or was counted dropped, and every
    # one it received reached the client (the first perhaps by its replay, if it came before the
    # subscription and so was published to no one)
    assert live["states_offered"] == live["states_received"] + live["dropped_pipe_full"]
    assert len(states) == live["states_received"] and live["states_published"] in (len(states), len(states) - 1)
    assert (live["dropped_oldest"], live["clients"], live["problem"]) == (0, 1, None)


def test_the_metadata_and_the_status_tell_the_run_from_start_to_end(lockstep_live):
    messages, out = lockstep_live["messages"], lockstep_live["out"] / "live"
    metadata = [json.loads(m.message.data) for m in messages if m.topic == "/wmr/metadata"]
    assert metadata[0]["metrics"]["status"] == "running" and metadata[-1]["metrics"]["status"] == "ok"
    assert all(document["scenario"] == (out / "scenario.toml").read_text() for document in metadata)
    final = {k: v for k, v in metadata[-1]["metrics"].items() if k != "live"}
    assert final == {k: v for k, v in _metrics(out).items() if k != "live"}
    status = [m.message for m in messages if m.topic == "/wmr/status"]
    assert {s["status"] for s in status[:-1]} == {"running"}
    assert status[-1]["status"] == "ok" and status[-1]["progress"] == 1.0
    assert (status[-1]["scenario"], status[-1]["controller"], status[-1]["link"]) == ("paper_c2", "hc", "inproc")
    assert any(s["message"] == "paper_c2: ok" for s in lockstep_live["client"].statuses)


def test_a_lockstep_run_has_the_same_numbers_with_and_without_the_stream(lockstep_live, tmp_path):
    thread, _holder = _run_in_thread(tmp_path / "bare", None, mode="lockstep", duration=3.0)
    thread.join(120)
    assert _numbers(tmp_path / "bare") == _numbers(lockstep_live["out"] / "live")
    assert _metrics(tmp_path / "bare")["live"] is None


def test_the_shipped_layout_is_the_generated_one_and_names_only_advertised_channels(lockstep_live):
    layout = json.loads(LAYOUT_PATH.read_text(encoding="utf-8"))
    assert LAYOUT_PATH.read_text(encoding="utf-8") == to_json(build())   # python -m orchestration.live.layout FILE
    named = topics_named(layout)
    assert named <= set(lockstep_live["client"].topics)
    assert {"/wmr/odom/true", "/wmr/reference", "/wmr/tracking_error", "/wmr/command", "/wmr/timing",
            "/wmr/status"} <= named
    assert {config.get("topicPath") for config in layout["configById"].values()} >= {"/wmr/status"}


def test_a_real_time_run_streams_every_stride_th_step_with_the_csv_numbers_and_keeps_them(tmp_path):
    port = free_loopback_port()
    thread, holder = _run_in_thread(tmp_path / "live", port, mode="realtime", duration=2.0, rate=50.0)
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    client.subscribe(["/wmr/odom/true", "/wmr/tracking_error", "/wmr/command", "/wmr/timing", "/wmr/status"])
    messages = client.messages()
    thread.join(120)
    result = holder["result"]
    assert result.status == "ok"
    csv = read_timeseries(tmp_path / "live" / "timeseries.csv")
    checked = _check_against_csv(messages, csv, result.scenario.step)
    assert set(checked) == {"/wmr/odom/true", "/wmr/tracking_error", "/wmr/command", "/wmr/timing"}
    steps = [m.log_time // 1_000_000 for m in messages if m.topic == "/wmr/tracking_error"]
    assert len(steps) >= 10 and all(k % 20 == 0 for k in steps[:-1])   # 50 Hz of a 1 kHz run; then the last step
    timing = [m.message for m in messages if m.topic == "/wmr/timing"]
    assert all("rtt_us" not in t and "lateness_us" in t for t in timing)
    assert [t["deadline_misses"] for t in timing] == sorted(t["deadline_misses"] for t in timing)
    # the same run without the stream: every column but the wall clock's is the same
    thread, _ = _run_in_thread(tmp_path / "bare", None, mode="realtime", duration=2.0)
    thread.join(120)
    live, bare = _numbers(tmp_path / "live"), _numbers(tmp_path / "bare")
    assert live["csv"] == bare["csv"]
    assert {k: v for k, v in live["metrics"].items() if k != "message"} == \
        {k: v for k, v in bare["metrics"].items() if k != "message"}


def test_a_client_that_connects_mid_run_gets_the_metadata_and_the_state_at_once(tmp_path):
    port = free_loopback_port()
    midway = threading.Event()
    thread, holder = _run_in_thread(tmp_path / "live", port, mode="realtime", duration=2.0,
                                    progress=lambda k: midway.set() if k >= 500 else None)
    assert midway.wait(60)
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    client.subscribe(["/wmr/metadata", "/wmr/odom/true", "/wmr/status"])
    first = {}
    while len(first) < 3:
        message = client.receive(timeout=30)
        first.setdefault(message.topic, message)
    # the metadata went out at the start, before this client came: this copy is the replay
    assert json.loads(first["/wmr/metadata"].message.data)["metrics"]["status"] == "running"
    assert first["/wmr/odom/true"].log_time >= 500 * 1_000_000
    assert first["/wmr/status"].message["status"] == "running"
    client.messages()
    thread.join(120)
    assert holder["result"].status == "ok"


def test_bad_client_messages_are_answered_or_ignored_and_never_end_the_run(tmp_path):
    port = free_loopback_port()
    thread, holder = _run_in_thread(tmp_path / "live", port, mode="realtime", duration=2.0)
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    client.send({"op": "no_such_op"})
    client.send({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99999}]})
    client.send({"op": "unsubscribe", "subscriptionIds": [4242]})
    client.send(b"\x07not a frame")
    client.send("not json")
    client.subscribe(["/wmr/odom/true"])
    states = [m for m in client.messages() if m.topic == "/wmr/odom/true"]
    thread.join(120)
    assert holder["result"].status == "ok" and holder["result"].metrics["live"]["problem"] is None
    assert len(states) >= 10
    errors = [s["message"] for s in client.statuses if s["level"] == 2]   # level 2: error
    assert any("no_such_op" in e for e in errors) and any("99999" in e for e in errors)
    assert any("opcode 7" in e for e in errors)


def test_a_stalled_client_never_slows_the_run_nor_the_server(tmp_path):
    """A client that subscribes to everything and reads nothing: the server drops its oldest
    messages for it; the server process still reads every state the run hands it."""
    port = free_loopback_port()
    thread, holder = _run_in_thread(tmp_path / "live", port, mode="realtime", duration=3.0, rate=1000.0)
    stalled = subprocess.Popen([sys.executable, "-m", "benchmarks.live_client", f"ws://127.0.0.1:{port}", "--stall"],
                               cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert stalled.stdout.readline().strip() == "subscribed"
        thread.join(120)
    finally:
        stalled.stdin.close()
        stalled.wait(30)
    result = holder["result"]
    live = result.metrics["live"]
    # Not asserted: clients_cut_off (the client still held at the server's stop). Whether
    # foxglove still held the stalled client then, or had let it go before, is the SDK's
    # business; it was false once on a slow machine, and the run and the server went on either way.
    assert result.status == "ok" and live["clients"] == 1 and live["problem"] is None
    assert live["dropped_pipe_full"] == 0 and live["states_received"] == live["states_offered"] >= 1000


def test_a_stalled_server_process_costs_the_run_only_dropped_states(tmp_path):
    scenario = load_scenario(C2, {"simulation.duration": 1.5, "simulation.mode": "realtime"})
    stream = LiveStream("127.0.0.1", 0, rate_hz=1000.0, scenario=scenario)
    resumed = threading.Event()

    def stall(k: int) -> None:
        if k >= 300 and not resumed.is_set():   # SIGSTOP for longer than its pipe holds (about 0.2 s of states)
            resumed.set()
            os.kill(stream.pid, signal.SIGSTOP)
            threading.Timer(0.6, os.kill, (stream.pid, signal.SIGCONT)).start()

    result = run_scenario(scenario, tmp_path / "run", InprocLink(), progress=stall, live=stream)
    live = result.metrics["live"]
    assert result.status == "ok" and live["problem"] is None
    assert live["dropped_pipe_full"] > 0
    assert live["states_received"] + live["dropped_pipe_full"] == live["states_offered"]


def test_a_server_process_that_dies_ends_the_stream_not_the_run(tmp_path):
    scenario = load_scenario(C2, {"simulation.duration": 1.0, "simulation.mode": "realtime"})
    stream = LiveStream("127.0.0.1", 0, rate_hz=1000.0, scenario=scenario)
    killed = threading.Event()

    def kill(k: int) -> None:
        if k >= 300 and not killed.is_set():
            killed.set()
            os.kill(stream.pid, signal.SIGKILL)

    result = run_scenario(scenario, tmp_path / "run", InprocLink(), progress=kill, live=stream)
    live = result.metrics["live"]
    assert result.status == "ok" and result.metrics["steps"] == 1000
    assert live["problem"].startswith("the server process is gone") and live["states_received"] is None


def test_the_server_process_queue_drops_its_oldest_states_and_keeps_the_control_records():
    from orchestration.live._server import QUEUE_STATES, LiveServer
    from orchestration.live.stream import RECORD

    server = LiveServer("sweep", {})
    server._main_busy = True   # the main thread publishing a record: every record after it queues
    states = [RECORD.pack(b"S", 2) + bytes([i // 256, i % 256]) for i in range(QUEUE_STATES + 44)]
    control = RECORD.pack(b"J", 2) + b"{}"
    server.read(io.BytesIO(b"".join(states[:10]) + control + b"".join(states[10:]) + RECORD.pack(b"E", 0)))
    kinds = [kind for kind, _ in server._queue]
    assert kinds.count(b"S") == QUEUE_STATES and kinds.count(b"J") == 1 and kinds[-1] == b"E"
    kept = [payload for kind, payload in server._queue if kind == b"S"]
    assert kept[0] == bytes([0, 44]) and kept[-1] == bytes([(QUEUE_STATES + 43) // 256, (QUEUE_STATES + 43) % 256])
    assert server.stats["dropped_oldest"] == 44 and server.stats["states_received"] == QUEUE_STATES + 44


def test_lockstep_decimation_keeps_its_rate_when_a_block_of_rows_is_offered_at_once(monkeypatch):
    """The loop in C hands the recorder 200 rows at once, offered within a µs or so: two offers
    that close tell nothing of the run's speed (they once made a stride of a whole run, four
    states in 1.1 s where 55 were due); the stride then doubles until the offers are far enough
    apart to measure the speed. Here on a clock the test moves: 200,000 steps/s for 1 s."""
    from types import SimpleNamespace

    from orchestration.live import stream as stream_module

    clock = [0]
    monkeypatch.setattr(stream_module, "time", SimpleNamespace(perf_counter_ns=lambda: clock[0],
                                                               monotonic=stream_module.time.monotonic))
    timing = SimpleNamespace(deadline_misses=0, stale_commands=0)
    offered: list[tuple[int, int]] = []
    with LiveStream("127.0.0.1", 0, scenario=load_scenario(C2)) as stream:
        raw = bytes(stream._sample_size - stream_module.SAMPLE.size)
        for k0 in range(0, 200_000, 200):   # a block of 200 rows every 1 ms
            clock[0] = k0 * 5_000
            k = max(k0, stream.next_k)
            while k < k0 + 200:   # as Recorder.filled offers them
                offered.append((k, clock[0]))
                stream.offer(k, raw, timing)
                clock[0] += 200   # 0.2 µs an offer
                k = max(k + 1, stream.next_k)
    gaps_ms = [(b[1] - a[1]) / 1e6 for a, b in zip(offered, offered[1:])]
    assert 45 <= len(offered) <= 80, len(offered)   # 50 Hz over 1 s, and the first ones while it learns
    assert max(gaps_ms) <= 40.0, max(gaps_ms)       # never more than two intervals without a state


def test_an_unwatched_state_is_kept_by_the_reader_at_once_and_a_watched_one_queues_for_the_main_thread():
    """Nothing watching and nothing queued: the reader keeps a state itself (no wake-up of the
    main thread per state, what an unwatched stream cost); a control record, or any state after
    one still queued, waits in order; so does every state while the main thread is busy."""
    from orchestration.live._server import LiveServer
    from orchestration.live.stream import RECORD, SAMPLE
    from orchestration.recorders.derive import DeriveParameters

    derive = DeriveParameters.for_scenario(load_scenario(C2), realtime=False)
    server = LiveServer("run", {"derive": derive.to_json()})

    def state(k: int) -> bytes:
        body = SAMPLE.pack(k, 0, 0) + bytes(8 * derive.raw_width)
        return RECORD.pack(b"S", len(body)) + body

    control = RECORD.pack(b"J", 2) + b"{}"
    server.read(io.BytesIO(state(1) + state(2) + control + state(3) + RECORD.pack(b"E", 0)))
    # states 1 and 2 kept at once (the newest unwatched), then the control record and, behind it, state 3
    assert [kind for kind, _ in server._queue] == [b"J", b"S", b"E"]
    assert SAMPLE.unpack_from(server._queue[1][1])[0] == 3
    assert SAMPLE.unpack_from(server._unseen[0])[0] == 2 and server._status["step"] == 2
    assert server.stats["states_received"] == 3


def test_a_client_offering_only_the_old_subprotocol_name_is_refused():
    """foxglove-sdk servers accept the protocol under its current name only (docs/live.md)."""
    from websockets.exceptions import InvalidStatus

    with LiveStream("127.0.0.1", 0, kind="sweep") as stream:
        with pytest.raises(InvalidStatus, match="HTTP 400"):
            FoxgloveClient(stream.url, subprotocols=("foxglove.websocket.v1",))
        client = FoxgloveClient(stream.url, subprotocols=("foxglove.websocket.v1", SUBPROTOCOL))
        assert client.ws.subprotocol == SUBPROTOCOL
        client.close()


@pytest.mark.parametrize("value, message", [
    ("abc", "--live: got 'abc', expected [HOST:]PORT with PORT in 1..65535"),
    ("0", "--live: got '0', expected [HOST:]PORT with PORT in 1..65535"),
    ("host:70000", "--live: got 'host:70000', expected [HOST:]PORT with PORT in 1..65535"),
    (("127.0.0.1", -1), "--live: got \"('127.0.0.1', -1)\", expected [HOST:]PORT with PORT in 1..65535"),
])
def test_a_bad_live_address_is_refused_before_anything_runs(value, message, tmp_path):
    with pytest.raises(LiveError, match=re.escape(message)):
        wmr_cosim.run(C2, link="inproc", out=tmp_path / "out", live=value)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("rate", [0, -5.0, float("nan"), "50"])
def test_a_bad_live_rate_is_refused_before_anything_runs(rate, tmp_path):
    with pytest.raises(wmr_cosim.ScenarioError, match=re.escape(f"--live-rate: got {rate!r}, expected a number > 0")):
        wmr_cosim.run(C2, link="inproc", out=tmp_path / "out", live=("127.0.0.1", 0), live_rate=rate)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value, host, port", [("8765", "127.0.0.1", 8765), ("0.0.0.0:9000", "0.0.0.0", 9000),
                                               ("[::1]:8765", "::1", 8765), ("localhost:1", "localhost", 1)])
def test_a_live_address_is_host_and_port_with_loopback_by_default(value, host, port):
    from controller_service.argtypes import host_port

    assert host_port(value) == (host, port)


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wmr_cosim", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_the_command_line_refuses_a_bad_value_and_a_port_in_use_with_exit_2(tmp_path):
    bad = _cli("run", str(C2), "--out", str(tmp_path / "a"), "--live", "abc")
    assert bad.returncode == 2
    assert "argument --live: got 'abc', expected [HOST:]PORT with PORT in 1..65535" in bad.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        busy = _cli("run", str(C2), "--out", str(tmp_path / "b"), "--link", "inproc", "--live", f"127.0.0.1:{port}")
    assert busy.returncode == 2, busy.stderr
    assert f"wmr-cosim: --live: cannot listen on 127.0.0.1:{port}: " in busy.stderr and "in use" in busy.stderr
    assert "Traceback" not in busy.stderr and not (tmp_path / "b").exists()


def _watched_run(args: list[str], port: int) -> tuple[int, str, str, list]:
    """``wmr-cosim run ARGS --live 127.0.0.1:PORT`` in a process, watched by a client subscribed to
    the pose, error, command and status channels: ``(exit code, stdout, stderr, messages)``."""
    run = subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", *args, "--live", f"127.0.0.1:{port}"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", connect_timeout=120)
        client.subscribe(["/wmr/odom/true", "/wmr/tracking_error", "/wmr/command", "/wmr/status"])
        messages = client.messages()
        stdout, stderr = run.communicate(timeout=120)
    finally:
        run.kill()
    return run.returncode, stdout, stderr, messages


def test_wmr_cosim_run_realtime_live_is_watched_as_it_goes_and_ends_ok(tmp_path):
    """The user's command, over the default link (an embedded controller service), seen by a client.

    Stale commands are held (``realtime.on_stale=hold``), as in tests/test_ros2_loop.py: on a
    loaded machine a stall can outlast the 20 ms watchdog, with or without the stream.
    """
    port = free_loopback_port()
    returncode, stdout, stderr, messages = _watched_run(
        [str(C2), "--mode", "realtime", "--no-figures", "--set", "simulation.duration=3",
         "--set", "realtime.on_stale=hold", "--out", str(tmp_path)], port)
    assert returncode == 0, stderr
    assert f"live: ws://127.0.0.1:{port} (Foxglove WebSocket, {SUBPROTOCOL}" in stdout
    seen = {}
    for m in messages:
        seen.setdefault(m.topic, []).append(m.log_time)
    assert all(len(seen[t]) >= 20 and seen[t] == sorted(seen[t]) and len(set(seen[t])) == len(seen[t])
               for t in ("/wmr/odom/true", "/wmr/tracking_error", "/wmr/command"))
    assert [m.message["status"] for m in messages if m.topic == "/wmr/status"][-1] == "ok"
    metrics = _metrics(tmp_path)
    assert metrics["status"] == "ok" and metrics["link"] == "zenoh" and metrics["live"]["clients"] == 1
    csv = read_timeseries(tmp_path / "timeseries.csv")
    checked = _check_against_csv(messages, csv, 1e-3)
    assert checked["/wmr/odom/true"] == len(seen["/wmr/odom/true"])


def test_a_run_over_the_ros2_link_is_streamed_as_any_other(tmp_path):
    """The stream is the recorder's, whatever the link: a real-time run over ``--link ros2``
    (``wmr-controller --ros2`` on loopback, as tests/test_ros2_loop.py runs it), seen by a client."""
    from test_ros2_loop import COMMON, SCENARIO, ControllerProcess

    port = free_loopback_port()
    controller = ControllerProcess("--watchdog", "0.5")
    try:
        returncode, _, stderr, messages = _watched_run(
            [SCENARIO, "--link", "ros2", "--connect", controller.endpoint, "--out", str(tmp_path), *COMMON], port)
    finally:
        controller.stop()
    assert returncode == 0, stderr
    metrics = _metrics(tmp_path)
    assert metrics["status"] == "ok" and metrics["link"] == "ros2" and metrics["live"]["clients"] == 1
    assert [m.message["status"] for m in messages if m.topic == "/wmr/status"][-1] == "ok"
    checked = _check_against_csv(messages, read_timeseries(tmp_path / "timeseries.csv"), 1e-3)
    assert all(checked.get(topic, 0) >= 20 for topic in ("/wmr/odom/true", "/wmr/tracking_error", "/wmr/command"))


def test_a_sweep_streams_its_progress_and_each_finished_run(tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'base = "{C2}"\n[set]\n"simulation.duration" = 0.5\n'
                     '[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc"]\n')
    port = free_loopback_port()
    holder: dict = {}
    thread = threading.Thread(target=lambda: holder.update(result=wmr_cosim.sweep(
        sweep, tmp_path / "out", workers=1, live=("127.0.0.1", port))), daemon=True)
    thread.start()
    client = FoxgloveClient(f"ws://127.0.0.1:{port}")
    assert client.server_info["name"] == "wmr-cosim sweep sweep"   # the sweep file's stem
    assert set(client.topics) == {"/wmr/sweep/progress", "/wmr/sweep/run"}
    client.subscribe()
    messages = client.messages()
    thread.join(300)
    assert holder["result"].complete
    progress = [m.message for m in messages if m.topic == "/wmr/sweep/progress"]
    assert progress[-1] == {"done": 2, "failed": 0, "total": 2, "progress": 1.0}
    runs = [m.message for m in messages if m.topic == "/wmr/sweep/run"]
    assert runs and {r["run_id"] for r in runs} <= {r["run_id"] for r in holder["result"].records}
    assert all(r["status"] == "ok" for r in runs)


@pytest.mark.parametrize("host, loopback", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True),
                                            ("localhost", True), ("0.0.0.0", False), ("192.0.2.1", False),
                                            ("bench.example", False)])
def test_only_loopback_hosts_go_without_the_unauthenticated_warning(host, loopback):
    from orchestration.live.stream import is_loopback

    assert is_loopback(host) is loopback


class _FakeChannel:
    """A channel whose subscriber is in place (``has_sinks``) before its ``on_subscribe`` runs, as foxglove's are."""

    def __init__(self) -> None:
        self.sinks, self.logged = False, []

    def has_sinks(self) -> bool:
        return self.sinks

    def log(self, payload: bytes, log_time: int) -> None:
        if self.sinks:
            self.logged.append(log_time)


def _live_server_on_fake_channels():
    """A run's LiveServer (C2) whose channels are :class:`_FakeChannel`; ``(server, state(k), period_ns)``."""
    from types import SimpleNamespace

    from orchestration.live._server import LiveServer
    from orchestration.live.stream import SAMPLE
    from orchestration.recorders.derive import DeriveParameters

    derive = DeriveParameters.for_scenario(load_scenario(C2), realtime=False)
    server = LiveServer("run", {"name": "test", "derive": derive.to_json()})
    server.channels = {name: _FakeChannel() for name in server.channels}
    server.server = SimpleNamespace(broadcast_time=lambda t_ns: None)

    def state(k: int) -> None:
        with server._turn:
            server._state(SAMPLE.pack(k, 0, 0) + np.zeros(server.width).tobytes())

    return server, state, round(derive.h * 1e9)


def _subscribe(server, topic: str) -> None:
    from types import SimpleNamespace

    server.channels[topic].sinks = True   # the subscription is in place ...
    server.on_subscribe(SimpleNamespace(id=1), SimpleNamespace(topic=topic))   # ... and announced


@pytest.mark.parametrize("published_between", [False, True], ids=["replayed", "reached-before-announced"])
@pytest.mark.parametrize("topic", ["/wmr/odom/true", "/wmr/timing"])
def test_a_subscriber_gets_the_newest_message_once_however_its_subscription_races_the_run(topic, published_between):
    """The race CI met once: state 0 published after the client's subscription was in place but
    before its on_subscribe ran, then replayed to it by on_subscribe: the client saw step 0 twice."""
    from types import SimpleNamespace

    server, state, period = _live_server_on_fake_channels()
    state(0)                              # before anyone subscribed: published to no one
    channel = server.channels[topic]
    channel.sinks = True                  # the subscription is in place ...
    if published_between:
        state(1)                          # ... a state goes out to it ...
    server.on_subscribe(SimpleNamespace(id=1), SimpleNamespace(topic=topic))   # ... then it is announced
    state(2)
    assert channel.logged == ([period, 2 * period] if published_between else [0, 2 * period])


def test_a_state_nobody_watches_is_kept_underived_until_a_client_subscribes(monkeypatch):
    server, state, period = _live_server_on_fake_channels()
    derived = []
    derive = server.deriver.derive
    monkeypatch.setattr(server.deriver, "derive", lambda raw: derived.append(server.deriver.steps) or derive(raw))
    for k in range(3):
        state(k)
    assert derived == []   # no client: nothing derived, encoded or sent
    _subscribe(server, "/wmr/tracking_error")
    assert derived == [2] and server.channels["/wmr/tracking_error"].logged == [2 * period]
    _subscribe(server, "/wmr/timing")   # the newest state, derived once for both
    assert derived == [2] and server.channels["/wmr/timing"].logged == [2 * period]
    state(3)
    assert derived == [2, 3] and server.channels["/wmr/timing"].logged == [2 * period, 3 * period]
