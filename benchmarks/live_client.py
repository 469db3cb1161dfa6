"""A Foxglove WebSocket client, written from the protocol, for the live stream's tests and benchmarks.

It speaks what the Foxglove app speaks (``foxglove.websocket.v1`` under its current name
``foxglove.sdk.v1``): it reads the ``serverInfo`` and ``advertise`` messages, subscribes by
channel id, and decodes each binary ``messageData`` frame (opcode 1: subscription id, log
time, payload) with the schema its channel advertised: CDR with a ROS 2 decoder built from
the ``ros2msg`` schema text (``mcap-ros2-support``, a reader of its own), JSON with ``json``.

    python -m benchmarks.live_client ws://127.0.0.1:8765 [--topics T ...] [--stall]

connects (retrying until the server is up), subscribes, prints ``subscribed`` and then, when
the server closes the connection, one JSON line of message counts per topic; with
``--stall`` it subscribes and then reads nothing more (a viewer that hangs).
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any

__all__ = ["SUBPROTOCOL", "Message", "FoxgloveClient"]

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = struct.Struct("<BIQ")   # opcode 1, subscription id, log time (ns)


@dataclass(frozen=True)
class Message:
    """One ``messageData`` frame, decoded: its topic, log time (ns) and message."""

    topic: str
    log_time: int
    message: Any


class FoxgloveClient:
    """A connection to a Foxglove WebSocket server (synchronous; ``websockets.sync``).

    Parameters
    ----------
    url : str
        ``ws://HOST:PORT``.
    connect_timeout : float
        Keep trying to connect this long (the server may still be starting).
    receive_buffer : int, optional
        The socket's SO_RCVBUF in bytes: small, for a client whose stall the server must feel soon.
    max_queue : int
        Frames the connection buffers before it stops reading the socket.
    subprotocols : sequence of str
        What the client offers in its handshake.
    """

    def __init__(self, url: str, *, connect_timeout: float = 30.0, receive_buffer: int | None = None,
                 max_queue: int = 64, subprotocols: tuple[str, ...] = (SUBPROTOCOL,)) -> None:
        from websockets.sync.client import connect

        host, port = url.removeprefix("ws://").rsplit(":", 1)
        deadline = time.monotonic() + connect_timeout
        while True:
            sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
            if receive_buffer is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
            try:
                sock.connect((host.strip("[]"), int(port)))
                break
            except OSError:
                sock.close()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        # entered as a context manager, as websockets 17 wants it
        self.ws = connect(url, sock=sock, subprotocols=list(subprotocols), proxy=None, max_size=None,
                          max_queue=max_queue, compression=None).__enter__()
        self.server_info = json.loads(self.ws.recv(timeout=10))   # the protocol's first message
        self.channels: dict[int, dict] = {}
        self.statuses: list[dict] = []
        self._subscriptions: dict[int, dict] = {}
        self._decoders: dict[int, Any] = {}
        while not self.channels:   # the advertisement follows serverInfo (a status may come first)
            frame = self.ws.recv(timeout=10)
            if isinstance(frame, str):   # else a binary time message (nothing is subscribed yet)
                self._handle_text(json.loads(frame))

    @property
    def topics(self) -> dict[str, dict]:
        """Advertised channels by topic."""
        return {channel["topic"]: channel for channel in self.channels.values()}

    def _handle_text(self, document: dict) -> None:
        if document["op"] == "advertise":
            for channel in document["channels"]:
                self.channels[channel["id"]] = channel
        elif document["op"] == "unadvertise":
            for channel_id in document["channelIds"]:
                self.channels.pop(channel_id, None)
        elif document["op"] == "status":
            self.statuses.append(document)

    def send(self, document: dict | bytes) -> None:
        """Send a JSON message (a dict) or a binary frame as it is."""
        self.ws.send(document if isinstance(document, bytes) else json.dumps(document))

    def subscribe(self, topics=None) -> None:
        """Subscribe to these topics (default: every advertised one), one subscription id each."""
        wanted = self.topics if topics is None else {topic: self.topics[topic] for topic in topics}
        subscriptions = []
        for channel in wanted.values():
            subscription = len(self._subscriptions) + 1
            self._subscriptions[subscription] = channel
            subscriptions.append({"id": subscription, "channelId": channel["id"]})
            self._decoder(subscription)   # built now, as a viewer does: not while the messages come
        self.send({"op": "subscribe", "subscriptions": subscriptions})

    def _decoder(self, subscription: int):
        decoder = self._decoders.get(subscription)
        if decoder is None:
            channel = self._subscriptions[subscription]
            if channel["encoding"] == "json":
                decoder = json.loads
            else:   # decoded with the schema the channel advertised, nothing else
                from mcap.records import Schema
                from mcap_ros2.decoder import DecoderFactory

                schema = Schema(id=channel["id"], name=channel["schemaName"], encoding=channel["schemaEncoding"],
                                data=channel["schema"].encode())
                decoder = DecoderFactory().decoder_for(channel["encoding"], schema)
            self._decoders[subscription] = decoder
        return decoder

    def receive(self, timeout: float | None = None) -> Message | None:
        """The next decoded message (text messages are handled on the way); None when the server closed."""
        from websockets.exceptions import ConnectionClosed

        while True:
            try:
                frame = self.ws.recv(timeout=timeout)
            except ConnectionClosed:
                return None
            if isinstance(frame, str):
                self._handle_text(json.loads(frame))
                continue
            if frame[0] != 1:   # time (2) and other binary frames carry no message
                continue
            _op, subscription, log_time = _MESSAGE_DATA.unpack_from(frame)
            channel = self._subscriptions[subscription]
            return Message(channel["topic"], log_time, self._decoder(subscription)(frame[_MESSAGE_DATA.size:]))

    def messages(self, timeout: float = 60.0) -> list[Message]:
        """Every message until the server closes the connection (at most ``timeout`` s of silence)."""
        received = []
        while (message := self.receive(timeout)) is not None:
            received.append(message)
        return received

    def close(self) -> None:
        self.ws.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.live_client", description=__doc__.splitlines()[0])
    parser.add_argument("url")
    parser.add_argument("--topics", nargs="*", default=None)
    parser.add_argument("--stall", action="store_true", help="subscribe, then read nothing")
    args = parser.parse_args(argv)
    client = FoxgloveClient(args.url, receive_buffer=4096 if args.stall else None, max_queue=1 if args.stall else 64)
    client.subscribe(args.topics)
    print("subscribed", flush=True)
    if args.stall:
        sys.stdin.read()   # until told to go (stdin closes)
        return 0
    counts: dict[str, int] = {}
    while (message := client.receive(timeout=120)) is not None:
        counts[message.topic] = counts.get(message.topic, 0) + 1
    print(json.dumps(counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
