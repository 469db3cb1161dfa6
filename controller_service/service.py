"""The controller service: control laws behind Zenoh, one session per plant driver.

``wmr-controller`` (or ``python -m controller_service``) opens a Zenoh session, declares

* a liveliness token on ``{prefix}/{id}/alive`` (clients watch it to notice a dead service),
* a liveliness subscriber on ``{prefix}/{id}/client/*``: a session ends when the token of the
  client that opened it vanishes, or after :data:`DEFAULT_IDLE_TIMEOUT` s without a record,
* a queryable on ``{prefix}/{id}/control`` answering JSON documents (open, close, list, health),
* per open session, a subscriber on that session's meas key (:meth:`ControlSession.start`),
* a catch-all subscriber on ``{prefix}/{id}/session/*/meas`` into a ring buffer, scanned every
  :data:`UNKNOWN_SCAN_PERIOD` s, that answers measurements for sessions that are not open,

and serves until SIGINT or SIGTERM. ``docs/protocol.md`` describes every document and byte.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import secrets
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

from .laws import LAWS, ControlLaw, LawSpecError, allowed_laws
from .protocol import (CLIENT_ID_CHARS, KEY_PREFIX, PROTOCOL_VERSION, ProtocolError, ServiceKeys, is_service_id,
                       session_tag)
from .realtime import RealtimePrivileges, add_realtime_arguments, observe, settings_from_args
from .session import (DEFAULT_PERIOD, TIMINGS, ControlSession, ErrorLogLimiter, LockstepSession,
                      RealtimeSession, build_law, peek_seq)
from .zenoh_config import ZenohConfigError, add_zenoh_arguments, config_from_args

__all__ = ["ControllerService", "build_parser", "main", "error_reply", "UNKNOWN_SCAN_PERIOD",
           "CLOSED_GRACE", "DEFAULT_IDLE_TIMEOUT", "IDLE_SCAN_PERIOD", "REQUEST_FIELDS"]

log = logging.getLogger("controller_service")

_PLAIN_CHUNK = re.compile(r"[^/*$?#]+")   # one key-expression chunk without wildcards
_ERR_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)

#: How often (s) the catch-all ring is scanned for measurements to sessions that are not open.
UNKNOWN_SCAN_PERIOD = 0.01
#: A session closed this recently (s) is not "unknown" yet: the ring still holds measurements
#: it handled before it closed. Measurements sent to it after close() in this window go unanswered.
CLOSED_GRACE = 0.5
#: Capacity of the catch-all ring: ~0.5 s of 8 sessions at full lockstep speed. A ring drops the
#: oldest sample when full (a FIFO would block the Zenoh thread feeding it).
UNKNOWN_RING = 16384
#: A session without a record on its meas key for this long (s) is closed: the orchestrator's
#: step timeout (0.5 s) plus a margin for a client that is slow but alive. ``--idle-timeout``.
DEFAULT_IDLE_TIMEOUT = 5.0
#: How often (s) sessions are checked against the idle timeout (by the scanner thread).
IDLE_SCAN_PERIOD = 0.1
#: How long (s) open waits for a client token it has not seen yet (declared just before the open).
CLIENT_TOKEN_WAIT = 1.0
#: The fields each control-plane request may carry; any other is refused (bad_field).
REQUEST_FIELDS = {
    "open": frozenset({"op", "version", "client", "controller", "robot", "h", "timing", "period"}),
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


class ControllerService:
    """The service's Zenoh entities and its sessions.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session; the service declares its entities on it and never closes it.
    service_id : str, default "default"
        Instance name used in every key.
    prefix : str
        Key prefix (``KEY_PREFIX``).
    laws : mapping of str to ControlLaw subclass, optional
        The only kinds an ``open`` may name (``laws.allowed_laws``); default the built-ins. Any
        other kind is refused with ``unknown_law`` and nothing is imported.
    idle_timeout : float, default DEFAULT_IDLE_TIMEOUT
        Seconds without a record on a session's meas key after which the session is closed.
    """

    def __init__(self, session: zenoh.Session, service_id: str = "default", *, prefix: str = KEY_PREFIX,
                 laws: Mapping[str, type[ControlLaw]] | None = None,
                 idle_timeout: float = DEFAULT_IDLE_TIMEOUT) -> None:
        if not (isinstance(idle_timeout, (int, float)) and math.isfinite(idle_timeout) and idle_timeout > 0):
            raise ValueError(f"idle_timeout: got {idle_timeout!r}, expected a number of seconds > 0")
        self.idle_timeout = float(idle_timeout)
        self._zenoh = session
        self.laws = dict(LAWS if laws is None else laws)
        self.service_id = service_id
        self.keys = ServiceKeys(service_id, prefix)
        self._sessions: dict[str, ControlSession] = {}
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._closed = False
        self._unknown_log = ErrorLogLimiter()
        self._meas_prefix_len = len(f"{prefix}/{service_id}/session/")
        self._recently_closed: dict[str, float] = {}   # sid -> time.monotonic() of its close
        self._alive_clients: set[str] = set()   # client ids whose liveliness token is declared
        #: set by main(): the --rt-priority/--cpu privileges the service asked for
        self.privileges: RealtimePrivileges | None = None
        # Every measurement also lands here, but nothing wakes for it: a thread scans the ring
        # every UNKNOWN_SCAN_PERIOD. Routing the data plane itself through this wildcard with a
        # Python callback (as before) cost 0.08-0.15 of the lockstep/ping-pong ratio;
        # docs/protocol.md §9.
        self._catch_all = session.declare_subscriber(f"{prefix}/{service_id}/session/*/meas",
                                                     zenoh.handlers.RingChannel(UNKNOWN_RING))
        self._stop_scan = threading.Event()
        self._scanner = threading.Thread(target=self._scan_loop, name="unknown-session-scan", daemon=True)
        self._scanner.start()
        # history: tokens declared before the service started count too
        self._client_tokens = session.liveliness().declare_subscriber(self.keys.clients, self._on_client_token,
                                                                      history=True)
        self._queryable = session.declare_queryable(self.keys.control, self._on_query)
        self._token = session.liveliness().declare_token(self.keys.alive)

    # -- data plane ---------------------------------------------------------------------------

    def _scan_loop(self) -> None:
        next_idle_check = time.monotonic() + IDLE_SCAN_PERIOD
        while not self._stop_scan.wait(UNKNOWN_SCAN_PERIOD):
            try:
                self.scan_unknown()
                if time.monotonic() >= next_idle_check:
                    next_idle_check = time.monotonic() + IDLE_SCAN_PERIOD
                    self.close_idle()
            except Exception:   # the scanner must not die: log and keep scanning
                log.exception("unknown-session scan failed")

    def close_idle(self) -> int:
        """Close every session idle for longer than ``idle_timeout``; returns how many."""
        timeout = self.idle_timeout
        with self._lock:
            idle = [s for s in self._sessions.values() if s.idle_s() > timeout]
            for control_session in idle:
                del self._sessions[control_session.sid]
        for control_session in idle:
            self._close_session(control_session, "idle")
        return len(idle)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        client = str(sample.key_expr).rpartition("/")[2]
        if sample.kind != zenoh.SampleKind.DELETE:
            with self._lock:
                self._alive_clients.add(client)
            return
        with self._lock:
            self._alive_clients.discard(client)
            gone = [s for s in self._sessions.values() if s.client == client]
            for control_session in gone:
                del self._sessions[control_session.sid]
        for control_session in gone:
            self._close_session(control_session, "client_gone")

    def _client_alive(self, client: str) -> bool:
        """Whether the token of ``client`` is declared: seen by the subscriber, or found by a get."""
        if client in self._alive_clients:
            return True
        # declared just before the open: its declaration may still be on its way to the subscriber
        key = self.keys.client(client)
        if not any(reply.ok is not None for reply in self._zenoh.liveliness().get(key, timeout=CLIENT_TOKEN_WAIT)):
            return False
        with self._lock:
            self._alive_clients.add(client)
        return True

    def scan_unknown(self) -> int:
        """Answer every measurement in the catch-all ring whose session is not open; returns how many.

        Called by the scanner thread only (a zenoh channel must not be read by two threads).
        """
        sessions = self._sessions
        recently_closed = self._recently_closed
        now = time.monotonic()
        for sid, closed_at in list(recently_closed.items()):
            if now - closed_at > CLOSED_GRACE:
                del recently_closed[sid]
        prefix_len = self._meas_prefix_len
        try_recv = self._catch_all.try_recv
        answered = 0
        while (sample := try_recv()) is not None:
            key = str(sample.key_expr)
            sid = key[prefix_len:-5]   # strip ".../session/" and "/meas"
            # A put on a wildcard key (.../session/*/meas, .../**) names no session: answering
            # it would put the error on a wildcard err key, into every client's session.
            if (sid not in sessions and sid not in recently_closed and _PLAIN_CHUNK.fullmatch(sid)
                    and key == self.keys.session(sid).meas):
                self._unknown_session(sid, sample.payload.to_bytes())
                answered += 1
        return answered

    def _unknown_session(self, sid: str, payload: bytes) -> None:
        doc: dict[str, Any] = {"code": "unknown_session", "message": f"no open session {session_tag(sid)}…",
                               "field": "session"}
        seq = peek_seq(payload)
        if seq is not None:
            doc["seq"] = seq
        if not self._closed:
            self._zenoh.put(self.keys.session(sid).err, json.dumps(doc), **_ERR_QOS)
        if self._unknown_log.should_log():
            log.warning("measurement for unknown session %s (error #%d)", session_tag(sid), self._unknown_log.count)

    # -- control plane ------------------------------------------------------------------------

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
        handlers = {"open": self._open, "close": self._close, "list": self._list, "health": self._health}
        handler = handlers.get(op) if isinstance(op, str) else None   # a list or object op is unhashable
        if handler is None:
            return error_reply("bad_request", f"got {op!r}, expected one of open, close, list, health", "op")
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

    def _open(self, request: dict) -> dict:
        version = request.get("version")
        if version != PROTOCOL_VERSION or isinstance(version, bool):
            hint = ("; version 1 is no longer served: declare a client liveliness token and send its id "
                    "as client (docs/protocol.md)") if version == 1 else ""
            raise ProtocolError("bad_version", f"got {version!r}, expected {PROTOCOL_VERSION}{hint}", "version")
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
        kind = controller.get("kind")
        law, _ = build_law(kind, controller.get("gains"), request.get("robot"), request.get("h", 1e-3), self.laws)
        client = request.get("client")
        if not isinstance(client, str) or not 1 <= len(client) <= 64 or not set(client) <= CLIENT_ID_CHARS:
            raise ProtocolError("bad_field", f"got {client!r}, expected the id of the client's liveliness token "
                                "(1-64 of A-Z a-z 0-9 - _)", "client")
        if not self._client_alive(client):
            raise ProtocolError("bad_field", f"no liveliness token on {self.keys.client(client)}: declare it "
                                "before open", "client")
        sid = secrets.token_hex(16)
        keys = self.keys.session(sid)
        if timing == "realtime":
            control_session: ControlSession = RealtimeSession(self._zenoh, sid, keys, law, kind, client=client,
                                                              period=float(period))
        else:
            control_session = LockstepSession(self._zenoh, sid, keys, law, kind, client=client)
        with self._lock:
            # the token may have vanished since the check: then the session must not outlive it
            registered = client in self._alive_clients
            if registered:
                self._sessions[sid] = control_session
        if not registered:
            control_session.close()
            raise ProtocolError("bad_field", f"the liveliness token on {self.keys.client(client)} vanished "
                                "during open", "client")
        control_session.start()   # before the reply: the client publishes once it has the keys
        log.info("session opened session=%s kind=%s timing=%s%s open_sessions=%d", control_session.tag, kind,
                 timing, f" period={period}" if timing == "realtime" else "", len(self._sessions))
        reply = {"ok": True, "session": sid, "keys": keys._asdict(), "version": PROTOCOL_VERSION}
        if timing == "realtime":   # what the session's tick thread actually got (docs/realtime.md)
            reply["realtime"] = self.realtime_report(getattr(control_session, "tick_thread_id", None))
        return reply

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
            control_session = self._sessions.pop(sid, None) if isinstance(sid, str) else None
        if control_session is None:
            # the tag only: replies end up in logs, and a full id is a capability
            named = f"{session_tag(sid)}…" if isinstance(sid, str) else repr(sid)
            raise ProtocolError("unknown_session", f"no open session {named}", "session")
        self._close_session(control_session, "client")
        return {"ok": True, "session": sid}

    def _close_session(self, control_session: ControlSession, reason: str) -> None:
        if reason != "idle":   # an idle session has no measurement of its own left in the ring
            self._recently_closed[control_session.sid] = time.monotonic()
        idle_s = control_session.idle_s()
        control_session.close()
        log.info("session closed session=%s reason=%s steps=%d errors=%d idle_s=%.3f", control_session.tag,
                 reason, control_session.steps, control_session.errors, idle_s)

    def _list(self, request: dict) -> dict:
        sessions = [{"tag": s.tag, "kind": s.kind, "timing": s.timing, "steps": s.steps,
                     "idle_s": s.idle_s()} for s in list(self._sessions.values())]
        return {"ok": True, "sessions": sessions}

    def _health(self, request: dict) -> dict:
        sessions = {session_tag(sid): s.report() for sid, s in list(self._sessions.items())}
        return {"ok": True, "service": self.service_id, "uptime_s": time.monotonic() - self._started,
                "open_sessions": len(sessions), "laws": list(self.laws), "sessions": sessions,
                "realtime": self.realtime_report()}

    # -- lifetime -----------------------------------------------------------------------------

    @property
    def open_sessions(self) -> int:
        return len(self._sessions)

    def close(self) -> None:
        """Close every session, then undeclare the service's entities; idempotent."""
        if self._closed:
            return
        self._closed = True
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for control_session in sessions:
            self._close_session(control_session, "shutdown")
        self._token.undeclare()
        self._queryable.undeclare()
        self._client_tokens.undeclare()
        self._stop_scan.set()
        if self._scanner is not threading.current_thread():
            self._scanner.join(timeout=2.0)
        self._catch_all.undeclare()

    def __enter__(self) -> "ControllerService":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _service_id(text: str) -> str:
    if not is_service_id(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a service id (letters, digits, '-', '_', '.')")
    return text


def _idle_timeout(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"got {text!r}, expected a number of seconds > 0")
    return value


def _listen_endpoints(conf: zenoh.Config) -> str:
    """The configured listen endpoints, comma-separated, for the ready line."""
    endpoints = conf.get_json("listen/endpoints")
    if isinstance(endpoints, str):
        try:
            endpoints = json.loads(endpoints)
        except json.JSONDecodeError:
            return endpoints
    if isinstance(endpoints, dict):   # per-mode form: {"peer": [...], "router": [...]}
        endpoints = [e for values in endpoints.values() for e in values]
    return ",".join(map(str, endpoints)) if isinstance(endpoints, list) else str(endpoints)


def build_parser() -> argparse.ArgumentParser:
    """The ``wmr-controller`` command line."""
    parser = argparse.ArgumentParser(prog="wmr-controller", description=__doc__.splitlines()[0])
    parser.add_argument("--id", type=_service_id, default="default", metavar="NAME",
                        help="service id used in every key (default: default)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="Python log level (default: INFO)")
    parser.add_argument("--idle-timeout", type=_idle_timeout, default=DEFAULT_IDLE_TIMEOUT, metavar="SECONDS",
                        help="close a session after this long without a measurement "
                             f"(default: {DEFAULT_IDLE_TIMEOUT:g})")
    parser.add_argument("--exit-on-stdin-eof", action="store_true",
                        help="shut down when standard input closes: a service embedded by a run dies with it")
    parser.add_argument("--ros2", action="store_true",
                        help="run a law as a ROS 2 node instead (see `wmr-controller --ros2 --help`)")
    laws = parser.add_argument_group("user control laws (docs/laws.md)")
    laws.add_argument("--allow-law", action="append", default=[], metavar="SPEC",
                      help="serve this law besides hc, fc, ftc: an import path package.module:ClassName or an "
                           "entry-point name of wmr_cosim.laws (repeatable); imported at startup")
    laws.add_argument("--law-path", action="append", default=[], type=_law_folder, metavar="DIR",
                      help="folder to import --allow-law modules from, before the Python path (repeatable)")
    add_zenoh_arguments(parser)
    add_realtime_arguments(parser)
    return parser


def _law_folder(text: str) -> str:
    if not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"got {text!r}, expected an existing folder")
    return text


def _stop_on_stdin_eof(stop: threading.Event) -> None:
    """Block on stdin until it closes (the parent exited, even by SIGKILL), then stop."""
    # os.read, not sys.stdin.buffer: a daemon thread blocked inside the buffered reader holds
    # its lock, and interpreter shutdown after SIGTERM would then abort on it.
    fd = sys.stdin.fileno()
    try:
        while os.read(fd, 4096):
            pass
    except OSError:
        pass   # a closed or broken stdin means the same: the parent is gone
    log.info("standard input closed (the parent process is gone), shutting down")
    stop.set()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the service until SIGINT or SIGTERM; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--ros2" in argv:   # a law as a ROS 2 node instead: controller_service/ros2/controller.py
        from .ros2.controller import main as ros2_main

        return ros2_main([a for a in argv if a != "--ros2"])
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        conf = config_from_args(args)
    except ZenohConfigError as exc:
        parser.error(str(exc))   # exits 2, naming the option
    try:
        laws = allowed_laws(args.allow_law, search_path=args.law_path)
    except LawSpecError as exc:
        parser.error(f"--allow-law: {exc}")   # exits 2 before anything is served
    zenoh.init_log_from_env_or("error")

    stop = threading.Event()

    def request_stop(signum: int, _frame: Any) -> None:
        log.info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    if args.exit_on_stdin_eof:
        threading.Thread(target=_stop_on_stdin_eof, args=(stop,), name="stdin-watch", daemon=True).start()
    # For the service's whole life; applied before the session opens, so Zenoh's threads
    # inherit it, and again once the service's own threads exist.
    privileges = RealtimePrivileges(settings_from_args(args), who="wmr-controller", hold_gc=False,
                                    restore=False).apply()
    try:
        zenoh_session = zenoh.open(conf)
    except zenoh.ZError as exc:
        log.error("cannot open the Zenoh session (check --listen/--connect/--config): %s", exc)
        return 1
    with zenoh_session:
        with ControllerService(zenoh_session, args.id, laws=laws, idle_timeout=args.idle_timeout) as service:
            if args.allow_law:
                log.info("user laws allowed: %s", ", ".join(args.allow_law))
            service.privileges = privileges.apply()
            if privileges.settings.enabled or privileges.settings.cpus:
                got = observe()
                log.info("real-time privileges: %s priority %d on CPUs %s, memory locked %d kB (threads: %s)",
                         got["policy"], got["priority"], got["cpus"], got["memory_locked_kb"], got["threads"])
            log.info("wmr-controller ready id=%s listen=%s idle_timeout=%g", args.id, _listen_endpoints(conf),
                     args.idle_timeout)
            # Waiting with a timeout keeps the main thread responsive to signals.
            while not stop.wait(0.2):
                pass
            log.info("closing %d session(s)", service.open_sessions)
    log.info("wmr-controller stopped id=%s", args.id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
