"""One control session of the controller service: a law, its data-plane publishers, statistics.

Two timings (``docs/protocol.md`` §6):

* :class:`LockstepSession` steps the law once per measurement, on the service's dispatcher
  thread (``ControllerService.dispatch``: one thread for every lockstep session), and answers
  with one command carrying the measurement's ``seq``. It is deterministic: the same
  measurements give bit-identical commands to the same law run in-process.
* :class:`RealtimeSession` runs the law on its own thread at a fixed period on absolute
  deadlines, on the freshest measurement received, and keeps ros2_control-style timing
  statistics.

A :class:`LockstepGroup` has no law: a frame on its meas key carries several lockstep sessions'
measurements, each handed to its session (:meth:`LockstepSession.command_for`), and their
commands go back in one frame (docs/protocol.md §5.5).

Both open every record with the session's key first (``protocol.SessionCipher``): a record
the key did not seal is dropped unanswered and counted, and so is a sealed one whose seq does
not follow the last one (a replay). Both validate every other measurement; a bad one is
answered with a sealed error document on the session's err key and the session goes on.
Nothing here touches another session; but every lockstep session's measurements wait in one
ring for one thread, so a flood on one session delays the others by the time its records take
(docs/protocol.md §9). A real-time session subscribes to its own meas key
(:meth:`RealtimeSession.start`).
"""

from __future__ import annotations

import json
import logging
import math
import struct
import threading
import time
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import zenoh

from .laws import LAWS, ControlLaw, GainError, LawNotAllowedError, make_law
from .laws.registry import check_diagnostics, law_step_error
from .protocol import (FLAG_RESET, KNOWN_FLAGS, SEALED_MEASUREMENT_SIZE, Measurement, ProtocolError, SealError,
                       SessionCipher, SessionKeys, decode_frame, decode_measurement, encode_command, encode_frame,
                       seq_follows, session_tag)
from .pacing import Ticker
from .realtime import GC_HOLD
from .robot import ReferenceSample, RobotGeometry

__all__ = [
    "TIMINGS", "DEFAULT_PERIOD", "RunningStats", "ErrorLogLimiter", "BurstLogLimiter", "ControlSession",
    "LockstepSession", "LockstepGroup", "RealtimeSession", "field_of_error", "build_law", "peek_seq",
]

log = logging.getLogger("controller_service.session")

TIMINGS = ("lockstep", "realtime")
#: Default real-time period in s (1 kHz).
DEFAULT_PERIOD = 1e-3

#: Capacity of a real-time session's measurement ring, drained by its tick thread every tick.
MEASUREMENT_RING = 64

_SEQ = struct.Struct("<I")
_ERR_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)


def peek_seq(payload: bytes) -> int | None:
    """The ``seq`` of a record that failed validation, if its header is long enough to hold one."""
    if len(payload) >= 8:
        return _SEQ.unpack_from(payload, 4)[0]
    return None


def field_of_error(exc: Exception) -> tuple[str | None, str]:
    """Split a law or geometry error message into (request field path, rest of the message).

    ``make_law`` and ``RobotGeometry`` start their messages with the field they refuse
    (``"gains.beta2: got -1.0, expected > 0"``, ``"robot.l: ..."``, ``"controller.kind: ..."``,
    ``"h: ..."``); gains live under ``controller`` in an open request, so ``gains.x`` becomes
    ``controller.gains.x``.
    """
    text = str(exc)
    head, sep, rest = text.partition(": ")
    if not sep or " " in head.replace(", ", ","):
        return None, text
    fields = []
    for name in head.split(", "):
        if name == "gains" or name.startswith("gains."):
            name = "controller." + name
        fields.append(name)
    return ", ".join(fields), rest


def build_law(kind: Any, gains: Any, robot: Any, h: Any,
              laws: Mapping[str, type[ControlLaw]] = LAWS) -> tuple[ControlLaw, RobotGeometry]:
    """Validate the law part of an open request and build the law.

    ``laws`` (default: the built-ins) are the only kinds served; nothing is imported here.

    Raises
    ------
    ProtocolError
        ``unknown_law`` for a kind not in ``laws`` (field ``controller.kind``); ``bad_field``,
        naming the request field (``controller.gains.beta2``, ``robot.l``, ``h``).
    """
    if robot is None:
        robot = {}
    if not isinstance(robot, Mapping):
        raise ProtocolError("bad_field", f"got {type(robot).__name__}, expected a table with l, delta, phi_max",
                            field="robot")
    known = ("l", "delta", "phi_max")
    for name in robot:
        if name not in known:
            raise ProtocolError("bad_field", f"unknown robot field, expected one of {', '.join(known)}",
                                field=f"robot.{name}")
    try:
        geometry = RobotGeometry(**robot)
        law = make_law(kind, gains, geometry, h, laws=laws)
    except LawNotAllowedError as exc:
        raise ProtocolError("unknown_law", field_of_error(exc)[1], field="controller.kind") from None
    except (GainError, ValueError, TypeError) as exc:
        field, message = field_of_error(exc)
        raise ProtocolError("bad_field", message, field=field) from None
    return law, geometry


class RunningStats:
    """Mean over all samples and percentiles over the most recent ``window``, in bounded memory.

    Parameters
    ----------
    window : int, default 4096
        Size of the ring buffer of recent samples the percentiles are taken from.
    """

    def __init__(self, window: int = 4096) -> None:
        self.window = window
        self.count = 0
        self.total = 0.0
        self.maximum = -math.inf
        self._ring = array("d", bytes(8 * window))

    def add(self, value: float) -> None:
        """Record one sample."""
        self._ring[self.count % self.window] = value
        self.count += 1
        self.total += value
        if value > self.maximum:
            self.maximum = value

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def percentile(self, q: float) -> float:
        """The q-th percentile (0 < q ≤ 100, nearest rank) of the recent samples; NaN if none."""
        n = min(self.count, self.window)
        if n == 0:
            return math.nan
        recent = sorted(self._ring[:n])
        return recent[max(0, math.ceil(q / 100.0 * n) - 1)]

    def summary(self) -> dict:
        """``{"mean", "p99", "max", "n"}``; the numbers are None while there are no samples (JSON has no NaN)."""
        if not self.count:
            return {"mean": None, "p99": None, "max": None, "n": 0}
        return {"mean": self.mean, "p99": self.percentile(99.0), "max": self.maximum, "n": self.count}


class ErrorLogLimiter:
    """Decide which errors to log: the first ``first`` ones, then every ``every``-th.

    So a flood of garbage packets costs a few log lines, not one per packet.
    """

    def __init__(self, first: int = 10, every: int = 1000) -> None:
        self.first = first
        self.every = every
        self.count = 0

    def should_log(self) -> bool:
        """Count one error; True when this one is to be logged."""
        self.count += 1
        return self.count <= self.first or self.count % self.every == 0


class BurstLogLimiter:
    """Decide which dropped records to log: the first of each burst (after ``quiet`` s without one).

    Dropped records are answered with nothing, so this is their only trace besides the counters.
    """

    def __init__(self, quiet: float = 1.0) -> None:
        self.quiet_ns = int(quiet * 1e9)
        self.count = 0
        self._last_ns = -self.quiet_ns - 1

    def should_log(self) -> bool:
        """Count one drop; True when it starts a new burst."""
        self.count += 1
        now = time.perf_counter_ns()
        starts = now - self._last_ns > self.quiet_ns
        self._last_ns = now
        return starts


def _finite(v: tuple[float, float]) -> tuple[float, float]:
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
        A freshly built law.
    kind : str
        The law's kind, for reports.

    Notes
    -----
    Only :attr:`tag` may appear in logs: the full ``sid`` is a capability (docs/protocol.md §2).
    """

    timing: ClassVar[str]

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw,
                 kind: str) -> None:
        self.sid = sid
        self.tag = session_tag(sid)
        self.slot = slot
        self.keys = keys
        cipher = SessionCipher(sid, keys)   # one AESGCM per session, not per record
        self._open_meas = cipher.opener("meas")
        self._seal_cmd = cipher.sealer("cmd")
        self._seal_err = cipher.sealer("err")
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
        self._err = session.declare_publisher(keys.err, **_ERR_QOS)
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
        time). ``key``: ``str(sample.key_expr)``, if the caller has it already (0.3 µs).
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
        return {"kind": self.kind, "timing": self.timing, "slot": self.slot, "steps": self.steps,
                "errors": self.errors, "unauthenticated": self.unauthenticated, "replays": self.replays,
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


class LockstepSession(ControlSession):
    """One command per measurement, same ``seq``, computed on the service's dispatcher thread."""

    timing = "lockstep"

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw,
                 kind: str, *, group: "LockstepGroup | None" = None) -> None:
        super().__init__(session, sid, slot, keys, law, kind)
        #: the group whose frames may carry this session's measurements (docs/protocol.md §5.5)
        self.group = group

    def on_measurement(self, payload: bytes) -> None:
        command = self.command_for(payload)
        if command is not None:
            with self._lock:
                if not self.closed:
                    self._cmd.put(command)

    def command_for(self, payload: bytes) -> bytes | None:
        """The sealed command answering one sealed measurement, or None (refused, reported, or closed).

        :meth:`on_measurement` puts it on the session's cmd key; a :class:`LockstepGroup` puts
        it in the frame answering the frame it came in.
        """
        started = time.perf_counter_ns()
        plaintext = self._open(payload)
        if plaintext is None:
            return None
        measurement = self._decode(plaintext)
        if measurement is None:
            return None
        law = self.law
        # Measurements of one session normally arrive one at a time; the lock keeps the law's
        # state consistent if a misbehaving client sends concurrently, and close() out.
        with self._lock:
            if self.closed:
                return None
            # the rules in three integer tests; the slow path only runs when one fails
            k = measurement.k
            if (k != self._next_k or measurement.flags & ~KNOWN_FLAGS
                    or not 0 < (measurement.seq - self._last_seq) & 0xFFFFFFFF < 0x80000000):
                if self._breaks_rules(measurement, contiguous=True):
                    return None
            else:   # the fast path does what _breaks_rules does for a record it accepts
                self._last_seq = measurement.seq
                self.last_activity_ns = started
            self._next_k = k + 1
            if measurement.flags & FLAG_RESET:
                law.reset()
            try:
                v = _finite(law.step(measurement.k, measurement.q, ReferenceSample._make(measurement.ref)))
                command = encode_command(measurement.seq, measurement.k, v, check_diagnostics(law.diagnostics))
            except Exception as exc:   # a user law may raise anything
                self.report_error("law_error", law_step_error(self.kind, measurement.k, exc), seq=measurement.seq)
                return None
            # counted before it is sent: a client that has its command may ask for the count
            self.steps += 1
            sealed = self._seal_cmd(command)
        self.exec_us.add((time.perf_counter_ns() - started) / 1000.0)
        return sealed


class LockstepGroup(ControlSession):
    """Several lockstep sessions of one client, stepped together: one frame each way per round.

    A client that steps N lockstep sessions on one thread (``wmr-cosim reproduce``) puts their
    N sealed measurements in one frame on the group's meas key instead of N puts, and gets
    their N sealed commands back in one frame on the group's cmd key (docs/protocol.md §5.5):
    the per-message cost of Zenoh, paid N times a step before, is paid once. Each entry is
    handled exactly as the same record on its session's own key (its seal, its rules, its
    errors on its own err key) and is answered only if its slot's session was opened into
    this group, so a frame can move no other client's record. The group has no law.

    Parameters
    ----------
    member : callable
        The open session on a slot, or None (the service's slot table).
    """

    timing = "group"

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys,
                 member: "Callable[[int], ControlSession | None]") -> None:
        super().__init__(session, sid, slot, keys, None, "group")
        self._member = member
        #: entries that named a slot with no session of this group, and frames that did not parse
        self.strays = 0
        self.bad_frames = 0
        self._stray_log = BurstLogLimiter()

    def on_measurement(self, payload: bytes) -> None:
        started = time.perf_counter_ns()
        try:
            entries = decode_frame(payload, SEALED_MEASUREMENT_SIZE)
        except ProtocolError as exc:
            self.bad_frames += 1
            if self._stray_log.should_log():
                log.warning("group %s: dropped a frame: %s (%d so far)", self.tag, exc, self.bad_frames)
            return
        member, answers = self._member, []
        for slot, record in entries:
            session = member(slot)
            if not (isinstance(session, LockstepSession) and session.group is self):
                self.strays += 1
                if self._stray_log.should_log():
                    log.warning("group %s: dropped an entry for slot %d, which has no session of this group "
                                "(%d so far)", self.tag, slot, self.strays)
                continue
            command = session.command_for(record)
            if command is not None:
                answers.append((slot, command))
        if not answers:
            return
        self.last_activity_ns = started   # a fresh sealed record of a member came: the group is in use
        with self._lock:
            if not self.closed:
                self.steps += 1
                self._cmd.put(encode_frame(answers))
        self.exec_us.add((time.perf_counter_ns() - started) / 1000.0)


class RealtimeSession(ControlSession):
    """The law on its own thread at a fixed period, on the freshest measurement.

    Parameters
    ----------
    period : float, default 1e-3
        Tick period in s. Deadlines are absolute, ``t0 + n·period``; a tick woken more than a
        whole period late skips the missed ticks (counted in ``overruns``) instead of catching up.
    spin_ns : int, optional
        Spin this long before each deadline; default ``pacing.spin_margin_ns`` for the tick
        thread's scheduling policy.

    Notes
    -----
    Commands carry ``seq`` = tick number and ``k`` = the step index of the measurement used.
    Nothing is published before the first measurement arrives. Measurements wait in a ring
    (:data:`MEASUREMENT_RING`) that the tick thread drains at each tick, so no subscriber
    thread competes with the tick for the GIL. While a real-time session is open the garbage
    collector of the process is held off (``realtime.GC_HOLD``).
    """

    timing = "realtime"

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw, kind: str,
                 *, period: float = DEFAULT_PERIOD, spin_ns: int | None = None) -> None:
        super().__init__(session, sid, slot, keys, law, kind)
        self.period = period
        self._period_ns = max(1, round(period * 1e9))
        self._spin_ns = spin_ns
        self.ticks = 0
        self.overruns = 0
        self.no_new_measurement = 0
        self.period_error_us = RunningStats()
        # (measurement, arrival number), replaced as a whole so the tick thread reads a consistent pair.
        self._latest: tuple[Measurement, int] | None = None
        self._arrivals = 0
        # Reset requests are counted, not flagged, so one arriving while a tick consumes the
        # previous one is not lost.
        self._resets_requested = 0
        self._stop = threading.Event()
        self._try_recv = None
        self._gc_held = False
        self._thread = threading.Thread(target=self._run, name=f"realtime-{sid[:8]}", daemon=True)
        self._thread.start()

    @property
    def tick_thread_id(self) -> int | None:
        """Native id of the tick thread (for its scheduling report)."""
        return self._thread.native_id

    def start(self) -> None:
        """Subscribe to the meas key into a ring the tick thread drains; hold the collector off."""
        with self._close_lock:
            if self._started or self.closed:
                return
            self._started = True
            GC_HOLD.acquire()
            self._gc_held = True
            self._measurements = self._zenoh.declare_subscriber(
                self.keys.meas, zenoh.handlers.RingChannel(MEASUREMENT_RING))
            self._try_recv = self._measurements.try_recv

    @classmethod
    def command_qos(cls) -> dict:
        # DROP: a tick must never block on a slow reader; the next tick's command supersedes it.
        return dict(express=True, priority=zenoh.Priority.REAL_TIME,
                    congestion_control=zenoh.CongestionControl.DROP)

    def on_measurement(self, payload: bytes) -> None:
        plaintext = self._open(payload)
        if plaintext is None:
            return
        measurement = self._decode(plaintext)
        if measurement is None or self._breaks_rules(measurement, contiguous=False):
            return
        self._next_k = measurement.k + 1
        if measurement.flags & FLAG_RESET:
            self._resets_requested += 1
        self._arrivals += 1
        self._latest = (measurement, self._arrivals)

    def _run(self) -> None:
        ticker = Ticker(self._period_ns, spin_ns=self._spin_ns)   # built here: the spin follows this thread's policy
        law = self.law
        cmd = self._cmd
        seal = self._seal_cmd
        stop = self._stop
        last_arrival = 0
        resets_applied = 0
        while not stop.is_set():
            n, woke, late = ticker.wait()
            self.overruns = ticker.overruns
            self.period_error_us.add(late / 1000.0)
            self.ticks += 1
            try_recv = self._try_recv
            if try_recv is not None:
                while (sample := try_recv()) is not None:
                    self.on_sample(sample)
            latest = self._latest
            if latest is not None:
                measurement, arrival = latest
                if arrival == last_arrival:
                    self.no_new_measurement += 1
                last_arrival = arrival
                requested = self._resets_requested
                if requested != resets_applied:
                    resets_applied = requested
                    law.reset()
                try:
                    v = _finite(law.step(measurement.k, measurement.q, ReferenceSample._make(measurement.ref)))
                    command = encode_command(n, measurement.k, v, check_diagnostics(law.diagnostics))
                except Exception as exc:   # as in lockstep: any exception of the law is a law_error
                    self.report_error("law_error", law_step_error(self.kind, measurement.k, exc), seq=measurement.seq)
                else:
                    with self._lock:
                        if not self.closed:
                            cmd.put(seal(command))
                    self.steps += 1
            self.exec_us.add((time.perf_counter_ns() - woke) / 1000.0)

    def report(self) -> dict:
        doc = super().report()
        doc.update(period_s=self.period, ticks=self.ticks, overruns=self.overruns,
                   no_new_measurement=self.no_new_measurement,
                   period_error_us=self._stats_doc(self.period_error_us))
        return doc

    def close(self) -> None:
        if self.closed:
            return
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._try_recv = None
        super().close()
        if self._gc_held:
            self._gc_held = False
            GC_HOLD.release()
