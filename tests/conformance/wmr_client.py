"""A minimal client of the wmr-cosim controller protocol, version 4, written from docs/protocol.md alone.

It imports only ``zenoh``, ``cryptography`` (AES-GCM), ``struct``, ``json``, ``hashlib``/``hmac``
and the rest of the standard library — nothing of the project — so it shows what a client in
any language has to do. Section numbers (§) refer to ``docs/protocol.md``. It is deliberately
small: no retries, no threads of its own.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import math
import os
import queue
import random
import struct
import time
from dataclasses import dataclass
from dataclasses import field as dataclass_field

import zenoh
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

VERSION = 4                     # §1
PREFIX = "wmr/ctl"              # §2
MEASUREMENT, COMMAND, CHECKPOINT = 1, 2, 3     # record kinds, byte 1 (§5, §5.6)
FLAG_RESET = 0x0001             # §5.1
RECORD_SIZE = 112
MEASUREMENT_FORMAT = struct.Struct("<BBHIq4d8d")   # version, kind, flags, seq, k, q[4], ref[8]
COMMAND_FORMAT = struct.Struct("<BBHIq2d10d")      # version, kind, status, seq, k, v[2], diagnostics[10]
DIAGNOSTICS = ("x1", "x2", "x3", "x4", "sigma_hat1", "sigma_hat2", "u1", "u2", "u21", "u22")   # §5.2
KEY_INFO = b"wmr-ctl-v3 session key"   # §5.4
NONCE_SIZE, TAG_SIZE = 12, 16          # §5.4
CHECKPOINT_HEADER = struct.Struct("<BBHIqQ")   # §5.6: version, kind, flags, seq, k, number
NO_MEASUREMENT = 0x0001                        # §5.6: flag of the open's checkpoint
RESUME_LABEL = b"wmr-ctl-v4 resume"            # §4.7
POOL_SETTLE = 0.2                              # §4.1: wait this long for more instances after the first


def session_key(sid: str) -> bytes:
    """§5.4: HKDF-SHA256 (RFC 5869), no salt (= 32 zero bytes), IKM = the id's 16 bytes, 32 bytes out."""
    prk = hmac.new(bytes(32), bytes.fromhex(sid), hashlib.sha256).digest()        # extract
    return hmac.new(prk, KEY_INFO + b"\x01", hashlib.sha256).digest()              # expand: one block


def seal(key: bytes, aad: str | bytes, plaintext: bytes, nonce: bytes | None = None) -> bytes:
    """§5.4: nonce (12 random bytes) || AES-256-GCM ciphertext || tag, aad = the record's key expression."""
    nonce = os.urandom(NONCE_SIZE) if nonce is None else nonce
    return nonce + AESGCM(key).encrypt(nonce, plaintext, aad if isinstance(aad, bytes) else aad.encode())


def unseal(key: bytes, aad: str | bytes, record: bytes) -> bytes:
    """The plaintext of a sealed record; ``InvalidTag`` if this key did not seal it for this key expression."""
    if len(record) < NONCE_SIZE + TAG_SIZE:
        raise InvalidTag()
    return AESGCM(key).decrypt(record[:NONCE_SIZE], record[NONCE_SIZE:],
                               aad if isinstance(aad, bytes) else aad.encode())


def proof(sid: str, instance_control_key: str, blob: bytes, replay: list[bytes], nonce: bytes | None = None) -> bytes:
    """§4.7: the replayed measurement plaintexts, sealed with the session key for one instance and one checkpoint."""
    aad = RESUME_LABEL + b"\x00" + instance_control_key.encode() + b"\x00" + hashlib.sha256(blob).digest()
    return seal(session_key(sid), aad, b"".join(replay), nonce)


def zenoh_config(*endpoints: str, mode: str = "peer", low_latency: bool = False) -> zenoh.Config:
    """The client-side Zenoh settings of §3.1: connect to every instance, no scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if low_latency:   # only if the service runs with --low-latency (§3.1)
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def encode_measurement(seq: int, k: int, q, ref, flags: int = 0, *, version: int = VERSION,
                       kind: int = MEASUREMENT) -> bytes:
    """A measurement record (§5.1); ``version``/``kind`` may be overridden to build bad records."""
    return MEASUREMENT_FORMAT.pack(version, kind, flags, seq, k, *q, *ref)


@dataclass(frozen=True)
class Command:
    """A decoded command record (§5.2)."""

    version: int
    kind: int
    status: int
    seq: int
    k: int
    v: tuple[float, float]
    diagnostics: tuple[float, ...]

    @classmethod
    def decode(cls, payload: bytes) -> "Command":
        if len(payload) != RECORD_SIZE:
            raise ValueError(f"a command is {RECORD_SIZE} bytes, got {len(payload)}")
        values = COMMAND_FORMAT.unpack(payload)
        return cls(values[0], values[1], values[2], values[3], values[4], values[5:7], values[7:])

    def bits(self) -> bytes:
        """The exact IEEE bits of v and the diagnostics, for bit-identity checks (NaN included)."""
        return struct.pack("<12d", *self.v, *self.diagnostics)


@dataclass
class ErrorDocument:
    """An error document from a session's err key (§5.3)."""

    code: str
    message: str
    field: str | None = None
    seq: int | None = None
    extra: dict = dataclass_field(default_factory=dict)

    @classmethod
    def decode(cls, payload: bytes) -> "ErrorDocument":
        doc = json.loads(payload.decode("utf-8"))
        known = {name: doc.pop(name) for name in ("code", "message", "field", "seq") if name in doc}
        return cls(**known, extra=doc)


class ControlError(Exception):
    """An ``ok: false`` control-plane reply (§4.1); ``code`` and ``field`` as the service sent them."""

    def __init__(self, error: dict) -> None:
        super().__init__(f"{error.get('code')}: {error.get('field')}: {error.get('message')}")
        self.code = error.get("code")
        self.field = error.get("field")
        self.message = error.get("message")


class Client:
    """One Zenoh session to one instance of a controller service pool (§3); its sessions each declare a token (§4.6).

    Parameters
    ----------
    session : zenoh.Session
        Open, reaching the pool's instances (see :func:`zenoh_config`).
    service_id : str
        The pool's ``--service-id``.
    instance : str, optional
        The instance to open on; default the least loaded that answers (§4.1).
    """

    def __init__(self, session: zenoh.Session, service_id: str, instance: str | None = None) -> None:
        self.zenoh = session
        self.service_id = service_id
        self.pool = f"{PREFIX}/{service_id}"
        self.sessions: list[Session] = []
        self.instance = instance if instance is not None else self.choose()

    @property
    def base(self) -> str:
        """§2: ``{prefix}/{id}/i/{instance}``, the prefix of every key of the instance."""
        return f"{self.pool}/i/{self.instance}"

    def undeclare_tokens(self) -> None:
        """Going away: every session whose token goes ends (§4.6)."""
        for session in self.sessions:
            session.undeclare_token()

    def pool_request(self, document: dict, timeout: float = 5.0) -> list[dict]:
        """§4.1: every instance's reply to ``health`` or ``list`` on the pool's key (target ALL, no consolidation)."""
        arrived: queue.SimpleQueue = queue.SimpleQueue()
        done = object()
        self.zenoh.get(f"{self.pool}/control", payload=json.dumps(document), timeout=timeout,
                       target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                       handler=zenoh.handlers.Callback(lambda r: arrived.put(r), lambda: arrived.put(done)))
        replies: list[dict] = []
        deadline = time.monotonic() + timeout
        while (wait := deadline - time.monotonic()) > 0:
            try:
                reply = arrived.get(timeout=wait)
            except queue.Empty:
                break
            if reply is done:
                break
            if reply.ok is not None:
                if not replies:   # the others within POOL_SETTLE of the first
                    deadline = min(deadline, time.monotonic() + POOL_SETTLE)
                replies.append(json.loads(reply.ok.payload.to_bytes()))
        return replies

    def choose(self, timeout: float = 5.0, exclude: tuple[str, ...] = ()) -> str:
        """§4.1: the least loaded instance that answers ``health`` on the pool's key, ties at random."""
        replies = [r for r in self.pool_request({"op": "health"}, timeout) if r.get("instance") not in exclude]
        if not replies:
            raise TimeoutError(f"no instance of {self.pool} answered within {timeout} s")
        random.shuffle(replies)
        return min(replies, key=lambda r: r["open_sessions"])["instance"]

    def request(self, document: dict | bytes | str, timeout: float = 5.0, *, key: str | None = None) -> dict:
        """Send one control-plane document to the instance (or ``key``); the first ``ok`` reply's JSON (§4.1)."""
        key = key if key is not None else f"{self.base}/control"
        payload = document if isinstance(document, (bytes, str)) else json.dumps(document)
        for reply in self.zenoh.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            # a Zenoh error reply is not an answer of the service (§4.1): keep waiting
        raise TimeoutError(f"no reply from {key} within {timeout} s")

    def open(self, kind: str = "hc", *, gains: dict | None = None, robot: dict | None = None,
             h: float | None = None, timing: str | None = None, period: float | None = None,
             **extra) -> "Session":
        """Send ``open`` and set the session up: token on the slot, subscribers, publisher (§4.2, §3.3).

        Raises
        ------
        ControlError
            For an ``ok: false`` reply.
        """
        request: dict = {"op": "open", "version": VERSION, "controller": {"kind": kind, "gains": gains}}
        for name, value in (("robot", robot), ("h", h), ("timing", timing), ("period", period)):
            if value is not None:
                request[name] = value
        request.update(extra)
        reply = self.request(request)
        if not reply.get("ok"):
            raise ControlError(reply["error"])
        session = Session(self, reply)
        self.sessions.append(session)
        return session

    def resume_request(self, instance: str, sid: str, blob: bytes, replay: list[bytes]) -> dict:
        """§4.7: ``resume`` on ``instance``'s control key with this checkpoint and replay; the reply."""
        control = f"{self.pool}/i/{instance}/control"
        return self.request({"op": "resume", "version": VERSION, "checkpoint": base64.b64encode(blob).decode(),
                             "proof": base64.b64encode(proof(sid, control, blob, replay)).decode()}, key=control)

    def resume(self, moved: "Session", instance: str) -> "Session":
        """§4.7: move ``moved`` to ``instance`` from its newest checkpoint, replaying its journal.

        Raises
        ------
        ControlError
            For an ``ok: false`` reply.
        """
        header, blob = moved.checkpoint()
        reply = self.resume_request(instance, moved.sid, blob, moved.journal(header))
        if not reply.get("ok"):
            raise ControlError(reply["error"])
        moved.undeclare()
        session = Session(self, {**reply, "session": moved.sid})
        session.seq = moved.seq   # §4.7: it goes on with its next seq
        self.sessions.append(session)
        return session


class Session:
    """One open session: its slot's keys, its key (§5.4), token and subscribers before the first measurement.

    With checkpoints (§4.7) it keeps every checkpoint record that came (:attr:`checkpoints`) and
    every measurement it sent (:attr:`sent`), to resume from.
    """

    def __init__(self, client: Client, reply: dict, *, declare_token: bool = True) -> None:
        self.client = client
        self.reply = reply
        self.sid: str = reply["session"]
        self.instance: str = reply["instance"]
        self.slot: int = reply["slot"]
        self.keys: dict = reply["keys"]
        self.key = session_key(self.sid)
        z = client.zenoh
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.errors: queue.SimpleQueue[ErrorDocument] = queue.SimpleQueue()
        #: unauthenticated documents on the err key (§5.3: advisory) and records that did not open
        self.advisories: queue.SimpleQueue[ErrorDocument] = queue.SimpleQueue()
        self.foreign: list[bytes] = []
        #: §5.6: (header fields, sealed checkpoint) of every checkpoint record, oldest first
        self.checkpoints: list[tuple[dict, bytes]] = []
        #: every measurement sent: (seq, plaintext)
        self.sent: list[tuple[int, bytes]] = []
        if "checkpoint" in reply:   # §4.2: the first one comes in the reply
            self._take_checkpoint(base64.b64decode(reply["checkpoint"]))
        # §4.6: the token on the slot, after the reply
        self.token = z.liveliness().declare_token(self.keys["client"]) if declare_token else None
        # §3.3: cmd, err and ckpt subscribers first, then the publisher, then measurements
        self._subscribers = [
            z.declare_subscriber(self.keys["cmd"], self._on_command),
            z.declare_subscriber(self.keys["err"], self._on_error),
            z.declare_subscriber(self.keys["ckpt"], lambda sample: self._take_checkpoint(sample.payload.to_bytes())),
        ]
        # §3.2: express, REAL_TIME priority, BLOCK congestion control
        self.publisher = z.declare_publisher(self.keys["meas"], express=True, priority=zenoh.Priority.REAL_TIME,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.seq = 0

    def _take_checkpoint(self, record: bytes) -> None:
        """§5.6: a checkpoint record that opens with the session key for the ckpt key; others are ignored."""
        try:
            plaintext = unseal(self.key, self.keys["ckpt"], record)
        except InvalidTag:
            self.foreign.append(record)
            return
        version, kind, flags, seq, k, number = CHECKPOINT_HEADER.unpack_from(plaintext)
        header = {"version": version, "kind": kind, "flags": flags, "seq": seq, "k": k, "number": number}
        self.checkpoints.append((header, plaintext[CHECKPOINT_HEADER.size:]))

    def checkpoint(self, number: int | None = None) -> tuple[dict, bytes]:
        """The newest checkpoint (or the one of this number): its header and its sealed checkpoint."""
        if number is None:
            return max(self.checkpoints, key=lambda c: c[0]["number"])
        return next(c for c in self.checkpoints if c[0]["number"] == number)

    def journal(self, header: dict) -> list[bytes]:
        """§4.7: the measurements sent since the one ``header`` names (all, for the open's checkpoint)."""
        if header["flags"] & NO_MEASUREMENT:
            return [plaintext for _, plaintext in self.sent]
        seqs = [seq for seq, _ in self.sent]
        return [plaintext for _, plaintext in self.sent[seqs.index(header["seq"]) + 1:]]

    def _on_command(self, sample: zenoh.Sample) -> None:
        record = sample.payload.to_bytes()
        try:
            self.commands.put(Command.decode(unseal(self.key, self.keys["cmd"], record)))
        except InvalidTag:
            self.foreign.append(record)   # not the service's: ignored (§5.4)

    def _on_error(self, sample: zenoh.Sample) -> None:
        record = sample.payload.to_bytes()
        try:
            self.errors.put(ErrorDocument.decode(unseal(self.key, self.keys["err"], record)))
        except InvalidTag:
            try:
                self.advisories.put(ErrorDocument.decode(record))   # plaintext: advisory only (§5.3)
            except (UnicodeDecodeError, ValueError):
                self.foreign.append(record)

    def undeclare_token(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    # -- sending ----------------------------------------------------------------------------

    def seal(self, plaintext: bytes) -> bytes:
        """A measurement record sealed for this session's meas key (§5.4)."""
        return seal(self.key, self.keys["meas"], plaintext)

    def send_raw(self, plaintext: bytes) -> None:
        """Seal and put any plaintext on the meas key (to break rules on purpose)."""
        self.publisher.put(self.seal(plaintext))

    def send_unsealed(self, payload: bytes) -> None:
        """Put a payload as it is (what a client without the session id can do)."""
        self.publisher.put(payload)

    def send(self, k: int, q, ref, flags: int = 0, *, seq: int | None = None) -> int:
        """Send a measurement with the next seq (or the given one); returns its seq (§4.1 of the rules)."""
        if seq is None:
            self.seq = (self.seq + 1) % 2**32
            seq = self.seq
        plaintext = encode_measurement(seq, k, q, ref, flags)
        self.sent.append((seq, plaintext))
        self.publisher.put(self.seal(plaintext))
        return seq

    # -- waiting ----------------------------------------------------------------------------

    def answer(self, seq: int, timeout: float = 5.0) -> Command | ErrorDocument:
        """The command or error document for ``seq``; older ones are discarded (§6.2)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                error = self.errors.get_nowait()
            except queue.Empty:
                pass
            else:
                if error.seq == seq:
                    return error
            try:
                command = self.commands.get(timeout=0.005)
            except queue.Empty:
                continue
            if command.seq == seq:
                return command
        raise TimeoutError(f"no command or error document for seq {seq} within {timeout} s")

    def step(self, k: int, q, ref, flags: int = 0, timeout: float = 5.0) -> Command | ErrorDocument:
        """One lockstep step: at most one measurement in flight (§6.2)."""
        return self.answer(self.send(k, q, ref, flags), timeout)

    def next_error(self, timeout: float = 5.0) -> ErrorDocument:
        """The next sealed error document on the err key (TimeoutError if none comes: the record was accepted)."""
        try:
            return self.errors.get(timeout=timeout)
        except queue.Empty:
            commands = self.commands.qsize()
            raise TimeoutError(f"no error document on {self.keys['err']} within {timeout} s "
                               f"({commands} command(s) arrived instead)") from None

    def close(self) -> dict:
        """``close`` (§4.3) on its instance, then undeclare this session's entities and its token."""
        reply = self.client.request({"op": "close", "session": self.sid}, key=f"{self.client.pool}/i/{self.instance}/control")
        self.undeclare()
        return reply

    def undeclare(self) -> None:
        for entity in (*self._subscribers, *([self.publisher] if self.publisher is not None else [])):
            entity.undeclare()
        self._subscribers = []
        self.publisher = None
        self.undeclare_token()


def reference(t: float) -> tuple[float, ...]:
    """A reference sample (§5.1): x_d = t, y_d = sin(πt) and their 1st–3rd time derivatives."""
    s, c = math.sin(math.pi * t), math.cos(math.pi * t)
    return (t, 1.0, 0.0, 0.0, s, math.pi * c, -math.pi ** 2 * s, -math.pi ** 3 * c)


def plant_step(q, v, h: float):
    """A forward-Euler car-like robot, only to close the loop deterministically in the tests."""
    x, y, theta, phi = q
    v1, v2 = v
    return (x + h * math.cos(theta) * v1, y + h * math.sin(theta) * v1,
            theta + h * math.tan(phi) / 0.5 * v1, max(-1.45, min(1.45, phi + h * v2)))
