"""The live stream's server process: ``python -m orchestration.live._server HOST PORT KIND PARAMETERS``.

Started by :class:`orchestration.live.stream.LiveStream`. It binds a Foxglove WebSocket server
(``foxglove-sdk``) on HOST:PORT and prints one JSON line, ``{"ready": port}`` or
``{"error": why}``; then reads records from stdin (``stream.RECORD``) until the end record or
EOF (the run's process died), and prints its counters as a last JSON line.

A reader thread moves each record from the pipe into a queue that keeps at most
``QUEUE_STATES`` states, dropping the oldest (so the run's pipe never stays full because this
process is busy); the main thread publishes. While no client watches a state and nothing waits
in the queue, the reader takes the state itself (it only keeps it: a few µs), which spares the
main thread's wake-up per state, most of what an unwatched stream cost. A state is derived
into its ``timeseries.csv`` row by the recorder's own code (``BlockDeriver``), so the streamed
numbers are the CSV's, and is encoded only for channels that have a subscriber; while no
client watches a state or the timing, the newest state is only kept, and derived if one
subscribes. A client that subscribes is sent the newest message of that channel at once (the
metadata, the status, the latest state), since a live stream has no history.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from typing import Any, BinaryIO

import numpy as np

from .channels import (JSON_SCHEMAS, JSON_TOPICS, METADATA_TOPIC, RUN_TOPICS, STATUS_TOPIC, SWEEP_TOPICS, TIMING_TOPIC,
                       json_document, ros2msg_schema, timing_document)
from ..recorders.json_file import json_text
from .stream import RECORD, SAMPLE

#: States the queue holds at most; beyond it the oldest is dropped.
QUEUE_STATES = 256
#: The status channel is republished at most this often while a run goes (and at every change).
STATUS_PERIOD_S = 0.2
#: How long the server keeps running after the end record, for its last messages to leave;
#: how long it then waits for its clients to close.
LINGER_S, STOP_TIMEOUT_S = 0.3, 2.0

log = logging.getLogger("orchestration.live")


class LiveServer:
    """The channels, the latest message of each, and the WebSocket server over them.

    Parameters
    ----------
    kind : {"run", "sweep"}
        Which channels (``RUN_TOPICS`` or ``SWEEP_TOPICS``).
    parameters : dict
        ``name`` (the server's), and for a run ``derive``: ``DeriveParameters.to_json()``.
    """

    def __init__(self, kind: str, parameters: dict) -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        topics = RUN_TOPICS if kind == "run" else SWEEP_TOPICS
        self.channels: dict[str, Any] = {}
        for topic, ros_type in topics.items():
            if topic in JSON_TOPICS:
                channel = foxglove.Channel(topic, schema=JSON_SCHEMAS[topic], context=self.context)
            else:
                schema = foxglove.Schema(name=ros_type, encoding="ros2msg", data=ros2msg_schema(ros_type).encode())
                channel = foxglove.Channel(topic, message_encoding="cdr", schema=schema, context=self.context)
            self.channels[topic] = channel
        self.name = parameters.get("name", "wmr-cosim")
        self.deriver = self.messages = None
        if "derive" in parameters:
            from ..recorders.derive import BlockDeriver, DeriveParameters
            from ..recorders.mcap import StepMessages

            # no channel carries the L2-gain columns: the server derives without their running sums
            derive = dataclasses.replace(DeriveParameters.from_json(parameters["derive"]), l2=False)
            self.deriver = BlockDeriver(derive)
            self.messages = StepMessages(derive.columns, derive.h)
            self.width, self.h = derive.raw_width, derive.h
            self.period_ns = round(derive.h * 1e9)
            column = derive.columns.index
            self._timing_columns = tuple(column(name) if name in derive.columns else None
                                         for name in ("lateness_us", "cmd_age_us", "rtt_us"))
            # rosbags builds a type's serializer on first use: build them now, not during the run
            for topic, message in self.messages(0, [0.0] * len(derive.columns)):
                serialize(message, RUN_TOPICS[topic])
            serialize(_string(""), RUN_TOPICS[METADATA_TOPIC])
        self._latest: dict[str, tuple[bytes, int]] = {}   # topic → (payload, log time) of a JSON channel
        self._latest_state: tuple | None = None            # (t_ns, row) of the newest state derived
        self._unseen: tuple | None = None   # (payload, dropped) of a newer state nobody watched, not derived
        self._t_ns = 0                       # the newest state's time
        self._state_topics = tuple(topic for topic in self.channels if topic not in (METADATA_TOPIC, STATUS_TOPIC))
        self._status: dict = {"status": "starting", "message": "", "step": 0, "steps": 0, "t": 0.0, "progress": 0.0}
        self._status_sent = 0.0
        self._queue: collections.deque = collections.deque()
        self._queued_states = 0
        self._ready = threading.Condition()
        self._main_busy = False   # the main thread is publishing a record it took from the queue
        self.stats = {"states_received": 0, "states_published": 0, "dropped_oldest": 0, "clients": 0,
                      "subscriptions": 0, "clients_cut_off": False}
        self._clients: set[int] = set()
        # A subscription's replay and a record's publication take turns, and a message that
        # reached a subscriber whose on_subscribe had not yet run (foxglove puts the subscription
        # in place first) is not replayed to it: a client gets each message once.
        self._turn = threading.Lock()
        self._announced: collections.Counter = collections.Counter()   # topic → subscribers announced
        self._reached_unannounced: dict[str, tuple] = {}   # topic → the newest message such a subscriber got
        self.server = None

    # -- the server ------------------------------------------------------------------------

    def start(self, host: str, port: int) -> int:
        """Bind and serve; the port bound. Raises RuntimeError (foxglove's error) if it cannot."""
        foxglove = self._foxglove
        self.server = foxglove.start_server(name=self.name, host=host, port=port, context=self.context,
                                            server_listener=self, capabilities=[foxglove.Capability.Time])
        return self.server.port

    def on_subscribe(self, client: Any, channel: Any) -> None:
        """A client subscribed: send it that channel's newest message now (a live stream has no history).

        The replay goes to every subscriber of the channel (the SDK names no client's sink), so
        one already subscribed sees the newest message again when another client subscribes.
        """
        topic = channel.topic
        with self._turn:
            self._clients.add(client.id)
            self.stats["clients"] = len(self._clients)
            self.stats["subscriptions"] += 1
            if self._unseen is not None and topic in self._state_topics:
                self._derive(*self._unseen)
                self._unseen = None
            latest = self._latest.get(topic)
            if latest is None and topic not in JSON_TOPICS:
                latest = self._latest_state
            if latest is not None and self._reached_unannounced.get(topic) is not latest:
                if latest is not self._latest_state:
                    self.channels[topic].log(latest[0], log_time=latest[1])
                else:
                    t_ns, row = latest
                    for name, message in self.messages(t_ns, row):
                        if name == topic:
                            self.channels[topic].log(serialize(message, RUN_TOPICS[topic]), log_time=t_ns)
            self._announced[topic] += 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._turn:
            self._announced[channel.topic] = max(self._announced[channel.topic] - 1, 0)

    def _log(self, topic: str, payload: bytes, log_time: int, newest: tuple) -> None:
        """Log on a channel; ``newest`` is the message it is, for ``on_subscribe``'s replay."""
        channel = self.channels[topic]
        channel.log(payload, log_time=log_time)
        if not self._announced[topic] and channel.has_sinks():
            self._reached_unannounced[topic] = newest

    # -- records ---------------------------------------------------------------------------

    def read(self, pipe: BinaryIO) -> None:
        """The reader thread: every record from the pipe into the queue, until the end or EOF."""
        header = RECORD.size
        while True:
            head = pipe.read(header)
            if len(head) < header:
                break   # EOF: the run's process is gone
            kind, size = RECORD.unpack(head)
            payload = pipe.read(size) if size else b""
            if len(payload) < size:
                break
            with self._ready:
                # an unwatched state, with nothing before it still to publish: kept here, at once
                inline = kind == b"S" and not self._queue and not self._main_busy and not self._watched()
                if inline:
                    self.stats["states_received"] += 1
                elif kind == b"S":
                    if self._queued_states >= QUEUE_STATES:   # drop the oldest state, keep the control records
                        for index, (queued_kind, _payload) in enumerate(self._queue):
                            if queued_kind == b"S":
                                del self._queue[index]
                                break
                        self.stats["dropped_oldest"] += 1
                    else:
                        self._queued_states += 1
                    self.stats["states_received"] += 1
                if not inline:
                    self._queue.append((kind, payload))
                    self._ready.notify()
            if inline:
                self._publish(kind, payload)
            elif kind == b"E":
                return
        with self._ready:
            self._queue.append((b"E", b""))
            self._ready.notify()

    def publish_all(self) -> None:
        """The main thread: publish every queued record in order, until the end record."""
        while True:
            with self._ready:
                self._main_busy = False
                while not self._queue:
                    self._ready.wait()
                kind, payload = self._queue.popleft()
                self._main_busy = True
                if kind == b"S":
                    self._queued_states -= 1
            if kind == b"E":
                return
            self._publish(kind, payload)

    def _watched(self) -> bool:
        """Whether a client subscribes to a channel a state is published on."""
        return any(self.channels[topic].has_sinks() for topic in self._state_topics)

    def _publish(self, kind: bytes, payload: bytes) -> None:
        """Publish one record (a state or a control record), taking turns with a subscription's replay."""
        try:
            with self._turn:
                if kind == b"S":
                    self._state(payload)
                else:
                    self._control(json.loads(payload))
        except Exception:   # one bad record must not end the stream
            log.exception("could not publish a record of kind %r", kind)

    def _publish_json(self, topic: str, document: dict, log_time: int) -> None:
        newest = self._latest[topic] = (json_document(document), log_time)
        self._log(topic, *newest, newest)

    def _state(self, payload: bytes) -> None:
        k = SAMPLE.unpack_from(payload)[0]
        t_ns = self._t_ns = k * self.period_ns   # simulated time from the step index, as in run.mcap
        channels = self.channels
        if self._watched():
            self._unseen = None
            newest = self._derive(payload, self.stats["dropped_oldest"])
            row = newest[1]
            published = False
            for topic, message in self.messages(t_ns, row):
                if channels[topic].has_sinks():
                    self._log(topic, serialize(message, RUN_TOPICS[topic]), t_ns, newest)
                    published = True
            self._log(TIMING_TOPIC, *self._latest[TIMING_TOPIC], self._latest[TIMING_TOPIC])
            self.stats["states_published"] += published or channels[TIMING_TOPIC].has_sinks()
        else:   # nobody watches the state: derived only if a client subscribes before the next one
            self._unseen = (payload, self.stats["dropped_oldest"])
        status = self._status
        status.update(step=k, t=k * self.h, progress=(k + 1) / status["steps"] if status["steps"] else 0.0)
        now = time.monotonic()
        if now - self._status_sent >= STATUS_PERIOD_S:
            self._status_sent = now
            self._publish_json(STATUS_TOPIC, status, t_ns)
        self.server.broadcast_time(t_ns)

    def _derive(self, payload: bytes, dropped: int) -> tuple:
        """Make a state the newest: its row (the CSV's) and its timing document; the (t_ns, row) kept."""
        k, misses, stale = SAMPLE.unpack_from(payload)
        self.deriver.steps = k   # the row's time column is k·h
        row = self.deriver.derive(np.frombuffer(payload, offset=SAMPLE.size).reshape(1, self.width))[0].tolist()
        t_ns = k * self.period_ns
        lateness, cmd_age, rtt = (row[i] if i is not None else float("nan") for i in self._timing_columns)
        self._latest[TIMING_TOPIC] = (json_document(timing_document(k * self.h, misses, stale, lateness, cmd_age, rtt,
                                                                    dropped)), t_ns)
        self._latest_state = (t_ns, row)
        return self._latest_state

    def _control(self, document: dict) -> None:
        op = document.pop("op")
        t_ns = self._t_ns
        if op == "json":
            self._publish_json(document["topic"], document["message"], time.time_ns())
        elif op == "metadata":
            message = json_text(document, sort_keys=True)
            newest = self._latest[METADATA_TOPIC] = (serialize(_string(message), RUN_TOPICS[METADATA_TOPIC]), t_ns)
            self._log(METADATA_TOPIC, *newest, newest)
        elif op == "status":
            status = self._status
            done = document.pop("steps_done", None)
            status.update({key: value for key, value in document.items() if value is not None})
            if done is not None and status["steps"]:
                status.update(step=max(done - 1, 0), t=max(done - 1, 0) * self.h, progress=done / status["steps"])
            self._status_sent = time.monotonic()
            self._publish_json(STATUS_TOPIC, status, t_ns)
            level = self._foxglove.StatusLevel.Info if status["status"] in ("running", "ok") \
                else self._foxglove.StatusLevel.Error
            text = f"{status.get('scenario')}: {status['status']}" + (f": {status['message']}" if status["message"] else "")
            self.server.publish_status(text, level, id="run")

    def stop(self) -> None:
        """Stop serving; a client that does not close its end in ``STOP_TIMEOUT_S`` is cut off at exit."""
        if self._clients:   # the last messages are in the clients' queues; let them leave
            time.sleep(LINGER_S)
        # foxglove's stop waits for every client to close, and a stalled one never does
        stopper = threading.Thread(target=self.server.stop, name="live-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_TIMEOUT_S)
        self.stats["clients_cut_off"] = stopper.is_alive()


def serialize(message: Any, ros_type: str) -> bytes:
    """CDR of a ROS 2 message (``controller_service.ros2.wire``)."""
    from controller_service.ros2.wire import serialize as cdr

    return cdr(message, ros_type)


def _string(text: str) -> Any:
    from controller_service.ros2.messages import string

    return string(text)


def main(argv: list[str]) -> int:
    host, port, kind, parameters = argv[0], int(argv[1]), argv[2], json.loads(argv[3])
    # Ctrl-C reaches the whole process group: the run ends "interrupted" and tells this process,
    # which publishes that and stops on the end record (or on EOF if the run's process dies)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="wmr-cosim live: %(message)s")
    try:
        server = LiveServer(kind, parameters)
        bound = server.start(host, port)
    except (RuntimeError, OSError, ValueError) as exc:   # foxglove reports a bind failure as RuntimeError
        print(json.dumps({"error": str(exc).removeprefix("FoxgloveError: ")}), flush=True)
        return 1
    print(json.dumps({"ready": bound}), flush=True)
    serving = time.process_time()
    reader = threading.Thread(target=server.read, args=(sys.stdin.buffer,), name="live-reader", daemon=True)
    reader.start()
    try:
        server.publish_all()
    finally:
        server.stop()
    server.stats["cpu_s"] = time.process_time() - serving
    print(json.dumps(server.stats), flush=True)
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    os._exit(code)   # not sys.exit: the interpreter's exit would wait on a server thread a stalled client holds

