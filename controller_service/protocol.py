"""Wire protocol between a plant driver (the orchestrator, a robot bridge) and the controller service.

Shared by both sides; ``docs/protocol.md`` is the normative specification (this module follows
it, not the other way round). Two planes:

* **Control plane**: JSON documents over Zenoh queryables: every instance of a pool answers
  ``health`` and ``list`` on the pool's ``{prefix}/{pool}/control``, and every request (open,
  open_group, resume, close, list, health) on its own ``{prefix}/{pool}/i/{instance}/control``;
  low rate.
* **Data plane**: fixed-layout little-endian binary records on the keys of the session's
  *slot* on its instance, ``{prefix}/{pool}/i/{instance}/slot/{n}/{meas|cmd|err|ckpt}`` (a
  small integer reused once free, so Zenoh's per-key state stays bounded), each sealed with AES-256-GCM under a key derived from
  the session id (128 random bits, a capability handed only to the client that opened the
  session): a client without the id reads only ciphertext and cannot forge a record.
  :class:`SessionCipher` is the one implementation of the sealing, for the service and the client.
"""

from __future__ import annotations

import collections
import math
import os
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "PROTOCOL_VERSION", "KEY_PREFIX", "MEASUREMENT", "COMMAND", "FLAG_RESET",
    "N_DIAGNOSTICS", "MEASUREMENT_SIZE", "COMMAND_SIZE",
    "ProtocolError", "Measurement", "Command", "ServiceKeys", "InstanceKeys", "SessionKeys",
    "encode_measurement", "decode_measurement", "encode_command", "decode_command",
    "ERROR_CODES", "session_tag", "KNOWN_FLAGS", "SEQ_MODULUS", "seq_follows",
    "SERVICE_ID_CHARS", "is_service_id", "NO_SERVICE_CAUSES", "no_service_message",
    "NONCE_SIZE", "TAG_SIZE", "SEAL_OVERHEAD", "KEY_INFO", "NONCE_BATCH", "SealError", "session_key",
    "SessionCipher", "aead_sealer", "aead_opener", "CHECKPOINT",
    "parse_slot", "SEALED_MEASUREMENT_SIZE", "SEALED_COMMAND_SIZE", "FRAME_MAGIC", "FRAME_HEADER_SIZE",
    "FRAME_MAX_ENTRIES", "encode_frame", "decode_frame",
]

#: Version 4: a pool of instances under one service id, each with its own keys, checkpoints
#: and ``resume``; an open of versions 1 to 3 is refused with ``bad_version`` (docs/protocol.md §1).
PROTOCOL_VERSION = 4
KEY_PREFIX = "wmr/ctl"

#: Characters of a service id: it is one chunk of every key expression, so no '/', '*', '$'.
SERVICE_ID_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def is_service_id(text: object) -> bool:
    """True if ``text`` can be a service id (a non-empty string of :data:`SERVICE_ID_CHARS`)."""
    return isinstance(text, str) and bool(text) and set(text) <= SERVICE_ID_CHARS


#: Record kinds (byte 1 of every data-plane record).
MEASUREMENT = 1
COMMAND = 2
CHECKPOINT = 3

#: Measurement flag: reset the session's law before this step.
FLAG_RESET = 0x0001
#: Every flag bit this version defines; a measurement with any other bit set is refused (bad_flags).
KNOWN_FLAGS = FLAG_RESET

#: seq is a u32 counter compared in serial-number arithmetic (RFC 1982): b follows a when
#: 0 < (b − a) mod 2³² < 2³¹.
SEQ_MODULUS = 1 << 32
_SEQ_HALF = 1 << 31

N_DIAGNOSTICS = 10

# version u8, kind u8, flags u16, seq u32, k i64, then doubles. The header is 16 bytes, so
# every double is 8-byte aligned.
_HEADER = "<BBHIq"
_MEASUREMENT = struct.Struct(_HEADER + "4d8d")
_HEADER_STRUCT = struct.Struct(_HEADER)
_STATE = struct.Struct("<4d")
_REFERENCE = struct.Struct("<8d")
_COMMAND = struct.Struct(_HEADER + "2d%dd" % N_DIAGNOSTICS)
MEASUREMENT_SIZE = _MEASUREMENT.size   # 112
COMMAND_SIZE = _COMMAND.size           # 112
# offsets of q and ref in a measurement record, for decoding without slicing
_STATE_OFFSET = _HEADER_STRUCT.size
_REFERENCE_OFFSET = _STATE_OFFSET + _STATE.size
_new_tuple = tuple.__new__   # builds a named tuple from a tuple without its Python-level __new__

#: Error codes carried in error documents on the err key and in control-plane replies.
ERROR_CODES = {
    "bad_length": "payload length is not the record size",
    "bad_version": "unknown protocol version",
    "bad_kind": "record kind is not a measurement",
    "not_finite": "a number in the record is NaN or infinite",
    "unknown_session": "no open session has this id",
    "bad_request": "the control-plane document is malformed",
    "bad_field": "a field of the request is missing or out of range",
    "unknown_law": "the law is neither built in nor allowed by the service's operator",
    "law_error": "the control law raised while stepping",
    "bad_flags": "a measurement sets a flag bit this version does not define",
    "bad_k": "a measurement's step index k breaks the k rules",
    "bad_checkpoint": "a resume whose checkpoint or proof the pool did not issue, or may no longer accept",
}


def seq_follows(seq: int, previous: int) -> bool:
    """True when ``seq`` comes after ``previous`` in serial-number arithmetic modulo 2³²."""
    return 0 < (seq - previous) % SEQ_MODULUS < _SEQ_HALF


class ProtocolError(ValueError):
    """A record or document that does not follow the protocol.

    Attributes
    ----------
    code : str
        One of ``ERROR_CODES``.
    field : str or None
        The offending field, where one can be named.
    """

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.field = field

    def to_dict(self) -> dict:
        doc = {"code": self.code, "message": str(self)}
        if self.field is not None:
            doc["field"] = self.field
        return doc


class Measurement(NamedTuple):
    """Plant → controller: the measured state at step k and the reference sample at t_k."""

    seq: int
    k: int
    q: tuple[float, float, float, float]
    ref: tuple[float, float, float, float, float, float, float, float]
    flags: int = 0


class Command(NamedTuple):
    """Controller → plant: the command for [t_k, t_k+1) and the law's diagnostics.

    In lockstep ``seq`` and ``k`` echo the measurement's. In real time ``seq`` counts the
    service's ticks and ``k`` is the step index of the measurement the tick used (−1: none yet).
    """

    seq: int
    k: int
    v: tuple[float, float]
    diagnostics: tuple[float, ...]
    status: int = 0


_MEAS_FIELDS = ("x", "y", "theta", "phi", "ref.x", "ref.dx", "ref.ddx", "ref.dddx",
                "ref.y", "ref.dy", "ref.ddy", "ref.dddy")


def encode_measurement(seq: int, k: int, q, ref, flags: int = 0) -> bytes:
    """Pack a measurement record (``MEASUREMENT_SIZE`` bytes)."""
    return _MEASUREMENT.pack(PROTOCOL_VERSION, MEASUREMENT, flags, seq & 0xFFFFFFFF, k, *q, *ref)


def _check_header(payload: bytes | bytearray | memoryview, size: int, kind: int) -> None:
    if len(payload) != size:
        raise ProtocolError("bad_length", f"payload is {len(payload)} bytes, expected {size}")
    if payload[0] != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"protocol version {payload[0]}, expected {PROTOCOL_VERSION}")
    if payload[1] != kind:
        raise ProtocolError("bad_kind", f"record kind {payload[1]}, expected {kind}")


def decode_measurement(payload: bytes | bytearray | memoryview) -> Measurement:
    """Unpack and validate a measurement record.

    Raises
    ------
    ProtocolError
        For a wrong length, version or kind, or a non-finite number (naming the field).
    """
    # This runs once per step on the service's hot path: the header is checked inline (the
    # helper only runs to raise), and the record is built without the named tuple's __new__.
    if len(payload) != MEASUREMENT_SIZE or payload[0] != PROTOCOL_VERSION or payload[1] != MEASUREMENT:
        _check_header(payload, MEASUREMENT_SIZE, MEASUREMENT)
    _, _, flags, seq, k = _HEADER_STRUCT.unpack_from(payload)
    q = _STATE.unpack_from(payload, _STATE_OFFSET)
    ref = _REFERENCE.unpack_from(payload, _REFERENCE_OFFSET)
    total = sum(q) + sum(ref)
    # NaN and ±inf propagate through the sum, so one C-level pass clears the common case; only
    # a non-finite sum (a bad field, or finite values overflowing) looks field by field
    if total - total != 0.0:
        for name, value in zip(_MEAS_FIELDS, q + ref):
            if not math.isfinite(value):
                raise ProtocolError("not_finite", f"{name} = {value!r} is not finite", field=name)
    return _new_tuple(Measurement, (seq, k, q, ref, flags))


def encode_command(seq: int, k: int, v, diagnostics, status: int = 0) -> bytes:
    """Pack a command record (``COMMAND_SIZE`` bytes)."""
    return _COMMAND.pack(PROTOCOL_VERSION, COMMAND, status, seq & 0xFFFFFFFF, k, *v, *diagnostics)


def decode_command(payload: bytes | bytearray | memoryview) -> Command:
    """Unpack a command record (diagnostics may be NaN where a law does not define them)."""
    if len(payload) != COMMAND_SIZE or payload[0] != PROTOCOL_VERSION or payload[1] != COMMAND:
        _check_header(payload, COMMAND_SIZE, COMMAND)
    values = _COMMAND.unpack(payload)
    return _new_tuple(Command, (values[3], values[4], values[5:7], values[7:], values[2]))


@dataclass(frozen=True)
class ServiceKeys:
    """Key expressions of one service id: a **pool** of any number of instances (docs/protocol.md §2)."""

    service_id: str
    prefix: str = KEY_PREFIX

    @property
    def control(self) -> str:
        """The pool's control key: every instance answers ``health`` and ``list`` on it."""
        return f"{self.prefix}/{self.service_id}/control"

    @property
    def instances_alive(self) -> str:
        """Wildcard over every instance's liveliness token (what a client watches)."""
        return f"{self.prefix}/{self.service_id}/i/*/alive"

    @property
    def notices(self) -> str:
        """Where the instances tell each other which checkpoints they issued and which were resumed."""
        return f"{self.prefix}/{self.service_id}/notices"

    def instance(self, instance_id: str) -> "InstanceKeys":
        """The keys of one instance of the pool."""
        return InstanceKeys(self.service_id, instance_id, self.prefix)

    def instance_of(self, key: str) -> str | None:
        """The instance a key ``{prefix}/{id}/i/{instance}/...`` names, or None."""
        head = f"{self.prefix}/{self.service_id}/i/"
        if not key.startswith(head):
            return None
        instance = key[len(head):].split("/", 1)[0]
        return instance if is_service_id(instance) else None


@dataclass(frozen=True)
class InstanceKeys:
    """Key expressions of one instance of a pool: its control key, token and slots."""

    service_id: str
    instance_id: str
    prefix: str = KEY_PREFIX

    @property
    def base(self) -> str:
        """``{prefix}/{pool}/i/{instance}``: every key of the instance starts with it."""
        return f"{self.prefix}/{self.service_id}/i/{self.instance_id}"

    @property
    def pool(self) -> ServiceKeys:
        return ServiceKeys(self.service_id, self.prefix)

    @property
    def control(self) -> str:
        return f"{self.base}/control"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    @property
    def slots_meas(self) -> str:
        """Wildcard over every slot's meas key (what the instance's dispatcher subscribes to)."""
        return f"{self.base}/slot/*/meas"

    @property
    def slot_clients(self) -> str:
        """Wildcard over every slot's client token (what the instance watches)."""
        return f"{self.base}/slot/*/client"

    def slot(self, n: int) -> "SessionKeys":
        """The keys of slot ``n``: the four data keys and the client's liveliness token."""
        base = f"{self.base}/slot/{n}"
        return SessionKeys(meas=f"{base}/meas", cmd=f"{base}/cmd", err=f"{base}/err", ckpt=f"{base}/ckpt",
                           client=f"{base}/client")

    def slot_of(self, key: str, leaf: str) -> int | None:
        """The slot a key ``{base}/slot/{n}/{leaf}`` names, or None for any other key."""
        head = f"{self.base}/slot/"
        if not (key.startswith(head) and key.endswith("/" + leaf)):
            return None
        return parse_slot(key[len(head):-len(leaf) - 1])


_SLOT_CHUNK = re.compile(r"0|[1-9][0-9]{0,8}")


def parse_slot(chunk: str) -> int | None:
    """A slot number from its key chunk: canonical decimal only (``"07"``, ``"*"`` name no slot)."""
    return int(chunk) if _SLOT_CHUNK.fullmatch(chunk) else None


def session_tag(sid: str) -> str:
    """What ``list`` and ``health`` show of a session id: its first 8 hex digits.

    The full id is a capability: whoever has it can drive the session. It is handed only to
    the client that opened the session; the tag is enough to tell sessions apart.
    """
    return sid[:8]


class SessionKeys(NamedTuple):
    """Keys of one session's slot: the data keys and the client's liveliness token."""

    meas: str
    cmd: str
    err: str
    ckpt: str
    client: str


# -- sealing (docs/protocol.md §5.4) ---------------------------------------------------------------

NONCE_SIZE = 12
TAG_SIZE = 16
#: Bytes a sealed record adds to its plaintext: the nonce in front, the GCM tag behind.
SEAL_OVERHEAD = NONCE_SIZE + TAG_SIZE
#: HKDF-SHA256 ``info`` of the session key (no salt; the input key material is the id's 16 bytes).
KEY_INFO = b"wmr-ctl-v3 session key"
#: Nonces drawn from ``os.urandom`` at once: os.urandom releases the GIL, and a release per record
#: handed the GIL to another thread on the hot path, which made every lockstep step wait for it.
NONCE_BATCH = 256


class SealError(ValueError):
    """A record that does not open with the session's key (forged, another session's, or plain)."""


def session_key(sid: str) -> bytes:
    """The 32-byte AES-256-GCM key of session ``sid``: HKDF-SHA256(ikm=bytes.fromhex(sid), salt=none, info=KEY_INFO).

    Raises
    ------
    ValueError
        If ``sid`` is not 32 hex digits.
    """
    ikm = bytes.fromhex(sid)
    if len(ikm) != 16:
        raise ValueError(f"a session id is 32 hex digits, got {len(sid)} characters")
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=KEY_INFO).derive(ikm)


def aead_sealer(aead: AESGCM, aad: bytes) -> Callable[[bytes], bytes]:
    """A function sealing plaintexts as ``nonce(12) || AES-256-GCM(nonce, plaintext, aad)`` with ``aead``.

    The nonces come from ``os.urandom`` :data:`NONCE_BATCH` at a time (``os.urandom`` releases
    the GIL: once per batch, not once per record), handed out by an atomic ``deque.popleft``, so
    threads sharing a sealer never get the same one. Inline on purpose: this runs twice per
    lockstep step on each side.
    """
    encrypt, urandom = aead.encrypt, os.urandom
    nonces: collections.deque[bytes] = collections.deque()
    take = nonces.popleft

    def seal(plaintext: bytes) -> bytes:
        try:
            nonce = take()
        except IndexError:
            block = urandom(NONCE_SIZE * NONCE_BATCH)
            nonces.extend(block[i:i + NONCE_SIZE] for i in range(0, len(block), NONCE_SIZE))
            nonce = take()
        return nonce + encrypt(nonce, plaintext, aad)
    return seal


def aead_opener(aead: AESGCM, aad: bytes, what: str) -> Callable[[bytes], bytes]:
    """A function opening what :func:`aead_sealer` sealed; :class:`SealError` naming ``what`` otherwise."""
    decrypt = aead.decrypt

    def open_(record: bytes) -> bytes:
        if len(record) < SEAL_OVERHEAD:
            raise SealError(f"a sealed record is at least {SEAL_OVERHEAD} bytes, got {len(record)}")
        try:
            return decrypt(record[:NONCE_SIZE], record[NONCE_SIZE:], aad)
        except InvalidTag:
            raise SealError(f"the record does not open with {what}") from None
    return open_


class SessionCipher:
    """Seals and opens one session's records: ``nonce(12) || AES-256-GCM(key, nonce, plaintext, aad)``.

    The associated data is the UTF-8 key expression the record travels on, so a record cannot
    be moved to another direction (a command replayed as a measurement), slot or service.

    Parameters
    ----------
    sid : str
        The session id (32 hex digits); the key is :func:`session_key` of it.
    keys : SessionKeys
        The session's keys, whose meas, cmd and err names are the associated data.

    Notes
    -----
    One AESGCM object per session; each seal takes a fresh random 96-bit nonce, so no state is
    shared between the two ends or between retransmissions. The nonces come from ``os.urandom``
    in batches of :data:`NONCE_BATCH` (one GIL release per batch, not per record), handed out by
    an atomic ``deque.popleft``, so threads sharing a sealer never get the same one. With random
    nonces a key MUST NOT seal more than 2³² records (docs/protocol.md §5.4). A cipher must not
    be used on both sides of a ``fork`` (the copies would hand out the same nonces); a Zenoh
    session cannot be either.
    """

    def __init__(self, sid: str, keys: SessionKeys) -> None:
        self._aead = AESGCM(session_key(sid))
        self._aad = {"meas": keys.meas.encode(), "cmd": keys.cmd.encode(), "err": keys.err.encode(),
                     "ckpt": keys.ckpt.encode()}

    def sealer(self, direction: str) -> Callable[[bytes], bytes]:
        """A function sealing plaintexts for ``direction`` (``meas``, ``cmd``, ``err`` or ``ckpt``)."""
        return aead_sealer(self._aead, self._aad[direction])

    def opener(self, direction: str) -> Callable[[bytes], bytes]:
        """A function opening records of ``direction``; it raises :class:`SealError` for any record
        this session's key did not seal for that key."""
        return aead_opener(self._aead, self._aad[direction], "this session's key")


#: A measurement and a command as they travel: the 112-byte record, sealed.
SEALED_MEASUREMENT_SIZE = MEASUREMENT_SIZE + SEAL_OVERHEAD
SEALED_COMMAND_SIZE = COMMAND_SIZE + SEAL_OVERHEAD

# -- group frames (docs/protocol.md §5.5) ----------------------------------------------------------

#: A group frame: ``b"WG"``, the protocol version (u8), the entry count (u8), then that many
#: entries of a slot (u32, little-endian) and one sealed record of that slot's session, each
#: sealed exactly as it would be on the slot's own key.
FRAME_MAGIC = b"WG"
_FRAME_HEADER = struct.Struct("<2sBB")
_FRAME_SLOT = struct.Struct("<I")
FRAME_HEADER_SIZE = _FRAME_HEADER.size   # 4
FRAME_MAX_ENTRIES = 255


def encode_frame(entries) -> bytes:
    """Pack ``(slot, sealed record)`` pairs into one group frame (at most ``FRAME_MAX_ENTRIES``)."""
    if not 0 < len(entries) <= FRAME_MAX_ENTRIES:
        raise ValueError(f"a frame holds 1 to {FRAME_MAX_ENTRIES} entries, got {len(entries)}")
    pack = _FRAME_SLOT.pack
    return b"".join([_FRAME_HEADER.pack(FRAME_MAGIC, PROTOCOL_VERSION, len(entries)),
                     *(pack(slot) + record for slot, record in entries)])


def decode_frame(payload: bytes, record_size: int) -> list[tuple[int, bytes]]:
    """The ``(slot, sealed record)`` pairs of a group frame whose records are ``record_size`` bytes.

    Raises
    ------
    ProtocolError
        ``bad_length`` if the length is not that of a header and its count of entries,
        ``bad_version`` for another magic or version.
    """
    if len(payload) < FRAME_HEADER_SIZE:
        raise ProtocolError("bad_length", f"a group frame is at least {FRAME_HEADER_SIZE} bytes, got {len(payload)}")
    magic, version, count = _FRAME_HEADER.unpack_from(payload)
    if magic != FRAME_MAGIC or version != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"expected a version {PROTOCOL_VERSION} group frame ({FRAME_MAGIC!r}), "
                            f"got magic {magic!r} version {version}")
    stride = _FRAME_SLOT.size + record_size
    if count == 0 or len(payload) != FRAME_HEADER_SIZE + count * stride:
        raise ProtocolError("bad_length", f"a frame of {count} entries of {record_size}-byte records is "
                            f"{FRAME_HEADER_SIZE + count * stride} bytes, got {len(payload)}")
    unpack = _FRAME_SLOT.unpack_from
    return [(unpack(payload, at)[0], payload[at + 4:at + stride])
            for at in range(FRAME_HEADER_SIZE, len(payload), stride)]


#: What :func:`no_service_message` lists as likely causes.
NO_SERVICE_CAUSES = ("the service is not running, a wrong endpoint, or its TLS certificate or credentials "
                     "were refused")


def no_service_message(service_id: str, endpoints: Sequence[str], timeout: float,
                       prefix: str = KEY_PREFIX) -> str:
    """The one wording of "no controller service answered" (a client's, for its user).

    Parameters
    ----------
    service_id : str
        The service asked for.
    endpoints : sequence of str
        The endpoints tried; empty means the session scouted for the service.
    timeout : float
        Seconds waited.
    prefix : str, default KEY_PREFIX
        Key prefix.

    Examples
    --------
    >>> no_service_message("lab", ["tls/192.0.2.1:7447"], 5.0)  # doctest: +NORMALIZE_WHITESPACE
    "no controller service 'lab' answered on wmr/ctl/lab/control within 5 s (endpoints tried:
    tls/192.0.2.1:7447; likely causes: the service is not running, a wrong endpoint, or its TLS
    certificate or credentials were refused)"
    """
    tried = ", ".join(endpoints) if endpoints else "none (scouting)"
    return (f"no controller service {service_id!r} answered on {ServiceKeys(service_id, prefix).control} within "
            f"{timeout:g} s (endpoints tried: {tried}; likely causes: {NO_SERVICE_CAUSES})")
