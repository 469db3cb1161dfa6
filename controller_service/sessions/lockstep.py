"""Lockstep sessions: one command per measurement, on the service's dispatcher thread.

* :class:`LockstepSession` steps the law once per measurement, on the service's dispatcher
  thread (``ControllerService.dispatch``: one thread for every lockstep session), and answers
  with one command carrying the measurement's ``seq``. It is deterministic: the same
  measurements give bit-identical commands to the same law run in-process.
* A :class:`LockstepGroup` has no law: a frame on its meas key carries several lockstep
  sessions' measurements, each handed to its session (:meth:`LockstepSession.command_for`), and
  their commands go back in one frame (docs/protocol.md §5.5).

Every lockstep session's measurements wait in one ring for one thread, so a flood on one session
delays the others by the time its records take (docs/protocol.md §9).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import zenoh

from ..laws import ControlLaw
from ..laws.registry import check_diagnostics, law_step_error
from ..protocol import (FLAG_RESET, KNOWN_FLAGS, SEALED_MEASUREMENT_SIZE, ProtocolError, SessionKeys, decode_frame,
                        encode_command, encode_frame)
from ..robot import ReferenceSample
from ..stats import BurstLogLimiter
from .base import Checkpointer, ControlSession, finite_command

__all__ = ["LockstepSession", "LockstepGroup"]

log = logging.getLogger("controller_service.session")


class LockstepSession(ControlSession):
    """One command per measurement, same ``seq``, computed on the service's dispatcher thread."""

    timing = "lockstep"

    def __init__(self, session: zenoh.Session, sid: str, slot: int, keys: SessionKeys, law: ControlLaw,
                 kind: str, *, group: "LockstepGroup | None" = None, checkpointer: Checkpointer | None = None) -> None:
        super().__init__(session, sid, slot, keys, law, kind, checkpointer=checkpointer)
        #: the group whose frames may carry this session's measurements (docs/protocol.md §5.5)
        self.group = group

    def on_measurement(self, payload: bytes) -> None:
        command = self.command_for(payload)
        if command is not None:
            with self._lock:
                if not self.closed:
                    self._cmd.put(command)
            if self._checkpoint_due is not None:
                self._put_checkpoint()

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
                v = finite_command(law.step(measurement.k, measurement.q, ReferenceSample._make(measurement.ref)))
                command = encode_command(measurement.seq, measurement.k, v, check_diagnostics(law.diagnostics))
            except Exception as exc:   # a user law may raise anything
                self.report_error("law_error", law_step_error(self.kind, measurement.k, exc), seq=measurement.seq)
                return None
            # counted before it is sent: a client that has its command may ask for the count
            self.steps += 1
            if self.checkpointer is not None:
                self._count_step(measurement.seq, k)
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
        for slot, _ in answers:   # the members' checkpoints go on their own keys, after the frame
            session = member(slot)
            if session is not None and session._checkpoint_due is not None:
                session._put_checkpoint()
        self.exec_us.add((time.perf_counter_ns() - started) / 1000.0)
