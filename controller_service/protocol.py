"""Wire protocol between a plant driver (the orchestrator, a robot bridge) and the controller service.

Shared by both sides; ``docs/protocol.md`` is the normative specification (this module follows
it, not the other way round). Two planes:

* **Control plane**: JSON documents over a Zenoh queryable at ``{prefix}/{service}/control``
  (open, close, list, health), low rate.
* **Data plane**: fixed-layout little-endian binary records on per-session keys
  ``{prefix}/{service}/session/{sid}/{meas|cmd|err}``; the session id is random (128 bits)
  and part of every data key, so a session's keys cannot be guessed.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "PROTOCOL_VERSION", "KEY_PREFIX", "MEASUREMENT", "COMMAND", "FLAG_RESET",
    "N_DIAGNOSTICS", "MEASUREMENT_SIZE", "COMMAND_SIZE",
    "ProtocolError", "Measurement", "Command", "ServiceKeys", "SessionKeys",
    "encode_measurement", "decode_measurement", "encode_command", "decode_command",
    "ERROR_CODES", "session_tag", "KNOWN_FLAGS", "SEQ_MODULUS", "seq_follows", "CLIENT_ID_CHARS",
    "SERVICE_ID_CHARS", "is_service_id", "NO_SERVICE_CAUSES", "no_service_message",
]

#: Version 2 (2026-12-16): the rules on k, seq and flags, the client liveliness token and the
#: idle timeout; a version-1 open is refused with ``bad_version`` (docs/protocol.md §1).
PROTOCOL_VERSION = 2
KEY_PREFIX = "wmr/ctl"

#: Characters of a service id: it is one chunk of every key expression, so no '/', '*', '$'.
SERVICE_ID_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def is_service_id(text: object) -> bool:
    """True if ``text`` can be a service id (a non-empty string of :data:`SERVICE_ID_CHARS`)."""
    return isinstance(text, str) and bool(text) and set(text) <= SERVICE_ID_CHARS


#: Record kinds (byte 1 of every data-plane record).
MEASUREMENT = 1
COMMAND = 2

#: Measurement flag: reset the session's law before this step.
FLAG_RESET = 0x0001
#: Every flag bit this version defines; a measurement with any other bit set is refused (bad_flags).
KNOWN_FLAGS = FLAG_RESET

#: seq is a u32 counter compared in serial-number arithmetic (RFC 1982): b follows a when
#: 0 < (b − a) mod 2³² < 2³¹.
SEQ_MODULUS = 1 << 32
_SEQ_HALF = 1 << 31

#: Characters of a client id (the last chunk of the client's liveliness token key).
CLIENT_ID_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")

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
    "bad_seq": "a measurement's seq does not follow the session's previous seq",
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
    """Key expressions of one controller service instance."""

    service_id: str
    prefix: str = KEY_PREFIX

    @property
    def control(self) -> str:
        return f"{self.prefix}/{self.service_id}/control"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/{self.service_id}/alive"

    def client(self, client_id: str) -> str:
        """Key of the liveliness token a client declares before it opens sessions."""
        return f"{self.prefix}/{self.service_id}/client/{client_id}"

    @property
    def clients(self) -> str:
        """Wildcard over every client token of this service (what the service watches)."""
        return f"{self.prefix}/{self.service_id}/client/*"

    def session(self, sid: str) -> "SessionKeys":
        base = f"{self.prefix}/{self.service_id}/session/{sid}"
        return SessionKeys(meas=f"{base}/meas", cmd=f"{base}/cmd", err=f"{base}/err")


def session_tag(sid: str) -> str:
    """What ``list`` and ``health`` show of a session id: its first 8 hex digits.

    The full id is a capability: whoever has it can drive the session. It is handed only to
    the client that opened the session; the tag is enough to tell sessions apart.
    """
    return sid[:8]


class SessionKeys(NamedTuple):
    """Data-plane keys of one session."""

    meas: str
    cmd: str
    err: str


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
