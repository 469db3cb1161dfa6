"""Session isolation without access control: what a client that does not hold a session's id can do.

The session id is 128 random bits, handed only to the client that opened the session (``list``
and ``health`` show 8 hex digits of it); it is in no key. Every record on a session's slot keys
is sealed with AES-256-GCM under a key derived from it (docs/protocol.md §5.4). So a wildcard
subscriber, which Zenoh routes to every slot, receives records it cannot open, and measurements
it seals with a guessed id, or replays as it captured them, change nothing: the session's step
count stays, and its real client sees no foreign command or error. docs/deployment.md §6 says
what still does not hold within one access-control subject.
"""

from __future__ import annotations

import math
import secrets
import time

import pytest
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from _zenoh_helpers import ErrorCollector, client_config, reference, wait_until
from controller_service.protocol import (NONCE_SIZE, PROTOCOL_VERSION, SessionCipher, encode_measurement, session_key,
                                         session_tag)
from controller_service.robot import RobotGeometry
from orchestration.links import ZenohLink, open_zenoh_session

START = (-2.0, -1.0, math.atan(math.pi), 0.0)


@pytest.fixture(scope="module")
def intruder(service):
    """Another client of the same service, which did not open the session."""
    with open_zenoh_session(client_config(service.endpoint)) as session:
        yield session


@pytest.fixture
def victim(service, zsession):
    link = ZenohLink(zsession, service.service_id, step_timeout=5.0)
    link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
    for k in range(5):
        link.step(k, START, reference(k * 1e-3))
    yield link
    link.close()


def _report(session, service_id: str, sid: str) -> dict:
    return ZenohLink(session, service_id).request({"op": "health"})["sessions"][session_tag(sid)]


def _steps(session, service_id: str, sid: str) -> int:
    return _report(session, service_id, sid)["steps"]


def _measurement(link: ZenohLink, ahead: int) -> bytes:
    """The plaintext the victim would send ``ahead`` steps on (the intruder can guess that much)."""
    return encode_measurement(link._seq + ahead, 4 + ahead, START, reference(0.0))


def test_a_guessed_session_id_drives_nothing(service, zsession, intruder, victim):
    # The intruder knows the slot (list shows it), the layout and the next seq and k: all but the id.
    guess = SessionCipher(secrets.token_hex(16), victim.keys).sealer("meas")
    errors = ErrorCollector(zsession, victim.keys.err, victim)
    for ahead in range(1, 51):
        intruder.put(victim.keys.meas, guess(_measurement(victim, ahead)))
        intruder.put(victim.keys.meas, _measurement(victim, ahead))   # and unsealed
    assert wait_until(lambda: _report(zsession, service.service_id, victim.sid)["unauthenticated"] == 100)
    time.sleep(0.2)
    errors.close()
    assert _steps(zsession, service.service_id, victim.sid) == 5
    assert errors.documents == [] and errors.plaintext == []   # nothing answered to anyone
    victim.step(5, START, reference(5e-3))   # and the real client goes on
    assert _steps(zsession, service.service_id, victim.sid) == 6


def test_a_measurement_on_a_wildcard_key_drives_no_session(service, zsession, intruder, victim):
    def dropped() -> bool:
        return any("which is no slot's meas key" in line for line in service.log_lines)

    # The service must not answer them either: an unknown_session error put on the wildcard
    # err key would reach every session's client.
    errors = ErrorCollector(zsession, victim.keys.err, victim)
    # Even sealed with the right key (the worst case): the service's dispatcher hands a session
    # only what came on its exact key, and drops these. Until the service's log shows it got
    # (and dropped) them.
    seal = SessionCipher(victim.sid, victim.keys).sealer("meas")
    for ahead in range(1, 201):
        intruder.put(f"wmr/ctl/{service.service_id}/i/{service.instance_id}/slot/*/meas", seal(_measurement(victim, ahead)))
        intruder.put(f"wmr/ctl/{service.service_id}/**", seal(_measurement(victim, ahead)))
        if wait_until(dropped, timeout=0.02):
            break
    assert dropped()
    assert _steps(zsession, service.service_id, victim.sid) == 5
    # The victim's own exact-key measurement is served: the count can move.
    zsession.put(victim.keys.meas, seal(_measurement(victim, 1)))
    assert wait_until(lambda: _steps(zsession, service.service_id, victim.sid) == 6)
    time.sleep(0.3)
    assert _steps(zsession, service.service_id, victim.sid) == 6
    errors.close()
    assert errors.documents == [] and errors.plaintext == []


def test_a_wildcard_subscriber_reads_only_ciphertext_it_cannot_open(service, intruder, victim):
    """What the limit of version 2 became: the intruder gets every record, and no plaintext."""
    seen: list[tuple[str, bytes]] = []
    sub = intruder.declare_subscriber(f"wmr/ctl/{service.service_id}/i/{service.instance_id}/slot/*/*",
                                      lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    try:
        # The subscription reaches the service after a moment: step until it sees a command.
        k = 5
        while not any(key == victim.keys.cmd for key, _ in seen) and k < 500:
            victim.step(k, START, reference(k * 1e-3))
            k += 1
        for k in range(k, k + 20):
            victim.step(k, START, reference(k * 1e-3))
        assert wait_until(lambda: sum(key == victim.keys.cmd for key, _ in seen) >= 20)
    finally:
        sub.undeclare()
    # (in this peer layout measurements go straight from the client to the service; through a
    # router the intruder would get them too, as sealed as the commands)
    assert victim.keys.cmd in {key for key, _ in seen}
    assert all(victim.sid not in key for key, _ in seen)   # no key names the session id
    guesses = [AESGCM(session_key(secrets.token_hex(16))) for _ in range(3)] + [AESGCM(bytes(32))]
    for key, record in seen:
        for aead in guesses:
            with pytest.raises(InvalidTag):
                aead.decrypt(record[:NONCE_SIZE], record[NONCE_SIZE:], key.encode())
        # the plaintext layout (version byte, kind, seq) is not visible either
        assert encode_measurement(victim._seq, k, START, reference(k * 1e-3))[:8] not in record
    # only the session's own key opens them
    opener = SessionCipher(victim.sid, victim.keys).opener("cmd")
    assert all(opener(record)[:2] == bytes([PROTOCOL_VERSION, 2]) for key, record in seen if key == victim.keys.cmd)


def test_replayed_records_change_nothing_and_the_real_client_sees_nothing(service, zsession, intruder, victim):
    # An attacker on the path (a router both reach, a tap) captures the sealed measurements. In
    # this peer layout they go straight to the service, so they are captured on the client's own
    # Zenoh session, then replayed by the intruder.
    captured: list[bytes] = []
    sub = zsession.declare_subscriber(victim.keys.meas, lambda s: captured.append(s.payload.to_bytes()))
    try:
        k = 5
        while len(captured) < 10 and k < 500:
            victim.step(k, START, reference(k * 1e-3))
            k += 1
    finally:
        sub.undeclare()
    assert len(captured) >= 10
    before = _report(zsession, service.service_id, victim.sid)
    foreign_commands: list[bytes] = []
    commands = zsession.declare_subscriber(victim.keys.cmd, lambda s: foreign_commands.append(s.payload.to_bytes()))
    errors = ErrorCollector(zsession, victim.keys.err, victim)
    try:
        time.sleep(0.2)
        for record in captured * 3:   # every captured record, three times over, the newest included
            intruder.put(victim.keys.meas, record)
        assert wait_until(lambda: _report(zsession, service.service_id, victim.sid)["replays"]
                          == before["replays"] + 3 * len(captured))
        time.sleep(0.2)
    finally:
        commands.undeclare()
        errors.close()
    after = _report(zsession, service.service_id, victim.sid)
    assert after["steps"] == before["steps"] and after["errors"] == before["errors"]
    assert foreign_commands == [] and errors.documents == [] and errors.plaintext == []
    victim.step(k, START, reference(k * 1e-3))   # the session's state is what the real client left
    assert _steps(zsession, service.service_id, victim.sid) == before["steps"] + 1
