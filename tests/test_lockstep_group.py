"""Lockstep groups (docs/protocol.md §5.5): several sessions' records in one frame each way.

The service runs in this process on its own Zenoh session, the client on another one over
loopback (as in ``test_service_dispatch.py``), so the tests can read the service's group and
watch the keys it puts on. Over the embedded service and the orchestrator, a reproduction's
runs use a group (the last tests).
"""

from __future__ import annotations

import json
import secrets
import time

import pytest
import zenoh

from controller_service.laws import LAWS, make_law
from controller_service.protocol import (FRAME_HEADER_SIZE, FRAME_MAGIC, FRAME_MAX_ENTRIES, PROTOCOL_VERSION,
                                         SEALED_COMMAND_SIZE, SEALED_MEASUREMENT_SIZE, ProtocolError,
                                         SessionCipher, decode_frame, encode_frame, encode_measurement)
from controller_service.service import ControllerService
from controller_service.sessions import LockstepGroup
from controller_service.zenoh_config import make_config
from orchestration.links import ControllerTimeout, LinkError, ZenohLink, free_loopback_port, open_zenoh_session
from orchestration.links.zenoh import ZenohLockstepGroup

from _zenoh_helpers import GEOMETRY, H, START, bits, client_config, closed_loop, plant_step, reference, wait_until


class FailsAtFive(LAWS["hc"]):
    """The HC law, raising at k = 5 (a law_error for that step only)."""

    kind = "fails_at_five"

    def step(self, k, q, ref):
        if k == 5:
            raise RuntimeError("no command at k = 5")
        return super().step(k, q, ref)


@pytest.fixture
def inproc():
    """(service, its Zenoh session, a client Zenoh session connected to it)."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with zenoh.open(make_config(mode="peer", listen=[endpoint])) as service_session:
        service = ControllerService(service_session, f"group-{secrets.token_hex(4)}",
                                    laws={**LAWS, FailsAtFive.kind: FailsAtFive})
        try:
            with open_zenoh_session(client_config(endpoint)) as client:
                yield service, service_session, client
        finally:
            service.close()


def _members(group: ZenohLockstepGroup, kinds, **options) -> list[ZenohLink]:
    links = []
    for kind in kinds:
        link = group.link()
        link.open(kind=kind, gains=None, geometry=GEOMETRY, h=H, **options)
        links.append(link)
    return links


def _together(links, steps: int) -> list[list[tuple]]:
    """Step every link as ``run_lockstep_together`` does: all send, then all receive, in order."""
    states = [START] * len(links)
    results: list[list[tuple]] = [[] for _ in links]
    for k in range(steps):
        for link, q in zip(links, states):
            link.send(k, q, reference(k * H))
        for i, link in enumerate(links):
            v1, v2, diagnostics = link.receive()
            results[i].append((v1, v2, tuple(diagnostics)))
            states[i] = plant_step(states[i], v1, v2)
    return results


# -- frames -----------------------------------------------------------------------------------


@pytest.mark.parametrize("count", [1, 6, FRAME_MAX_ENTRIES])
def test_a_frame_holds_its_entries_in_order(count):
    entries = [(slot * 7, bytes([slot % 256]) * SEALED_MEASUREMENT_SIZE) for slot in range(count)]
    frame = encode_frame(entries)
    assert frame[:2] == FRAME_MAGIC and frame[2] == PROTOCOL_VERSION and frame[3] == count
    assert len(frame) == FRAME_HEADER_SIZE + count * (4 + SEALED_MEASUREMENT_SIZE)
    assert decode_frame(frame, SEALED_MEASUREMENT_SIZE) == entries


@pytest.mark.parametrize("count", [0, FRAME_MAX_ENTRIES + 1])
def test_a_frame_of_no_entries_or_too_many_is_refused(count):
    with pytest.raises(ValueError, match=r"a frame holds 1 to 255 entries, got"):
        encode_frame([(0, bytes(SEALED_COMMAND_SIZE))] * count)


def _good_frame() -> bytes:
    return encode_frame([(3, bytes(SEALED_COMMAND_SIZE)), (4, bytes(SEALED_COMMAND_SIZE))])


@pytest.mark.parametrize("payload, code, message", [
    (b"WG", "bad_length", r"at least 4 bytes, got 2"),
    (b"XX" + _good_frame()[2:], "bad_version", rf"group frame \(b'WG'\), got magic b'XX' version {PROTOCOL_VERSION}"),
    (b"WG\x02" + _good_frame()[3:], "bad_version", r"got magic b'WG' version 2"),
    (_good_frame()[:-1], "bad_length", r"a frame of 2 entries of 140-byte records is 292 bytes, got 291"),
    (b"WG" + bytes([PROTOCOL_VERSION, 0]), "bad_length", r"a frame of 0 entries"),
])
def test_a_malformed_frame_is_refused_with_what_is_wrong(payload, code, message):
    with pytest.raises(ProtocolError, match=message) as raised:
        decode_frame(payload, SEALED_COMMAND_SIZE)
    assert raised.value.code == code


# -- the service's groups ---------------------------------------------------------------------


def test_links_of_a_group_give_the_numbers_of_links_alone_in_one_frame_each_way(inproc):
    service, service_session, client = inproc
    kinds = ["hc", "fc", "ftc"]
    alone = []
    for kind in kinds:
        link = ZenohLink(client, service.service_id, step_timeout=5.0)
        link.open(kind=kind, gains=None, geometry=GEOMETRY, h=H)
        alone.append(bits(closed_loop(link, 40)))
        link.close()
    seen = service_session.declare_subscriber(f"{service.keys.base}/slot/*/*",
                                              zenoh.handlers.RingChannel(4096))
    try:
        with ZenohLockstepGroup(client, service.service_id, step_timeout=5.0, frame_size=3) as group:
            links = _members(group, kinds)
            together = _together(links, 40)
            frames = []

            def all_seen() -> bool:
                # the service's put reaches its own session's subscriber, and this one, after the
                # client may already have the frame it carried: take what came until all did
                frames.extend((str(s.key_expr), len(s.payload.to_bytes())) for s in iter(seen.try_recv, None))
                return len(frames) >= 80

            assert wait_until(all_seen, timeout=5), frames[-4:]
            group_session = service._sessions[group.sid]
            assert isinstance(group_session, LockstepGroup)
            assert group_session.steps == 40 and group_session.strays == 0
            assert [service._sessions[link.sid].steps for link in links] == [40, 40, 40]
            for link in links:
                link.close()
    finally:
        seen.undeclare()
    assert [bits(r) for r in together] == alone
    # one frame a step each way on the group's keys, nothing on the members' own data keys
    meas = FRAME_HEADER_SIZE + 3 * (4 + SEALED_MEASUREMENT_SIZE)
    cmd = FRAME_HEADER_SIZE + 3 * (4 + SEALED_COMMAND_SIZE)
    assert frames.count((group.keys.meas, meas)) == 40
    assert frames.count((group.keys.cmd, cmd)) == 40
    member_keys = {key for link in links for key in (link.keys.meas, link.keys.cmd)}
    assert not [key for key, _ in frames if key in member_keys]


def test_the_default_frame_is_half_the_group(inproc):
    service, service_session, client = inproc
    seen = service_session.declare_subscriber(f"{service.keys.base}/slot/*/meas",
                                              zenoh.handlers.RingChannel(1024))
    try:
        with ZenohLockstepGroup(client, service.service_id, step_timeout=5.0) as group:
            links = _members(group, ["hc"] * 5)
            _together(links, 4)
            sizes = []
            assert wait_until(lambda: sizes.extend(len(s.payload.to_bytes()) for s in iter(seen.try_recv, None))
                              or len(sizes) >= 8, timeout=5), sizes
            for link in links:
                link.close()
    finally:
        seen.undeclare()
    entry = 4 + SEALED_MEASUREMENT_SIZE
    # five links: a frame of three as the third is staged, one of two when the first waits
    assert sizes == [FRAME_HEADER_SIZE + 3 * entry, FRAME_HEADER_SIZE + 2 * entry] * 4


@pytest.mark.serial
def test_a_law_error_fails_its_own_step_and_not_the_others(inproc):
    service, _, client = inproc
    with ZenohLockstepGroup(client, service.service_id, step_timeout=5.0) as group:
        failing, healthy = _members(group, [FailsAtFive.kind, "hc"])
        _together([failing, healthy], 5)
        failing.send(5, START, reference(5 * H))
        healthy.send(5, START, reference(5 * H))
        started = time.monotonic()
        with pytest.raises(LinkError, match=r"fails_at_five.*no command at k = 5") as raised:
            failing.receive()
        assert raised.value.code == "law_error"
        assert time.monotonic() - started < 2.0   # the error document, not the 5 s step timeout
        v1, v2, _ = healthy.receive()
        assert all(map(lambda v: v == v, (v1, v2)))
        healthy.close()
        failing.close()


def test_a_member_whose_session_ended_times_out_alone(inproc):
    service, _, client = inproc
    with ZenohLockstepGroup(client, service.service_id, step_timeout=0.3) as group:
        ended, healthy = _members(group, ["hc", "hc"])
        _together([ended, healthy], 3)
        reply = service.handle_control(json.dumps({"op": "close", "session": ended.sid}).encode())
        assert reply["ok"]
        ended.send(3, START, reference(3 * H))
        healthy.send(3, START, reference(3 * H))
        with pytest.raises(ControllerTimeout, match=r"no command for seq 4 \(k=3\) within 0.3 s"):
            ended.receive()   # woken by its watchdog through the group's cmd key
        healthy.receive()
        assert wait_until(lambda: service._sessions[group.sid].strays == 1)
        assert closed_loop(healthy, 2, k0=4)   # a link alone in the group, stepped on its own
        healthy.close()
        ended.close()


def test_an_answer_that_came_is_taken_even_when_its_turn_comes_after_the_step_timeout(inproc):
    """The thread that waits is the one that ends the group's other runs (their files, their
    close): a member whose turn comes late finds its answer, not a timeout."""
    service, _, client = inproc
    with ZenohLockstepGroup(client, service.service_id, step_timeout=0.2, frame_size=1) as group:   # a frame each: the late answer waits in the ring
        first, late = _members(group, ["hc", "fc"])
        for link in (first, late):
            link.send(0, START, reference(0.0))
        first.receive()
        time.sleep(0.5)   # past the late member's step timeout, its answer long in
        v1, v2, _ = late.receive()
        law = make_law("fc", geometry=GEOMETRY, h=H)
        assert (v1, v2) == law.step(0, START, reference(0.0))   # its own answer, bit for bit
        # a step whose answer never comes (its session closed on the service) still times out
        assert service.handle_control(json.dumps({"op": "close", "session": late.sid}).encode())["ok"]
        late.send(1, START, reference(H))
        time.sleep(0.3)
        with pytest.raises(ControllerTimeout, match=r"no command for seq 2 \(k=1\) within 0\.2 s"):
            late.receive()


def test_an_entry_of_a_session_outside_the_group_is_dropped(inproc):
    service, _, client = inproc
    outsider = ZenohLink(client, service.service_id, step_timeout=5.0)
    outsider.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
    with ZenohLockstepGroup(client, service.service_id) as group:
        record = SessionCipher(outsider.sid, outsider.keys).sealer("meas")(
            encode_measurement(1, 0, START, reference(0.0)))
        client.put(group.keys.meas, encode_frame([(outsider.slot, record)]))
        group_session = service._sessions[group.sid]
        assert wait_until(lambda: group_session.strays == 1)
        assert service._sessions[outsider.sid].steps == 0   # not stepped: its command would go to the group
        client.put(group.keys.meas, b"WG\x03\x01 not a frame")
        assert wait_until(lambda: group_session.bad_frames == 1)
    assert closed_loop(outsider, 2)   # the same record on its own key is its own
    outsider.close()


def test_an_open_into_no_group_or_in_real_time_is_refused(inproc):
    service, _, client = inproc
    nowhere = ZenohLink(client, service.service_id)
    with pytest.raises(ProtocolError, match=r"no open group 00000000…"):
        service._group_of("00" * 16, "lockstep")
    with ZenohLockstepGroup(client, service.service_id) as group:
        with pytest.raises(LinkError, match=r"a group steps lockstep sessions only, got timing 'realtime'"):
            group.link().open(kind="hc", gains=None, geometry=GEOMETRY, h=H, timing="realtime")
        request = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "hc", "gains": None},
                   "timing": "realtime", "group": group.sid}
        reply = nowhere.request(request, instance=service.instance_id)
        assert reply["error"]["code"] == "bad_field" and reply["error"]["field"] == "group"
        member = group.link()
        member.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        with pytest.raises(LinkError, match=r"a link of a group is lockstep: publish\(\) is for real time"):
            member.publish(0, START, reference(0.0))
        member.close()
    request = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "hc", "gains": None},
               "group": group.sid}   # closed with the with block
    reply = nowhere.request(request, instance=service.instance_id)
    assert reply["error"]["code"] == "unknown_session" and reply["error"]["field"] == "group"
    assert nowhere.request({"op": "open_group", "version": 2}, instance=service.instance_id)["error"]["code"] \
        == "bad_version"


@pytest.mark.parametrize("frame_size", [0, 256, 2.0, True])
def test_a_frame_size_out_of_range_is_refused(frame_size):
    with pytest.raises(ValueError, match=r"frame_size: got .*, expected an integer in \[1, 255\]"):
        ZenohLockstepGroup(None, frame_size=frame_size)


# -- the orchestrator -------------------------------------------------------------------------


def test_a_reproduction_steps_its_runs_as_one_group(tmp_path, monkeypatch):
    import wmr_cosim

    frames = []
    flush = ZenohLockstepGroup.flush

    def counted(self):
        frames.append(len(self._staged))
        flush(self)

    monkeypatch.setattr(ZenohLockstepGroup, "flush", counted)
    results = wmr_cosim.reproduce(tmp_path, overrides={"simulation.duration": 0.05}, link="zenoh")
    assert {r.metrics["status"] for r in results.values()} == {"ok"}
    assert sum(frames) == sum(r.metrics["steps"] for r in results.values()) > 0   # every measurement in a frame
    assert max(frames) == 3        # two frames a step: half the group each


def test_a_reproduction_with_faults_uses_no_group(tmp_path, monkeypatch):
    import wmr_cosim

    frames = []
    monkeypatch.setattr(ZenohLockstepGroup, "open", lambda self: frames.append("opened") or self)
    results = wmr_cosim.reproduce(tmp_path, overrides={"simulation.duration": 0.05, "faults.command_delay": 0.002},
                                  link="zenoh")
    assert {r.metrics["status"] for r in results.values()} == {"ok"}
    assert frames == []   # fault-injecting links get a thread each: no group, whose links share one


def test_a_service_without_groups_gets_one_link_per_run(tmp_path):
    from orchestration.reproduce import _group_links
    import contextlib

    class NoGroups:
        def open(self):
            raise LinkError("got 'open_group', expected one of open, close, list, health", code="bad_request")

    class Refused:
        def open(self):
            raise LinkError("the service is full", code="bad_field")

    with contextlib.ExitStack() as stack:
        assert _group_links(stack, NoGroups) is None
        with pytest.raises(LinkError, match="the service is full"):
            _group_links(stack, Refused)
