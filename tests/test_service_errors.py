"""Malformed input to the controller service: every case answered, nobody else affected.

A healthy lockstep session runs in a background thread through the whole module's abuse and
must end bit-identical to a solo in-process run.
"""

from __future__ import annotations

import json
import math
import secrets
import struct
import threading
import time

import pytest
import zenoh

from controller_service.protocol import FLAG_RESET, MEASUREMENT, PROTOCOL_VERSION, SessionCipher, encode_measurement
from controller_service.robot import RobotGeometry
from controller_service.service import CLOSED_GRACE
from orchestration.links import InprocLink, LinkError, ZenohLink

from _zenoh_helpers import (GEOMETRY, H, START, ErrorCollector, SealedPublisher, bits, cipher_of, closed_loop,
                            control, plant_step, reference, wait_until)

Q = (-2.0, -1.0, math.atan(math.pi), 0.0)
#: How long (s) to wait for an answer that must not come: the service answers a measurement as
#: its dispatcher takes it, so this is a generous bound, not a period to outwait.
SILENCE_S = 0.2
REF = (0.0, 1.0, 0.0, 0.0, 0.0, math.pi, 0.0, -math.pi ** 3)


@pytest.fixture(scope="module")
def healthy(zsession, service):
    """A lockstep session stepping in the background until the module's last test stops it."""
    outcome: dict = {"results": []}
    started = threading.Event()
    stop = threading.Event()

    def drive() -> None:
        results = outcome["results"]
        try:
            with ZenohLink(zsession, service.service_id) as link:
                link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
                started.set()
                q = START
                k = 0
                while not stop.is_set():
                    v1, v2, diagnostics = link.step(k, q, reference(k * H))
                    results.append((v1, v2, diagnostics))
                    q = plant_step(q, v1, v2)
                    k += 1
        except BaseException as exc:   # reported by the final test
            outcome["error"] = exc
            started.set()

    thread = threading.Thread(target=drive, name="healthy-session")
    thread.start()
    assert started.wait(10)
    yield thread, stop, outcome
    stop.set()
    thread.join(timeout=60)


@pytest.fixture()
def victim(zsession, service, healthy):
    """An open lockstep session whose meas key the test writes garbage to (sealed with its key)."""
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        collector = ErrorCollector(zsession, link.keys.err, link)
        publisher = SealedPublisher(zsession, link)
        yield link, publisher, collector
        publisher.undeclare()
        collector.close()


def _with_byte(record: bytes, offset: int, value: int) -> bytes:
    return record[:offset] + bytes([value]) + record[offset + 1:]


def _with_double(record: bytes, index: int, value: float) -> bytes:
    offset = 16 + 8 * index
    return record[:offset] + struct.pack("<d", value) + record[offset + 8:]


GOOD = encode_measurement(77, 5, Q, REF)

BAD_RECORDS = [
    ("short", GOOD[:50], "bad_length", None, 77),
    ("tiny", GOOD[:5], "bad_length", None, None),
    ("long", GOOD + b"\x00", "bad_length", None, 77),
    ("empty", b"", "bad_length", None, None),
    ("version", _with_byte(GOOD, 0, PROTOCOL_VERSION + 1), "bad_version", None, 77),
    ("kind", _with_byte(GOOD, 1, MEASUREMENT + 1), "bad_kind", None, 77),
    ("nan_x", _with_double(GOOD, 0, math.nan), "not_finite", "x", 77),
    ("inf_phi", _with_double(GOOD, 3, math.inf), "not_finite", "phi", 77),
    ("minus_inf_ref", _with_double(GOOD, 9, -math.inf), "not_finite", "ref.dy", 77),
]


@pytest.mark.parametrize("name, payload, code, field, seq", BAD_RECORDS, ids=[case[0] for case in BAD_RECORDS])
def test_malformed_measurement_is_answered_on_the_err_key(victim, name, payload, code, field, seq):
    link, publisher, collector = victim
    publisher.put(payload)
    documents = collector.wait_for(1)
    assert len(documents) == 1, documents
    document = documents[0]
    assert document["code"] == code
    assert document.get("field") == field
    assert document.get("seq") == seq
    assert document["message"]
    # The session carries on: its next step is answered as if nothing happened. The record used
    # seq 77 up (§6.1), so the link's counter goes on after it.
    link._seq = max(link._seq, 77)
    with InprocLink() as solo:
        solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        assert bits(closed_loop(link, 3)) == bits(closed_loop(solo, 3))


def test_an_error_for_the_current_step_raises_link_error(zsession, service, healthy):
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        with pytest.raises(LinkError, match="not finite") as caught:
            link.step(0, (math.nan, 0.0, 0.0, 0.0), REF)
        assert caught.value.code == "not_finite" and caught.value.field == "x"
        with InprocLink() as solo:   # and the session still works
            solo.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            assert bits(closed_loop(link, 3)) == bits(closed_loop(solo, 3))


def test_a_measurement_on_a_slot_without_session_gets_a_plaintext_unknown_session(zsession, service, healthy):
    with ZenohLink(zsession, service.service_id) as link:   # a slot the service has handed out
        link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        closed_loop(link, 3)
        keys, slot, seal = link.keys, link.slot, cipher_of(link).sealer("meas")
    time.sleep(CLOSED_GRACE + 0.05)
    collector = ErrorCollector(zsession, keys.err)
    try:
        # sealed or not, the service holds no key for the slot: the answer carries nothing secret
        zsession.put(keys.meas, seal(encode_measurement(12, 3, Q, REF)))
        zsession.put(keys.meas, b"anything")
        documents = collector.wait_for(2)
    finally:
        collector.close()
    assert documents == [{"code": "unknown_session", "message": f"no open session on slot {slot}",
                          "field": "session"}] * 2


def test_a_slot_never_handed_out_is_not_answered(zsession, service, healthy):
    # the keys the service puts on stay a bounded set: only slots of its pool are answered
    base = f"wmr/ctl/{service.service_id}/i/{service.instance_id}/slot/{10**6}"
    collector = ErrorCollector(zsession, f"{base}/err")
    try:
        zsession.put(f"{base}/meas", encode_measurement(12, 0, Q, REF))
        time.sleep(SILENCE_S)
    finally:
        collector.close()
    assert collector.documents == []


def test_an_open_sessions_measurements_get_no_unknown_session_answer(zsession, service):
    # Every measurement goes through the service's dispatcher, which answers those of slots
    # without a session; only its lookup hands these to their session instead. Silence.
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        collector = ErrorCollector(zsession, link.keys.err, link)
        try:
            closed_loop(link, 200)
            time.sleep(SILENCE_S)
            assert collector.documents == [] and collector.plaintext == []
        finally:
            collector.close()


@pytest.mark.serial   # within the 0.5 s grace and after it, on Zenoh's own delivery
def test_a_closed_session_is_unknown_once_its_grace_period_has_passed(zsession, service):
    link = ZenohLink(zsession, service.service_id)
    link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
    keys = link.keys
    closed_loop(link, 50)
    seal = cipher_of(link).sealer("meas")
    collector = ErrorCollector(zsession, keys.err)
    try:
        link.close()
        # Measurements its client sent before closing may still be on their way: they must not
        # come back as unknown_session, and neither does one sent within the grace period.
        zsession.put(keys.meas, seal(encode_measurement(76, 50, Q, REF)))
        time.sleep(CLOSED_GRACE / 2)
        assert collector.documents == []
        time.sleep(CLOSED_GRACE / 2 + 0.05)
        zsession.put(keys.meas, seal(encode_measurement(77, 50, Q, REF)))
        documents = collector.wait_for(1)
    finally:
        collector.close()
    assert [(d["code"], d.get("seq")) for d in documents] == [("unknown_session", None)]


def test_a_flood_of_sealed_garbage_is_answered_but_logged_sparingly(zsession, service, victim):
    link, _, collector = victim
    # BLOCK so that every packet reaches the service; its error documents may be dropped
    # under the flood (the err publisher is DROP), which is the point of that choice.
    flood = SealedPublisher(zsession, link, congestion_control=zenoh.CongestionControl.BLOCK)
    for i in range(10_000):   # each with a fresh seq: else all but the first are replays, unanswered
        flood.put(struct.pack("<BBHI", PROTOCOL_VERSION, MEASUREMENT, 0, i + 1) + b"garbage")
    flood.undeclare()
    link._seq = 10_000

    def errors_counted() -> int:
        return link.request({"op": "health"})["sessions"][link.sid[:8]]["errors"]

    assert wait_until(lambda: errors_counted() >= 10_000, timeout=30), errors_counted()
    assert errors_counted() == 10_000
    assert collector.documents, "no error document arrived at all"
    assert {document["code"] for document in collector.documents} == {"bad_length"}
    flood_lines = [line for line in service.log_lines if f"session {link.sid[:8]}:" in line and "bad_length" in line]
    assert 10 <= len(flood_lines) <= 30   # the first 10, then every 1000th
    # The flooded session itself still works.
    with InprocLink() as solo:
        solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        assert bits(closed_loop(link, 3)) == bits(closed_loop(solo, 3))


def test_a_flood_of_unsealed_records_is_dropped_counted_and_logged_once(zsession, service, victim):
    link, _, collector = victim
    flood = SealedPublisher(zsession, link, congestion_control=zenoh.CongestionControl.BLOCK)
    # right layout and key expression, wrong key: sealed under a guessed session id
    forged = SessionCipher(secrets.token_hex(16), link.keys).sealer("meas")
    for i in range(5_000):
        flood.put_raw(encode_measurement(i + 1, i, Q, REF))
        flood.put_raw(forged(encode_measurement(i + 1, i, Q, REF)))
    flood.undeclare()

    def report() -> dict:
        return link.request({"op": "health"})["sessions"][link.sid[:8]]

    assert wait_until(lambda: report()["unauthenticated"] >= 10_000, timeout=30), report()
    assert (report()["unauthenticated"], report()["errors"], report()["steps"]) == (10_000, 0, 0)
    time.sleep(0.2)
    assert collector.documents == [] and collector.plaintext == []   # never answered
    lines = [line for line in service.log_lines if f"session {link.sid[:8]}:" in line and "not sealed" in line]
    assert 1 <= len(lines) <= 3   # once per burst
    with InprocLink() as solo:
        solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        assert bits(closed_loop(link, 3)) == bits(closed_loop(solo, 3))


def test_reset_flag_on_a_bad_record_does_not_reset(victim):
    link, publisher, collector = victim
    with InprocLink() as solo:
        solo.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
        expected = closed_loop(solo, 6)
    first = closed_loop(link, 3)
    publisher.put(_with_double(encode_measurement(link._seq + 1, 0, Q, REF, FLAG_RESET), 2, math.nan))
    link._seq += 1
    assert collector.wait_for(1)[0]["code"] == "not_finite"
    q = START
    for v1, v2, _ in first:
        q = plant_step(q, v1, v2)
    rest = closed_loop(link, 3, k0=3, q0=q)
    # Same as an uninterrupted run: the rejected record's reset flag was not acted on.
    assert bits(first + rest) == bits(expected)


def _open_request(**overrides) -> dict:
    request = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "hc", "gains": None},
               "robot": {"l": 0.5, "delta": 0.3, "phi_max": 1.45}, "h": 0.001, "timing": "lockstep"}
    request.update(overrides)
    return request


BAD_CONTROL = [
    ("not_json", b"{not json", "bad_request", None),
    ("not_utf8", b"\xff\xfe", "bad_request", None),
    ("array", b"[1, 2]", "bad_request", None),
    ("no_op", json.dumps({"version": PROTOCOL_VERSION}), "bad_request", "op"),
    ("unknown_op", json.dumps({"op": "explode"}), "bad_request", "op"),
    ("bad_version", json.dumps(_open_request(version=PROTOCOL_VERSION + 1)), "bad_version", "version"),
    ("version_1", json.dumps(_open_request(version=1)), "bad_version", "version"),
    ("version_2", json.dumps(_open_request(version=2, client="c" * 32)), "bad_version", "version"),
    ("unknown_open_field", json.dumps(_open_request(extra=1)), "bad_field", "extra"),
    ("unknown_list_field", json.dumps({"op": "list", "verbose": True}), "bad_field", "verbose"),
    ("client_is_gone_in_v3", json.dumps(_open_request(client="c" * 32)), "bad_field", "client"),
    ("no_version", json.dumps({k: v for k, v in _open_request().items() if k != "version"}), "bad_version", "version"),
    ("bad_gain", json.dumps(_open_request(controller={"kind": "hc", "gains": {"beta2": -1.0}})),
     "bad_field", "controller.gains.beta2"),
    ("unknown_gain", json.dumps(_open_request(controller={"kind": "hc", "gains": {"nope": 1.0}})),
     "bad_field", "controller.gains.nope"),
    ("gain_not_number", json.dumps(_open_request(controller={"kind": "fc", "gains": {"kp1": "x"}})),
     "bad_field", "controller.gains.kp1"),
    ("unknown_kind", json.dumps(_open_request(controller={"kind": "pid"})), "unknown_law", "controller.kind"),
    ("kind_not_a_string", json.dumps(_open_request(controller={"kind": ["hc"]})), "bad_field", "controller.kind"),
    ("no_controller", json.dumps({k: v for k, v in _open_request().items() if k != "controller"}),
     "bad_field", "controller"),
    ("bad_robot_l", json.dumps(_open_request(robot={"l": -0.5})), "bad_field", "robot.l"),
    ("bad_robot_phi_max", json.dumps(_open_request(robot={"phi_max": 2.0})), "bad_field", "robot.phi_max"),
    ("unknown_robot_field", json.dumps(_open_request(robot={"wheels": 4})), "bad_field", "robot.wheels"),
    ("bad_h", json.dumps(_open_request(h=0)), "bad_field", "h"),
    ("bad_timing", json.dumps(_open_request(timing="sometimes")), "bad_field", "timing"),
    ("bad_period", json.dumps(_open_request(timing="realtime", period=-1)), "bad_field", "period"),
    ("close_unknown", json.dumps({"op": "close", "session": "0" * 32}), "unknown_session", "session"),
]


@pytest.mark.parametrize("name, payload, code, field", BAD_CONTROL, ids=[case[0] for case in BAD_CONTROL])
def test_bad_control_request_is_answered_with_an_error_naming_it(zsession, service, healthy, name, payload,
                                                                  code, field):
    reply = control(zsession, service.service_id, payload)
    assert reply["ok"] is False
    assert reply["error"]["code"] == code
    assert reply["error"].get("field") == field
    assert reply["error"]["message"]


def test_link_open_raises_link_error_naming_the_field(zsession, service, healthy):
    with pytest.raises(LinkError, match=r"^controller\.gains\.beta2: got -1\.0, expected > 0$") as caught:
        with ZenohLink(zsession, service.service_id) as link:
            link.open(kind="hc", gains={"beta2": -1.0}, geometry=GEOMETRY, h=H)
    assert caught.value.code == "bad_field" and caught.value.field == "controller.gains.beta2"
    with pytest.raises(LinkError, match=r"^controller\.kind: got 'pid'"):
        with ZenohLink(zsession, service.service_id) as link:
            link.open(kind="pid", gains=None, geometry=GEOMETRY, h=H)
    with pytest.raises(LinkError, match=r"^h: got -0\.001"):
        with ZenohLink(zsession, service.service_id) as link:
            link.open(kind="fc", gains=None, geometry=RobotGeometry(), h=-0.001)
    # The in-process link reports the same way.
    with pytest.raises(LinkError, match=r"^controller\.gains\.beta2: got -1\.0, expected > 0$"):
        InprocLink().open(kind="hc", gains={"beta2": -1.0}, geometry=GEOMETRY, h=H)


# -- the k, seq and flags rules (docs/protocol.md §6.1) ------------------------------------------

def _record(seq: int, k: int, flags: int = 0) -> bytes:
    return struct.pack("<BBHIq12d", PROTOCOL_VERSION, MEASUREMENT, flags, seq, k, *Q, *REF)


RULE_BREAKS = [
    ("unknown_flag_bits", [_record(1, 0, 0xFFFE)], "bad_flags", "flags"),
    ("reset_plus_unknown_bit", [_record(1, 0), _record(2, 1, FLAG_RESET | 0x8000)], "bad_flags", "flags"),
    ("negative_k_first", [_record(1, -5)], "bad_k", "k"),
    ("negative_k_with_reset", [_record(1, 0), _record(2, -1, FLAG_RESET)], "bad_k", "k"),
    ("k_jump", [_record(1, 0), _record(2, 999_999)], "bad_k", "k"),
    ("k_repeated", [_record(1, 7), _record(2, 7)], "bad_k", "k"),
    ("k_backwards", [_record(1, 7), _record(2, 8), _record(3, 7)], "bad_k", "k"),
]

#: §6.1: a sealed record whose seq does not follow the last one is a replay: dropped unanswered
SEQ_REPLAYS = [
    ("seq_repeated", [_record(5, 0), _record(5, 1)]),
    ("seq_backwards", [_record(5, 0), _record(4, 1)]),
    ("seq_half_the_circle_ahead", [_record(5, 0), _record(5 + 2**31, 1)]),
    ("after_a_refused_record", [_record(5, 0), _record(6, 99)]),   # k = 99 refused (bad_k), its seq used up
]

RULE_KEEPERS = [
    ("first_k_anywhere", [_record(1, 12_345)]),
    ("reset_restarts_k", [_record(1, 0), _record(2, 1), _record(3, 0, FLAG_RESET), _record(4, 1)]),
    ("reset_jumps_k", [_record(1, 0), _record(2, 500, FLAG_RESET)]),
    ("seq_gap", [_record(1, 0), _record(10, 1)]),
    ("seq_wraps", [_record(2**32 - 1, 0), _record(0, 1), _record(1, 2)]),
]


class _Commands:
    def __init__(self, session: zenoh.Session, link: ZenohLink) -> None:
        self.seqs: list[int] = []
        open_cmd = cipher_of(link).opener("cmd")
        self._subscriber = session.declare_subscriber(link.keys.cmd, lambda s: self.seqs.append(
            struct.unpack_from("<I", open_cmd(s.payload.to_bytes()), 4)[0]))

    def close(self) -> None:
        self._subscriber.undeclare()


@pytest.mark.parametrize("name, records, code, field", RULE_BREAKS, ids=[case[0] for case in RULE_BREAKS])
def test_a_measurement_breaking_a_rule_is_refused_and_not_stepped(zsession, victim, name, records, code, field):
    link, publisher, collector = victim
    commands = _Commands(zsession, link)
    try:
        for record in records[:-1]:
            publisher.put(record)
            seq = struct.unpack_from("<I", record, 4)[0]
            assert wait_until(lambda: seq in commands.seqs), (name, commands.seqs, collector.documents)
        publisher.put(records[-1])
        documents = collector.wait_for(1)
        assert [(d["code"], d.get("field"), d.get("seq")) for d in documents] == [
            (code, field, struct.unpack_from("<I", records[-1], 4)[0])]
        assert len(commands.seqs) == len(records) - 1   # no command for the refused record
    finally:
        commands.close()
    # refused, not stepped: the session's step count is that of the accepted records
    assert link.request({"op": "health"})["sessions"][link.sid[:8]]["steps"] == len(records) - 1


@pytest.mark.parametrize("name, records", SEQ_REPLAYS, ids=[case[0] for case in SEQ_REPLAYS])
def test_a_sealed_record_whose_seq_does_not_follow_is_dropped_as_a_replay(zsession, victim, name, records):
    link, publisher, collector = victim
    commands = _Commands(zsession, link)
    try:
        publisher.put(records[0])
        assert wait_until(lambda: commands.seqs == [5]), (commands.seqs, collector.documents)
        refused = name == "after_a_refused_record"
        if refused:
            publisher.put(records[1])
            assert [d["code"] for d in collector.wait_for(1)] == ["bad_k"]
        publisher.put(records[1] if not refused else _record(6, 1))   # the same seq again
        health = link.request({"op": "health"})["sessions"]
        assert wait_until(lambda: link.request({"op": "health"})["sessions"][link.sid[:8]]["replays"] == 1), health
        time.sleep(0.1)
        assert commands.seqs == [5] and len(collector.documents) == int(refused)   # nothing more sent
    finally:
        commands.close()
    report = link.request({"op": "health"})["sessions"][link.sid[:8]]
    assert (report["steps"], report["replays"], report["unauthenticated"]) == (1, 1, 0)


@pytest.mark.parametrize("name, records", RULE_KEEPERS, ids=[case[0] for case in RULE_KEEPERS])
def test_measurements_within_the_rules_are_all_answered(zsession, victim, name, records):
    link, publisher, collector = victim
    commands = _Commands(zsession, link)
    try:
        for record in records:
            publisher.put(record)
        expected = [struct.unpack_from("<I", record, 4)[0] for record in records]
        assert wait_until(lambda: len(commands.seqs) == len(records)), (commands.seqs, collector.documents)
        assert commands.seqs == expected
        assert collector.documents == []
    finally:
        commands.close()


def test_zz_healthy_session_was_unaffected(healthy):
    """Runs last in this module: the background session ended bit-identical to a solo run."""
    thread, stop, outcome = healthy
    stop.set()
    thread.join(timeout=60)
    assert not thread.is_alive()
    assert "error" not in outcome, outcome.get("error")
    results = outcome["results"]
    assert len(results) > 100   # it really ran alongside the other tests
    with InprocLink() as solo:
        solo.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        assert bits(results) == bits(closed_loop(solo, len(results)))


def test_a_non_finite_command_is_never_published_and_reset_recovers(zsession, service, healthy):
    reference_at = lambda k: reference(k * H)   # noqa: E731
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        link.step(0, START, reference_at(0))
        huge = (1e308, -1e308, 1e308, 0.0)      # finite, valid on the wire, but the law overflows
        with pytest.raises(LinkError, match=r"not finite.*reset the session") as caught:
            link.step(1, huge, reference_at(1))
        assert caught.value.code == "law_error"
        # the law's state is lost; a reset brings the session back to a fresh law's numbers
        v1, v2, _ = link.step(0, START, reference_at(0), reset=True)
        fresh = InprocLink()
        fresh.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        assert (v1, v2) == fresh.step(0, START, reference_at(0))[:2]

