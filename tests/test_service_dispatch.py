"""The service's measurement dispatcher, with the service in this process.

One subscriber on ``slot/*/meas`` feeds one thread (docs/protocol.md §9), which hands each
measurement to the lockstep session on its exact key or answers it with ``unknown_session``
at once. Here the service runs on its own Zenoh session in the test process and the client on
another one, connected over loopback, so the tests can watch what the service puts in the
order it puts it (a subscriber on the service's own session gets its puts as they are made),
call :meth:`ControllerService.dispatch` directly, and find the dispatcher among the threads.
That N lockstep sessions add no thread to the service process is tested from outside, in
``test_service_sessions.py``.
"""

from __future__ import annotations

import logging
import secrets
import struct
import threading
import time

import pytest
import zenoh

from controller_service.laws import LAWS
from controller_service.protocol import FLAG_RESET, MEASUREMENT, PROTOCOL_VERSION, SessionCipher, encode_measurement
from controller_service.service import CLOSED_GRACE, ControllerService
from controller_service.sessions import LockstepSession
from controller_service.zenoh_config import make_config
from orchestration.links import InprocLink, ZenohLink, free_loopback_port, open_zenoh_session

from _zenoh_helpers import GEOMETRY, H, START, bits, client_config, closed_loop, reference, wait_until

DISPATCHER = "lockstep-dispatch"


#: set by the test: until then a Stalls law's first step blocks (and with it the dispatcher)
STALL = threading.Event()
#: set by a Stalls law when its first step has begun
STALLED = threading.Event()


class Stalls(LAWS["hc"]):
    """The HC law, whose first step waits for :data:`STALL`: the dispatcher is busy meanwhile."""

    kind = "stalls"

    def step(self, k, q, ref):
        if k == 0:
            STALLED.set()
            STALL.wait(10.0)
        return super().step(k, q, ref)


class ResetFails(LAWS["hc"]):
    """The HC law, except that a reset after the one that builds it raises (outside the law_error net)."""

    kind = "reset_fails"

    def reset(self) -> None:
        super().reset()
        self.resets = getattr(self, "resets", 0) + 1
        if self.resets > 1:
            raise RuntimeError("this law cannot be reset")


@pytest.fixture
def inproc():
    """(service, its Zenoh session, a client Zenoh session connected to it)."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with zenoh.open(make_config(mode="peer", listen=[endpoint])) as service_session:
        service = ControllerService(service_session, f"dispatch-{secrets.token_hex(4)}",
                                    laws={**LAWS, ResetFails.kind: ResetFails, Stalls.kind: Stalls})
        try:
            with open_zenoh_session(client_config(endpoint)) as client:
                yield service, service_session, client
        finally:
            service.close()


class FakeSample:
    """What :meth:`ControllerService.dispatch` reads of a sample: its key and its payload."""

    class _Payload:
        def __init__(self, data: bytes) -> None:
            self._data = data

        def to_bytes(self) -> bytes:
            return self._data

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self._Payload(payload)


def _dispatchers() -> list[threading.Thread]:
    return [thread for thread in threading.enumerate() if thread.name == DISPATCHER]


def _open(client: zenoh.Session, service: ControllerService, kind: str = "hc", **options) -> ZenohLink:
    link = ZenohLink(client, service.service_id, step_timeout=5.0)
    link.open(kind=kind, gains=None, geometry=GEOMETRY, h=H, **options)
    return link


def test_an_unknown_session_is_answered_before_a_later_measurement_is_stepped(inproc):
    service, service_session, client = inproc
    # What the service puts, in the order it puts it (delivered to this subscriber on its own
    # session as each put is made).
    seen = service_session.declare_subscriber(f"{service.keys.base}/slot/*/*",
                                              zenoh.handlers.RingChannel(1024))
    try:
        healthy = _open(client, service)
        gone = _open(client, service)
        closed_loop(healthy, 3)
        gone_keys = gone.keys
        gone.close()
        time.sleep(CLOSED_GRACE + 0.05)
        while seen.try_recv() is not None:
            pass
        # Same QoS as the link's measurements, so the two arrive at the service in this order.
        client.put(gone_keys.meas, b"anything", priority=zenoh.Priority.REAL_TIME, express=True)
        closed_loop(healthy, 1, k0=3)
        order: list[str] = []

        def both_seen() -> bool:
            while (sample := seen.try_recv()) is not None:
                key = str(sample.key_expr)
                if key in (gone_keys.err, healthy.keys.cmd):
                    order.append(key)
            return len(order) >= 2

        assert wait_until(both_seen, timeout=5), order
        healthy.close()
    finally:
        seen.undeclare()
    # Not held for a scan (the scanner before the dispatcher answered every 10 ms): the
    # advisory for the earlier measurement was put before the command for the later one.
    assert order == [gone_keys.err, healthy.keys.cmd]


def test_a_backlog_on_one_session_is_served_in_rounds_not_ahead_of_another_session(inproc):
    service, service_session, client = inproc
    seen = service_session.declare_subscriber(f"{service.keys.base}/slot/*/*",
                                              zenoh.handlers.RingChannel(4096))
    STALL.clear()
    STALLED.clear()
    try:
        flooded = _open(client, service, kind=Stalls.kind)
        healthy = _open(client, service)
        seal_flooded = SessionCipher(flooded.sid, flooded.keys).sealer("meas")
        seal_healthy = SessionCipher(healthy.sid, healthy.keys).sealer("meas")
        flood = client.declare_publisher(flooded.keys.meas, congestion_control=zenoh.CongestionControl.BLOCK)
        # the first record stalls the dispatcher in the law; what comes next waits in the ring
        flood.put(seal_flooded(encode_measurement(1, 0, START, reference(0.0))))
        assert STALLED.wait(10.0)
        for seq in range(2, 202):   # sealed garbage, answered with one bad_length each
            flood.put(seal_flooded(struct.pack("<BBHI", PROTOCOL_VERSION, MEASUREMENT, 0, seq) + b"garbage"))
            if seq == 100:   # the healthy session's record, in the middle of the flood
                client.put(healthy.keys.meas, seal_healthy(encode_measurement(1, 0, START, reference(0.0))),
                           priority=zenoh.Priority.DATA)
        flood.undeclare()
        puts: list[str] = []
        arrived = 0

        def take() -> None:
            nonlocal arrived
            while (sample := seen.try_recv()) is not None:
                key = str(sample.key_expr)
                if key.endswith("/meas"):
                    arrived += 1
                else:
                    puts.append(key)

        # every record is at the service (and so in the dispatcher's ring) before it goes on
        assert wait_until(lambda: take() or arrived == 202, timeout=10), arrived
        STALL.set()
        assert wait_until(lambda: take() or len(puts) == 202, timeout=10), len(puts)
    finally:
        STALL.set()
        seen.undeclare()
    assert puts[0] == flooded.keys.cmd   # the stalled step's command
    # In arrival order the healthy record would be answered after 98 flood records; in rounds
    # (one record per session) it is the first or second thing the backlog gets.
    assert healthy.keys.cmd in puts[1:3], puts.index(healthy.keys.cmd)
    assert puts.count(flooded.keys.err) == 200
    healthy.close()
    flooded.close()


def test_dispatch_hands_a_sample_to_its_session_or_answers_it_by_the_rules(inproc):
    service, _, client = inproc
    link = _open(client, service)
    realtime = _open(client, service, timing="realtime")
    try:
        seal = SessionCipher(link.sid, link.keys).sealer("meas")
        record = seal(encode_measurement(1, 0, START, reference(0.0)))
        base = f"{service.keys.base}/slot"
        # to no session and not answered: a wildcard key (the answer would go to every err key),
        # a slot chunk that is not canonical decimal, a slot never handed out, a real-time slot
        for key in (f"{base}/*/meas", f"{base}/0{link.slot}/meas", f"{base}/{10**6}/meas",
                    realtime.keys.meas, f"{base}/wake/meas"):
            assert service.dispatch(FakeSample(key, record)) is False, key
        assert link.request({"op": "health"})["sessions"][link.sid[:8]]["steps"] == 0
        # the session's exact key: stepped, not answered
        assert service.dispatch(FakeSample(link.keys.meas, record)) is False
        assert link.request({"op": "health"})["sessions"][link.sid[:8]]["steps"] == 1
        slot = link.slot
    finally:
        realtime.close()
        link.close()
    # closed by its client: within the grace not answered, then answered. The grace is judged on
    # the time its close was recorded, moved here rather than slept (a loaded machine took
    # longer than the grace between the close and the dispatch)
    closed_at = service._slot_freed[slot]
    assert closed_at <= time.monotonic()
    service._slot_freed[slot] = time.monotonic()
    assert service.dispatch(FakeSample(f"{base}/{slot}/meas", record)) is False
    service._slot_freed[slot] = time.monotonic() - CLOSED_GRACE - 0.01
    assert service.dispatch(FakeSample(f"{base}/{slot}/meas", record)) is True


def test_a_failing_session_handler_does_not_stop_the_dispatcher(inproc, caplog):
    service, _, client = inproc
    healthy = _open(client, service, kind="fc")
    failing = _open(client, service, kind=ResetFails.kind)
    try:
        closed_loop(failing, 2)
        seal = SessionCipher(failing.sid, failing.keys).sealer("meas")
        with caplog.at_level(logging.ERROR, logger="controller_service"):
            # the reset raises out of the session's handler (no law_error: it is not in step)
            client.put(failing.keys.meas, seal(encode_measurement(failing._seq + 1, 0, START, reference(0.0),
                                                                   FLAG_RESET)))
            assert wait_until(lambda: "measurement handler failed" in caplog.text)
        with InprocLink() as solo:   # the other session is served as if nothing happened
            solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
            assert bits(closed_loop(healthy, 5)) == bits(closed_loop(solo, 5))
    finally:
        healthy.close()
        failing.close()


def test_an_exception_out_of_dispatch_is_logged_and_the_next_sample_served(inproc, caplog, monkeypatch):
    service, _, client = inproc
    victim = _open(client, service, kind="fc")
    healthy = _open(client, service, kind="fc")
    victim_key = victim.keys.meas
    original = LockstepSession.on_sample

    def on_sample(session: LockstepSession, sample: zenoh.Sample, key: str | None = None) -> None:
        if session.keys.meas == victim_key:
            raise RuntimeError("a handler that raises past its own guard")
        original(session, sample, key)

    try:
        monkeypatch.setattr(LockstepSession, "on_sample", on_sample)
        with caplog.at_level(logging.ERROR, logger="controller_service"):
            client.put(victim_key, b"anything")
            assert wait_until(lambda: "dispatching a measurement" in caplog.text)
        assert _dispatchers() and all(thread.is_alive() for thread in _dispatchers())
        with InprocLink() as solo:
            solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
            assert bits(closed_loop(healthy, 5)) == bits(closed_loop(solo, 5))
    finally:
        monkeypatch.undo()
        victim.close()
        healthy.close()


def test_close_stops_the_dispatcher_and_is_idempotent(inproc):
    service, _, client = inproc
    link = _open(client, service)
    closed_loop(link, 3)
    assert len(_dispatchers()) == 1
    service.close()   # with a session open and the dispatcher waiting in recv()
    assert _dispatchers() == []
    service.close()
    link.close()
