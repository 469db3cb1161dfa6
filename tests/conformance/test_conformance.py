"""Every rule of docs/protocol.md, checked against a real service subprocess by the minimal client.

Each test names the section of the doc it checks. Nothing here imports the project: the
service is a subprocess (conftest.py), the client is ``wmr_client.py``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re
import secrets
import struct
import time
from pathlib import Path

import pytest
import zenoh
from cryptography.exceptions import InvalidTag

from service_process import IDLE_TIMEOUT, ServiceProcess
from wmr_client import (CHECKPOINT, DIAGNOSTICS, FLAG_RESET, MEASUREMENT, NO_MEASUREMENT, NONCE_SIZE, PREFIX,
                        RESUME_LABEL, VERSION, Client, Command, ControlError, ErrorDocument, Session,
                        encode_measurement, plant_step, proof, reference, seal, session_key, unseal, zenoh_config)

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
H = 0.001
Q0 = (-2.0, -1.0, math.atan(math.pi), 0.0)
#: §4.3: a closed session's records go unanswered for this long, then are unknown_session
CLOSED_GRACE = 0.5
#: §4.6: the bound within which a session whose client token vanished is closed (same host)
CLIENT_GONE_BOUND = 2.0


def documented_error_codes() -> set[str]:
    """The codes of the error-code table of §7 of the doc."""
    text = DOC.read_text(encoding="utf-8")
    section = text[text.index("## 7. Error codes"):]
    section = section[:section.index("\n## ", 1)]
    return set(re.findall(r"^\| `([a-z_]+)` \|", section, flags=re.M))


def run(session, steps: int, k0: int = 0, q0=Q0, flags_at: dict | None = None) -> list[Command]:
    """A closed loop of lockstep steps; every answer must be a command."""
    q, commands = q0, []
    for k in range(k0, k0 + steps):
        answer = session.step(k, q, reference(k * H), (flags_at or {}).get(k, 0))
        assert isinstance(answer, Command), answer
        commands.append(answer)
        q = plant_step(q, answer.v, H)
    return commands


def bits(commands: list[Command]) -> bytes:
    return b"".join(c.bits() for c in commands)


# -- §4 control plane -------------------------------------------------------------------------------

def test_open_reply_names_the_session_its_slot_and_the_slot_keys(client, service):
    session = client.open("hc")
    reply = session.reply
    assert reply["ok"] is True and reply["version"] == VERSION and reply["instance"] == service.instance_id
    assert re.fullmatch(r"[0-9a-f]{32}", reply["session"])
    assert isinstance(reply["slot"], int) and reply["slot"] >= 0
    base = f"{PREFIX}/{service.service_id}/i/{service.instance_id}/slot/{reply['slot']}"
    assert reply["keys"] == {"meas": f"{base}/meas", "cmd": f"{base}/cmd", "err": f"{base}/err",
                             "ckpt": f"{base}/ckpt", "client": f"{base}/client"}
    assert reply["checkpoint_every"] == 0 and "checkpoint" not in reply   # none asked for
    assert reply["session"] not in json.dumps(reply["keys"])   # §2: the capability is in no key
    assert session.close() == {"ok": True, "session": reply["session"]}


def test_list_and_health_show_the_tag_idle_time_and_never_the_full_id(client):
    session = client.open("ftc")
    run(session, 25)
    listing = client.request({"op": "list"})
    health = client.request({"op": "health"})
    tag = session.sid[:8]
    entry = next(e for e in listing["sessions"] if e["tag"] == tag)
    assert entry["kind"] == "ftc" and entry["timing"] == "lockstep" and entry["steps"] == 25
    assert entry["slot"] == session.slot
    assert 0 <= entry["idle_s"] < IDLE_TIMEOUT
    report = health["sessions"][tag]
    assert report["steps"] == 25 and report["errors"] == 0 and report["idle_s"] >= 0 and report["age_s"] > 0
    assert report["slot"] == session.slot and report["unauthenticated"] == 0 and report["replays"] == 0
    assert health["ok"] and health["service"] and health["open_sessions"] >= 1 and health["uptime_s"] > 0
    assert health["instance"] == client.instance and listing["instance"] == client.instance
    assert session.sid not in json.dumps(listing) + json.dumps(health)
    session.close()


def test_health_says_the_service_is_on_the_ordinary_transport(client):
    # §3.1, §4.5: the suite's service runs without --low-latency
    assert client.request({"op": "health"})["low_latency"] is False


def test_health_says_a_low_latency_service_is_on_the_low_latency_transport():
    # §3.1, §4.5: a client reads the transport it must match from health, and matches it
    process = ServiceProcess("--zenoh-low-latency")
    try:
        with zenoh.open(zenoh_config(process.endpoint, low_latency=True)) as zs:
            c = Client(zs, process.service_id)
            deadline = time.monotonic() + 10
            while True:
                try:
                    health = c.request({"op": "health"}, timeout=1.0)
                    break
                except TimeoutError:   # the client's Zenoh session may still be connecting
                    assert time.monotonic() < deadline, "no health reply from the low-latency service"
            assert health["ok"] is True and health["low_latency"] is True
            session = c.open("hc")
            run(session, 3)   # both ends on the low-latency transport: the data plane works
            session.close()
            c.undeclare_tokens()
    finally:
        process.stop()


BAD_REQUESTS = [
    ("not_json", b"{oops", "bad_request", None),
    ("not_an_object", b"[1]", "bad_request", None),
    ("unknown_op", {"op": "explode"}, "bad_request", "op"),
    ("version_1", {"op": "open", "version": 1}, "bad_version", "version"),
    ("version_2", {"op": "open", "version": 2, "client": "c" * 32, "controller": {"kind": "hc"}}, "bad_version",
     "version"),
    ("version_3", {"op": "open", "version": 3, "controller": {"kind": "hc"}}, "bad_version", "version"),
    ("version_missing", {"op": "open"}, "bad_version", "version"),
    ("unknown_open_field", {"op": "open", "version": VERSION, "extra": 1}, "bad_field", "extra"),
    ("unknown_list_field", {"op": "list", "extra": 1}, "bad_field", "extra"),
    ("unknown_health_field", {"op": "health", "x": None}, "bad_field", "x"),
    ("unknown_close_field", {"op": "close", "session": "0" * 32, "force": True}, "bad_field", "force"),
    ("no_controller", {"op": "open", "version": VERSION}, "bad_field", "controller"),
    ("unknown_kind", {"op": "open", "version": VERSION, "controller": {"kind": "pid"}}, "unknown_law",
     "controller.kind"),
    ("kind_not_a_string", {"op": "open", "version": VERSION, "controller": {"kind": 5}}, "bad_field",
     "controller.kind"),
    ("unknown_gain", {"op": "open", "version": VERSION, "controller": {"kind": "hc", "gains": {"kp1": 1.0}}},
     "bad_field", "controller.gains.kp1"),
    ("gain_not_positive", {"op": "open", "version": VERSION, "controller": {"kind": "fc", "gains": {"kp1": 0}}},
     "bad_field", "controller.gains.kp1"),
    ("robot_l", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "robot": {"l": 0}},
     "bad_field", "robot.l"),
    ("robot_delta", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "robot": {"delta": 0}},
     "bad_field", "robot.delta"),
    ("h", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "h": -1}, "bad_field", "h"),
    ("timing", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "timing": "soon"},
     "bad_field", "timing"),
    ("period", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "timing": "realtime",
                "period": 5}, "bad_field", "period"),
    ("client_is_not_a_v3_member", {"op": "open", "version": VERSION, "controller": {"kind": "hc"},
                                   "client": secrets.token_hex(16)}, "bad_field", "client"),
    ("close_unknown", {"op": "close", "session": "0" * 32}, "unknown_session", "session"),
    ("checkpoint_every", {"op": "open", "version": VERSION, "controller": {"kind": "hc"}, "checkpoint_every": -1},
     "bad_field", "checkpoint_every"),
    ("resume_without_proof", {"op": "resume", "version": VERSION, "checkpoint": "AAAA"}, "bad_field", "proof"),
    ("resume_not_base64", {"op": "resume", "version": VERSION, "checkpoint": "not base64!", "proof": "AAAA"},
     "bad_field", "checkpoint"),
    ("unknown_resume_field", {"op": "resume", "version": VERSION, "checkpoint": "AAAA", "proof": "AAAA", "x": 1},
     "bad_field", "x"),
]


@pytest.mark.parametrize("name, document, code, field", BAD_REQUESTS, ids=[case[0] for case in BAD_REQUESTS])
def test_a_bad_request_gets_one_ok_false_reply_naming_code_and_field(client, name, document, code, field):
    reply = client.request(document)   # §4.1: an ordinary reply, never a Zenoh error reply
    assert reply["ok"] is False
    assert reply["error"]["code"] == code and reply["error"].get("field") == field
    assert isinstance(reply["error"]["message"], str) and reply["error"]["message"]


@pytest.mark.parametrize("on", ["instance", "pool"])
@pytest.mark.parametrize("version", [1, 2, 3])
def test_an_older_client_is_told_what_version_4_needs(client, version, on):
    # §1: on the pool's key too, where an older client sends its open
    key = f"{client.pool}/control" if on == "pool" else None
    reply = client.request({"op": "open", "version": version, "controller": {"kind": "hc"}}, key=key)
    message = reply["error"]["message"]
    assert reply["error"]["code"] == "bad_version" and reply["error"]["field"] == "version"
    assert "slot" in message and "AES-256-GCM" in message and "token" in message and "instance" in message


# -- §8 laws: gain names and defaults -----------------------------------------------------------------

DOCUMENTED_DEFAULTS = {   # §8, copied from the doc's table
    "hc": {"ko1": 100.0, "ko2": 100.0, "lo1": 1.0, "lo2": 1.0, "beta2": 700.0, "beta3": 300.0,
           "beta5": 1200.0, "beta6": 300.0},
    "fc": {"ka1": 15.0, "kv1": 75.0, "kp1": 125.0, "ka2": 15.0, "kv2": 75.0, "kp2": 125.0, "xi1_min": 0.05},
    "ftc": {"k1": 3.0, "k2": 3.0, "k3": 3.0, "k4": 5.0, "alpha": 0.75, "theta_max": 1.5, "w1_min": 0.05},
}
#: §5.2: the diagnostics each law defines (the others are NaN)
DEFINED_DIAGNOSTICS = {"hc": set(DIAGNOSTICS), "fc": {"u1", "u2"}, "ftc": {"u1", "u2"}}


@pytest.mark.parametrize("kind", sorted(DOCUMENTED_DEFAULTS))
def test_the_documented_defaults_are_the_defaults_and_diagnostics_are_as_documented(client, kind):
    implicit = client.open(kind)
    explicit = client.open(kind, gains=DOCUMENTED_DEFAULTS[kind], robot={"l": 0.5, "delta": 0.3, "phi_max": 1.45},
                           h=H, timing="lockstep")
    a, b = run(implicit, 300), run(explicit, 300)
    assert bits(a) == bits(b)   # §6.2: deterministic; and the defaults are what the doc says
    for command in a:
        assert command.version == VERSION and command.kind == 2 and command.status == 0
        defined = {name for name, value in zip(DIAGNOSTICS, command.diagnostics) if not math.isnan(value)}
        assert defined == DEFINED_DIAGNOSTICS[kind]
    other = client.open(kind, gains={next(iter(DOCUMENTED_DEFAULTS[kind])): 2.0})
    assert bits(run(other, 300)) != bits(a)   # a gain really changes the law
    for session in (implicit, explicit, other):
        session.close()


def test_delta_is_part_of_the_law(client):
    near, far = client.open("hc", robot={"delta": 0.3}), client.open("hc", robot={"delta": 0.6})
    assert bits(run(near, 50)) != bits(run(far, 50))
    near.close(), far.close()


# -- §6 lockstep ----------------------------------------------------------------------------------------

def test_a_command_echoes_seq_and_k_and_the_first_step_needs_no_reset(client):
    session = client.open("hc")
    seq = session.send(41, Q0, reference(41 * H), seq=1000)   # any k >= 0, any seq to start
    command = session.answer(seq)
    assert isinstance(command, Command) and (command.seq, command.k) == (1000, 41)
    assert all(math.isfinite(v) for v in command.v)
    session.close()


def test_reset_makes_the_law_fresh_and_may_restart_k(client):
    fresh = run(client.open("hc"), 100)
    session = client.open("hc")
    run(session, 250)
    again = run(session, 100, k0=0, flags_at={0: FLAG_RESET})
    assert bits(again) == bits(fresh)


def test_measurements_are_answered_in_arrival_order(client):
    session = client.open("fc")
    seqs = [session.send(k, Q0, reference(k * H)) for k in range(5)]   # pipelined (§6.2 says: don't)
    answers = [session.answer(seq) for seq in seqs]
    assert [(a.seq, a.k) for a in answers] == list(zip(seqs, range(5)))
    session.close()


def test_commands_are_not_stored_for_a_late_subscriber(client, zsession):
    # §3.3: why the cmd subscriber must exist before the first measurement
    reply = client.request({"op": "open", "version": VERSION, "controller": {"kind": "hc"}})
    keys, key = reply["keys"], session_key(reply["session"])
    token = zsession.liveliness().declare_token(keys["client"])
    zsession.put(keys["meas"], seal(key, keys["meas"], encode_measurement(1, 0, Q0, reference(0.0))))
    time.sleep(0.3)
    got: list[bytes] = []
    sub = zsession.declare_subscriber(keys["cmd"], lambda s: got.append(s.payload.to_bytes()))
    time.sleep(0.3)
    assert got == []
    # k = 1: k = 0 was stepped
    zsession.put(keys["meas"], seal(key, keys["meas"], encode_measurement(2, 1, Q0, reference(H))))
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    assert [Command.decode(unseal(key, keys["cmd"], p)).k for p in got] == [1]
    client.request({"op": "close", "session": reply["session"]})
    token.undeclare()


# -- §5, §6.1, §7: every error code ---------------------------------------------------------------------

def _record(**fields) -> bytes:
    values = {"version": VERSION, "kind": MEASUREMENT, "flags": 0, "seq": 7, "k": 0, "q": Q0,
              "ref": reference(0.0), **fields}
    return struct.pack("<BBHIq4d8d", values["version"], values["kind"], values["flags"], values["seq"],
                       values["k"], *values["q"], *values["ref"])


def _data_error(session, payload: bytes) -> ErrorDocument:
    session.send_raw(payload)
    return session.next_error()


def _code_on_session(kind: str, before: list[bytes], payload: bytes):
    def trigger(client: Client, zsession) -> ErrorDocument:
        session = client.open(kind)
        for record in before:
            session.send_raw(record)
            assert isinstance(session.answer(struct.unpack_from("<I", record, 4)[0]), Command)
        document = _data_error(session, payload)
        # §5.3: the session goes on after an error (seq 1000 follows the records' 7, §6.1)
        assert isinstance(session.answer(session.send(1000, Q0, reference(1.0), FLAG_RESET, seq=1000)), Command)
        session.close()
        return document
    return trigger


def _unknown_session_on_the_data_plane(client: Client, zsession) -> ErrorDocument:
    # §5.3: a measurement on a slot with no open session (here: one just closed, after the grace
    # of §4.3) gets a plaintext unknown_session, without seq: the service holds no key for it
    session = client.open("hc")
    run(session, 2)
    keys = session.keys
    session.close()
    time.sleep(CLOSED_GRACE + 0.1)
    documents: list[ErrorDocument] = []
    sub = zsession.declare_subscriber(keys["err"], lambda s: documents.append(ErrorDocument.decode(
        s.payload.to_bytes())))
    zsession.put(keys["meas"], seal(session.key, keys["meas"], _record(seq=12, k=2)))
    deadline = time.monotonic() + 5
    while not documents and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    return documents[0]


def _control_code(document):
    def trigger(client: Client, zsession) -> ErrorDocument:
        error = client.request(document)["error"]
        return ErrorDocument(error["code"], error["message"], error.get("field"))
    return trigger


ZERO_SPEED = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)   # §5.1: the reference speed must not be zero
#: one way to provoke each documented code: (trigger, expected field, expected seq)
CODE_RECIPES = {
    "bad_request": (_control_code(b"\xff"), None, None),
    "bad_field": (_control_code({"op": "open", "version": VERSION, "extra": 1}), "extra", None),
    "unknown_law": (_control_code({"op": "open", "version": VERSION, "controller": {"kind": "os:system"}}),
                    "controller.kind", None),
    "bad_version": (_code_on_session("hc", [], _record(version=1)), None, 7),
    "bad_length": (_code_on_session("hc", [], _record()[:50]), None, 7),
    "bad_kind": (_code_on_session("hc", [], _record(kind=2)), None, 7),
    "not_finite": (_code_on_session("hc", [], _record(q=(0.0, math.nan, 0.0, 0.0))), "y", 7),
    "law_error": (_code_on_session("hc", [], _record(ref=ZERO_SPEED)), None, 7),
    "bad_flags": (_code_on_session("hc", [], _record(flags=0xFFFE)), "flags", 7),
    "bad_k": (_code_on_session("hc", [], _record(k=-5)), "k", 7),
    "unknown_session": (_unknown_session_on_the_data_plane, "session", None),
    # §4.7: a checkpoint nobody in the pool sealed
    "bad_checkpoint": (_control_code({"op": "resume", "version": VERSION, "checkpoint": base64.b64encode(
        secrets.token_bytes(64)).decode(), "proof": base64.b64encode(secrets.token_bytes(40)).decode()}),
        "checkpoint", None),
}


def test_every_documented_error_code_has_a_recipe():
    assert set(CODE_RECIPES) == documented_error_codes()


@pytest.mark.parametrize("code", sorted(CODE_RECIPES))
def test_every_error_code_is_sent_as_documented(client, zsession, code):
    trigger, field, seq = CODE_RECIPES[code]
    document = trigger(client, zsession)
    assert (document.code, document.field, document.seq) == (code, field, seq)
    assert document.message


def test_an_error_document_has_no_seq_when_the_record_is_shorter_than_8_bytes(client):
    session = client.open("fc")
    document = _data_error(session, b"\x03\x01\x00")
    assert (document.code, document.seq) == ("bad_length", None)
    session.close()


K_AND_SEQ_BREAKS = [   # §6.1, lockstep: (records accepted first, the record refused, code)
    ("negative_k", [], _record(k=-1, flags=FLAG_RESET), "bad_k"),
    ("k_jump", [_record(seq=1, k=0)], _record(seq=2, k=999_999), "bad_k"),
    ("k_repeated", [_record(seq=1, k=3)], _record(seq=2, k=3), "bad_k"),
    ("unknown_flag", [_record(seq=1, k=3)], _record(seq=2, k=4, flags=0x0002), "bad_flags"),
]


@pytest.mark.parametrize("name, before, refused, code", K_AND_SEQ_BREAKS, ids=[c[0] for c in K_AND_SEQ_BREAKS])
def test_out_of_rule_measurements_are_refused_and_not_stepped(client, name, before, refused, code):
    session = client.open("hc")
    for record in before:
        session.send_raw(record)
        assert isinstance(session.answer(struct.unpack_from("<I", record, 4)[0]), Command)
    assert _data_error(session, refused).code == code
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert entry["steps"] == len(before) and entry["errors"] == 1
    session.close()


def test_seq_wraps_and_may_skip(client):
    session = client.open("hc")
    for seq, k in ((2**32 - 2, 0), (2**32 - 1, 1), (0, 2), (5, 3)):
        assert isinstance(session.answer(session.send(k, Q0, reference(k * H), seq=seq)), Command)
    session.close()


# -- §6.3 real time ---------------------------------------------------------------------------------

def test_realtime_ticks_on_the_freshest_measurement_and_k_must_increase(client):
    session = client.open("hc", timing="realtime", period=0.002)
    time.sleep(0.1)
    assert session.commands.empty()   # nothing before the first measurement
    for k in range(40):
        session.send(k, Q0, reference(k * H))
        time.sleep(0.002)
    time.sleep(0.05)
    commands = []
    while not session.commands.empty():
        commands.append(session.commands.get())
    assert len(commands) > 5
    seqs = [c.seq for c in commands]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)   # seq = tick number
    assert all(0 <= c.k < 40 for c in commands) and commands[-1].k == 39
    session.send(39, Q0, reference(0.039))          # k did not increase
    assert session.next_error().code == "bad_k"
    session.send(100, Q0, reference(0.1))           # gaps are allowed in real time
    time.sleep(0.1)
    assert session.errors.empty()
    session.close()


# -- §4.6 session lifetime ------------------------------------------------------------------------------

def _open_tags(client: Client) -> set[str]:
    return {entry["tag"] for entry in client.request({"op": "list"})["sessions"]}


def _unknown_after_grace(zsession, keys: dict) -> str:
    time.sleep(CLOSED_GRACE + 0.1)
    documents: list[ErrorDocument] = []
    sub = zsession.declare_subscriber(keys["err"], lambda s: documents.append(ErrorDocument.decode(
        s.payload.to_bytes())))
    zsession.put(keys["meas"], _record(seq=99, k=500))
    deadline = time.monotonic() + 5
    while not documents and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    return documents[0].code


def test_close_ends_the_session(client, zsession):
    session = client.open("fc")
    run(session, 5)
    keys = session.keys
    session.close()
    assert session.sid[:8] not in _open_tags(client)
    assert _unknown_after_grace(zsession, keys) == "unknown_session"


def test_a_session_ends_when_its_client_token_vanishes(client, zsession, service):
    session = client.open("hc")
    run(session, 5)
    other = Client(zsession, service.service_id, service.instance_id)
    try:
        survivor = other.open("hc")   # another client's session is not affected
        session.undeclare_token()
        deadline = time.monotonic() + CLIENT_GONE_BOUND
        while session.sid[:8] in _open_tags(other):
            assert time.monotonic() < deadline, "the session outlived its client's token"
            time.sleep(0.02)
        assert survivor.sid[:8] in _open_tags(other)
        assert _unknown_after_grace(zsession, session.keys) == "unknown_session"
        session.undeclare()
        survivor.close()
    finally:
        other.undeclare_tokens()


def test_an_idle_session_is_closed_after_the_idle_timeout(client, zsession):
    session = client.open("hc")
    run(session, 3)
    deadline = time.monotonic() + IDLE_TIMEOUT + 2.0
    while session.sid[:8] in _open_tags(client):
        assert time.monotonic() < deadline, "the idle session was not closed"
        time.sleep(0.05)
    assert _unknown_after_grace(zsession, session.keys) == "unknown_session"
    session.undeclare()


def test_the_service_token_goes_when_the_service_stops():
    service = ServiceProcess()
    with zenoh.open(zenoh_config(service.endpoint)) as z:
        alive = f"{PREFIX}/{service.service_id}/i/{service.instance_id}/alive"
        events: list[zenoh.SampleKind] = []
        sub = z.liveliness().declare_subscriber(alive, lambda s: events.append(s.kind), history=True)
        deadline = time.monotonic() + 10
        while zenoh.SampleKind.PUT not in events:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert service.stop() == 0
        deadline = time.monotonic() + 10
        while zenoh.SampleKind.DELETE not in events:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        sub.undeclare()


# -- smaller rules --------------------------------------------------------------------------------------

def test_numbers_are_json_numbers_and_lockstep_ignores_period(client):
    # §4.2: version 4.0 is 4; period is only read in real time; absent gains are the defaults
    reply = client.request({"op": "open", "version": 4.0, "controller": {"kind": "fc"}, "period": 99})
    assert reply["ok"] is True, reply
    assert client.request({"op": "close", "session": reply["session"]})["ok"] is True
    assert client.request({"op": "open", "version": True,
                           "controller": {"kind": "fc"}})["error"]["code"] == "bad_version"


def test_the_reset_flag_of_a_refused_record_is_not_acted_on(client):
    # §5.3: a record that gets an error document is not acted on, FLAG_RESET included
    reference_run = run(client.open("hc"), 6)
    session = client.open("hc")
    first = run(session, 3)
    bad = _record(seq=50, k=0, flags=FLAG_RESET, q=(math.nan, 0.0, 0.0, 0.0))
    assert _data_error(session, bad).code == "not_finite"
    q = Q0
    for command in first:
        q = plant_step(q, command.v, H)
    session.seq = 50
    rest = run(session, 3, k0=3, q0=q)
    assert bits(first + rest) == bits(reference_run)
    session.close()


def test_each_session_has_its_own_token_on_its_slot(client):
    # §4.6: one token per session, on its slot: one going ends that session only
    sessions = [client.open("hc"), client.open("fc")]
    assert sessions[0].slot != sessions[1].slot
    for session in sessions:
        run(session, 3)
    sessions[0].undeclare_token()
    deadline = time.monotonic() + CLIENT_GONE_BOUND
    while sessions[0].sid[:8] in _open_tags(client):
        assert time.monotonic() < deadline, "a session outlived its client's token"
        time.sleep(0.02)
    assert sessions[1].sid[:8] in _open_tags(client)
    run(sessions[1], 2, k0=3)
    sessions[0].undeclare()
    sessions[1].close()


def test_a_closed_sessions_records_go_unanswered_during_the_grace_period(client, zsession):
    # §4.3: no answer at all for 0.5 s after close. Timed from before the close request, which
    # precedes the service's close, so a slow machine can only make answers later, never earlier.
    session = client.open("fc")
    run(session, 3)
    keys = session.keys
    arrivals: list[float] = []
    sub = zsession.declare_subscriber(keys["err"], lambda s: arrivals.append(time.monotonic()))
    close_sent = time.monotonic()
    session.close()
    zsession.put(keys["meas"], _record(seq=77, k=3))
    time.sleep(CLOSED_GRACE + 0.3)
    sub.undeclare()
    assert all(arrived - close_sent >= CLOSED_GRACE for arrived in arrivals), [a - close_sent for a in arrivals]


# -- §2, §4.6 slots -------------------------------------------------------------------------------------

def _raw_open(client: Client, kind: str = "hc") -> dict:
    reply = client.request({"op": "open", "version": VERSION, "controller": {"kind": kind}})
    assert reply["ok"] is True, reply
    return reply


def test_a_slot_is_reused_lowest_first_but_not_during_its_grace_nor_while_a_token_is_on_it(client, zsession):
    first, busy = client.open("hc"), client.open("fc")
    slot = first.slot
    first.close()   # close, then its token goes (Session.close)
    during_grace = client.open("hc")
    assert during_grace.slot not in (slot, busy.slot)
    time.sleep(CLOSED_GRACE + 0.1)
    again = client.open("hc")
    assert again.slot <= slot and again.slot != busy.slot   # the lowest free slot
    # A client that outlives its session (closed here; idle or gone alike) keeps its token, and
    # with it its slot: the next session must not inherit a stale token.
    hung = again.slot
    assert client.request({"op": "close", "session": again.sid})["ok"] is True
    time.sleep(CLOSED_GRACE + 0.1)
    assert _advisory_on(zsession, again, _record(seq=3, k=0)).code == "unknown_session"   # §5.3
    others = [client.open("hc") for _ in range(3)]
    assert hung not in {s.slot for s in others}
    again.undeclare()   # the token goes: the slot is free again
    time.sleep(0.2)
    reused = client.open("hc")
    assert reused.slot <= hung
    for session in (busy, during_grace, *others, reused):
        session.close()


def test_a_session_whose_client_never_declares_its_token_ends_by_the_idle_timeout(client, zsession):
    reply = _raw_open(client)
    tag = reply["session"][:8]
    assert tag in _open_tags(client)
    deadline = time.monotonic() + IDLE_TIMEOUT + 2.0
    while tag in _open_tags(client):
        assert time.monotonic() < deadline, "a session without a token outlived the idle timeout"
        time.sleep(0.05)


def _advisory_on(zsession, session: Session, plaintext: bytes) -> ErrorDocument:
    """The plaintext document a sealed measurement on ``session``'s (free) slot is answered with."""
    documents: list[ErrorDocument] = []
    sub = zsession.declare_subscriber(session.keys["err"], lambda s: documents.append(ErrorDocument.decode(
        s.payload.to_bytes())))
    zsession.put(session.keys["meas"], session.seal(plaintext))
    deadline = time.monotonic() + 5
    while not documents and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    assert documents, "no unknown_session document"
    return documents[0]


# -- §5.4 sealed records ----------------------------------------------------------------------------------

#: §5.4's test vector, copied from the doc
VECTOR_SID = "00112233445566778899aabbccddeeff"
VECTOR_KEY = "0b116d1c63eeda829b8f82523fa31031fc741bcf1a00d439be18d922737534c6"
VECTOR_AAD = "wmr/ctl/default/i/a1b2c3d4/slot/0/meas"
VECTOR_NONCE = "a0a1a2a3a4a5a6a7a8a9aaab"
VECTOR_PLAINTEXT = ("0401000001000000000000000000000000000000000000c0000000000000f0bf000000000000e03f0000000000000000"
                    "0000000000000000000000000000f03f000000000000000000000000000000000000000000000000000000000000e03f"
                    "0000000000000000000000000000d0bf")
VECTOR_SEALED = ("a0a1a2a3a4a5a6a7a8a9aaab060ba8845ff47cc54db2c29cad1d3504a5d79b6be56afe21f2211ddaf1326b28ba040ea3"
                 "722c83e77d3209bdfbcae2bf4cc0fbeb3a56ca33fca0851ea6877c86c72f6257d6771df5e383e10d081b82bbc9e70f40"
                 "5d1c99a3c8bb206e0199521b130b77ee17393c06673ac077fdcf518e59d82fcfc68ae05e440ca911286452c2")
#: §5.6's proof vector
VECTOR_CONTROL = "wmr/ctl/default/i/a1b2c3d4/control"
VECTOR_BLOB = bytes(range(0x40, 0x70))
VECTOR_PROOF_NONCE = "b0b1b2b3b4b5b6b7b8b9babb"
VECTOR_PROOF_AAD = ("776d722d63746c2d763420726573756d6500776d722f63746c2f64656661756c742f692f61316232633364342f636f"
                    "6e74726f6c006f8c40508471ed66a982c13dd5275455008ec1cd33fdbd2351a5d8c8f1574564")
VECTOR_PROOF = ("b0b1b2b3b4b5b6b7b8b9babb8c16c2bf3131b7b8246a312b9128571ed7f442231eeb1491bfab8d2d1279b6d3684b89"
                "15237339ddfc01979f6d96a00b38774e8beb88306d16e44a7fe8a74569b53cd4d0452fbc031ceacc8b74529a3d298a"
                "c8a4e7ad34a2c8d27623b7fcbedb78a8496c733f94032a35a8c95ba0d8e9d6e025a14a4a36c3320e183d9d022923")


def test_the_sealing_matches_the_documents_test_vector():
    key = session_key(VECTOR_SID)
    assert key.hex() == VECTOR_KEY
    plaintext = encode_measurement(1, 0, (-2.0, -1.0, 0.5, 0.0), (0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.0, -0.25))
    assert plaintext.hex() == VECTOR_PLAINTEXT
    sealed = seal(key, VECTOR_AAD, plaintext, bytes.fromhex(VECTOR_NONCE))
    assert sealed.hex() == VECTOR_SEALED and len(sealed) == 12 + 112 + 16
    assert unseal(key, VECTOR_AAD, sealed) == plaintext
    for aad in ("wmr/ctl/default/i/a1b2c3d4/slot/0/cmd", "wmr/ctl/default/i/a1b2c3d4/slot/1/meas",
                "wmr/ctl/default/i/e5f6a7b8/slot/0/meas", "wmr/ctl/lab/i/a1b2c3d4/slot/0/meas"):
        with pytest.raises(InvalidTag):   # the aad binds direction, slot, instance and pool
            unseal(key, aad, sealed)
    the_doc = DOC.read_text(encoding="utf-8")
    assert all(value in the_doc.replace("\n", "").replace(" ", "") for value in
               (VECTOR_SID, VECTOR_KEY, VECTOR_NONCE, VECTOR_PLAINTEXT, VECTOR_SEALED))


def test_commands_and_error_documents_are_sealed_with_the_session_key(client, zsession):
    session = client.open("hc")
    raw: list[tuple[str, bytes]] = []
    subs = [zsession.declare_subscriber(session.keys[name], lambda s: raw.append((str(s.key_expr),
                                                                               s.payload.to_bytes())))
            for name in ("cmd", "err")]
    time.sleep(0.2)
    run(session, 3)
    assert _data_error(session, _record(seq=100, k=-1)).code == "bad_k"
    time.sleep(0.2)
    for sub in subs:
        sub.undeclare()
    assert {key for key, _ in raw} == {session.keys["cmd"], session.keys["err"]}
    other = session_key(secrets.token_hex(16))
    for key, record in raw:
        plaintext = unseal(session.key, key, record)
        assert (plaintext[:2] == bytes([VERSION, 2])) if key.endswith("/cmd") else json.loads(plaintext)["code"] == "bad_k"
        with pytest.raises(InvalidTag):
            unseal(other, key, record)
    assert session.foreign == [] and session.advisories.empty()
    session.close()


@pytest.mark.parametrize("how", ["unsealed", "guessed_key", "sealed_for_cmd", "sealed_for_another_slot", "short"])
def test_a_measurement_not_sealed_with_the_session_key_for_its_meas_key_is_dropped_and_counted(client, how):
    session = client.open("hc")
    run(session, 2)
    plaintext = _record(seq=session.seq + 1, k=2)
    other_slot = session.keys["meas"].replace(f"/slot/{session.slot}/", f"/slot/{session.slot + 1}/")
    payload = {"unsealed": plaintext,
               "guessed_key": seal(session_key(secrets.token_hex(16)), session.keys["meas"], plaintext),
               "sealed_for_cmd": seal(session.key, session.keys["cmd"], plaintext),
               "sealed_for_another_slot": seal(session.key, other_slot, plaintext),
               "short": b"\x03\x01"}[how]
    session.send_unsealed(payload)
    with pytest.raises(TimeoutError):
        session.next_error(timeout=0.5)   # never answered
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert (entry["unauthenticated"], entry["steps"], entry["errors"]) == (1, 2, 0)
    assert session.commands.empty() and session.advisories.empty()
    run(session, 2, k0=2)   # the session goes on as if nothing came
    session.close()


def test_a_wildcard_subscriber_reads_only_ciphertext_it_cannot_open(client, zsession, service):
    seen: list[tuple[str, bytes]] = []
    sub = zsession.declare_subscriber(f"{PREFIX}/{service.service_id}/i/*/slot/*/cmd",
                                      lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    time.sleep(0.2)
    session = client.open("fc")
    commands = run(session, 10)
    time.sleep(0.2)
    sub.undeclare()
    mine = [record for key, record in seen if key == session.keys["cmd"]]
    assert len(mine) == 10
    plain = {c.bits() for c in commands}
    for record in mine:
        assert all(c.bits()[:16] not in record for c in commands)   # no plaintext v1, v2
        for guess in (session_key(secrets.token_hex(16)), bytes(32)):
            with pytest.raises(InvalidTag):
                unseal(guess, session.keys["cmd"], record)
        assert Command.decode(unseal(session.key, session.keys["cmd"], record)).bits() in plain
    session.close()


def test_a_replayed_measurement_changes_nothing_and_is_not_answered(client, zsession):
    session = client.open("hc")
    captured: list[bytes] = []
    sub = zsession.declare_subscriber(session.keys["meas"], lambda s: captured.append(s.payload.to_bytes()))
    time.sleep(0.1)
    run(session, 5)
    sub.undeclare()
    assert len(captured) == 5
    for record in captured + captured[-1:] * 3:   # every one again, the newest (in flight a moment ago) more
        session.send_unsealed(record)
    time.sleep(0.5)
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert (entry["replays"], entry["steps"], entry["errors"], entry["unauthenticated"]) == (8, 5, 0, 0)
    assert session.commands.empty() and session.errors.empty() and session.advisories.empty()
    run(session, 2, k0=5)   # the session's state is the real client's
    session.close()


@pytest.mark.parametrize("before, replayed", [
    ([_record(seq=1, k=3)], _record(seq=1, k=4)),     # seq repeated
    ([_record(seq=9, k=3)], _record(seq=8, k=4)),     # seq backwards
    ([_record(seq=5, k=0)], _record(seq=5 + 2**31, k=1)),   # half the circle ahead
], ids=["seq_repeated", "seq_backwards", "seq_half_the_circle_ahead"])
def test_a_sealed_record_whose_seq_does_not_follow_is_dropped_as_a_replay(client, before, replayed):
    # §6.1: indistinguishable from a replay, so unanswered whatever else it carries
    session = client.open("hc")
    for record in before:
        session.send_raw(record)
        assert isinstance(session.answer(struct.unpack_from("<I", record, 4)[0]), Command)
    session.send_raw(replayed)
    with pytest.raises(TimeoutError):
        session.next_error(timeout=0.5)
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert (entry["steps"], entry["replays"], entry["errors"]) == (len(before), 1, 0)
    assert session.commands.empty()
    session.close()


def test_a_replay_does_not_move_the_seq_reference_point(client):
    # §6.1 rule 1: after seq 10, a replayed seq 9 is dropped and seq 10 is still the reference,
    # so a record with seq 10 again is a replay too (had 9 become the reference, 10 would follow)
    session = client.open("hc")
    session.send_raw(_record(seq=10, k=0))
    assert isinstance(session.answer(10), Command)
    session.send_raw(_record(seq=9, k=1))
    session.send_raw(_record(seq=10, k=1))
    session.send_raw(_record(seq=10 + 2**31, k=1))   # exactly half the circle ahead of 10: a replay too
    session.send_raw(_record(seq=11, k=1))            # follows 10 (not 10 + 2**31): answered
    assert isinstance(session.answer(11), Command)
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert (entry["steps"], entry["replays"], entry["errors"]) == (2, 3, 0)
    assert session.commands.empty() and session.errors.empty()
    session.close()


@pytest.mark.parametrize("refused, code", [
    (_record(seq=2, k=5), "bad_k"),                                   # refused by the rules of §6.1
    (_record(seq=2, k=1, q=(0.0, math.inf, 0.0, 0.0)), "not_finite"),   # refused by §5.1's checks
    (_record(seq=2, k=1)[:60], "bad_length"),                         # too short, but long enough for a seq
], ids=["bad_k", "not_finite", "bad_length"])
def test_a_refused_record_uses_up_its_seq(client, refused, code):
    # §6.1 rule 1: a sealed record refused by a later rule still consumes its seq, so the
    # same seq on a correct record is a replay, dropped unanswered
    session = client.open("hc")
    session.send_raw(_record(seq=1, k=0))
    assert isinstance(session.answer(1), Command)
    assert _data_error(session, refused).code == code
    session.send_raw(_record(seq=2, k=1))              # correct, but seq 2 is used up
    with pytest.raises(TimeoutError):
        session.next_error(timeout=0.3)
    session.send_raw(_record(seq=3, k=1))              # the next seq is answered (k = 1 still expected)
    assert isinstance(session.answer(3), Command)
    entry = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert (entry["steps"], entry["replays"], entry["errors"]) == (2, 1, 1)
    session.close()


# -- §4.1, §4.7, §5.6 a pool: checkpoints and resume ---------------------------------------------------------

def test_the_proof_matches_the_documents_test_vector():
    plaintext = bytes.fromhex(VECTOR_PLAINTEXT)
    aad = RESUME_LABEL + b"\x00" + VECTOR_CONTROL.encode() + b"\x00" + hashlib.sha256(VECTOR_BLOB).digest()
    assert aad.hex() == VECTOR_PROOF_AAD
    made = proof(VECTOR_SID, VECTOR_CONTROL, VECTOR_BLOB, [plaintext], bytes.fromhex(VECTOR_PROOF_NONCE))
    assert made.hex() == VECTOR_PROOF and len(made) == 12 + 112 + 16
    assert unseal(session_key(VECTOR_SID), aad, made) == plaintext
    the_doc = DOC.read_text(encoding="utf-8").replace("\n", "").replace(" ", "")
    assert VECTOR_PROOF_AAD in the_doc and VECTOR_PROOF in the_doc


def test_every_instance_answers_health_and_list_on_the_pools_key(client, service, standby):
    health = client.pool_request({"op": "health"})
    assert sorted(h["instance"] for h in health) == sorted([service.instance_id, standby.instance_id])
    assert all(h["ok"] and h["service"] == service.service_id for h in health)
    assert len({h["pool_key_id"] for h in health}) == 1 and health[0]["pool_key_id"]   # one pool key
    listing = client.pool_request({"op": "list"})
    assert sorted(entry["instance"] for entry in listing) == sorted(h["instance"] for h in health)


@pytest.mark.parametrize("op", ["open", "open_group", "resume", "close"])
def test_the_pools_key_answers_only_health_and_list(client, op):
    # §4.1: what changes a session goes to an instance's key
    document = {"op": op, "version": VERSION, "controller": {"kind": "hc"}} if op != "close" else \
        {"op": op, "session": "0" * 32}
    reply = client.request(document, key=f"{client.pool}/control")
    assert reply["ok"] is False and reply["error"]["code"] == "bad_request" and reply["error"]["field"] == "op"


def test_a_client_chooses_the_least_loaded_instance(zsession, service, standby):
    busy = Client(zsession, service.service_id, service.instance_id)
    try:
        held = [busy.open("hc") for _ in range(2)]
        chooser = Client(zsession, service.service_id)   # §4.1: as many sessions as load
        assert chooser.instance == standby.instance_id
        for session in held:
            session.close()
    finally:
        busy.undeclare_tokens()


def test_the_open_reply_carries_the_first_checkpoint_and_records_come_every_n_steps(client):
    session = client.open("hc", checkpoint_every=5)
    assert session.reply["checkpoint_every"] == 5
    first, _ = session.checkpoint()
    assert first == {"version": VERSION, "kind": CHECKPOINT, "flags": NO_MEASUREMENT, "seq": 0, "k": -1,
                     "number": 1}
    commands = run(session, 12)
    deadline = time.monotonic() + 5
    while len(session.checkpoints) < 3:
        assert time.monotonic() < deadline, f"checkpoints: {[c[0] for c in session.checkpoints]}"
        time.sleep(0.01)
    # after k = 4 and k = 9, each naming the measurement the law stepped last
    assert [(h["number"], h["k"], h["seq"], h["flags"]) for h, _ in session.checkpoints[1:]] == \
        [(2, 4, commands[4].seq, 0), (3, 9, commands[9].seq, 0)]
    assert session.foreign == []
    health = client.request({"op": "health"})["sessions"][session.sid[:8]]
    assert health["checkpoint_every"] == 5 and health["checkpoint"] == 3
    session.close()


def test_a_session_resumed_on_another_instance_goes_on_bit_identically(client, zsession, standby):
    session, twin = client.open("hc", checkpoint_every=5), client.open("hc")
    q = Q0
    for k in range(12):   # both: the same closed loop
        a, b = session.step(k, q, reference(k * H)), twin.step(k, q, reference(k * H))
        assert a.bits() == b.bits()
        q = plant_step(q, a.v, H)
    deadline = time.monotonic() + 5
    while session.checkpoint()[0]["number"] < 3:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    header, blob = session.checkpoint()
    replay = session.journal(header)
    assert header["k"] == 9 and len(replay) == 2
    reply = client.resume_request(standby.instance_id, session.sid, blob, replay)
    assert reply["ok"] is True and reply["instance"] == standby.instance_id, reply
    assert reply["replayed"] == 2 and reply["k"] == 11 and session.sid not in json.dumps(reply)
    key = session_key(session.sid)
    last = Command.decode(unseal(key, reply["keys"]["cmd"], base64.b64decode(reply["command"])))
    assert (last.seq, last.k) == (session.seq, 11)   # the answer to the last replayed measurement
    fresh = unseal(key, reply["keys"]["ckpt"], base64.b64decode(reply["checkpoint"]))
    assert struct.unpack_from("<BBHIqQ", fresh)[5] == 4   # numbering goes on across the move
    session.undeclare()
    moved = Session(client, {**reply, "session": session.sid})
    moved.seq = session.seq
    for k in range(12, 40):
        a, b = moved.step(k, q, reference(k * H)), twin.step(k, q, reference(k * H))
        assert a.bits() == b.bits()   # §4.7: as if nothing had happened
        q = plant_step(q, a.v, H)
    # §4.6: the first instance heard of the resume and let go of its copy
    deadline = time.monotonic() + 5
    while session.sid[:8] in _open_tags(client):
        assert time.monotonic() < deadline, "the first instance kept the moved session"
        time.sleep(0.02)
    moved.close()
    twin.close()


def _stepped_with_checkpoints(client, steps: int = 12) -> Session:
    session = client.open("fc", checkpoint_every=5)
    run(session, steps)
    deadline = time.monotonic() + 5
    while session.checkpoint()[0]["number"] < 1 + steps // 5:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return session


def _flip(blob: bytes, at: int) -> bytes:
    return blob[:at] + bytes([blob[at] ^ 1]) + blob[at + 1:]


@pytest.mark.parametrize("how, field", [
    ("forged", "checkpoint"),           # a bit of the sealed checkpoint flipped
    ("foreign", "proof"),               # another session's checkpoint, with this session's proof
    ("no_session_key", "proof"),        # a proof sealed under a guessed id
    ("for_another_instance", "proof"),  # a proof made for the first instance, sent to the second
    ("stale", "checkpoint"),            # the open's checkpoint, after two newer ones
    ("used", "checkpoint"),             # a checkpoint resumed once already
])
def test_a_resume_the_pool_may_not_accept_is_bad_checkpoint_and_changes_nothing(client, zsession, service, standby,
                                                                               how, field):
    session = _stepped_with_checkpoints(client)
    header, blob = session.checkpoint()
    replay, target, sid = session.journal(header), standby.instance_id, session.sid
    control = f"{client.pool}/i/{target}/control"
    if how == "forged":
        blob = _flip(blob, len(blob) // 2)
    elif how == "foreign":
        other = _stepped_with_checkpoints(client)
        blob = other.checkpoint()[1]
    elif how == "no_session_key":
        sid = secrets.token_hex(16)
    elif how == "for_another_instance":
        control = f"{client.pool}/i/{service.instance_id}/control"
    elif how == "stale":   # §4.7: the standby hears of checkpoints 2 and 3 within 0.1 s
        header, blob = session.checkpoint(1)
        replay = session.journal(header)
        time.sleep(0.5)
    if how == "used":
        assert client.resume_request(target, sid, blob, replay)["ok"] is True
        target = service.instance_id   # ... then the same, to the instance that heard of it
        control = f"{client.pool}/i/{target}/control"
        deadline = time.monotonic() + 5
        while session.sid[:8] in _open_tags(client):   # its copy closed: `moved`
            assert time.monotonic() < deadline
            time.sleep(0.02)
    before = client.request({"op": "health"}, key=f"{client.pool}/i/{target}/control")
    reply = client.request({"op": "resume", "version": VERSION, "checkpoint": base64.b64encode(blob).decode(),
                            "proof": base64.b64encode(proof(sid, control, blob, replay)).decode()},
                           key=f"{client.pool}/i/{target}/control")
    assert reply["ok"] is False and reply["error"]["code"] == "bad_checkpoint", reply
    assert reply["error"]["field"] == field and session.sid not in json.dumps(reply)
    after = client.request({"op": "health"}, key=f"{client.pool}/i/{target}/control")
    assert after["open_sessions"] == before["open_sessions"] and set(after["sessions"]) == set(before["sessions"])
    if how != "used":   # the session goes on where it was
        assert isinstance(session.step(12, Q0, reference(12 * H)), Command)
        session.close()
