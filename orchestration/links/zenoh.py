"""One session of the controller service over Zenoh, following ``docs/protocol.md``.

A lockstep :meth:`ZenohLink.step` is on the hot path (thousands per second), so it waits for
its command with a blocking ``recv()`` on a Zenoh channel handler: of the primitives measured
(``threading.Event``, ``threading.Lock`` or ``queue.SimpleQueue`` fed by a callback, channel
``recv()`` or a ``try_recv()`` spin) ``recv()`` wakes up fastest, because the Zenoh thread
hands the sample straight to the waiting thread instead of through a Python callback thread.
It is a ring channel, which never blocks the Zenoh thread that feeds it. ``recv()`` has no
timeout, so a watchdog thread wakes the waiter with a session-local empty sample on the
command key when the step timeout passes; the liveliness and error callbacks do the same.

Every record is sealed and opened with the session's key (``protocol.SessionCipher``, the same
code the service uses): a command or error document that does not open is not the service's
and is ignored; a plaintext document (``unknown_session`` on a slot whose session ended) is
only advisory: it is kept in :attr:`ZenohLink.advisories` and named when the step times out.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

from controller_service.checkpoints import (b64decode, b64encode, decode_checkpoint_record, replay_digest,
                                            seal_proof)
from controller_service.protocol import (FLAG_RESET, FRAME_MAX_ENTRIES, KEY_PREFIX, PROTOCOL_VERSION,
                                         SEALED_COMMAND_SIZE, Command, InstanceKeys, ProtocolError, SealError,
                                         ServiceKeys, SessionCipher, SessionKeys, decode_command, decode_frame,
                                         encode_frame, encode_measurement)
from controller_service.pacing import AwakeTime, sleep_until_ns
from controller_service.realtime import start_thread
from controller_service.robot import RobotGeometry

from .base import ControllerLink, ControllerLost, ControllerTimeout, LinkError, check_timing, error_from_document
from .failover import Failover, Journal, PoolView

if TYPE_CHECKING:
    import zenoh

__all__ = ["ZenohLink", "ZenohLockstepGroup", "open_zenoh_session", "REALTIME_RING", "DEFAULT_FAILOVER_AFTER",
           "STALE_ARMING", "WARMUP_PERIODS", "WARMUP_K"]

log = logging.getLogger("orchestration.links")

#: Capacity of the real-time command ring (drained every loop step; only the newest counts).
REALTIME_RING = 64
#: Real time: no fresh command for this long (s) while measurements go out moves the session.
DEFAULT_FAILOVER_AFTER = 0.01
#: Real time: for this long (s) after the first command of its instance a late command does not
#: move the session: a run's processes (its CSV writer among them) and a new session warm up
#: then. A vanished instance's token still moves it at once, and the watchdog still watches.
STALE_ARMING = 1.0
#: Real time: measurements sent at the period before a run's clock starts (:meth:`ZenohLink.warm_up`).
WARMUP_PERIODS = 20
#: Real time: the k of the first warm-up measurement; beyond any run's steps, so that a command
#: answering one is never taken for the answer to a step of the run (its k is ahead of every k sent).
WARMUP_K = 1 << 62
#: Python's thread switch interval (s) while a real-time session moves (sys.setswitchinterval).
FAILOVER_SWITCH_INTERVAL = 1e-4
#: Capacity of a real-time session's error-document ring (drained by every publish).
ERR_RING = 64



def _control(session: "zenoh.Session", service_keys: "ServiceKeys | InstanceKeys", request: dict,
             timeout: float) -> dict | None:
    """The reply to one control-plane document on a pool's or an instance's key, or None if none came in ``timeout``."""
    replies = session.get(service_keys.control, payload=json.dumps(request), timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise LinkError(f"malformed control-plane reply: {exc}", code="bad_request") from None
    return None


class _Channels(NamedTuple):
    """Real time: what publish() and latest() use of a session's slot, swapped as one when it moves."""

    put: Callable[[bytes], None]
    seal: Callable[[bytes], bytes]
    commands: Callable[[], Any]
    open_cmd: Callable[[bytes], bytes]
    errors: Callable[[], Any]
    open_err: Callable[[bytes], bytes]
    checkpoints: Callable[[], Any] | None
    open_ckpt: Callable[[bytes], bytes]


def _request(session: "zenoh.Session", service_keys: "ServiceKeys | InstanceKeys", request: dict,
             timeout: float) -> dict:
    reply = _control(session, service_keys, request, timeout)
    if reply is None:
        raise ControllerTimeout(f"no controller service answered on {service_keys.control} "
                                f"within {timeout:g} s", code="no_service")
    return reply


class ZenohLink(ControllerLink):
    """One session of a controller service pool over Zenoh, moved to another instance if its own dies.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session reaching the service; it may be shared by several links (and
        threads, one link per thread). The link never closes it.
    service_id : str, default "default"
        The pool (``--service-id`` of its instances).
    step_timeout : float, default 0.5
        Seconds :meth:`step` waits for its command before raising :class:`ControllerTimeout`
        (or failing over).
    open_timeout : float, default 5.0
        Seconds :meth:`open` (and a resume) waits for the control-plane reply.
    prefix : str
        Key prefix (``KEY_PREFIX``).
    group : ZenohLockstepGroup, optional
        Open the session into this group (on the group's instance): :meth:`send` hands the
        sealed measurement to the group, which puts the staged records of its links in frames
        (see its ``frame_size``), and :meth:`receive` takes the command from the frames that
        come back (docs/protocol.md §5.5). Lockstep only; every link of a group is used from one
        thread. Same numbers as without a group. A link that fails over leaves its group.
    checkpoint_every : int, default 0
        Ask the service for a checkpoint every this many steps (lockstep) or ticks (real time),
        so that the session can move to another instance of the pool when its own is lost
        (docs/protocol.md §4.7); 0: no checkpoints, no failover.
    failover_after : float, default 0.01
        Real time: fail over when no fresh command came for this long (s) while measurements
        went out (a stopped instance; a vanished one is noticed by its token at once); not in
        the first :data:`STALE_ARMING` s of commands from an instance. Counted over time the
        caller kept polling :meth:`latest`: after a gap of more than two periods between polls
        (the caller stalled) the count starts again.
    instance : str, optional
        Open on this instance of the pool instead of the least loaded (docs/protocol.md §4.1).

    Attributes
    ----------
    instance : str or None
        The instance serving the session now.
    failovers : list of Failover
        Every move of the session, in order.

    Notes
    -----
    Call :meth:`step` and :meth:`close` from the same thread.
    """

    def __init__(self, session: "zenoh.Session", service_id: str = "default", *, step_timeout: float = 0.5,
                 open_timeout: float = 5.0, prefix: str = KEY_PREFIX,
                 group: "ZenohLockstepGroup | None" = None, checkpoint_every: int = 0,
                 failover_after: float = DEFAULT_FAILOVER_AFTER, instance: str | None = None) -> None:
        import zenoh  # the in-process link must not need zenoh

        if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 0:
            raise ValueError(f"checkpoint_every: got {checkpoint_every!r}, expected an integer >= 0")
        self._group = group
        self._z = zenoh
        self._session = session
        self.service_keys = ServiceKeys(service_id, prefix)
        self.step_timeout = float(step_timeout)
        self.open_timeout = float(open_timeout)
        self.checkpoint_every = checkpoint_every
        self.failover_after = float(failover_after)
        self.sid: str | None = None
        self.slot: int | None = None
        self.keys: SessionKeys | None = None
        self.instance: str | None = None
        self.instance_keys: InstanceKeys | None = None
        self._pinned = instance
        self.failovers: list[Failover] = []
        #: why the session cannot fail over (the service's no_checkpoints), None if it can or was not asked
        self.no_failover: str | None = None
        self._pool: PoolView | None = None
        self._journal: Journal | None = None
        # the liveliness token on the slot's client key: the service ends the session when it vanishes
        self._client_token = None
        self._seal_meas = self._open_cmd = self._open_err = self._open_ckpt = None
        #: plaintext (unauthenticated) documents seen on the err key: advisory only, never raised
        self.advisories: collections.deque[dict] = collections.deque(maxlen=16)
        self.timing: str | None = None
        self._seq = 0
        self._sent_k = 0
        self._closed = False
        self._lost = False
        self._unresponsive = False
        self._errors: collections.deque[dict] = collections.deque(maxlen=256)
        self._latest: tuple[Command, int] | None = None
        self._meas_pub = None
        self._cmd_sub = None
        self._err_sub = None
        self._ckpt_sub = None
        self._ckpt_in: bytes | None = None   # the newest sealed checkpoint record, not yet taken (a Zenoh thread sets it)
        self._pending: bytes | None = None   # lockstep: the plaintext of the measurement awaiting its command
        self._recv = None
        #: the service's real-time privileges, from its open reply (None if it sent none)
        self.service_realtime: dict | None = None
        # perf_counter_ns() when the measurement now awaiting its command was sent, else 0; read by the watchdog.
        self._waiting_since = 0
        self._wake_pending = False
        self._receiving = False   # a thread is inside receive()'s recv(): close() lets it leave first
        self._watchdog: threading.Thread | None = None
        self._watchdog_stop = threading.Event()
        # real time: a failover under way on the mover thread (the loop goes on meanwhile), its outcome
        self._failing = False
        self._failed: LinkError | None = None
        self._mover: threading.Thread | None = None
        self._move_request = threading.Event()
        self._move: tuple | None = None
        self._rt: _Channels | None = None   # real time: the slot's channels, swapped as one by a move
        self._rt_lock = threading.Lock()
        self._seq_offset = 0   # real time: added to a resumed session's tick numbers (they start again)
        self._fresh_k = 0   # real time: the k last published when a new command came
        self._moved: Failover | None = None   # real time: a move done, whose gap latest() has yet to count
        self._steady_since = 0   # real time: perf_counter_ns() of the current instance's first command
        # real time: the instance's silence over the time latest() was polling; open() sets its
        # credit to two of the session's periods
        self._silence = AwakeTime(2_000_000)
        self._restart = False   # real time: the next publish() sets FLAG_RESET (after the warm-up)
        self._left: set[str] = set()   # instances this session moved away from: never taken back

    # -- control plane ------------------------------------------------------------------------

    def _control(self, request: dict, timeout: float) -> dict | None:
        keys = self.instance_keys if self.instance_keys is not None else self.service_keys
        return _control(self._session, keys, request, timeout)

    def request(self, request: dict, timeout: float | None = None, *, instance: str | None = None) -> dict:
        """Send a control-plane document and return its reply (``list``, ``health``, ``close``).

        To ``instance`` if given, else to the instance serving the session once it is open,
        else to the pool's key (the first instance to answer; only ``list`` and ``health`` are
        answered there).

        Raises
        ------
        ControllerTimeout
            If no service answered within ``timeout`` (default ``open_timeout``).
        """
        keys = (self.service_keys.instance(instance) if instance is not None
                else self.instance_keys if self.instance_keys is not None else self.service_keys)
        return _request(self._session, keys, request, self.open_timeout if timeout is None else timeout)

    def open(self, *, kind: str, gains: dict | None, geometry: RobotGeometry, h: float,
             timing: str = "lockstep", period: float | None = None) -> None:
        """Open a session on the least loaded instance of the pool (``period``: real-time tick period, default ``h``).

        Raises
        ------
        ControllerTimeout
            If no instance answered.
        LinkError
            If the instance refused the request (the message names the field).
        """
        if self.sid is not None or self._closed:
            raise LinkError("this link is already open or closed; use a new ZenohLink")
        check_timing(timing)
        request: dict[str, Any] = {
            "op": "open", "version": PROTOCOL_VERSION,
            "controller": {"kind": kind, "gains": gains},
            "robot": {"l": geometry.l, "delta": geometry.delta, "phi_max": geometry.phi_max},
            "h": h, "timing": timing,
        }
        if timing == "realtime":
            # the service ticks at the plant's rate unless told otherwise
            request["period"] = h if period is None else period
            self._silence = AwakeTime(int(2 * h * 1e9))   # a poll counts for at most two periods
        elif period is not None:
            request["period"] = period
        group = self._group
        if group is not None:
            if timing != "lockstep":
                raise LinkError(f"a group steps lockstep sessions only, got timing {timing!r}")
            request["group"] = group.sid
        if self.checkpoint_every:
            request["checkpoint_every"] = self.checkpoint_every
        self._pool = PoolView(self._session, self.service_keys, self._on_instance_gone)
        candidates = ([group.instance] if group is not None else [self._pinned] if self._pinned is not None
                      else self._pool.ranked(self.open_timeout))
        reply = None
        for instance in candidates:
            reply = _control(self._session, self.service_keys.instance(instance), request, self.open_timeout)
            if reply is not None:
                break
        if reply is None:
            raise ControllerTimeout(f"no controller service {self.service_keys.service_id!r} answered on "
                                    f"{self.service_keys.control} within {self.open_timeout:g} s", code="no_service")
        if not reply.get("ok"):
            raise error_from_document(reply.get("error"), "bad_request")
        self.sid = reply["session"]
        self.timing = timing
        if self.checkpoint_every:
            self._journal = Journal(self.checkpoint_every)
            if not reply.get("checkpoint_every"):
                self.no_failover = reply.get("no_checkpoints") or "the service sends no checkpoints"
                self._journal = None
                log.warning("this session cannot move to another instance of %r: %s", self.service_keys.service_id,
                            self.no_failover)
        self._rt = self._attach(reply["instance"], reply)
        log.info("session opened on instance %s of %r (slot %d)", self.instance, self.service_keys.service_id,
                 self.slot)

    def _attach(self, instance: str, reply: dict) -> "_Channels | None":
        """Take on the keys of an open or resume reply: cipher, token, subscribers, publisher.

        Real time: returns the slot's channels, for the caller to put in place (``self._rt``).
        """
        z, session = self._z, self._session
        self.instance = instance
        self.instance_keys = self.service_keys.instance(instance)
        self.slot = reply["slot"]
        self.keys = SessionKeys(**reply["keys"])
        cipher = SessionCipher(self.sid, self.keys)   # once per session: the hot path only calls it
        self._seal_meas = cipher.sealer("meas")
        self._open_cmd = cipher.opener("cmd")
        self._open_err = cipher.opener("err")
        self._open_ckpt = cipher.opener("ckpt")
        self.service_realtime = reply.get("realtime", self.service_realtime)
        if self._journal is not None and "checkpoint" in reply:
            header, blob = decode_checkpoint_record(self._open_ckpt(b64decode(reply["checkpoint"], "checkpoint")))
            self._journal.reset(header, blob)
        # on the slot, after the reply; gone with this process however it dies (docs/protocol.md §4.6)
        self._client_token = session.liveliness().declare_token(self.keys.client)
        if self.timing == "lockstep":   # an error document wakes the waiting step
            self._err_sub = session.declare_subscriber(self.keys.err, self._on_error)
            if self._journal is not None:
                self._ckpt_sub = session.declare_subscriber(self.keys.ckpt, self._on_checkpoint)
        else:
            # Rings, drained by publish(): a callback subscriber starts a thread, and under mlockall
            # a new thread's locked stack takes milliseconds while the plant waits for the move.
            self._err_sub = session.declare_subscriber(self.keys.err, z.handlers.RingChannel(ERR_RING))
            if self._journal is not None:
                self._ckpt_sub = session.declare_subscriber(self.keys.ckpt, z.handlers.RingChannel(4))
        group = self._group
        if group is not None:
            self._recv = group.next_record   # commands come in the group's frames
        elif self.timing == "lockstep":
            # A ring channel never blocks the Zenoh thread feeding it (a FIFO does when full).
            self._cmd_sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(256))
            self._recv = self._cmd_sub.recv
        else:
            # Drained by latest() on the loop's thread: no Python callback thread competes with
            # the loop for the GIL, and a loop that stalled finds the commands that came meanwhile.
            self._cmd_sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(REALTIME_RING))
        if self.timing == "realtime" and self._journal is not None and self._mover is None:
            self._mover = threading.Thread(target=self._mover_loop, name=f"link-mover-{self.sid[:8]}", daemon=True)
            start_thread(self._mover)
        if self.timing == "lockstep" and self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, name=f"link-watchdog-{self.sid[:8]}",
                                              daemon=True)
            self._watchdog.start()
        if group is None:   # a group's links put their measurements in its frames
            self._meas_pub = session.declare_publisher(self.keys.meas, express=True,
                                                       priority=z.Priority.REAL_TIME,
                                                       congestion_control=z.CongestionControl.BLOCK)
        self._lost = False
        self._unresponsive = False
        if self.timing != "realtime":
            return None
        return _Channels(self._meas_pub.put, self._seal_meas, self._cmd_sub.try_recv, self._open_cmd,
                         self._err_sub.try_recv, self._open_err,
                         self._ckpt_sub.try_recv if self._ckpt_sub is not None else None, self._open_ckpt)

    def _entities(self) -> tuple:
        """The lost instance's token, subscribers and publisher, for :meth:`_detach` once the session moved."""
        return (self._client_token, self._meas_pub, self._cmd_sub, self._err_sub, self._ckpt_sub)

    def _detach(self, entities: tuple) -> None:
        """Let go of the lost instance's session (:meth:`_entities`); no close request.

        After the new instance answered: undeclaring takes Zenoh round trips the move need not wait for.
        """
        for entity in entities:
            if entity is not None:
                try:
                    entity.undeclare()
                except self._z.ZError:
                    pass   # the Zenoh session was closed first: already undeclared

    # -- wake-ups -----------------------------------------------------------------------------

    def _wake(self, *, closing: bool = False) -> None:
        """Wake a step() blocked in recv(): an empty sample, delivered to this session only.

        Only while a step waits, and at most once per step, so a flood of error documents
        cannot fill the channel with wake-ups. ``closing``: close() wakes after marking the
        link closed, so the woken step cannot miss it.
        """
        if self._group is not None:
            if self._waiting_since and (closing or not self._closed):
                self._group.wake()
            return
        if (self._waiting_since and not self._wake_pending and self.timing == "lockstep"
                and (closing or not self._closed)):
            self._wake_pending = True
            try:
                self._session.put(self.keys.cmd, b"", allowed_destination=self._z.Locality.SESSION_LOCAL)
            except self._z.ZError:
                pass   # the Zenoh session is closing; nobody is left to wake

    def _on_instance_gone(self, instance: str) -> None:
        if instance == self.instance:
            self._lost = True
            self._wake()

    def _on_checkpoint(self, sample: "zenoh.Sample") -> None:
        self._ckpt_in = sample.payload.to_bytes()   # taken on the link's own thread (_take_checkpoint)

    def _take_checkpoint(self, payload: bytes, open_ckpt: Callable[[bytes], bytes]) -> None:
        try:
            header, blob = decode_checkpoint_record(open_ckpt(payload))
        except (SealError, ProtocolError):
            return   # not the service's (an old slot's, a stranger's): nothing to keep
        self._journal.checkpoint(header, blob)

    def _on_error(self, sample: "zenoh.Sample") -> None:
        self._error_document(sample.payload.to_bytes(), self._open_err)

    def _error_document(self, payload: bytes, open_err: Callable[[bytes], bytes]) -> None:
        try:
            text = open_err(payload)
        except SealError:
            # Not sealed with this session's key: anyone on the subject may have put it. The
            # service's own unknown_session on an ended session's slot is plaintext, and advisory.
            try:
                doc = json.loads(payload)
            except (UnicodeDecodeError, json.JSONDecodeError):
                return
            if isinstance(doc, dict):
                self.advisories.append(doc)
            return
        try:
            doc = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError):
            doc = {"code": "bad_request", "message": "malformed error document from the service"}
        if not isinstance(doc, dict):
            doc = {"code": "bad_request", "message": f"malformed error document: {doc!r}"}
        self._errors.append(doc)
        self._wake()

    def _watch(self) -> None:
        interval = min(0.1, max(0.01, self.step_timeout / 10))
        timeout_ns = int(self.step_timeout * 1e9)
        stop = self._watchdog_stop
        woken_for = 0
        while not stop.wait(interval):
            since = self._waiting_since
            if since and since != woken_for and time.perf_counter_ns() - since >= timeout_ns:
                woken_for = since
                self._wake()

    def _lost_error(self) -> ControllerLost:
        return ControllerLost(f"controller service {self.service_keys.service_id!r} instance {self.instance!r} is gone "
                              f"(liveliness token {self.instance_keys.alive} vanished)", code="lost")

    def _raise_pending(self, seq: int | None) -> None:
        """Raise for a lost instance, or for an error document about measurement ``seq``.

        With ``seq`` None (real time) any pending error document raises. In lockstep only the
        current step's does: others are about earlier, abandoned steps or about records this
        link did not send, and must not fail a healthy step.
        """
        if self._lost:
            raise self._lost_error()
        while self._errors:
            doc = self._errors.popleft()
            if seq is None or doc.get("seq") == seq:
                raise error_from_document(doc, "bad_request")

    # -- failover (docs/protocol.md §4.7) ----------------------------------------------------------

    @property
    def can_fail_over(self) -> bool:
        """True if the session has what a resume needs (a checkpoint and every measurement since)."""
        return self._journal is not None and self._journal.ready and not self._closed

    def _standby(self) -> list[str]:
        """The living instances the session could move to: not its own, none it left."""
        return self._pool.standby(self._left | {self.instance})

    def _resume(self, replay: list[bytes], reason: str) -> tuple[dict, list[str]]:
        """Resume the session on another living instance; its reply, and the refusals of those that would not.

        Raises
        ------
        ControllerLost
            If no instance took it (none left, none answered, or every one refused).
        """
        source = self.instance
        journal = self._journal
        header, blob = journal.header, journal.blob
        checkpoint = b64encode(blob)
        refusals = []
        candidates = self._standby()
        self._left.add(source)
        for instance in candidates:
            keys = self.service_keys.instance(instance)
            proof = seal_proof(self.sid, keys.control, blob, replay)
            reply = _control(self._session, keys, {"op": "resume", "version": PROTOCOL_VERSION,
                                                   "checkpoint": checkpoint, "proof": b64encode(proof)},
                             self.open_timeout)
            if reply is None:
                refusals.append(f"{instance}: no answer within {self.open_timeout:g} s")
                continue
            if not reply.get("ok"):
                error = reply.get("error") or {}
                refusals.append(f"{instance}: {error.get('code')}: {error.get('message')}")
                continue
            return reply, refusals
        tried = "; ".join(refusals) if refusals else "no other instance is alive"
        raise ControllerLost(f"controller service {self.service_keys.service_id!r}: instance {source!r} is lost "
                             f"({reason}) and no instance of the pool took the session from checkpoint "
                             f"{header.number} ({tried})", code="lost")

    def _fail_over_lockstep(self, failure: LinkError) -> tuple[float, float, tuple]:
        """Move the session and return the command of the step that was waiting (lockstep)."""
        started = time.perf_counter_ns()
        source = self.instance
        journal = self._journal
        entries = list(journal.entries)
        replay = [measurement for _, measurement, _ in entries] + [self._pending]
        try:
            reply, _ = self._resume(replay, failure.code or "lost")
        except ControllerLost as exc:
            raise exc from failure
        old, old_slot, group = self._entities(), self.slot, self._group
        self._group = None   # a moved session steps on its own keys
        self._errors.clear()
        self._attach(reply["instance"], reply)
        self._detach(old)
        if group is not None:
            group.forget(old_slot)
        command = decode_command(self._open_cmd(b64decode(reply["command"], "command")))
        matches = reply.get("replay_sha256") == replay_digest(command for _, _, command in entries)
        if not matches:
            log.warning("after the move to instance %s the replayed commands differ from those instance %s sent: "
                        "this run is no longer the one an unfaulted run would be", self.instance, source)
        self.failovers.append(Failover(k=self._sent_k, source=source, target=self.instance, reason=failure.code or "lost",
                                       replayed=len(replay), wall_ms=(time.perf_counter_ns() - started) / 1e6,
                                       replay_matches=matches))
        log.warning("session moved from instance %s to %s at k=%d (%s; %d measurements replayed)", source,
                    self.instance, self._sent_k, failure.code, len(replay))
        return command.v[0], command.v[1], command.diagnostics

    def _start_realtime_failover(self, reason: str) -> None:
        """Move the session on the mover thread: the loop goes on (on_stale decides what the plant gets)."""
        self._failing = True
        self._move = ([measurement for _, measurement, _ in list(self._journal.entries)], reason,
                      time.perf_counter_ns(), self._sent_k)
        self._move_request.set()

    def _mover_loop(self) -> None:
        """The real-time mover thread, started at the open: no thread is started while a move is due."""
        while True:
            self._move_request.wait()
            self._move_request.clear()
            if self._closed:
                return
            if self._move is not None:
                self._move_now(*self._move)

    def _move_now(self, replay: list[bytes], reason: str, started: int, k: int) -> None:
        source = self.instance
        # The loop thread spins before each deadline holding the GIL; each time this thread needs
        # it back (after every Zenoh call) it would wait for the loop's next sleep. A short switch
        # interval while the move lasts hands it over within 0.1 ms.
        interval = sys.getswitchinterval()
        sys.setswitchinterval(FAILOVER_SWITCH_INTERVAL)
        old = None
        try:
            reply, _ = self._resume(replay, reason)
            old = self._entities()
            self._errors.clear()
            channels = self._attach(reply["instance"], reply)
            command = None
            if "command" in reply:
                command = decode_command(channels.open_cmd(b64decode(reply["command"], "command")))
            moved = Failover(k=k, source=source, target=self.instance, reason=reason, replayed=len(replay),
                             wall_ms=(time.perf_counter_ns() - started) / 1e6)
            with self._rt_lock:   # make before break: the loop takes the old instance's commands until here
                self._rt = channels
                self._steady_since = 0   # the new instance's session starts warm-up
                last = self._latest[0].seq if self._latest is not None else 0
                self._seq_offset = (last + 1) & 0xFFFFFFFF
                if command is not None:   # fresh: the answer to the newest replayed measurement
                    self._latest = (command._replace(seq=self._seq_offset), time.perf_counter_ns())
                    self._silence.reset()
                    self._seq_offset = (self._seq_offset + 1) & 0xFFFFFFFF
                    self._moved = moved
                self.failovers.append(moved)
                self._failing = False
            log.warning("session moved from instance %s to %s at k=%d (%s; %d measurements replayed)", source,
                        self.instance, k, reason, len(replay))
        except LinkError as exc:
            self._failed = exc
        except Exception as exc:   # reported by the loop's next publish()
            self._failed = LinkError(f"the failover failed: {type(exc).__name__}: {exc}", code="lost")
        finally:
            sys.setswitchinterval(interval)
            self._move = None
            self._failing = False
        if old is not None:   # after the switch: undeclaring takes round trips nobody need wait for
            self._detach(old)

    # -- data plane ---------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._group is not None:
            raise LinkError("a link of a group is lockstep: publish() is for real time")
        if self._closed or self.sid is None:
            raise LinkError("the link is not open")

    overlaps_steps = True

    def step(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> tuple[float, float, tuple]:
        self.send(k, q, ref, reset=reset)
        return self.receive()

    def send(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> None:
        """Put measurement k and return at once; :meth:`receive` waits for its command."""
        if self._recv is None or self._closed:
            raise LinkError("the link is not open for lockstep")
        if self._ckpt_in is not None:
            payload, self._ckpt_in = self._ckpt_in, None
            self._take_checkpoint(payload, self._open_ckpt)
        seq = self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._sent_k = k
        self._wake_pending = False
        self._waiting_since = time.perf_counter_ns()   # the watchdog's step timeout counts from here
        plaintext = self._pending = encode_measurement(seq, k, q, ref, FLAG_RESET if reset else 0)
        if self._lost:   # lost before this step: receive() moves the session or raises
            return
        record = self._seal_meas(plaintext)
        if self._group is not None:
            self._group.stage(self.slot, record)
        else:
            self._meas_pub.put(record)

    def receive(self) -> tuple[float, float, tuple]:
        """The command for the measurement :meth:`send` put last (v1, v2, diagnostics).

        If the instance is lost (its token vanished) or the step times out and the session can
        fail over, it moves to another instance of the pool, which answers this step.

        Raises
        ------
        ControllerTimeout
            If it did not come within ``step_timeout`` of the send (and no other instance took the session).
        ControllerLost, LinkError
            For an instance that vanished and no other that took the session, an error document
            about this measurement, or a link closed meanwhile.
        """
        try:
            return self._receive()
        except (ControllerLost, ControllerTimeout) as exc:
            if not self.can_fail_over or (isinstance(exc, ControllerTimeout) and not self._standby()):
                raise
            try:
                return self._fail_over_lockstep(exc)
            finally:
                self._waiting_since = 0

    def _receive(self) -> tuple[float, float, tuple]:
        started = self._waiting_since
        if not started:
            raise LinkError("receive() without a measurement sent")
        seq, recv, open_cmd = self._seq, self._recv, self._open_cmd
        grouped = self._group is not None   # recv is then the group's next_record
        journal = self._journal
        self._receiving = True
        try:
            while True:
                if self._lost:
                    raise self._lost_error()
                # a link of a group: its command from the group's frames (None: woken, or not yet in)
                payload = recv(self) if grouped else recv().payload.to_bytes()
                if payload is not None and len(payload) == SEALED_COMMAND_SIZE:
                    try:
                        plaintext = open_cmd(payload)
                        command = decode_command(plaintext)
                    except (SealError, ProtocolError):
                        continue   # not a command of this session's
                    if command.seq == seq:
                        if journal is not None:
                            journal.append(seq, self._pending, plaintext)
                        return command.v[0], command.v[1], command.diagnostics
                    continue   # a stale command of an earlier, timed-out step
                # An empty sample is a wake-up: find out why.
                self._wake_pending = False
                self._raise_pending(seq)
                if self._closed:
                    raise LinkError("the link was closed while waiting")
                if time.perf_counter_ns() - started >= self.step_timeout * 1e9:
                    self._unresponsive = True
                    raise ControllerTimeout(f"no command for seq {seq} (k={self._sent_k}) within "
                                            f"{self.step_timeout:g} s from service "
                                            f"{self.service_keys.service_id!r} instance {self.instance!r}"
                                            f"{self._advisory_note()}", code="timeout", seq=seq)
        finally:
            self._waiting_since = 0
            self._receiving = False

    def publish(self, k: int, q: tuple, ref: tuple) -> None:
        """Send a measurement without waiting; raises pending errors of earlier ones.

        While the session moves to another instance the measurement is kept (replayed if the
        move needs it) and still sent to the old instance unless it is gone: one that was only
        slow goes on serving until the new one has taken over.

        Raises
        ------
        ControllerLost
            If the instance vanished and no other instance took the session.
        LinkError
            For an error document the service sent since the last call.
        """
        self._check_open()
        if self._failed is not None:
            raise self._failed
        seq = self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._sent_k = k
        flags = 0
        if self._restart:   # the run's first measurement after the warm-up: the law starts afresh
            self._restart, flags = False, FLAG_RESET
        plaintext = encode_measurement(seq, k, q, ref, flags)
        with self._rt_lock:   # a move swaps the channels under it, and then undeclares the old ones
            rt = self._rt
            if flags:   # the warm-up's commands answer no step of the run
                self._latest, self._steady_since, self._fresh_k = None, 0, k
            while (sample := rt.errors()) is not None:
                self._error_document(sample.payload.to_bytes(), rt.open_err)
            journal = self._journal
            if journal is not None:
                if not self._failing and rt.checkpoints is not None:
                    newest = None
                    while (sample := rt.checkpoints()) is not None:
                        newest = sample
                    if newest is not None:
                        self._take_checkpoint(newest.payload.to_bytes(), rt.open_ckpt)
                journal.append(seq, plaintext)
            if self._lost:
                if self._failing:
                    return
                if not self.can_fail_over or not self._standby():
                    raise self._lost_error()
                self._start_realtime_failover("lost")
                return
            self._raise_pending(None)
            rt.put(rt.seal(plaintext))

    @property
    def warmup_periods(self) -> int:
        return WARMUP_PERIODS if self.timing == "realtime" else 0

    def warm_up(self, q: tuple, ref: tuple, start_ns: int, period_ns: int, spin_ns: int) -> None:
        """Real time, before the run's clock starts at ``start_ns``: measurements at the period until then.

        Up to :data:`WARMUP_PERIODS` measurements of ``q`` and ``ref``, with k from
        :data:`WARMUP_K` on, on the run's grid before ``start_ns``; their commands are drained
        and never returned. The next :meth:`publish` (the run's k = 0) sets ``FLAG_RESET``, so
        the law starts from its initial state as if nothing came before, and its first command
        comes at the run's first steps as every later one does (on a machine whose idle CPUs
        halt, the first exchanges after idling otherwise come several periods late, at random).
        """
        self._check_open()
        periods = min(WARMUP_PERIODS, max(0, (start_ns - time.perf_counter_ns()) // period_ns - 1))
        for j in range(periods):
            sleep_until_ns(start_ns - (periods - j) * period_ns, spin_ns)
            self.publish(WARMUP_K + j, q, ref)
            self.latest()
        self._restart = periods > 0
        with self._rt_lock:
            self._latest = None

    def latest(self) -> tuple[Command, int] | None:
        """The freshest command and when this link first saw it (``time.perf_counter_ns()``).

        Drains the command ring: the receive time is the drain's, at most one loop period
        after the command's arrival. With checkpoints, a command older than ``failover_after``
        (while measurements go out) moves the session to another instance, on the mover
        thread; meanwhile the old instance's commands are still taken if it sends any, and the
        last one is returned, ageing.
        """
        if self._rt is None:
            return self._latest
        with self._rt_lock:
            rt, silence = self._rt, self._silence
            moved = self._moved
            if moved is not None:   # the resume reply's command is the first fresh one
                self._moved = None
                moved.gap_steps = max(0, self._sent_k - self._fresh_k - 1)
                self._fresh_k = self._sent_k
            samples = []
            while (sample := rt.commands()) is not None:
                samples.append(sample)
            for sample in reversed(samples):   # the newest that opens: a forged one must not hide it
                try:
                    command = decode_command(rt.open_cmd(sample.payload.to_bytes()))
                except (SealError, ProtocolError):
                    continue   # not a command of this session's: nothing the service sent
                if command.k > self._sent_k:
                    continue   # ahead of every measurement sent: an answer to the warm-up's
                if self._seq_offset:
                    command = command._replace(seq=(command.seq + self._seq_offset) & 0xFFFFFFFF)
                now = time.perf_counter_ns()
                self._latest = (command, now)
                self._fresh_k = self._sent_k
                if not self._steady_since:
                    self._steady_since = now
                silence.tick(now)
                silence.reset()
                break
            else:
                # The instance is judged over time this process was polling: each poll adds the
                # time since the one before, at most two periods, so a stall of this process (or
                # the machine), when nothing could be received, is not the instance's silence.
                now = time.perf_counter_ns()
                silent_ns = silence.tick(now)
                if (self._latest is not None and not self._failing and self.can_fail_over
                        and silent_ns > self.failover_after * 1e9
                        and now - self._steady_since > STALE_ARMING * 1e9 and self._standby()):
                    self._start_realtime_failover("stale")
        return self._latest

    def served(self) -> dict:
        """What metrics.json's ``service`` block adds for this session: which instances served it.

        ``instance``: the one it was opened on; ``served_by``: every one in order;
        ``checkpoint_every``: the interval asked for (0: none); ``no_failover``: why the session
        could not have moved (the service's reason), when it could not.
        """
        served_by = [failover.source for failover in self.failovers] + [self.instance]
        doc = {"instance": served_by[0], "served_by": served_by, "checkpoint_every": self.checkpoint_every}
        if self.no_failover is not None:
            doc["no_failover"] = self.no_failover
        return doc

    def _advisory_note(self) -> str:
        """What the last unauthenticated document said, for a timeout message (it may be forged)."""
        if not self.advisories:
            return ""
        doc = self.advisories[-1]
        return f"; an unauthenticated document on the err key says {doc.get('code')!r}: {doc.get('message')!r}"

    @property
    def lost(self) -> bool:
        """True once the serving instance's liveliness token vanished (until the session moved)."""
        return self._lost

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake(closing=True)   # a step blocked in another thread gets out and finds the link closed
        self._watchdog_stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
        if self._mover is not None:
            self._move_request.set()
            self._mover.join(timeout=self.open_timeout + 1.0)
        # a service that let a step time out would let the close request time out too
        if self.sid is not None and not self._lost and not self._unresponsive and not self._session.is_closed():
            try:
                self._control({"op": "close", "session": self.sid}, timeout=0.5)
            except (LinkError, self._z.ZError):
                pass   # best effort: the service forgets sessions on shutdown anyway
        # Undeclaring the subscriber while that step is still inside its recv() would raise
        # "Already borrowed": let it leave first (it was woken above).
        deadline = time.monotonic() + 1.0
        while self._receiving and time.monotonic() < deadline:
            time.sleep(0.001)
        for entity in (self._meas_pub, self._cmd_sub, self._err_sub, self._ckpt_sub):
            if entity is not None:
                try:
                    entity.undeclare()
                except self._z.ZError:
                    pass   # the Zenoh session was closed first: already undeclared
        self._meas_pub = self._cmd_sub = self._err_sub = self._ckpt_sub = None
        self._recv = None
        if self._pool is not None:
            self._pool.close()
        if self._group is not None and self.slot is not None:
            self._group.forget(self.slot)
        self._undeclare_token()   # after the close request: else the service closes it as client_gone

    def _undeclare_token(self) -> None:
        token, self._client_token = self._client_token, None
        if token is not None:
            try:
                token.undeclare()
            except self._z.ZError:
                pass   # the Zenoh session was closed first: the token is gone with it


class ZenohLockstepGroup:
    """Lockstep links to one service, stepped by one thread: their records in frames each way.

    ``wmr-cosim reproduce`` steps six sessions on one thread (``master.run_lockstep_together``):
    each step, every link sends, then every link waits. As a group, the sends only stage their
    sealed records, which go in a frame on the group's meas key once ``frame_size`` are staged
    or a link waits; the service answers each frame with one frame of commands on the group's
    cmd key, which the waits share out (docs/protocol.md §5.5). Zenoh's cost per message,
    which dominates a lockstep round trip, is paid once per frame instead of once per link. Each record is sealed by its own
    session and handled by the service as if it came on the session's own key; errors still
    come on each session's err key. The numbers are those of the same links without a group.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session reaching the service (the group never closes it).
    service_id : str, default "default"
        The service instance.
    step_timeout, open_timeout, checkpoint_every
        Of the links :meth:`link` makes (as :class:`ZenohLink`); ``open_timeout`` also bounds
        the group's own open. A link that fails over leaves the group.
    frame_size : int, optional
        Put a frame as soon as this many records are staged (else when a link waits). Default:
        half the group's links, rounded up: two frames a round, so the service computes one
        while this thread steps the plants of the other (the reproduction was fastest so, against
        one and three frames a round).
    prefix : str
        Key prefix (``KEY_PREFIX``).

    Raises
    ------
    LinkError
        From :meth:`open`, with code ``bad_request`` if the service has no groups (it answers
        ``open_group`` as an unknown op): use the links without a group.

    Examples
    --------
    >>> with ZenohLockstepGroup(session, "default") as group:   # doctest: +SKIP
    ...     links = [group.link() for _ in range(6)]
    """

    def __init__(self, session: "zenoh.Session", service_id: str = "default", *, step_timeout: float = 0.5,
                 open_timeout: float = 5.0, prefix: str = KEY_PREFIX, frame_size: int | None = None,
                 checkpoint_every: int = 0) -> None:
        import zenoh

        if frame_size is not None and (isinstance(frame_size, bool) or not isinstance(frame_size, int)
                                       or not 1 <= frame_size <= FRAME_MAX_ENTRIES):
            raise ValueError(f"frame_size: got {frame_size!r}, expected an integer in [1, {FRAME_MAX_ENTRIES}]")
        self._z = zenoh
        self.frame_size = frame_size
        self._frame_size = frame_size or FRAME_MAX_ENTRIES   # the default follows the links joined
        self._members = 0
        self._session = session
        self.service_keys = ServiceKeys(service_id, prefix)
        self.step_timeout = float(step_timeout)
        self.open_timeout = float(open_timeout)
        self.checkpoint_every = checkpoint_every
        self.sid: str | None = None
        self.slot: int | None = None
        self.keys: SessionKeys | None = None
        #: the instance the group (and every session of it) is on
        self.instance: str | None = None
        self._staged: list[tuple[int, bytes]] = []
        self._mailbox: dict[int, bytes] = {}   # slot -> its sealed command, from a frame, not yet taken
        self._wake_pending = False
        self._closed = False
        self._pub = self._sub = self._recv = self._token = None

    def open(self) -> "ZenohLockstepGroup":
        """Open the group on the service; returns self."""
        if self.sid is not None or self._closed:
            raise LinkError("this group is already open or closed; use a new ZenohLockstepGroup")
        with contextlib.closing(PoolView(self._session, self.service_keys)) as pool:
            ranked = pool.ranked(self.open_timeout)
        if not ranked:
            raise ControllerTimeout(f"no controller service {self.service_keys.service_id!r} answered on "
                                    f"{self.service_keys.control} within {self.open_timeout:g} s", code="no_service")
        self.instance = ranked[0]   # every link of the group opens on this instance
        reply = _request(self._session, self.service_keys.instance(self.instance),
                         {"op": "open_group", "version": PROTOCOL_VERSION}, self.open_timeout)
        if not reply.get("ok"):
            raise error_from_document(reply.get("error"), "bad_request")
        z, session = self._z, self._session
        self.sid, self.slot, self.keys = reply["session"], reply["slot"], SessionKeys(**reply["keys"])
        self._token = session.liveliness().declare_token(self.keys.client)
        self._sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(256))
        self._recv = self._sub.recv
        self._pub = session.declare_publisher(self.keys.meas, express=True, priority=z.Priority.REAL_TIME,
                                              congestion_control=z.CongestionControl.BLOCK)
        return self

    def link(self) -> ZenohLink:
        """A new link whose session :meth:`ZenohLink.open` opens into this group."""
        if self.sid is None or self._closed:
            raise LinkError("the group is not open")
        self._members += 1
        if self.frame_size is None:
            self._frame_size = min(FRAME_MAX_ENTRIES, (self._members + 1) // 2)
        return ZenohLink(self._session, self.service_keys.service_id, step_timeout=self.step_timeout,
                         open_timeout=self.open_timeout, prefix=self.service_keys.prefix, group=self,
                         checkpoint_every=self.checkpoint_every)

    # -- called by the group's links, on their one thread ----------------------------------------

    def stage(self, slot: int, record: bytes) -> None:
        """Keep a link's sealed measurement for the next frame."""
        self._staged.append((slot, record))
        if len(self._staged) >= self._frame_size:
            self.flush()

    def flush(self) -> None:
        """Put the staged records, one frame per ``FRAME_MAX_ENTRIES``."""
        staged = self._staged
        if staged and self._pub is not None:
            self._staged = []
            for at in range(0, len(staged), FRAME_MAX_ENTRIES):
                self._pub.put(encode_frame(staged[at:at + FRAME_MAX_ENTRIES]))

    def next_record(self, link: ZenohLink) -> bytes | None:
        """The next sealed command for ``link``'s slot, or None for the link to look why it has none.

        From a frame that came already; else, after putting the staged records, from the next
        frame, which waits. None at once if the link has something to raise (an error document,
        a lost service, a close), and past its step timeout unless its answer is among the frames
        that came: a wake-up meant for one link may be taken by another one's wait, so each
        looks before it waits.
        """
        record = self._mailbox.pop(link.slot, None)
        if record is not None:
            return record
        if any(slot == link.slot for slot, _ in self._staged):
            # Its record has not gone out yet (this thread was busy, e.g. ending another run):
            # the service cannot be late for it, so its wait starts now.
            self.flush()
            link._waiting_since = time.perf_counter_ns()
        if link._errors or link._lost or link._closed or self._closed:
            return None
        since = link._waiting_since
        if since and time.perf_counter_ns() - since >= link.step_timeout * 1e9:
            # frames that came while this thread was busy are answers, not a late service
            while (sample := self._sub.try_recv()) is not None:
                self._take_frame(sample.payload.to_bytes())
            return self._mailbox.pop(link.slot, None)
        self.flush()
        self._take_frame(self._recv().payload.to_bytes())
        return self._mailbox.pop(link.slot, None)

    def _take_frame(self, payload: bytes) -> None:
        """Put a frame's commands in the mailbox; an empty payload is a wake-up (:meth:`wake`)."""
        if not payload:
            self._wake_pending = False
            return
        try:
            entries = decode_frame(payload, SEALED_COMMAND_SIZE)
        except ProtocolError:
            return   # not the service's: it answers a frame with a frame
        mailbox = self._mailbox
        for slot, record in entries:
            mailbox[slot] = record

    def wake(self) -> None:
        """Wake the link waiting in :meth:`next_record` (at most one wake-up pending)."""
        if not self._wake_pending and self._sub is not None:
            self._wake_pending = True
            try:
                self._session.put(self.keys.cmd, b"", allowed_destination=self._z.Locality.SESSION_LOCAL)
            except self._z.ZError:
                pass   # the Zenoh session is closing; nobody is left to wake

    def forget(self, slot: int) -> None:
        """Drop what a closed link's slot has in the mailbox."""
        self._mailbox.pop(slot, None)

    # -- lifetime ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the group on the service (best effort) and undeclare its entities; idempotent.

        Close the links first: a link of a closed group can no longer step.
        """
        if self._closed:
            return
        self._closed = True
        if self.sid is not None and not self._session.is_closed():
            try:
                _control(self._session, self.service_keys.instance(self.instance), {"op": "close", "session": self.sid},
                         0.5)
            except (LinkError, self._z.ZError):
                pass   # best effort: the service closes it when the token goes
        for entity in (self._pub, self._sub, self._token):
            if entity is not None:
                try:
                    entity.undeclare()
                except self._z.ZError:
                    pass   # the Zenoh session was closed first
        self._pub = self._sub = self._recv = self._token = None

    def __enter__(self) -> "ZenohLockstepGroup":
        return self.open() if self.sid is None else self

    def __exit__(self, *exc_info) -> None:
        self.close()


def open_zenoh_session(config: "zenoh.Config") -> "zenoh.Session":
    """Open a Zenoh session (so callers need not import zenoh)."""
    import zenoh

    return zenoh.open(config)
