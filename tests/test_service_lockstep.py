"""Lockstep sessions of the controller service over real Zenoh on loopback.

One service subprocess for the module; every test opens its own sessions on it.
"""

from __future__ import annotations

import json
import threading

import pytest
import zenoh

from controller_service.protocol import ServiceKeys, SessionCipher, encode_measurement
from controller_service.open_request import build_law
from controller_service.sessions import LockstepSession
from controller_service.zenoh_config import make_config
from orchestration.links import InprocLink, LinkError, ZenohLink

from _zenoh_helpers import GEOMETRY, H, START, bits, closed_loop, reference


def inproc_run(kind: str, gains: dict | None, steps: int, **kwargs) -> list[tuple]:
    with InprocLink() as link:
        link.open(kind=kind, gains=gains, geometry=GEOMETRY, h=H)
        return closed_loop(link, steps, **kwargs)


def zenoh_run(zsession, service, kind: str, gains: dict | None, steps: int, **kwargs) -> list[tuple]:
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind=kind, gains=gains, geometry=GEOMETRY, h=H)
        return closed_loop(link, steps, **kwargs)


def test_hc_20_s_run_is_bit_identical_to_in_process(zsession, service):
    steps = 20_000   # 20 s at h = 1 ms
    remote = zenoh_run(zsession, service, "hc", None, steps)
    local = inproc_run("hc", None, steps)
    assert len(remote) == len(local) == steps
    # Bit-identical commands and diagnostics, NaN-aware (compare the IEEE bits).
    assert bits(remote) == bits(local)
    # The run really tracked something: commands change and diagnostics are defined for HC.
    assert remote[0][:2] != remote[-1][:2]
    assert all(value == value for value in remote[-1][2])   # HC defines all ten diagnostics


@pytest.mark.parametrize("kind", ["fc", "ftc"])
def test_other_laws_are_bit_identical_too(zsession, service, kind):
    remote = zenoh_run(zsession, service, kind, None, 2000)
    local = inproc_run(kind, None, 2000)
    assert bits(remote) == bits(local)


CONCURRENT = [
    ("hc", None), ("fc", None), ("ftc", None), ("hc", {"beta2": 600.0}),
    ("fc", {"kp1": 100.0}), ("hc", {"ko1": 80.0}), ("ftc", {"k4": 4.0}), ("fc", None),
]


def test_eight_concurrent_sessions_equal_their_solo_runs(zsession, service):
    steps = 1500
    results: dict[int, list[tuple]] = {}
    failures: list[BaseException] = []
    barrier = threading.Barrier(len(CONCURRENT))

    def drive(index: int, kind: str, gains: dict | None) -> None:
        try:
            with ZenohLink(zsession, service.service_id) as link:
                link.open(kind=kind, gains=gains, geometry=GEOMETRY, h=H)
                barrier.wait(timeout=10)
                results[index] = closed_loop(link, steps)
        except BaseException as exc:   # re-raised in the test thread below
            failures.append(exc)

    threads = [threading.Thread(target=drive, args=(i, kind, gains)) for i, (kind, gains) in enumerate(CONCURRENT)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not failures, failures
    assert sorted(results) == list(range(len(CONCURRENT)))
    for index, (kind, gains) in enumerate(CONCURRENT):
        assert bits(results[index]) == bits(inproc_run(kind, gains, steps)), (index, kind, gains)
    # Different gains really give different commands (the sessions did not share a law).
    assert bits(results[0]) != bits(results[3])


def test_reset_flag_makes_the_law_behave_as_fresh(zsession, service):
    fresh = zenoh_run(zsession, service, "hc", None, 300)
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        before = closed_loop(link, 500)
        after_reset = closed_loop(link, 300, reset_at=0)   # a reset may restart k anywhere (here 0)
        # no reset: k must go on from 300 (docs/protocol.md §6.1), and the law's state carries on
        again = closed_loop(link, 300, k0=300)
    assert bits(after_reset) == bits(fresh)
    assert bits(before[:300]) == bits(fresh)
    assert bits(again) != bits(fresh)


def test_health_and_list_report_sessions_and_close_forgets_them(zsession, service):
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="ftc", gains=None, geometry=GEOMETRY, h=H)
        closed_loop(link, 250)
        listing = link.request({"op": "list"})
        assert listing["ok"] is True
        entry = next(item for item in listing["sessions"] if item["tag"] == link.sid[:8])
        idle_s = entry.pop("idle_s")
        assert entry == {"tag": link.sid[:8], "slot": link.slot, "kind": "ftc", "timing": "lockstep", "steps": 250}
        assert 0 <= idle_s < 5.0   # seconds since its last measurement, below the idle timeout
        health = link.request({"op": "health"})
        # the full id drives the session: only its opener has it
        assert link.sid not in json.dumps(listing) and link.sid not in json.dumps(health)
        assert health["ok"] is True and health["uptime_s"] > 0
        assert health["open_sessions"] >= 1
        report = health["sessions"][link.sid[:8]]
        assert report["kind"] == "ftc" and report["steps"] == 250 and report["errors"] == 0
        assert report["slot"] == link.slot and report["unauthenticated"] == 0 and report["replays"] == 0
        assert report["idle_s"] >= idle_s
        assert 0 < report["exec_us"]["mean"] <= report["exec_us"]["p99"] * 10
        sid = link.sid
    # The link's close() closed the session on the service: it is unknown now.
    with ZenohLink(zsession, service.service_id) as probe:
        assert probe.request({"op": "close", "session": sid}, instance=service.instance_id) == {
            "ok": False, "error": {"code": "unknown_session", "message": f"no open session {sid[:8]}…",
                                   "field": "session"}}
        assert sid[:8] not in probe.request({"op": "health"})["sessions"]
        assert all(item["tag"] != sid[:8] for item in probe.request({"op": "list"})["sessions"])


def test_open_reply_names_the_session_and_its_slot_keys(zsession, service):
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        assert len(link.sid) == 32 and int(link.sid, 16) >= 0
        prefix = f"wmr/ctl/{service.service_id}/i/{service.instance_id}/slot/{link.slot}/"
        assert link.keys == (prefix + "meas", prefix + "cmd", prefix + "err", prefix + "ckpt", prefix + "client")
        assert link.instance == service.instance_id
        assert link.sid not in "".join(link.keys)   # the capability is in no key


def test_step_on_an_unopened_link_is_refused(zsession, service):
    link = ZenohLink(zsession, service.service_id)
    with pytest.raises(LinkError, match="not open"):
        link.step(0, (0.0,) * 4, (0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    link.close()
    link.close()   # idempotent


def test_stale_commands_are_discarded(zsession, service):
    """A command for an earlier seq arriving late must not be taken for the current one."""
    from controller_service.protocol import encode_command

    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        stale = zsession.declare_publisher(link.keys.cmd)
        seal = SessionCipher(link.sid, link.keys).sealer("cmd")
        stale.put(seal(encode_command(999, 0, (1.0, 2.0), (0.0,) * 10)))   # a seq nobody asked for
        result = closed_loop(link, 5)
        stale.undeclare()
    assert bits(result) == bits(inproc_run("hc", None, 5))


@pytest.mark.parametrize("bad_payload", [False, True], ids=["commands", "error-documents"])
def test_closing_a_session_while_it_publishes_never_raises(bad_payload):
    # A zenoh publisher undeclared by one thread while another puts on it raises "Already
    # borrowed"; SIGTERM during a run did exactly that. Close races a tight publishing loop.
    # good records follow the k and seq rules (k and seq go up by one), so each one is stepped
    ref0 = reference(0.0)
    plain = (lambda n: b"\x00" * 7) if bad_payload else (lambda n: encode_measurement(n, n, START, ref0))
    failures: list[BaseException] = []
    handled = 0   # over all attempts: at least the first record of each
    with zenoh.open(make_config(mode="peer")) as zsession:
        for attempt in range(40):
            law, _ = build_law("fc", None, None, H)
            sid = f"{attempt:032x}"
            keys = ServiceKeys("race").instance("i").slot(attempt)
            control_session = LockstepSession(zsession, sid, attempt, keys, law, "fc")
            seal = SessionCipher(sid, keys).sealer("meas")

            def record(n: int, seal=seal) -> bytes:
                return seal(plain(n))
            started = threading.Event()

            def publish(control_session: LockstepSession = control_session,
                        started: threading.Event = started) -> None:
                try:
                    # one record handled before close() is let go: the race is with the ones after
                    try:
                        control_session.on_measurement(record(0))
                    finally:
                        started.set()
                    n = 1
                    while not control_session.closed:
                        control_session.on_measurement(record(n))
                        n += 1
                except BaseException as exc:   # noqa: BLE001 - the test reports whatever escaped
                    failures.append(exc)

            thread = threading.Thread(target=publish)
            thread.start()
            started.wait()
            control_session.close()
            thread.join(timeout=5)
            assert not thread.is_alive()
            handled += control_session.errors if bad_payload else control_session.steps
    assert failures == []
    assert handled >= 40

