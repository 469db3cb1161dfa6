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
import json
import threading
import time
from typing import TYPE_CHECKING, Any

from controller_service.protocol import (FLAG_RESET, FRAME_MAX_ENTRIES, KEY_PREFIX, PROTOCOL_VERSION,
                                         SEALED_COMMAND_SIZE, Command, ProtocolError, SealError, ServiceKeys,
                                         SessionCipher, SessionKeys, decode_command, decode_frame, encode_frame,
                                         encode_measurement)
from controller_service.robot import RobotGeometry

from .base import ControllerLink, ControllerLost, ControllerTimeout, LinkError, check_timing, error_from_document

if TYPE_CHECKING:
    import zenoh

__all__ = ["ZenohLink", "ZenohLockstepGroup", "open_zenoh_session", "REALTIME_RING"]

#: Capacity of the real-time command ring (drained every loop step; only the newest counts).
REALTIME_RING = 64



def _control(session: "zenoh.Session", service_keys: ServiceKeys, request: dict, timeout: float) -> dict | None:
    """The service's reply to one control-plane document, or None if none came within ``timeout``."""
    replies = session.get(service_keys.control, payload=json.dumps(request), timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise LinkError(f"malformed control-plane reply: {exc}", code="bad_request") from None
    return None


def _request(session: "zenoh.Session", service_keys: ServiceKeys, request: dict, timeout: float) -> dict:
    reply = _control(session, service_keys, request, timeout)
    if reply is None:
        raise ControllerTimeout(f"no controller service answered on {service_keys.control} "
                                f"within {timeout:g} s", code="no_service")
    return reply


class ZenohLink(ControllerLink):
    """One session of the controller service over Zenoh.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session reaching the service; it may be shared by several links (and
        threads, one link per thread). The link never closes it.
    service_id : str, default "default"
        The service instance (``--id`` of the service).
    step_timeout : float, default 0.5
        Seconds :meth:`step` waits for its command before raising :class:`ControllerTimeout`.
    open_timeout : float, default 5.0
        Seconds :meth:`open` waits for the control-plane reply.
    prefix : str
        Key prefix (``KEY_PREFIX``).
    group : ZenohLockstepGroup, optional
        Open the session into this group: :meth:`send` hands the sealed measurement to the
        group, which puts the staged records of its links in frames (see its ``frame_size``),
        and :meth:`receive` takes the command from the frames that come back (docs/protocol.md
        §5.5). Lockstep only; every link of a group is used from one thread. Same numbers as
        without a group.

    Notes
    -----
    Call :meth:`step` and :meth:`close` from the same thread.
    """

    def __init__(self, session: "zenoh.Session", service_id: str = "default", *, step_timeout: float = 0.5,
                 open_timeout: float = 5.0, prefix: str = KEY_PREFIX,
                 group: "ZenohLockstepGroup | None" = None) -> None:
        import zenoh  # the in-process link must not need zenoh

        self._group = group
        self._z = zenoh
        self._session = session
        self.service_keys = ServiceKeys(service_id, prefix)
        self.step_timeout = float(step_timeout)
        self.open_timeout = float(open_timeout)
        self.sid: str | None = None
        self.slot: int | None = None
        self.keys: SessionKeys | None = None
        # the liveliness token on the slot's client key: the service ends the session when it vanishes
        self._client_token = None
        self._seal_meas = self._open_cmd = self._open_err = None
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
        self._alive_sub = None
        self._recv = None
        self._recv_realtime = None
        #: the service's real-time privileges, from its open reply (None if it sent none)
        self.service_realtime: dict | None = None
        # perf_counter_ns() when the measurement now awaiting its command was sent, else 0; read by the watchdog.
        self._waiting_since = 0
        self._wake_pending = False
        self._receiving = False   # a thread is inside receive()'s recv(): close() lets it leave first
        self._watchdog: threading.Thread | None = None
        self._watchdog_stop = threading.Event()

    # -- control plane ------------------------------------------------------------------------

    def _control(self, request: dict, timeout: float) -> dict | None:
        return _control(self._session, self.service_keys, request, timeout)

    def request(self, request: dict, timeout: float | None = None) -> dict:
        """Send a control-plane document to the service and return its reply (``list``, ``health``).

        Raises
        ------
        ControllerTimeout
            If no service answered within ``timeout`` (default ``open_timeout``).
        """
        return _request(self._session, self.service_keys, request,
                        self.open_timeout if timeout is None else timeout)

    def open(self, *, kind: str, gains: dict | None, geometry: RobotGeometry, h: float,
             timing: str = "lockstep", period: float | None = None) -> None:
        """Open a session on the service (``period``: real-time tick period in s, default ``h``)."""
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
        elif period is not None:
            request["period"] = period
        group = self._group
        if group is not None:
            if timing != "lockstep":
                raise LinkError(f"a group steps lockstep sessions only, got timing {timing!r}")
            request["group"] = group.sid
        reply = self.request(request)
        if not reply.get("ok"):
            raise error_from_document(reply.get("error"), "bad_request")
        z = self._z
        self.sid = reply["session"]
        self.slot = reply["slot"]
        self.keys = SessionKeys(**reply["keys"])
        cipher = SessionCipher(self.sid, self.keys)   # once per session: the hot path only calls it
        self._seal_meas = cipher.sealer("meas")
        self._open_cmd = cipher.opener("cmd")
        self._open_err = cipher.opener("err")
        self.timing = timing
        self.service_realtime = reply.get("realtime")
        session = self._session
        # on the slot, after the reply; gone with this process however it dies (docs/protocol.md §4.6)
        self._client_token = session.liveliness().declare_token(self.keys.client)
        self._alive_sub = session.liveliness().declare_subscriber(self.service_keys.alive, self._on_liveliness,
                                                                  history=True)
        self._err_sub = session.declare_subscriber(self.keys.err, self._on_error)
        if group is not None:
            self._recv = group.next_record   # commands come in the group's frames
        elif timing == "lockstep":
            # A ring channel never blocks the Zenoh thread feeding it (a FIFO does when full).
            self._cmd_sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(256))
            self._recv = self._cmd_sub.recv
        else:
            # Drained by latest() on the loop's thread: no Python callback thread competes with
            # the loop for the GIL, and a loop that stalled finds the commands that came meanwhile.
            self._cmd_sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(REALTIME_RING))
            self._recv_realtime = self._cmd_sub.try_recv
        if timing == "lockstep":
            self._watchdog = threading.Thread(target=self._watch, name=f"link-watchdog-{self.sid[:8]}",
                                              daemon=True)
            self._watchdog.start()
        if group is None:   # a group's links put their measurements in its frames
            self._meas_pub = session.declare_publisher(self.keys.meas, express=True,
                                                       priority=z.Priority.REAL_TIME,
                                                       congestion_control=z.CongestionControl.BLOCK)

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

    def _on_liveliness(self, sample: "zenoh.Sample") -> None:
        if sample.kind == self._z.SampleKind.DELETE:
            self._lost = True
            self._wake()

    def _on_error(self, sample: "zenoh.Sample") -> None:
        payload = sample.payload.to_bytes()
        try:
            text = self._open_err(payload)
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

    def _raise_pending(self, seq: int | None) -> None:
        """Raise for a lost service, or for an error document about measurement ``seq``.

        With ``seq`` None (real time) any pending error document raises. In lockstep only the
        current step's does: others are about earlier, abandoned steps or about records this
        link did not send, and must not fail a healthy step.
        """
        if self._lost:
            raise ControllerLost(f"controller service {self.service_keys.service_id!r} is gone "
                                 f"(liveliness token {self.service_keys.alive} vanished)", code="lost")
        while self._errors:
            doc = self._errors.popleft()
            if seq is None or doc.get("seq") == seq:
                raise error_from_document(doc, "bad_request")

    # -- data plane ---------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._group is not None:
            raise LinkError("a link of a group is lockstep: publish() is for real time")
        if self._meas_pub is None or self._closed:
            raise LinkError("the link is not open")

    overlaps_steps = True

    def step(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> tuple[float, float, tuple]:
        self.send(k, q, ref, reset=reset)
        return self.receive()

    def send(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> None:
        """Put measurement k and return at once; :meth:`receive` waits for its command."""
        if self._recv is None or self._closed:
            raise LinkError("the link is not open for lockstep")
        if self._lost:
            self._raise_pending(None)
        seq = self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._sent_k = k
        self._wake_pending = False
        self._waiting_since = time.perf_counter_ns()   # the watchdog's step timeout counts from here
        if self._lost:   # lost between the check above and now: no wake-up would come
            self._waiting_since = 0
            self._raise_pending(None)
        record = self._seal_meas(encode_measurement(seq, k, q, ref, FLAG_RESET if reset else 0))
        if self._group is not None:
            self._group.stage(self.slot, record)
        else:
            self._meas_pub.put(record)

    def receive(self) -> tuple[float, float, tuple]:
        """The command for the measurement :meth:`send` put last (v1, v2, diagnostics).

        Raises
        ------
        ControllerTimeout
            If it did not come within ``step_timeout`` of the send.
        ControllerLost, LinkError
            For a service that vanished, an error document about this measurement, or a link
            closed meanwhile.
        """
        started = self._waiting_since
        if not started:
            raise LinkError("receive() without a measurement sent")
        seq, recv, open_cmd = self._seq, self._recv, self._open_cmd
        grouped = self._group is not None   # recv is then the group's next_record
        self._receiving = True
        try:
            while True:
                # a link of a group: its command from the group's frames (None: woken, or not yet in)
                payload = recv(self) if grouped else recv().payload.to_bytes()
                if payload is not None and len(payload) == SEALED_COMMAND_SIZE:
                    try:
                        command = decode_command(open_cmd(payload))
                    except (SealError, ProtocolError):
                        continue   # not a command of this session's
                    if command.seq == seq:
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
                                            f"{self.service_keys.service_id!r}{self._advisory_note()}",
                                            code="timeout", seq=seq)
        finally:
            self._waiting_since = 0
            self._receiving = False

    def publish(self, k: int, q: tuple, ref: tuple) -> None:
        """Send a measurement without waiting; raises pending errors of earlier ones.

        Raises
        ------
        ControllerLost
            If the service's liveliness token vanished.
        LinkError
            For an error document the service sent since the last call.
        """
        self._check_open()
        self._raise_pending(None)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._meas_pub.put(self._seal_meas(encode_measurement(self._seq, k, q, ref)))

    def latest(self) -> tuple[Command, int] | None:
        """The freshest command and when this link first saw it (``time.perf_counter_ns()``).

        Drains the command ring: the receive time is the drain's, at most one loop period
        after the command's arrival.
        """
        try_recv = self._recv_realtime
        if try_recv is not None:
            samples = []
            while (sample := try_recv()) is not None:
                samples.append(sample)
            for sample in reversed(samples):   # the newest that opens: a forged one must not hide it
                try:
                    self._latest = (decode_command(self._open_cmd(sample.payload.to_bytes())),
                                    time.perf_counter_ns())
                    break
                except (SealError, ProtocolError):
                    continue   # not a command of this session's: nothing the service sent
        return self._latest

    def _advisory_note(self) -> str:
        """What the last unauthenticated document said, for a timeout message (it may be forged)."""
        if not self.advisories:
            return ""
        doc = self.advisories[-1]
        return f"; an unauthenticated document on the err key says {doc.get('code')!r}: {doc.get('message')!r}"

    @property
    def lost(self) -> bool:
        """True once the service's liveliness token vanished."""
        return self._lost

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake(closing=True)   # a step blocked in another thread gets out and finds the link closed
        self._watchdog_stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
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
        for entity in (self._meas_pub, self._cmd_sub, self._err_sub, self._alive_sub):
            if entity is not None:
                try:
                    entity.undeclare()
                except self._z.ZError:
                    pass   # the Zenoh session was closed first: already undeclared
        self._meas_pub = self._cmd_sub = self._err_sub = self._alive_sub = None
        self._recv = self._recv_realtime = None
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
    step_timeout, open_timeout : float
        Of the links :meth:`link` makes (as :class:`ZenohLink`); ``open_timeout`` also bounds
        the group's own open.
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
                 open_timeout: float = 5.0, prefix: str = KEY_PREFIX, frame_size: int | None = None) -> None:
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
        self.sid: str | None = None
        self.slot: int | None = None
        self.keys: SessionKeys | None = None
        self._staged: list[tuple[int, bytes]] = []
        self._mailbox: dict[int, bytes] = {}   # slot -> its sealed command, from a frame, not yet taken
        self._wake_pending = False
        self._closed = False
        self._pub = self._sub = self._recv = self._try_recv = self._token = None

    def open(self) -> "ZenohLockstepGroup":
        """Open the group on the service; returns self."""
        if self.sid is not None or self._closed:
            raise LinkError("this group is already open or closed; use a new ZenohLockstepGroup")
        reply = _request(self._session, self.service_keys, {"op": "open_group", "version": PROTOCOL_VERSION},
                         self.open_timeout)
        if not reply.get("ok"):
            raise error_from_document(reply.get("error"), "bad_request")
        z, session = self._z, self._session
        self.sid, self.slot, self.keys = reply["session"], reply["slot"], SessionKeys(**reply["keys"])
        self._token = session.liveliness().declare_token(self.keys.client)
        self._sub = session.declare_subscriber(self.keys.cmd, z.handlers.RingChannel(256))
        self._recv, self._try_recv = self._sub.recv, self._sub.try_recv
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
                         open_timeout=self.open_timeout, prefix=self.service_keys.prefix, group=self)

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
        if link._errors or link._lost or link._closed or self._closed:
            return None
        since = link._waiting_since
        if since and time.perf_counter_ns() - since >= link.step_timeout * 1e9:
            # Past the step timeout, the answer may still be here: the thread that waits is the
            # thread that ended the group's other runs meanwhile (their files, their close).
            # Take the frames that came; give up only if its answer is not among them.
            while (sample := self._try_recv()) is not None:
                self._take(sample.payload.to_bytes())
            return self._mailbox.pop(link.slot, None)
        self.flush()
        self._take(self._recv().payload.to_bytes())
        return self._mailbox.pop(link.slot, None)

    def _take(self, payload: bytes) -> None:
        """File a frame's commands in the mailbox (a wake-up, an empty payload, clears the pending one)."""
        if not payload:   # a wake-up (wake())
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
                _control(self._session, self.service_keys, {"op": "close", "session": self.sid}, 0.5)
            except (LinkError, self._z.ZError):
                pass   # best effort: the service closes it when the token goes
        for entity in (self._pub, self._sub, self._token):
            if entity is not None:
                try:
                    entity.undeclare()
                except self._z.ZError:
                    pass   # the Zenoh session was closed first
        self._pub = self._sub = self._recv = self._try_recv = self._token = None

    def __enter__(self) -> "ZenohLockstepGroup":
        return self.open() if self.sid is None else self

    def __exit__(self, *exc_info) -> None:
        self.close()


def open_zenoh_session(config: "zenoh.Config") -> "zenoh.Session":
    """Open a Zenoh session (so callers need not import zenoh)."""
    import zenoh

    return zenoh.open(config)
