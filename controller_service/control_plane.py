"""The control plane of a controller service instance: JSON requests and their replies (docs/protocol.md §4).

An instance answers every request (``open``, ``open_group``, ``resume``, ``close``, ``list``,
``health``) on its own key ``{prefix}/{pool}/i/{instance}/control``, and ``health`` and ``list``
on its pool's ``{prefix}/{pool}/control`` too, where every instance of the pool answers. Each is
answered with one JSON document, ``{"ok": true, ...}`` or an error reply naming its code and,
where one is to blame, the request field. A request never imports anything: an ``open`` (or a
checkpoint) may name only the laws the operator allowed (``ControllerService.laws``).

``resume`` (§4.7) opens a session moved from another instance: its checkpoint must open with
the pool key, its proof with the session's key, and it must not be stale; then the law is built
from the checkpoint's parameters, its state restored, the replayed measurements stepped, and
the session goes on here under its old id.
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Any

import zenoh

from .checkpoints import b64decode, b64encode, open_proof, replay_digest
from .laws.registry import check_diagnostics, law_step_error
from .open_request import DEFAULT_PERIOD, TIMINGS, build_law
from .protocol import (FLAG_RESET, KNOWN_FLAGS, PROTOCOL_VERSION, ProtocolError, SealError, SessionKeys,
                       decode_measurement, encode_command, seq_follows, session_tag)
from .realtime import GC_HOLD, observe
from .robot import ReferenceSample
from .sessions import Checkpointer, ControlSession, LockstepGroup, LockstepSession, RealtimeSession, finite_command

__all__ = ["ControlPlane", "REQUEST_FIELDS", "POOL_OPS", "MAX_CHECKPOINT_EVERY", "error_reply"]

log = logging.getLogger("controller_service")

#: The ops an instance answers on its pool's control key too (each instance for itself).
POOL_OPS = ("list", "health")
#: The largest ``checkpoint_every`` an open may ask for.
MAX_CHECKPOINT_EVERY = 1_000_000
#: The fields each control-plane request may carry; any other is refused (bad_field).
REQUEST_FIELDS = {
    "open": frozenset({"op", "version", "controller", "robot", "h", "timing", "period", "group", "checkpoint_every"}),
    "open_group": frozenset({"op", "version"}),
    "resume": frozenset({"op", "version", "checkpoint", "proof"}),
    "close": frozenset({"op", "session"}),
    "list": frozenset({"op"}),
    "health": frozenset({"op"}),
}


def error_reply(code: str, message: str, field: str | None = None) -> dict:
    """A control-plane error reply ``{"ok": false, "error": {...}}``."""
    error: dict[str, Any] = {"code": code, "message": message}
    if field is not None:
        error["field"] = field
    return {"ok": False, "error": error}


class ControlPlane:
    """The request handlers of :class:`~controller_service.service.ControllerService` (its base).

    They read and change the service's session registry through its attributes (``_sessions``,
    ``_slots``, ``_lock``, ``pool``, ``freshness``) and methods (``_new_session``, ``_forget``,
    ``_close_session``, ``_checkpointer``, ``announce_resumed``).
    """

    def _on_query(self, query: zenoh.Query) -> None:
        self._answer(query, pool=False)

    def _on_pool_query(self, query: zenoh.Query) -> None:
        self._answer(query, pool=True)

    def _answer(self, query: zenoh.Query, *, pool: bool) -> None:
        try:
            payload = query.payload
            reply = self.handle_control(payload.to_bytes() if payload is not None else b"", pool=pool)
        except Exception as exc:   # never leave a query unanswered
            log.exception("control handler failed")
            reply = error_reply("bad_request", f"internal error: {type(exc).__name__}: {exc}")
        query.reply(query.key_expr, json.dumps(reply))

    def handle_control(self, payload: bytes, *, pool: bool = False) -> dict:
        """Answer one control-plane document (``payload``: UTF-8 JSON) with a reply document.

        ``pool``: it came on the pool's control key, where only ``list`` and ``health`` are
        answered (an ``open`` is checked for its version first, so an older client learns why).
        """
        try:
            request = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            # ValueError covers JSONDecodeError and integers beyond Python's digit limit;
            # RecursionError, documents nested deeper than the decoder's recursion limit.
            return error_reply("bad_request", f"not a JSON document: {type(exc).__name__}: {exc}")
        if not isinstance(request, dict):
            return error_reply("bad_request", f"expected a JSON object, got {type(request).__name__}")
        op = request.get("op")
        handlers = {"open": self._open, "open_group": self._open_group, "resume": self._resume,
                    "close": self._close, "list": self._list, "health": self._health}
        handler = handlers.get(op) if isinstance(op, str) else None   # a list or object op is unhashable
        if handler is None:
            return error_reply("bad_request", f"got {op!r}, expected one of {', '.join(handlers)}", "op")
        if self._closed:
            return error_reply("bad_request", "the service is shutting down")
        try:
            if pool and op not in POOL_OPS:
                if op in ("open", "open_group", "resume"):
                    self._check_version(request)
                raise ProtocolError("bad_request", f"{op} goes to an instance's control key "
                                    f"({self.keys.prefix}/{self.service_id}/i/INSTANCE/control; the pool's "
                                    f"key answers {' and '.join(POOL_OPS)}, docs/protocol.md §4.1)", "op")
            if op != "open":   # open checks its version first, so a v1 client learns why
                self._refuse_unknown_fields(op, request)
            return handler(request)
        except ProtocolError as exc:
            return error_reply(exc.code, str(exc), exc.field)

    @staticmethod
    def _refuse_unknown_fields(op: str, request: dict) -> None:
        known = REQUEST_FIELDS[op]
        for name in request:
            if name not in known:
                raise ProtocolError("bad_field", f"unknown field of {op}, expected one of {', '.join(sorted(known))}",
                                    name)

    @staticmethod
    def _check_version(request: dict) -> None:
        version = request.get("version")
        if version != PROTOCOL_VERSION or isinstance(version, bool):
            hint = (f"; version {version} is no longer served: version 4 serves a pool of instances under one "
                    "service id, each on its own keys ({prefix}/{pool}/i/{instance}/...): send open to an "
                    "instance's control key (health on the pool's key lists them), use the reply's slot keys, "
                    "declare the liveliness token on keys.client after the reply, and seal every record with "
                    "AES-256-GCM under the session id's key (docs/protocol.md §1, §4.1, §5.4)"
                    ) if version in (1, 2, 3) else ""
            raise ProtocolError("bad_version", f"got {version!r}, expected {PROTOCOL_VERSION}{hint}", "version")

    def _open(self, request: dict) -> dict:
        self._check_version(request)
        self._refuse_unknown_fields("open", request)
        controller = request.get("controller")
        if not isinstance(controller, dict):
            raise ProtocolError("bad_field", "expected a table with kind and gains", "controller")
        for name in controller:
            if name not in ("kind", "gains"):
                raise ProtocolError("bad_field", "unknown controller field, expected kind or gains",
                                    f"controller.{name}")
        timing = request.get("timing", "lockstep")
        if timing not in TIMINGS:
            raise ProtocolError("bad_field", f"got {timing!r}, expected one of {', '.join(TIMINGS)}", "timing")
        period = request.get("period", DEFAULT_PERIOD)
        if timing == "realtime" and (isinstance(period, bool) or not isinstance(period, (int, float))
                                     or not math.isfinite(period) or not 1e-4 <= period <= 1.0):
            raise ProtocolError("bad_field", f"got {period!r}, expected a period in [0.0001, 1] s", "period")
        every = request.get("checkpoint_every", 0)
        if isinstance(every, bool) or not isinstance(every, (int, float)) or every != int(every) \
                or not 0 <= every <= MAX_CHECKPOINT_EVERY:
            raise ProtocolError("bad_field", f"got {every!r}, expected an integer in 0..{MAX_CHECKPOINT_EVERY} "
                                "(steps between checkpoints; 0: none)", "checkpoint_every")
        every = int(every)
        group = self._group_of(request.get("group"), timing)
        kind = controller.get("kind")
        law, _ = build_law(kind, controller.get("gains"), request.get("robot"), request.get("h", 1e-3), self.laws)
        params = {"controller": {"kind": kind, "gains": controller.get("gains")}, "robot": request.get("robot"),
                  "h": request.get("h", 1e-3), "timing": timing,
                  "period": float(period) if timing == "realtime" else None, "checkpoint_every": every}
        checkpointer, no_checkpoints = self._checkpointer(law, params, every) if every else (None, None)

        def make(sid: str, slot: int, keys: SessionKeys) -> ControlSession:
            if timing == "realtime":
                return RealtimeSession(self._zenoh, sid, slot, keys, law, kind, period=float(period),
                                       checkpointer=checkpointer)
            return LockstepSession(self._zenoh, sid, slot, keys, law, kind, group=group, checkpointer=checkpointer)

        control_session = self._new_session(make)
        sid, slot, keys = control_session.sid, control_session.slot, control_session.keys
        log.info("session opened session=%s slot=%d kind=%s timing=%s%s checkpoint_every=%d open_sessions=%d",
                 control_session.tag, slot, kind, timing, f" period={period}" if timing == "realtime" else "",
                 checkpointer.every if checkpointer is not None else 0, len(self._sessions))
        reply = {"ok": True, "session": sid, "instance": self.instance_id, "slot": slot, "keys": keys._asdict(),
                 "version": PROTOCOL_VERSION, "checkpoint_every": checkpointer.every if checkpointer else 0}
        if checkpointer is not None:   # the first one: the client can fail over from the first step on
            reply["checkpoint"] = b64encode(control_session.sealed_checkpoint(None, None))
        elif no_checkpoints is not None:
            reply["no_checkpoints"] = no_checkpoints
        if timing == "realtime":   # what the session's tick thread actually got (docs/realtime.md)
            reply["realtime"] = self.realtime_report(getattr(control_session, "tick_thread_id", None))
        return reply

    def _checkpointer(self, law, params: dict, every: int, number: int = 0) -> tuple[Checkpointer | None, str | None]:
        """A session's checkpointer, or None and why none (no pool key, or a law without ``state()``)."""
        if self.pool is None:
            return None, (f"instance {self.instance_id} has no pool key (it runs with --no-pool-key, or its key "
                          "file could not be used): its sessions cannot fail over")
        if not law.checkpointable():
            return None, (f"the law {law.kind!r} has no state() and restore() (docs/laws.md): its sessions cannot "
                          "fail over")
        return Checkpointer(self.pool, params, every, number, self.note_issued), None

    def _group_of(self, group_sid: Any, timing: str) -> LockstepGroup | None:
        """The open group an ``open`` names in ``group`` (its id: a capability), or None if it names none."""
        if group_sid is None:
            return None
        if timing != "lockstep":
            raise ProtocolError("bad_field", f"a group steps lockstep sessions only, got timing {timing!r}", "group")
        group = self._sessions.get(group_sid) if isinstance(group_sid, str) else None
        if not isinstance(group, LockstepGroup):
            named = f"{session_tag(group_sid)}…" if isinstance(group_sid, str) else repr(group_sid)
            raise ProtocolError("unknown_session", f"no open group {named}", "group")
        return group

    def _open_group(self, request: dict) -> dict:
        """Open a group (docs/protocol.md §5.5): a slot whose frames carry records of its member sessions."""
        self._check_version(request)
        group = self._new_session(lambda sid, slot, keys: LockstepGroup(self._zenoh, sid, slot, keys,
                                                                        self._slots.get))
        log.info("group opened session=%s slot=%d open_sessions=%d", group.tag, group.slot, len(self._sessions))
        return {"ok": True, "session": group.sid, "slot": group.slot, "keys": group.keys._asdict(),
                "version": PROTOCOL_VERSION}

    def _resume(self, request: dict) -> dict:
        """Go on with a session moved from another instance (docs/protocol.md §4.7).

        Refused, with nothing changed, for a checkpoint the pool did not seal (``bad_checkpoint``),
        a proof that does not open with the checkpoint's session key for this instance (another
        session's checkpoint, or a client without the id), a stale checkpoint (the pool knows a
        newer one, or resumed from it already), a session open here, replayed measurements that
        break the rules of §6.1; ``unknown_law`` for a law this instance does not serve.
        """
        self._check_version(request)
        self._refuse_unknown_fields("resume", request)
        for name in ("checkpoint", "proof"):
            if name not in request:
                raise ProtocolError("bad_field", "missing", name)
        blob = b64decode(request["checkpoint"], "checkpoint")
        proof = b64decode(request["proof"], "proof")
        if self.pool is None:
            raise ProtocolError("bad_checkpoint", f"instance {self.instance_id} has no pool key: it accepts no "
                                "checkpoint", "checkpoint")
        try:
            checkpoint = self.pool.open(blob)
        except SealError:
            raise ProtocolError("bad_checkpoint", "the checkpoint does not open with the pool key: not issued by "
                                f"pool {self.service_id!r} (forged, damaged, or another pool's)", "checkpoint") from None
        except ProtocolError as exc:   # sealed by the pool yet malformed: another version's
            raise ProtocolError("bad_checkpoint", f"the checkpoint: {exc}", "checkpoint") from None
        sid, header, params = checkpoint.sid, checkpoint.header, checkpoint.params
        try:
            replay = open_proof(sid, self.keys.control, blob, proof)
        except SealError:
            raise ProtocolError("bad_checkpoint", "the proof does not open with the session key of the checkpoint's "
                                f"session for instance {self.instance_id}: another session's checkpoint, or a "
                                "proof made for another instance", "proof") from None
        except ProtocolError as exc:
            raise ProtocolError("bad_checkpoint", f"the proof: {exc}", "proof") from None
        tag = session_tag(sid)
        if sid in self._sessions:
            raise ProtocolError("bad_checkpoint", f"session {tag} is open on this instance", "checkpoint")
        stale = self.freshness.refusal(sid, header.number)
        if stale is not None:
            raise ProtocolError("bad_checkpoint", f"session {tag}: {stale}", "checkpoint")
        every = params.get("checkpoint_every")
        if isinstance(every, bool) or not isinstance(every, int) or not 0 < every <= MAX_CHECKPOINT_EVERY:
            raise ProtocolError("bad_checkpoint", "the checkpoint's checkpoint_every is not an interval", "checkpoint")
        controller = params.get("controller") or {}
        kind, timing = controller.get("kind"), params.get("timing")
        law, _ = build_law(kind, controller.get("gains"), params.get("robot"), params.get("h"), self.laws)
        if not law.checkpointable():
            raise ProtocolError("bad_checkpoint", f"the law {kind!r} has no state() here", "checkpoint")
        try:
            law.restore(checkpoint.state)
        except (ValueError, TypeError) as exc:
            raise ProtocolError("bad_checkpoint", f"the law {kind!r} cannot restore the checkpoint's state: {exc}",
                                "checkpoint") from None
        last_seq = header.seq if header.stepped else None
        next_k = header.k + 1 if header.stepped else None
        commands, measurement = [], None
        for index, plaintext in enumerate(replay):
            measurement = self._replayed(index, plaintext, timing, last_seq, next_k)
            if measurement.flags & FLAG_RESET:
                law.reset()
            try:
                v = finite_command(law.step(measurement.k, measurement.q, ReferenceSample._make(measurement.ref)))
                commands.append(encode_command(measurement.seq, measurement.k, v, check_diagnostics(law.diagnostics)))
            except Exception as exc:   # the same law stepped these on the instance before: report it all the same
                raise ProtocolError("law_error", f"replayed measurement {index}: "
                                    f"{law_step_error(kind, measurement.k, exc)}", "proof") from None
            last_seq, next_k = measurement.seq, measurement.k + 1
        checkpointer, _ = self._checkpointer(law, params, every, header.number)

        def make(session_id: str, slot: int, keys: SessionKeys) -> ControlSession:
            if timing == "realtime":   # its ticks step nothing until the reply's checkpoint is taken (below)
                made = RealtimeSession(self._zenoh, session_id, slot, keys, law, kind, period=float(params["period"]),
                                       checkpointer=checkpointer)
            else:
                made = LockstepSession(self._zenoh, session_id, slot, keys, law, kind, checkpointer=checkpointer)
            made._last_seq, made._next_k, made.steps = last_seq, next_k, len(commands)
            return made

        stale = self.freshness.claim(sid, header.number)   # at once: of two resumes of one checkpoint, one wins
        if stale is not None:
            raise ProtocolError("bad_checkpoint", f"session {tag}: {stale}", "checkpoint")
        if timing == "realtime":   # the collector is held off without the first hold's collection: the
            GC_HOLD.acquire(collect=False)   # milliseconds it takes would delay the plant's next command
        try:
            control_session = self._new_session(make, sid=sid)
        finally:
            if timing == "realtime":
                GC_HOLD.release()   # the session holds it now
        self.announce_resumed(sid, header.number)
        stepped = measurement is not None or header.stepped
        reply = {"ok": True, "instance": self.instance_id, "slot": control_session.slot,
                 "keys": control_session.keys._asdict(), "version": PROTOCOL_VERSION,
                 "k": measurement.k if measurement is not None else header.k, "replayed": len(commands),
                 "checkpoint_every": every,
                 "checkpoint": b64encode(control_session.sealed_checkpoint(last_seq if stepped else None,
                                                                           next_k - 1 if stepped else None))}
        if timing == "realtime" and measurement is not None:
            # only now, the law's state taken: the ticks go on from the freshest measurement
            control_session._arrivals = 1
            control_session._latest = (measurement, 1)
        if commands:
            reply["replay_sha256"] = replay_digest(commands[:-1])
            reply["command"] = b64encode(control_session._seal_cmd(commands[-1]))
        # no realtime block: reading it back from the kernel takes milliseconds, while the plant waits
        log.info("session resumed session=%s slot=%d kind=%s timing=%s from_checkpoint=%d replayed=%d "
                 "open_sessions=%d", control_session.tag, control_session.slot, kind, timing, header.number,
                 len(commands), len(self._sessions))
        return reply

    @staticmethod
    def _replayed(index: int, plaintext: bytes, timing: str, last_seq: int | None, next_k: int | None):
        """Replayed measurement ``index``, checked by the rules of §6.1 against the one before it."""
        try:
            measurement = decode_measurement(plaintext)
        except ProtocolError as exc:
            raise ProtocolError("bad_checkpoint", f"replayed measurement {index}: {exc}", "proof") from None
        problem = None
        if last_seq is not None and not seq_follows(measurement.seq, last_seq):
            problem = f"seq {measurement.seq} does not follow {last_seq}"
        elif measurement.flags & ~KNOWN_FLAGS:
            problem = f"flags 0x{measurement.flags:04x}"
        elif measurement.k < 0:
            problem = f"k = {measurement.k}"
        elif next_k is not None and not measurement.flags & FLAG_RESET and (
                measurement.k != next_k if timing == "lockstep" else measurement.k < next_k):
            problem = f"k = {measurement.k} does not follow k = {next_k - 1}"
        if problem is not None:
            raise ProtocolError("bad_checkpoint", f"replayed measurement {index}: {problem} (docs/protocol.md §6.1)",
                                "proof")
        return measurement

    def realtime_report(self, thread_id: int | None = None) -> dict:
        """The service's real-time privileges: asked for (``--rt-priority``), had, refused."""
        privileges = self.privileges
        report = observe(thread_id)
        if privileges is not None:
            report = {"requested": privileges.settings.as_dict(), **report,
                      "memory_locked": privileges.memory_locked, "problems": list(privileges.problems)}
        return report

    def _close(self, request: dict) -> dict:
        sid = request.get("session")
        with self._lock:
            control_session = self._sessions.get(sid) if isinstance(sid, str) else None
            if control_session is not None:
                self._forget(control_session, "client")
        if control_session is None:
            # the tag only: replies end up in logs, and a full id is a capability
            named = f"{session_tag(sid)}…" if isinstance(sid, str) else repr(sid)
            raise ProtocolError("unknown_session", f"no open session {named}", "session")
        self._close_session(control_session, "client")
        return {"ok": True, "session": sid}

    def _list(self, request: dict) -> dict:
        sessions = [{"tag": s.tag, "slot": s.slot, "kind": s.kind, "timing": s.timing, "steps": s.steps,
                     "idle_s": s.idle_s()} for s in list(self._sessions.values())]
        return {"ok": True, "service": self.service_id, "instance": self.instance_id, "sessions": sessions}

    def _health(self, request: dict) -> dict:
        sessions = {session_tag(sid): s.report() for sid, s in list(self._sessions.items())}
        return {"ok": True, "service": self.service_id, "instance": self.instance_id,
                "uptime_s": time.monotonic() - self._started,
                "open_sessions": len(sessions), "laws": list(self.laws), "low_latency": self.low_latency,
                "pool_key_id": self.pool.key_id if self.pool is not None else None,
                "notices": {"received": self.notices_received, "refused": self.notices_refused,
                            "sessions_known": len(self.freshness)},
                "sessions": sessions, "realtime": self.realtime_report()}
