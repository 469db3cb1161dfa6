"""Session isolation without access control: what a client that does not hold a session's id can do.

The session id is 128 random bits, handed only to the client that opened the session (``list``
and ``health`` show 8 hex digits of it). Guessing it reaches nothing, and a measurement put on a
wildcard key drives no session. But Zenoh routes a wildcard *subscriber* to every matching
key: without access control, any client of the service reads every session's commands (and
learns their ids from the keys). docs/deployment.md §6 says so; the access rules of
``deploy/controller.json5`` keep clients outside a lab out (tests/test_deployment.py).
"""

from __future__ import annotations

import math
import secrets
import time

import pytest
import zenoh

from _zenoh_helpers import ErrorCollector, client_config, reference, wait_until
from controller_service.protocol import decode_command, encode_measurement, session_tag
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


def _steps(session, service_id: str, sid: str) -> int:
    health = ZenohLink(session, service_id).request({"op": "health"})
    return health["sessions"][session_tag(sid)]["steps"]


def _measurement(link: ZenohLink, ahead: int) -> bytes:
    return encode_measurement(link._seq + ahead, 4 + ahead, START, reference(0.0))


def test_a_guessed_session_id_reaches_no_session(service, zsession, intruder, victim):
    guess = secrets.token_hex(16)
    errors = ErrorCollector(intruder, f"wmr/ctl/{service.service_id}/session/{guess}/err")
    try:
        intruder.put(f"wmr/ctl/{service.service_id}/session/{guess}/meas", _measurement(victim, 1))
        documents = errors.wait_for(1)
    finally:
        errors.close()
    assert [d["code"] for d in documents] == ["unknown_session"]
    assert _steps(zsession, service.service_id, victim.sid) == 5


def test_a_measurement_on_a_wildcard_key_drives_no_session(service, zsession, intruder, victim):
    def dropped() -> bool:
        return any("not to its own key" in line for line in service.log_lines)

    # The service must not answer them either: an unknown_session error put on the wildcard
    # err key would reach every session's client.
    errors = ErrorCollector(zsession, victim.keys.err)
    # Until the service's log shows the session's subscriber got (and dropped) them: the
    # intruder's session may learn of that subscriber a moment after it was declared.
    for ahead in range(1, 201):
        intruder.put(f"wmr/ctl/{service.service_id}/session/*/meas", _measurement(victim, ahead))
        intruder.put(f"wmr/ctl/{service.service_id}/**", _measurement(victim, ahead))
        if wait_until(dropped, timeout=0.02):
            break
    assert dropped()
    assert _steps(zsession, service.service_id, victim.sid) == 5
    # The victim's own exact-key measurement is served: the count can move.
    zsession.put(victim.keys.meas, _measurement(victim, 1))
    assert wait_until(lambda: _steps(zsession, service.service_id, victim.sid) == 6)
    time.sleep(0.3)
    assert _steps(zsession, service.service_id, victim.sid) == 6
    errors.close()
    assert errors.documents == []


def test_without_access_control_a_wildcard_subscriber_reads_every_sessions_commands(service, intruder, victim):
    """The limit this module is about: documented, and closed for other labs by access control."""
    seen: list[tuple[str, int]] = []

    def on_command(sample: zenoh.Sample) -> None:
        seen.append((str(sample.key_expr), decode_command(sample.payload.to_bytes()).seq))

    sub = intruder.declare_subscriber(f"wmr/ctl/{service.service_id}/session/*/cmd", on_command)
    try:
        # The subscription reaches the service after a moment: step until it sees a command.
        k = 5
        while not seen and k < 500:
            victim.step(k, START, reference(k * 1e-3))
            k += 1
        assert seen, "the wildcard subscriber saw no command in 500 steps"
        first = victim._seq + 1
        for k in range(k, k + 5):
            victim.step(k, START, reference(k * 1e-3))
        assert wait_until(lambda: seen[-1][1] == first + 4)
    finally:
        sub.undeclare()
    assert {key for key, _ in seen} == {victim.keys.cmd}   # the key names the session id
    assert [seq for _, seq in seen if seq >= first] == list(range(first, first + 5))
