"""The control plane of the controller service: JSON requests on ``{prefix}/{id}/control``, and their replies.

Each request (``open``, ``open_group``, ``close``, ``list``, ``health``; docs/protocol.md §4) is
answered with one JSON document, ``{"ok": true, ...}`` or an error reply naming its code and, where
one is to blame, the request field. A request never imports anything: an ``open`` may name only
the laws the operator allowed (``ControllerService.laws``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Any

import zenoh

from .open_request import DEFAULT_PERIOD, TIMINGS, build_law
from .protocol import PROTOCOL_VERSION, ProtocolError, SessionKeys, session_tag
from .realtime import observe
from .sessions import ControlSession, LockstepGroup, LockstepSession, RealtimeSession

__all__ = ["ControlPlane", "REQUEST_FIELDS", "error_reply"]

log = logging.getLogger("controller_service")

#: The fields each control-plane request may carry; any other is refused (bad_field).
REQUEST_FIELDS = {
    "open": frozenset({"op", "version", "controller", "robot", "h", "timing", "period", "group"}),
    "open_group": frozenset({"op", "version"}),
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
    ``_slots``, ``_lock``) and methods (``_new_session``, ``_forget``, ``_close_session``).
    """

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            reply = self.handle_control(payload.to_bytes() if payload is not None else b"")
        except Exception as exc:   # never leave a query unanswered
            log.exception("control handler failed")
            reply = error_reply("bad_request", f"internal error: {type(exc).__name__}: {exc}")
        query.reply(query.key_expr, json.dumps(reply))

    def handle_control(self, payload: bytes) -> dict:
        """Answer one control-plane document (``payload``: UTF-8 JSON) with a reply document."""
        try:
            request = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            # ValueError covers JSONDecodeError and integers beyond Python's digit limit;
            # RecursionError, documents nested deeper than the decoder's recursion limit.
            return error_reply("bad_request", f"not a JSON document: {type(exc).__name__}: {exc}")
        if not isinstance(request, dict):
            return error_reply("bad_request", f"expected a JSON object, got {type(request).__name__}")
        op = request.get("op")
        handlers = {"open": self._open, "open_group": self._open_group, "close": self._close, "list": self._list,
                    "health": self._health}
        handler = handlers.get(op) if isinstance(op, str) else None   # a list or object op is unhashable
        if handler is None:
            return error_reply("bad_request", f"got {op!r}, expected one of {', '.join(handlers)}", "op")
        if self._closed:
            return error_reply("bad_request", "the service is shutting down")
        try:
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
            hint = (f"; version {version} is no longer served: version 3 drops client, uses the reply's slot "
                    "keys, declares the liveliness token on keys.client after the reply, and seals every "
                    "record with AES-256-GCM under the session id's key (docs/protocol.md §1, §5.4)"
                    ) if version in (1, 2) else ""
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
        group = self._group_of(request.get("group"), timing)
        kind = controller.get("kind")
        law, _ = build_law(kind, controller.get("gains"), request.get("robot"), request.get("h", 1e-3), self.laws)

        def make(sid: str, slot: int, keys: SessionKeys) -> ControlSession:
            if timing == "realtime":
                return RealtimeSession(self._zenoh, sid, slot, keys, law, kind, period=float(period))
            return LockstepSession(self._zenoh, sid, slot, keys, law, kind, group=group)

        control_session = self._new_session(make)
        sid, slot, keys = control_session.sid, control_session.slot, control_session.keys
        log.info("session opened session=%s slot=%d kind=%s timing=%s%s open_sessions=%d", control_session.tag,
                 slot, kind, timing, f" period={period}" if timing == "realtime" else "", len(self._sessions))
        reply = {"ok": True, "session": sid, "slot": slot, "keys": keys._asdict(), "version": PROTOCOL_VERSION}
        if timing == "realtime":   # what the session's tick thread actually got (docs/realtime.md)
            reply["realtime"] = self.realtime_report(getattr(control_session, "tick_thread_id", None))
        return reply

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
        return {"ok": True, "sessions": sessions}

    def _health(self, request: dict) -> dict:
        sessions = {session_tag(sid): s.report() for sid, s in list(self._sessions.items())}
        return {"ok": True, "service": self.service_id, "uptime_s": time.monotonic() - self._started,
                "open_sessions": len(sessions), "laws": list(self.laws), "low_latency": self.low_latency,
                "sessions": sessions, "realtime": self.realtime_report()}
