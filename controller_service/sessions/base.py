"""The base of a control session: its law, its sealed data plane, its rules and reports.

Every session opens each record with the session's key first (``protocol.SessionCipher``): a
record the key did not seal is dropped unanswered and counted, and so is a sealed one whose seq
does not follow the last one (a replay). Every other measurement is validated; a bad one is
answered with a sealed error document on the session's err key and the session goes on.
Nothing here touches another session.

A session whose client asked for checkpoints (and whose law has ``state()``) gets a
:class:`Checkpointer`: every so many steps its law's state, sealed by the pool
(``controller_service.pool``) and then with the session's key, goes to the client on the
session's ckpt key (docs/protocol.md §5.6).
"""

from __future__ import annotations

import json
import logging
import math
import struct
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import zenoh

from ..checkpoints import FLAG_NO_MEASUREMENT, CheckpointHeader, encode_checkpoint_record
from ..laws import ControlLaw
from ..protocol import (FLAG_RESET, KNOWN_FLAGS, Measurement, ProtocolError, SealError, SessionCipher, SessionKeys,
                        decode_measurement, seq_follows, session_tag)
from ..stats import BurstLogLimiter, ErrorLogLimiter, RunningStats

if TYPE_CHECKING:
    from ..pool import PoolSealer

__all__ = ["ControlSession", "ERR_QOS", "peek_seq", "finite_command", "Checkpointer"]

log = logging.getLogger("controller_service.session")

_SEQ = struct.Struct("<I")
#: QoS of error documents: dropped rather than blocking a session's thread on a slow reader.
ERR_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)


def peek_seq(payload: bytes) -> int | None:
    """The ``seq`` of a record that failed validation, if its header is long enough to hold one."""
    if len(payload) >= 8:
        return _SEQ.unpack_from(payload, 4)[0]
    return None


class Checkpointer:
    """A session's checkpoints (docs/protocol.md §5.6): numbered, sealed by the pool, announced to it.

    Parameters
    ----------
    sealer : PoolSealer
        The instance's pool sealer.
    params : dict
        The open request's law part, which every checkpoint carries (``pool.Checkpoint.params``).
    every : int
        Steps (lockstep) or ticks with a command (real time) between two checkpoints.
    number : int, default 0
        The number of the session's last checkpoint so far (a resumed session goes on from it).
    on_issued : callable, optional
        Called with ``(sid, number)`` for every checkpoint made (the instance's notices).
    """

    def __init__(self, sealer: "PoolSealer", params: dict, every: int, number: int = 0,
                 on_issued: Callable[[str, int], None] | None = None) -> None:
        from ..pool import Checkpoint   # the service's side only: a client never makes checkpoints

        self._checkpoint = Checkpoint
        self.sealer = sealer
        self.params = params
        self.every = every
        self.number = number
        self._on_issued = on_issued

    def record(self, sid: str, law: ControlLaw, seq: int | None, k: int | None) -> bytes:
        """The plaintext of the next checkpoint record: the law's state now, after measurement (seq, k).

        ``seq`` None: the law has stepped no measurement yet (the checkpoint of an open).
        """
        self.number += 1
        header = (CheckpointHeader(0, -1, self.number, FLAG_NO_MEASUREMENT) if seq is None
                  else CheckpointHeader(seq, k, self.number))
        blob = self.sealer.seal(self._checkpoint(header, sid, self.params, law.state()))
        if self._on_issued is not None:
            self._on_issued(sid, self.number)
        return encode_checkpoint_record(header, blob)


#: QoS of checkpoint records: below commands, so a checkpoint never delays one.
CHECKPOINT_PRIORITY = zenoh.Priority.DATA_HIGH


def finite_command(v: tuple[float, float]) -> tuple[float, float]:
    """A command, or ArithmeticError: a robot must never be sent NaN or an infinite speed."""
    if not (math.isfinite(v[0]) and math.isfinite(v[1])):
        raise ArithmeticError(f"the law's command v = ({v[0]}, {v[1]}) is not finite; "
                              "its state is lost: reset the session (FLAG_RESET)")
    return v


class ControlSession(ABC):
    """Base of a session: the law, the cmd and err publishers, error reporting.

    Parameters
    ----------
    session : zenoh.Session
        The service's Zenoh session; the publishers are declared on it here, once.
    sid : str
        Session id: the capability its records are sealed with (``protocol.session_key``).
    slot : int
        The slot whose keys the session uses.
    keys : SessionKeys
        The slot's keys.
    law : ControlLaw
        A freshly built law (or one restored from a checkpoint).
    kind : str
        The law's kind, for reports.
    checkpointer : Checkpointer, optional
        Makes the session's checkpoints; None: the session makes none (its client did not ask,
        the law has no ``state()``, or the instance has no pool key).

    Notes
    -----
    Only :attr:`tag` may appear in logs: the full ``sid`` is a capability (docs/protocol.md §2).
    """

    timing: ClassVar[str]

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw,
                 kind: str, *, checkpointer: Checkpointer | None = None) -> None:
        self.sid = sid
        self.tag = session_tag(sid)
        self.slot = slot
        self.keys = keys
        cipher = SessionCipher(sid, keys)   # one AESGCM per session, not per record
        self._open_meas = cipher.opener("meas")
        self._seal_cmd = cipher.sealer("cmd")
        self._seal_err = cipher.sealer("err")
        self._seal_ckpt = cipher.sealer("ckpt")
        self.checkpointer = checkpointer
        self._since_checkpoint = 0
        #: a sealed checkpoint record made after the last step, to put once its command is out
        self._checkpoint_due: bytes | None = None
        #: records dropped because they did not open with the key / sealed records that were replays
        self.unauthenticated = 0
        self.replays = 0
        self._unauthenticated_log = BurstLogLimiter()
        self._replay_log = BurstLogLimiter()
        self.law = law
        self.kind = kind
        self.steps = 0
        self.errors = 0
        self.exec_us = RunningStats()
        self.opened_at = time.monotonic()
        # perf_counter_ns() of the last fresh sealed record (or of the open): the idle clock. Records
        # that do not open, and replays, do not reset it: else a stranger could keep a session alive.
        self.last_activity_ns = time.perf_counter_ns()
        # the k rule (docs/protocol.md §6.1): None until the first accepted measurement
        self._next_k: int | None = None
        # the seq rule: the newest seq of a sealed record (accepted or refused), None until one came
        self._last_seq: int | None = None
        self.closed = False
        self._log_limiter = ErrorLogLimiter()
        # Guards every put against close(): a zenoh publisher used by one thread while another
        # undeclares it raises "Already borrowed". Reentrant: a law error is reported while held.
        self._lock = threading.RLock()
        self._cmd = session.declare_publisher(keys.cmd, **self.command_qos())
        self._err = session.declare_publisher(keys.err, **ERR_QOS)
        self._ckpt = (session.declare_publisher(keys.ckpt, priority=CHECKPOINT_PRIORITY,
                                                congestion_control=self.command_qos()["congestion_control"])
                      if checkpointer is not None else None)
        self._zenoh = session
        self._measurements: zenoh.Subscriber | None = None
        self._started = False
        self._close_lock = threading.Lock()

    def start(self) -> None:
        """Begin taking measurements; idempotent.

        A lockstep session has nothing to do here: it declares no subscriber of its own, the
        service's dispatcher thread hands it the samples on its exact meas key
        (``ControllerService.dispatch``), so N sessions cost the service one Python thread, not
        N (docs/protocol.md §9). :class:`RealtimeSession` subscribes to its meas key here, not in
        ``__init__``: a measurement may arrive as soon as the subscriber exists, and the
        subclass must be fully built by then.
        """
        self._started = True

    def on_sample(self, sample: zenoh.Sample, key: str | None = None) -> None:
        """Handle one sample from the session's meas key; never raises (a failure is logged).

        Called by the service's dispatcher thread (lockstep) or the session's tick thread (real
        time). ``key``: ``str(sample.key_expr)``, if the caller has it already (it is not free).
        """
        # A put on a wildcard key (.../slot/*/meas) matches every slot's key; only a measurement
        # sent to this session's exact key is its own (the seal binds the key the sealer named,
        # not the one the record travelled on). docs/deployment.md §6.
        if (str(sample.key_expr) if key is None else key) != self.keys.meas:
            if self._log_limiter.should_log():
                log.warning("session %s: dropped a measurement sent to %s, not to its own key (#%d)",
                            self.tag, sample.key_expr, self._log_limiter.count)
            return
        try:
            self.on_measurement(sample.payload.to_bytes())
        except Exception:   # the thread calling must not die: log and keep serving
            log.exception("session %s: measurement handler failed", self.tag)

    def _open(self, payload: bytes) -> bytes | None:
        """The plaintext of a sealed measurement, or None (counted, logged once per burst) if it does not open."""
        try:
            return self._open_meas(payload)
        except SealError:
            self.unauthenticated += 1
            if self._unauthenticated_log.should_log():
                log.warning("session %s: dropped a measurement not sealed with the session's key "
                            "(%d unauthenticated so far)", self.tag, self.unauthenticated)
            return None

    def _fresh(self, seq: int | None) -> bool:
        """Apply the seq rule to a sealed record: False (dropped, counted) for a replay, else consume seq.

        Every sealed seq is answered at most once, so a captured record sent again changes no
        state and makes the service send nothing (docs/protocol.md §6.1). A record too short to
        hold a seq has none to check.
        """
        if seq is None:
            return True
        last = self._last_seq
        if last is not None and not seq_follows(seq, last):
            self.replays += 1
            if self._replay_log.should_log():
                log.warning("session %s: dropped a sealed measurement whose seq %d does not follow %d, a replay "
                            "(%d so far)", self.tag, seq, last, self.replays)
            return False
        self._last_seq = seq
        self.last_activity_ns = time.perf_counter_ns()
        return True

    @classmethod
    def command_qos(cls) -> dict:
        """QoS of the command publisher."""
        return dict(express=True, priority=zenoh.Priority.REAL_TIME,
                    congestion_control=zenoh.CongestionControl.BLOCK)

    @abstractmethod
    def on_measurement(self, payload: bytes) -> None:
        """Handle one measurement record (called by :meth:`on_sample`)."""

    def sealed_checkpoint(self, seq: int | None, k: int | None) -> bytes:
        """A checkpoint record of the law's state now (after measurement (seq, k)), sealed for the ckpt key."""
        return self._seal_ckpt(self.checkpointer.record(self.sid, self.law, seq, k))

    def _count_step(self, seq: int, k: int) -> None:
        """After a law step with a checkpointer: make the checkpoint when one is due (put it later)."""
        self._since_checkpoint += 1
        if self._since_checkpoint >= self.checkpointer.every:
            self._since_checkpoint = 0
            try:
                self._checkpoint_due = self.sealed_checkpoint(seq, k)
            except Exception:   # a checkpoint must never cost the session its command
                log.exception("session %s: making a checkpoint failed", self.tag)

    def _put_checkpoint(self) -> None:
        """Put the checkpoint :meth:`_count_step` made, once the step's command is out."""
        record, self._checkpoint_due = self._checkpoint_due, None
        with self._lock:
            if not self.closed:
                self._ckpt.put(record)

    def report_error(self, code: str, message: str, *, field: str | None = None, seq: int | None = None) -> None:
        """Publish an error document on the err key and log it (rate-limited)."""
        self.errors += 1
        doc: dict[str, Any] = {"code": code, "message": message}
        if field is not None:
            doc["field"] = field
        if seq is not None:
            doc["seq"] = seq
        with self._lock:
            if not self.closed:
                self._err.put(self._seal_err(json.dumps(doc).encode()))
        if self._log_limiter.should_log():
            log.warning("session %s: %s: %s (seq=%s, error #%d)", self.tag, code, message, seq,
                        self._log_limiter.count)

    def report(self) -> dict:
        """Health entry of this session."""
        checkpointer = self.checkpointer
        return {"kind": self.kind, "timing": self.timing, "slot": self.slot, "steps": self.steps,
                "errors": self.errors, "unauthenticated": self.unauthenticated, "replays": self.replays,
                "checkpoint_every": checkpointer.every if checkpointer is not None else 0,
                "checkpoint": checkpointer.number if checkpointer is not None else None,
                "exec_us": self._stats_doc(self.exec_us),
                "age_s": time.monotonic() - self.opened_at, "idle_s": self.idle_s()}

    def idle_s(self) -> float:
        """Seconds since the last fresh sealed record on the session's meas key (or since the open)."""
        return (time.perf_counter_ns() - self.last_activity_ns) * 1e-9

    @staticmethod
    def _stats_doc(stats: RunningStats) -> dict:
        summary = stats.summary()
        return {"mean": summary["mean"], "p99": summary["p99"]}

    def close(self) -> None:
        """Stop listening, then undeclare the publishers; idempotent, safe while another thread publishes."""
        with self._close_lock:
            measurements, self._measurements = self._measurements, None
            self._started = True   # a start() after close() must not subscribe
        if measurements is not None:
            # Outside self._lock: a handler running now may need it to finish.
            measurements.undeclare()
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._cmd.undeclare()
            self._err.undeclare()
            if self._ckpt is not None:
                self._ckpt.undeclare()

    def _decode(self, plaintext: bytes) -> Measurement | None:
        """The measurement, or None: a refused plaintext is answered (unless it is a replay)."""
        try:
            return decode_measurement(plaintext)
        except ProtocolError as exc:
            seq = peek_seq(plaintext)
            if self._fresh(seq):
                self.report_error(exc.code, str(exc), field=exc.field, seq=seq)
            return None

    def _breaks_rules(self, measurement: Measurement, *, contiguous: bool) -> bool:
        """Report a measurement that breaks the flags, k or seq rules (docs/protocol.md §6.1).

        Called only when the inline check of the hot path failed (and for the first
        measurement). ``contiguous``: lockstep, where k must be the previous k + 1; in real time
        k must only increase. Returns True when the measurement was refused (a replay silently).
        The seq rule comes first: a replay must not be answered, whatever else it breaks.
        """
        flags, k, seq = measurement.flags, measurement.k, measurement.seq
        if not self._fresh(seq):
            return True
        if flags & ~KNOWN_FLAGS:
            self.report_error("bad_flags", f"flags = 0x{flags:04x} sets bits outside 0x{KNOWN_FLAGS:04x}",
                              field="flags", seq=seq)
            return True
        if k < 0:
            self.report_error("bad_k", f"k = {k} is negative", field="k", seq=seq)
            return True
        expected = self._next_k
        if expected is not None and not flags & FLAG_RESET:
            if contiguous and k != expected:
                self.report_error("bad_k", f"k = {k}, expected {expected} (the previous k + 1) or FLAG_RESET",
                                  field="k", seq=seq)
                return True
            if not contiguous and k < expected:
                self.report_error("bad_k", f"k = {k}, expected at least {expected} (k must increase) or "
                                  "FLAG_RESET", field="k", seq=seq)
                return True
        return False
