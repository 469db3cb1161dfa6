"""The controller service: control laws behind Zenoh, one session per plant driver.

Every service (``wmr-controller``, ``controller_service/cli.py``) is one **instance** of the pool
its service id names (``{id}``; any number of instances form a pool, docs/protocol.md §2). Its
keys are under ``{base}`` = ``{prefix}/{id}/i/{instance}``; it opens a Zenoh session and declares

* a liveliness token on ``{base}/alive`` (clients watch ``{prefix}/{id}/i/*/alive`` to notice a
  dead instance and fail over),
* one liveliness subscriber on ``{base}/slot/*/client``: a session ends when the token
  its client declared on its slot vanishes, or after :data:`DEFAULT_IDLE_TIMEOUT` s without a
  fresh sealed record; a slot is not given to a new session while a token is on it,
* a queryable on ``{base}/control`` answering JSON documents (open, open_group, resume, close,
  list, health), and one on the pool's ``{prefix}/{id}/control`` answering list and health,
* with a pool key, a subscriber and a publisher on ``{prefix}/{id}/notices``: the checkpoints
  this instance issued (every :data:`IDLE_SCAN_PERIOD` s, a batch) and resumed (at once), and
  those of the other instances (``pool.Freshness``),
* one subscriber on ``{base}/slot/*/meas`` into a ring buffer (:data:`DISPATCH_RING`),
  read by one dispatcher thread that hands each measurement to the lockstep session open on
  its slot, or answers it with ``unknown_session`` if the slot has none
  (:meth:`ControllerService.dispatch`), or a frame of several sessions' records to their
  group (``sessions.LockstepGroup``, docs/protocol.md §5.5), and serves a backlog in rounds,
  one record per session; a real-time session subscribes to its own meas key and drains it on its tick thread,
* a thread that closes sessions idle for longer than the idle timeout, every
  :data:`IDLE_SCAN_PERIOD` s, and puts the notices of the checkpoints issued meanwhile,

This module keeps the sessions, their slots and the data plane's dispatcher; the control plane's
requests are answered by :class:`~controller_service.control_plane.ControlPlane`.
``docs/protocol.md`` describes every document and byte.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Mapping

import zenoh

from .checkpoints import CheckpointHeader, encode_checkpoint_record, open_proof, replay_digest, seal_proof
from .control_plane import ControlPlane
from .laws import LAWS, ControlLaw
from .laws.registry import check_diagnostics
from .pool import NOTICE_ISSUED, NOTICE_RESUMED, Checkpoint, Freshness, Notice, PoolSealer
from .protocol import (KEY_PREFIX, N_DIAGNOSTICS, ProtocolError, SealError, ServiceKeys, SessionCipher, SessionKeys,
                       decode_measurement, encode_command, encode_measurement, is_service_id)
from .robot import ReferenceSample
from .realtime import RealtimePrivileges
from .sessions import ERR_QOS, ControlSession, LockstepGroup, LockstepSession
from .stats import ErrorLogLimiter

__all__ = ["ControllerService", "DISPATCH_RING", "DISPATCH_BACKLOG", "CLOSED_GRACE", "DEFAULT_IDLE_TIMEOUT",
           "IDLE_SCAN_PERIOD", "NOTICE_BATCH", "new_instance_id"]

log = logging.getLogger("controller_service")

#: A slot freed this recently (s) is neither answered nor given to a new session: measurements
#: its client sent before it closed may still be on their way (or in the ring), and the client
#: may still be sending.
CLOSED_GRACE = 0.5
#: Capacity of the ring every measurement waits in for the dispatcher thread. A ring, not a
#: FIFO: a full FIFO would block the Zenoh receive thread feeding it (and with it every record
#: on that link); a full ring drops its oldest record instead, whichever session it was for,
#: and a lockstep client whose record was dropped times out on the step (docs/protocol.md §9).
DISPATCH_RING = 16384
#: At most this many samples taken out of the ring wait in the dispatcher, where a backlog is
#: served in rounds, one record per session; past it, new samples wait in the ring. So records
#: are dropped only with more than DISPATCH_BACKLOG + DISPATCH_RING of them waiting.
DISPATCH_BACKLOG = 16384
#: A session without a record on its meas key for this long (s) is closed: the orchestrator's
#: step timeout (0.5 s) plus a margin for a client that is slow but alive. ``--idle-timeout``.
DEFAULT_IDLE_TIMEOUT = 5.0
#: How often (s) sessions are checked against the idle timeout (by the idle-check thread).
IDLE_SCAN_PERIOD = 0.1
#: Entries of one notice of issued checkpoints at most (a bigger batch goes in several).
NOTICE_BATCH = 1024


def new_instance_id() -> str:
    """A fresh instance id: 8 random hex digits."""
    return secrets.token_hex(4)
class ControllerService(ControlPlane):
    """The service's Zenoh entities and its sessions.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session; the service declares its entities on it and never closes it.
    service_id : str, default "default"
        The pool's name, in every key.
    instance_id : str, optional
        This instance's name within the pool (letters, digits, ``-``, ``_``, ``.``); default
        :func:`new_instance_id`.
    pool_key : bytes, optional
        The pool's 32-byte key (``pool.load_pool_key``): with it the instance issues checkpoints
        and accepts the pool's resumes; without, its sessions cannot fail over.
    prefix : str
        Key prefix (``KEY_PREFIX``).
    laws : mapping of str to ControlLaw subclass, optional
        The only kinds an ``open`` may name (``laws.allowed_laws``); default the built-ins. Any
        other kind is refused with ``unknown_law`` and nothing is imported.
    idle_timeout : float, default DEFAULT_IDLE_TIMEOUT
        Seconds without a record on a session's meas key after which the session is closed.
    low_latency : bool, default False
        Whether ``session`` is on Zenoh's low-latency transport (``configured_low_latency`` of
        its configuration); reported by ``health`` so that a client can match it
        (docs/protocol.md §3.1, §4.5).
    """

    def __init__(self, session: zenoh.Session, service_id: str = "default", *, instance_id: str | None = None,
                 pool_key: bytes | None = None, prefix: str = KEY_PREFIX,
                 laws: Mapping[str, type[ControlLaw]] | None = None,
                 idle_timeout: float = DEFAULT_IDLE_TIMEOUT, low_latency: bool = False) -> None:
        if not (isinstance(idle_timeout, (int, float)) and math.isfinite(idle_timeout) and idle_timeout > 0):
            raise ValueError(f"idle_timeout: got {idle_timeout!r}, expected a number of seconds > 0")
        instance_id = new_instance_id() if instance_id is None else instance_id
        if not is_service_id(instance_id):
            raise ValueError(f"instance_id: got {instance_id!r}, expected letters, digits, '-', '_', '.'")
        self.idle_timeout = float(idle_timeout)
        self.low_latency = bool(low_latency)
        self._zenoh = session
        self.laws = dict(LAWS if laws is None else laws)
        self.service_id = service_id
        self.instance_id = instance_id
        self.pool_keys = ServiceKeys(service_id, prefix)
        self.keys = self.pool_keys.instance(instance_id)
        #: seals and opens checkpoints and notices; None without a pool key
        self.pool = PoolSealer(pool_key, self.pool_keys) if pool_key is not None else None
        #: the newest checkpoint numbers known per session (this instance's and its peers')
        self.freshness = Freshness()
        self.notices_received = 0
        self.notices_refused = 0
        self._issued: dict[str, int] = {}   # sid -> newest checkpoint issued since the last notice
        self._issued_lock = threading.Lock()
        self._sessions: dict[str, ControlSession] = {}
        # The slot pool (docs/protocol.md §2): a slot is busy while a session is open on it, while
        # a client token is on it, and for CLOSED_GRACE s after its session closed; a new session
        # takes the lowest slot that is none of these, so the keys Zenoh sees stay a bounded set.
        self._slots: dict[int, ControlSession | None] = {}   # None: reserved by an open under way
        # What the dispatcher looks a sample's key up in, without the lock (a dict read is atomic
        # under the GIL): the exact meas key of every open lockstep session, and of every slot
        # handed out. A key in neither (a wildcard key such as .../slot/*/meas, a slot chunk
        # like 07, a slot out of the pool) reaches no session and is not answered.
        self._lockstep: dict[str, LockstepSession | LockstepGroup] = {}
        self._meas_slots: dict[str, int] = {}
        self._slot_tokens: set[int] = set()
        self._slot_freed: dict[int, float] = {}   # slot -> time.monotonic() its session closed
        self._slot_count = 0   # slots ever handed out (0 .. _slot_count - 1)
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._closed = False
        self._unknown_log = ErrorLogLimiter()
        self._dispatch_failures = ErrorLogLimiter()
        self._no_slot_log = ErrorLogLimiter()
        #: set by main(): the --rt-priority/--cpu privileges the service asked for
        self.privileges: RealtimePrivileges | None = None
        # Every measurement lands in one ring, read by one thread with a blocking recv(): the
        # Zenoh thread hands a sample straight to it, and N lockstep sessions cost one Python
        # thread instead of N handing the GIL to each other (docs/protocol.md §9).
        self._measurements = session.declare_subscriber(self.keys.slots_meas,
                                                        zenoh.handlers.RingChannel(DISPATCH_RING))
        self._dispatching = True
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="lockstep-dispatch", daemon=True)
        self._dispatcher.start()
        self._stop_idle_check = threading.Event()
        self._idle_checker = threading.Thread(target=self._idle_check_loop, name="session-idle-check",
                                              daemon=True)
        self._idle_checker.start()
        # history: tokens declared before the service started count too
        self._client_tokens = session.liveliness().declare_subscriber(self.keys.slot_clients,
                                                                      self._on_client_token, history=True)
        self._notices = (session.declare_subscriber(self.pool_keys.notices, self._on_notice,
                                                    allowed_origin=zenoh.Locality.REMOTE)
                         if self.pool is not None else None)
        if self.pool is not None:
            self.warm_up()
        self._queryable = session.declare_queryable(self.keys.control, self._on_query)
        self._pool_queryable = session.declare_queryable(self.pool_keys.control, self._on_pool_query)
        self._token = session.liveliness().declare_token(self.keys.alive)

    # -- data plane ---------------------------------------------------------------------------

    def _dispatch_loop(self) -> None:
        subscriber = self._measurements
        recv, try_recv, dispatch = subscriber.recv, subscriber.try_recv, self._dispatch_logged
        while True:
            try:
                sample = recv()
            except zenoh.ZError:   # the channel is closed: the Zenoh session was closed under the service
                return
            if not self._dispatching:   # close() woke this thread (_wake_dispatcher)
                return
            try:   # not _dispatch_logged: one Python call less on the hot path
                self.dispatch(sample)
            except Exception:
                self._log_dispatch_failure(sample)
            # Only now, with the command on its way, look for more: a try_recv() before the
            # dispatch cost the round trip a few µs on an idle VM.
            batch = []
            while len(batch) < DISPATCH_BACKLOG and (arrived := try_recv()) is not None:
                batch.append(arrived)
            if not batch:   # the common case: nothing else is waiting
                continue
            # Up to two records per open lockstep session (each has one in flight, and a stale one
            # after a timeout) and a few others: in arrival order. More is a backlog, most likely
            # a flood on one session: served in rounds instead (a little dearer per sample).
            if len(batch) > 2 * len(self._lockstep) + 8:
                if not self._serve_backlog(batch, try_recv):
                    return
                continue
            for sample in batch:
                if not self._dispatching:
                    return
                dispatch(sample)

    def _serve_backlog(self, batch: list[zenoh.Sample], try_recv: Callable[[], zenoh.Sample | None]) -> bool:
        """Serve a backlog in rounds, one sample per lane, until it is gone; False once close() stops the dispatcher.

        A lane per open lockstep session and one (None) for every other key: a flood on one
        session, or on keys of no session, costs each other session one record's time per
        round, not the whole flood. What arrives meanwhile joins its lane; past
        :data:`DISPATCH_BACKLOG` samples it waits in the ring.
        """
        lockstep, dispatch = self._lockstep, self._dispatch_logged
        lanes: dict[LockstepSession | None, collections.deque] = {}
        for sample in batch:
            lanes.setdefault(lockstep.get(str(sample.key_expr)), collections.deque()).append(sample)
        waiting = len(batch)
        while waiting:
            for lane_of, lane in list(lanes.items()):
                if not self._dispatching:
                    return False
                dispatch(lane.popleft())
                waiting -= 1
                if not lane:
                    del lanes[lane_of]
            while waiting < DISPATCH_BACKLOG and (arrived := try_recv()) is not None:
                lanes.setdefault(lockstep.get(str(arrived.key_expr)), collections.deque()).append(arrived)
                waiting += 1
        return True

    def _dispatch_logged(self, sample: zenoh.Sample) -> None:
        """:meth:`dispatch`, logging (sparingly) what it raises: one bad sample must not stop every session."""
        try:
            self.dispatch(sample)
        except Exception:
            self._log_dispatch_failure(sample)

    def _log_dispatch_failure(self, sample: zenoh.Sample) -> None:
        """Log the exception being handled, for the first few failures and then every 1000th."""
        if self._dispatch_failures.should_log():
            log.exception("dispatching a measurement on %s failed (#%d)", sample.key_expr,
                          self._dispatch_failures.count)

    def _wake_dispatcher(self) -> None:
        """Stop the dispatcher thread, which waits in recv() without a timeout, and wait for it to end."""
        self._dispatching = False
        # An empty sample on a key the wildcard matches but that names no slot, delivered to
        # this process only. Undeclaring the subscriber instead, while recv() waits on it,
        # raises "Already borrowed" and wakes nothing.
        try:
            self._zenoh.put(f"{self.keys.base}/slot/wake/meas", b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except zenoh.ZError:
            pass   # the Zenoh session is closed: recv() has raised already
        if self._dispatcher is not threading.current_thread():
            self._dispatcher.join(timeout=2.0)

    def _idle_check_loop(self) -> None:
        while not self._stop_idle_check.wait(IDLE_SCAN_PERIOD):
            try:
                self.close_idle()
                self.put_issued_notices()
            except Exception:   # the check must not die: log and keep checking
                log.exception("idle-session check failed")

    def warm_up(self) -> None:
        """Run a resume's code once before serving (laws, checkpoint, proof, replay), so that the first
        failover onto this instance pays no first-call costs (the native library, lazy imports)."""
        sid = secrets.token_hex(16)
        keys = self.keys.slot(0)
        measurement = encode_measurement(1, 0, (0.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        for kind, law_class in self.laws.items():
            if not law_class.checkpointable():
                continue
            try:
                law = law_class(None)
                law.restore(law.state())
                decoded = decode_measurement(measurement)
                law.step(decoded.k, decoded.q, ReferenceSample._make(decoded.ref))
                encode_command(decoded.seq, decoded.k, (0.0, 0.0), check_diagnostics(law.diagnostics))
            except Exception:   # a user law whose defaults do not build: nothing to warm
                log.debug("warming up law %s failed", kind, exc_info=True)
                continue
            header = CheckpointHeader(1, 0, 1)
            blob = self.pool.seal(Checkpoint(header, sid, {"controller": {"kind": kind}}, law.state()))
            self.pool.open(blob)
            open_proof(sid, self.keys.control, blob, seal_proof(sid, self.keys.control, blob, [measurement]))
            replay_digest([encode_command(1, 0, (0.0, 0.0), (0.0,) * N_DIAGNOSTICS)])
        SessionCipher(sid, keys).sealer("ckpt")(encode_checkpoint_record(CheckpointHeader(1, 0, 1), b"x" * 32))

    # -- the pool's notices (docs/protocol.md §4.7) --------------------------------------------

    def note_issued(self, sid: str, number: int) -> None:
        """A session here made checkpoint ``number``: remember it, and tell the pool with the next batch."""
        self.freshness.issued(sid, number)
        with self._issued_lock:
            self._issued[sid] = number

    def put_issued_notices(self) -> None:
        """Tell the other instances which checkpoints this one issued since the last call."""
        with self._issued_lock:
            issued, self._issued = self._issued, {}
        entries = list(issued.items())
        for at in range(0, len(entries), NOTICE_BATCH):
            self._put_notice(Notice(NOTICE_ISSUED, tuple(entries[at:at + NOTICE_BATCH]), self.instance_id))

    def announce_resumed(self, sid: str, number: int) -> None:
        """Tell the other instances, now, that a session was resumed here from checkpoint ``number``."""
        self._put_notice(Notice(NOTICE_RESUMED, ((sid, number),), self.instance_id))

    def _put_notice(self, notice: Notice) -> None:
        if self.pool is not None and notice.entries:
            try:
                self._zenoh.put(self.pool_keys.notices, self.pool.seal_notice(notice))
            except zenoh.ZError:
                log.warning("could not put a notice on %s", self.pool_keys.notices)

    def _on_notice(self, sample: zenoh.Sample) -> None:
        try:
            notice = self.pool.open_notice(sample.payload.to_bytes())
        except (SealError, ProtocolError):
            self.notices_refused += 1   # not sealed by an instance of this pool (or another version's)
            return
        self.notices_received += 1
        if notice.instance == self.instance_id:
            return
        if notice.event == NOTICE_ISSUED:
            for sid, number in notice.entries:
                self.freshness.issued(sid, number)
            return
        for sid, number in notice.entries:
            self.freshness.resumed(sid, number)
            # the session moved on to another instance (this one was stopped or cut off meanwhile):
            # it must not live on here too
            with self._lock:
                moved = self._sessions.get(sid)
                if moved is not None:
                    self._forget(moved, "moved")
            if moved is not None:
                self._close_session(moved, "moved")

    def close_idle(self) -> int:
        """Close every session idle for longer than ``idle_timeout``; returns how many."""
        timeout = self.idle_timeout
        with self._lock:
            idle = [s for s in self._sessions.values() if s.idle_s() > timeout]
            for control_session in idle:
                self._forget(control_session, "idle")
        for control_session in idle:
            self._close_session(control_session, "idle")
        return len(idle)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        slot = self.keys.slot_of(str(sample.key_expr), "client")
        if slot is None:
            return
        if sample.kind != zenoh.SampleKind.DELETE:
            with self._lock:
                self._slot_tokens.add(slot)
            return
        # Zenoh sends DELETE only when the last token on the key is gone (measured with 1.10.2),
        # so the session ends when no token is left on its slot.
        with self._lock:
            self._slot_tokens.discard(slot)
            control_session = self._slots.get(slot)
            if control_session is not None:
                self._forget(control_session, "client_gone")
        if control_session is not None:
            self._close_session(control_session, "client_gone")

    def _forget(self, control_session: ControlSession, reason: str) -> None:
        """Drop a session from the tables (with ``self._lock`` held); its slot stays busy if a token is on it.

        The slot's grace (:data:`CLOSED_GRACE`) starts here, in the same critical section, so the
        dispatcher never sees the slot without a session and not yet in its grace. An idle
        session gets none: it has no measurement of its own on the way.
        """
        del self._sessions[control_session.sid]
        del self._slots[control_session.slot]
        self._lockstep.pop(control_session.keys.meas, None)
        if reason != "idle":
            self._slot_freed[control_session.slot] = time.monotonic()

    def _take_slot(self, now: float) -> int:
        """Reserve the lowest free slot (no session, no token, not in its grace); with ``self._lock`` held."""
        for slot in range(self._slot_count):
            if slot in self._slots or slot in self._slot_tokens:
                continue
            freed = self._slot_freed.get(slot)
            if freed is not None and now - freed <= CLOSED_GRACE:
                continue
            self._slot_freed.pop(slot, None)
            break
        else:
            slot = self._slot_count
            self._slot_count += 1
            self._meas_slots[self.keys.slot(slot).meas] = slot
        self._slots[slot] = None
        return slot

    def dispatch(self, sample: zenoh.Sample) -> bool:
        """Hand one measurement to the lockstep session on its key, or answer it; returns True if answered.

        The dispatcher thread calls this for every sample on ``{prefix}/{id}/slot/*/meas``. A
        sample on the exact meas key of an open lockstep session goes to that session
        (:meth:`ControlSession.on_sample`). Any other is answered with a plaintext
        ``unknown_session`` on its slot's err key, except a sample on

        * a key that names no slot of the pool: a wildcard key (``.../slot/*/meas``: answering
          it would put the error on a wildcard err key, into every client's session), or a
          slot never handed out (the keys the service puts on stay a bounded set);
        * a slot that has a session (a real-time one drains its own ring) or one being opened;
        * a slot within :data:`CLOSED_GRACE` of its session's close.
        """
        key = str(sample.key_expr)
        control_session = self._lockstep.get(key)
        if control_session is not None:   # the hot path: one dict lookup
            control_session.on_sample(sample, key)
            return False
        slot = self._meas_slots.get(key)
        if slot is None:
            if self._no_slot_log.should_log():
                log.warning("dropped a measurement sent to %r, which is no slot's meas key (#%d)", key,
                            self._no_slot_log.count)
            return False
        # A real-time session's measurements come here too (1 kHz): turned away without the lock.
        if slot in self._slots or self._closed:
            return False
        with self._lock:   # rare (no session on the slot): read the tables as one
            if slot in self._slots:
                return False
            closed_at = self._slot_freed.get(slot)
            if closed_at is not None and time.monotonic() - closed_at <= CLOSED_GRACE:
                return False
        self._unknown_session(slot)
        return True

    def _unknown_session(self, slot: int) -> None:
        # Plaintext: the service holds no key for a slot without a session. It carries nothing
        # secret (no seq, no tag), and a client MUST treat it as advisory (docs/protocol.md §5.3).
        doc = {"code": "unknown_session", "message": f"no open session on slot {slot}", "field": "session"}
        if not self._closed:
            self._zenoh.put(self.keys.slot(slot).err, json.dumps(doc), **ERR_QOS)
        if self._unknown_log.should_log():
            log.warning("measurement on slot %d, which has no open session (error #%d)", slot,
                        self._unknown_log.count)

    def _new_session(self, make: Callable[[str, int, SessionKeys], ControlSession], *,
                     sid: str | None = None) -> ControlSession:
        """A session ``make(sid, slot, keys)`` builds on the lowest free slot, registered and started.

        ``sid``: a fresh id (an open), or the id of a session resumed from a checkpoint. Started
        before the reply: the client publishes once it has the keys. A lockstep session or
        group is routed by the dispatcher from here on.
        """
        sid = secrets.token_hex(16) if sid is None else sid
        with self._lock:
            slot = self._take_slot(time.monotonic())   # reserved (None) until the session is registered
        keys = self.keys.slot(slot)
        try:
            control_session = make(sid, slot, keys)
        except BaseException:
            with self._lock:
                del self._slots[slot]
            raise
        with self._lock:
            self._sessions[sid] = control_session
            self._slots[slot] = control_session
            if isinstance(control_session, (LockstepSession, LockstepGroup)):
                self._lockstep[keys.meas] = control_session
        control_session.start()
        return control_session

    def _close_session(self, control_session: ControlSession, reason: str) -> None:
        """Close a session already dropped from the tables (:meth:`_forget`) and log its statistics."""
        idle_s = control_session.idle_s()
        control_session.close()
        log.info("session closed session=%s slot=%d reason=%s steps=%d errors=%d unauthenticated=%d replays=%d "
                 "idle_s=%.3f", control_session.tag, control_session.slot, reason, control_session.steps,
                 control_session.errors, control_session.unauthenticated, control_session.replays, idle_s)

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
            self._slots.clear()
            self._lockstep.clear()
        for control_session in sessions:
            self._close_session(control_session, "shutdown")
        self.put_issued_notices()   # the last ones: the pool knows this instance's newest checkpoints
        self._token.undeclare()
        self._queryable.undeclare()
        self._pool_queryable.undeclare()
        self._client_tokens.undeclare()
        if self._notices is not None:
            self._notices.undeclare()
        self._stop_idle_check.set()
        if self._idle_checker is not threading.current_thread():
            self._idle_checker.join(timeout=2.0)
        self._wake_dispatcher()
        if self._dispatcher.is_alive():
            # Still inside a session's handler (a put blocked on a congested link): undeclaring
            # now would raise "Already borrowed"; closing the Zenoh session undeclares it.
            log.warning("the measurement dispatcher did not stop within 2 s; its subscriber is left to the "
                        "Zenoh session's close")
        else:
            self._measurements.undeclare()

    def __enter__(self) -> "ControllerService":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
