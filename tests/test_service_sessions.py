"""Session lifetime on the controller service: a session ends with its client, or when idle.

docs/protocol.md §4.6: a session ends on ``close``, when the liveliness token its client declared
on the session's slot vanishes (its process died, it undeclared the token, the network parted
for longer than the Zenoh lease), or after ``--idle-timeout`` s without a fresh sealed record on
its meas key. These tests watch the service from outside: its ``list``/``health`` replies, its
log, its threads and RSS (``/proc/PID/status``), and its subscribers in the Zenoh admin space
(``@/<zid>/peer/subscriber/<key>``, enabled for these services by a ``--config`` file).
"""

from __future__ import annotations

import collections
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import zenoh

from controller_service.protocol import (PROTOCOL_VERSION, ServiceKeys, SessionCipher, SessionKeys, decode_command,
                                         encode_measurement)
from orchestration.links import ZenohLink, open_zenoh_session

from _zenoh_helpers import GEOMETRY, H, START, client_config, closed_loop, reference, running_service, wait_until

#: run alone by make test (a session is freed within a time)
pytestmark = pytest.mark.serial

ADMIN_SPACE = '{ adminspace: { enabled: true, permissions: { read: true, write: false } } }'
#: Zenoh 1.10.2 keeps ~3 KB of native memory per subscriber or token declared (and undeclared) on
#: a *fresh* key, forever (eclipse-zenoh/zenoh #1518): protocol v2's per-session keys cost
#: +7-8 MB per 1,000 sessions. Version 3 reuses slot keys, so once the slot pool has reached its
#: size the growth is what is left: measured +0.22-0.48 MB per 1,000 cycles (and +1.27 MB over
#: 4,000: ~0.3 kB per session, not attributed yet). 1.5 MB is three times the worst run, and a
#: fifth of what the fresh keys of v2 cost.
RSS_GROWTH_LIMIT_KB = 1536
CYCLES = 1000
#: warm-up rounds of this many cycles, until one grows the slot pool no more (at most WARM_UP_ROUNDS)
WARM_UP_CYCLES = 500
WARM_UP_ROUNDS = 4
#: one cycle at most this often (s): the cycle rate sets how many hung tokens (and slots) are held
#: at once, so a fixed pace keeps the pool the size the warm-up reached
CYCLE_PERIOD = 0.004
#: A hung client keeps its token this long (s) after its last record: past the 0.5 s idle timeout
#: of the test's service, so its slot stays reserved after its session closed.
HUNG_S = 1.5
#: the documented bound (docs/protocol.md §4.6) for a client whose process dies on this host
CLIENT_GONE_BOUND_S = 2.0


#: how long Zenoh's runtime keeps an idle pool thread it grew for a new transport (measured ~10 s)
ZENOH_POOL_IDLE_S = 20.0


def python_threads(pid: int) -> int:
    """Threads of ``pid`` named ``python``: the interpreter's own (Zenoh's are rx-N, tx-N, net-N ...)."""
    names = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/comm", encoding="utf-8") as comm:
                names.append(comm.read().strip())
        except FileNotFoundError:
            pass   # the thread ended meanwhile
    return names.count("python")


def proc_status(pid: int, field: str) -> int:
    """An integer field of ``/proc/PID/status`` (``Threads``, ``VmRSS`` in kB)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


@pytest.fixture(scope="module")
def admin_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("zenoh") / "admin.json5"
    path.write_text(ADMIN_SPACE)
    return str(path)


def meas_subscribers(session: zenoh.Session, service_id: str) -> set[str]:
    """The slot chunks (``0``, ``*``) of the subscribers on meas keys, as the Zenoh admin space lists them."""
    chunks = set()
    pattern = re.compile(rf"/subscriber/wmr/ctl/{re.escape(service_id)}/i/[^/]+/slot/([^/]+)/meas$")
    for reply in session.get("@/**", timeout=2.0):
        if reply.ok is not None:
            match = pattern.search(str(reply.ok.key_expr))
            if match:
                chunks.add(match.group(1))
    return chunks


def open_tags(session: zenoh.Session, service_id: str) -> set[str]:
    link = ZenohLink(session, service_id)
    return {entry["tag"] for entry in link.request({"op": "list"})["sessions"]}


class RawClient:
    """Opens sessions by hand (open, token on the slot, one step) and abandons them without ``close``."""

    def __init__(self, session: zenoh.Session, service_id: str, instance_id: str) -> None:
        self.session = session
        self.keys = ServiceKeys(service_id).instance(instance_id)

    def open(self) -> dict:
        request = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "fc"}, "timing": "lockstep"}
        for reply in self.session.get(self.keys.control, payload=json.dumps(request), timeout=5.0):
            if reply.ok is not None:
                answer = json.loads(reply.ok.payload.to_bytes())
                assert answer["ok"], answer
                return answer
        raise AssertionError("no reply to open")

    def declare_token(self, answer: dict) -> zenoh.LivelinessToken:
        """The client's liveliness token on its slot (after the open reply, docs/protocol.md §4.6)."""
        return self.session.liveliness().declare_token(answer["keys"]["client"])

    @staticmethod
    def cipher(answer: dict) -> SessionCipher:
        return SessionCipher(answer["session"], SessionKeys(**answer["keys"]))

    def one_step(self, answer: dict) -> None:
        keys, cipher = answer["keys"], self.cipher(answer)
        commands = self.session.declare_subscriber(keys["cmd"], zenoh.handlers.FifoChannel(4))
        try:
            self.session.put(keys["meas"], cipher.sealer("meas")(encode_measurement(1, 0, START, reference(0.0))))
            assert decode_command(cipher.opener("cmd")(commands.recv().payload.to_bytes())).seq == 1
        finally:
            commands.undeclare()


def test_lockstep_sessions_share_one_dispatcher_thread(admin_config):
    # N lockstep sessions cost the service no thread and no subscriber of their own: its one
    # subscriber on slot/*/meas feeds one dispatcher thread (docs/protocol.md §9).
    with running_service(extra_args=["--zenoh-config", admin_config]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        with ZenohLink(session, service.service_id) as link:   # warm-up: pools that grow on first use
            link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            closed_loop(link, 20)
        assert wait_until(lambda: not open_tags(session, service.service_id))
        python_before = python_threads(service.pid)
        links = [ZenohLink(session, service.service_id) for _ in range(4)]
        try:
            for link in links:
                link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            for k in range(20):   # all four open and stepping, in turns
                for link in links:
                    link.step(k, START, reference(k * H))
            health = links[0].request({"op": "health"})
            assert [health["sessions"][link.sid[:8]]["steps"] for link in links] == [20] * 4
            assert python_threads(service.pid) == python_before   # was python_before + 4: a thread each
            assert meas_subscribers(session, service.service_id) == {"*"}
        finally:
            for link in links:
                link.close()


def test_sigkilled_client_frees_its_session(admin_config):
    with running_service(extra_args=["--zenoh-config", admin_config, "--idle-timeout", "60"]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        # warm-up: thread pools that grow on first use, then the baseline
        for _ in range(3):
            with ZenohLink(session, service.service_id) as link:
                link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
                closed_loop(link, 20)
        assert wait_until(lambda: not open_tags(session, service.service_id))
        time.sleep(0.5)
        threads_before = proc_status(service.pid, "Threads")
        python_before = python_threads(service.pid)
        script = textwrap.dedent(f"""
            import sys
            from controller_service.zenoh_config import make_config
            from orchestration.links import ZenohLink, open_zenoh_session
            sys.path.insert(0, {os.path.dirname(__file__)!r})
            from _zenoh_helpers import GEOMETRY, H, START, reference
            with open_zenoh_session(make_config(mode="peer", connect=[{service.endpoint!r}])) as z:
                link = ZenohLink(z, {service.service_id!r})
                link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
                print(link.sid, flush=True)
                k = 0
                while True:
                    link.step(k, START, reference(k * H))
                    k += 1
        """)
        client = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                                  env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
        try:
            sid = client.stdout.readline().strip()
            assert re.fullmatch(r"[0-9a-f]{32}", sid), sid
            tag = sid[:8]
            health = ZenohLink(session, service.service_id)
            assert wait_until(lambda: health.request({"op": "health"})["sessions"].get(tag, {}).get("steps", 0) > 100)
            slot = next(e["slot"] for e in health.request({"op": "list"})["sessions"] if e["tag"] == tag)
            threads_during = proc_status(service.pid, "Threads")
            # a lockstep session has no Python thread of its own: the dispatcher serves it
            assert python_threads(service.pid) == python_before
            client.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            client.wait()
        finally:
            if client.poll() is None:
                client.kill()
                client.wait()
        assert wait_until(lambda: tag not in open_tags(session, service.service_id), timeout=10, interval=0.01)
        freed_after = time.monotonic() - killed_at
        assert python_threads(service.pid) == python_before
        assert wait_until(lambda: f"session closed session={tag} slot={slot} reason=client_gone" in service.output())
        # Zenoh's runtime may grow pool threads (rx-N, net-N, acc-N) for the client's transport;
        # it keeps idle ones ~10 s, then the total is back too
        assert wait_until(lambda: proc_status(service.pid, "Threads") <= threads_before, timeout=ZENOH_POOL_IDLE_S)
        print(f"session freed {freed_after * 1e3:.0f} ms after SIGKILL; threads {threads_before} -> "
              f"{threads_during} -> {proc_status(service.pid, 'Threads')} (Python {python_before})")
        assert freed_after < CLIENT_GONE_BOUND_S


def test_an_idle_session_is_closed_after_the_idle_timeout_and_then_unknown(admin_config):
    with running_service(extra_args=["--zenoh-config", admin_config, "--idle-timeout", "1.5"]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        raw = RawClient(session, service.service_id, service.instance_id)
        answer = raw.open()
        token = raw.declare_token(answer)   # the client stays alive
        try:
            raw.one_step(answer)
            slot, tag = answer["slot"], answer["session"][:8]
            entry = next(e for e in ZenohLink(session, service.service_id).request({"op": "list"})["sessions"]
                         if e["tag"] == tag)
            assert 0 <= entry["idle_s"] < 1.5
            assert wait_until(lambda: tag not in open_tags(session, service.service_id), timeout=10)
            assert meas_subscribers(session, service.service_id) == {"*"}   # the dispatcher's only
            line = next(line for line in service.log_lines
                        if f"session closed session={tag} slot={slot} reason=idle" in line)
            idle_s = float(re.search(r"idle_s=([0-9.]+)", line).group(1))
            assert 1.5 <= idle_s < 1.5 + 1.0
            # an idle-closed session has no grace period: its next record is unknown at once, in
            # plaintext (the service holds no key for the slot any more)
            documents = []
            errors = session.declare_subscriber(answer["keys"]["err"],
                                                lambda s: documents.append(json.loads(s.payload.to_bytes())))
            session.put(answer["keys"]["meas"], raw.cipher(answer).sealer("meas")(
                encode_measurement(2, 1, START, reference(H))))
            assert wait_until(lambda: documents, timeout=5)
            errors.undeclare()
            assert [(d["code"], d.get("seq")) for d in documents] == [("unknown_session", None)]
            # its token is still there: the slot is not given to a new session
            fresh = raw.open()
            assert fresh["slot"] != slot
            fresh_token = raw.declare_token(fresh)
            fresh_token.undeclare()
        finally:
            token.undeclare()
        # once the token is gone (and the fresh session's grace has passed), the slot is free again
        time.sleep(0.6)
        assert wait_until(lambda: raw.open()["slot"] == slot, timeout=5)


def test_a_thousand_abandoned_sessions_leave_rss_and_threads_flat(admin_config):
    # Half the cycles abandon the session by undeclaring the client token (as a client that
    # exits), half keep the token for HUNG_S s and just stop sending (a hung client: the idle
    # timeout closes its session, its token then keeps the slot reserved until it goes).
    with running_service(extra_args=["--zenoh-config", admin_config, "--idle-timeout", "0.5"]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        raw = RawClient(session, service.service_id, service.instance_id)
        hung: collections.deque = collections.deque()   # (since, slot, token)

        def cycles(n: int) -> set[int]:
            slots = set()
            next_cycle = time.monotonic()
            for i in range(n):
                now = time.monotonic()
                if now < next_cycle:
                    time.sleep(next_cycle - now)
                    now = time.monotonic()
                next_cycle = max(now, next_cycle + CYCLE_PERIOD)
                while hung and now - hung[0][0] > HUNG_S:
                    hung.popleft()[2].undeclare()
                answer = raw.open()
                slot = answer["slot"]
                # never a slot whose (hung) client token is still declared
                assert slot not in {held for _, held, _ in hung}, (slot, sorted(held for _, held, _ in hung))
                slots.add(slot)
                token = raw.declare_token(answer)
                raw.one_step(answer)
                if i % 2:
                    hung.append((time.monotonic(), slot, token))
                else:
                    token.undeclare()
            return slots

        def all_freed() -> bool:
            return not open_tags(session, service.service_id)

        def release_hung() -> None:
            while hung:
                hung.popleft()[2].undeclare()

        # Warm-up of the same shape as the measured phase, so the slot pool (and allocator pools,
        # Zenoh's key tables and threads) has reached its size before the baseline.
        warm_slots: set[int] = set()
        for _ in range(WARM_UP_ROUNDS):
            grown = cycles(WARM_UP_CYCLES) - warm_slots
            warm_slots |= grown
            assert wait_until(all_freed, timeout=10)
            release_hung()
            if len(grown) <= 5:
                break
        time.sleep(1.0)
        rss_before = proc_status(service.pid, "VmRSS")
        threads_before = proc_status(service.pid, "Threads")
        started = time.monotonic()
        slots = cycles(CYCLES)
        elapsed = time.monotonic() - started
        assert wait_until(all_freed, timeout=10)
        release_hung()
        time.sleep(1.0)
        rss_after = proc_status(service.pid, "VmRSS")
        assert wait_until(lambda: proc_status(service.pid, "Threads") <= threads_before, timeout=5)
        threads_after = proc_status(service.pid, "Threads")
        log = service.output()
        closed_gone, closed_idle = log.count("reason=client_gone"), log.count("reason=idle")
        print(f"{CYCLES} open-and-abandon cycles in {elapsed:.1f} s on slots 0..{max(slots)} (warm-up "
              f"0..{max(warm_slots)}, {len(slots - warm_slots)} new): RSS {rss_before} -> {rss_after} kB ({rss_after - rss_before:+d} kB, "
              f"{(rss_after - rss_before) / CYCLES:.2f} kB per session), threads {threads_before} -> "
              f"{threads_after}; closed client_gone {closed_gone}, idle {closed_idle}")
        assert closed_gone >= CYCLES // 2 and closed_idle >= CYCLES // 2
        # a bounded key set: the measured phase reused the warm-up's slots (give or take the
        # cycle rate of a shared machine, which sets how many hung tokens are held at once)
        assert len(slots) <= 1.5 * len(warm_slots) + 20, (len(slots), len(warm_slots))
        assert meas_subscribers(session, service.service_id) == {"*"}   # the dispatcher's only
        assert rss_after - rss_before < RSS_GROWTH_LIMIT_KB
        assert service.process.poll() is None


def test_the_service_log_never_holds_a_full_session_id():
    """Normal, failing, abandoned, idle and real-time sessions: the log shows tags only."""
    sids = []
    with running_service(extra_args=["--idle-timeout", "1", "--log-level", "DEBUG"]) as service, \
            open_zenoh_session(client_config(service.endpoint)) as session:
        with ZenohLink(session, service.service_id) as link:   # normal
            link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            closed_loop(link, 50)
            sids.append(link.sid)
        with ZenohLink(session, service.service_id) as link:   # failing: every kind of bad record
            link.open(kind="fc", gains=None, geometry=GEOMETRY, h=H)
            sids.append(link.sid)
            seal = SessionCipher(link.sid, link.keys).sealer("meas")
            for payload in (b"x", encode_measurement(1, -5, START, reference(0.0)),
                            encode_measurement(2, 0, (math.nan,) * 4, reference(0.0)),
                            encode_measurement(3, 0, START, reference(0.0), flags=0xFFFE),
                            encode_measurement(4, 0, (1e308, -1e308, 1e308, 0.0), reference(0.0))):
                session.put(link.keys.meas, seal(payload))
            session.put(link.keys.meas, b"not sealed")   # dropped, logged by tag
            session.put(link.keys.meas, seal(encode_measurement(4, 1, START, reference(0.0))))   # a replay
            time.sleep(0.3)
            link.request({"op": "close", "session": "0" * 32})
        raw = RawClient(session, service.service_id, service.instance_id)
        for keep_token in (False, True):   # abandoned: client gone, then hung (idle)
            answer = raw.open()
            token = raw.declare_token(answer)
            sids.append(answer["session"])
            raw.one_step(answer)
            if not keep_token:
                token.undeclare()
            else:
                assert wait_until(lambda: f"session={answer['session'][:8]} slot={answer['slot']} reason=idle"
                                  in service.output(),
                                  timeout=10)
                token.undeclare()
        link = ZenohLink(session, service.service_id)   # real time, then an unknown-session record
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H, timing="realtime")
        sids.append(link.sid)
        for k in range(50):
            link.publish(k, START, reference(k * H))
            time.sleep(0.002)
        slot = link.slot
        link.close()
        time.sleep(0.6)
        session.put(link.instance_keys.slot(slot).meas, encode_measurement(9, 0, START, reference(0.0)))
        assert wait_until(lambda: "which has no open session" in service.output())
        assert service.stop() == 0
    log = service.output()
    assert all(f"session opened session={sid[:8]}" in log for sid in sids), log
    assert "bad_k" in log and "bad_flags" in log and "law_error" in log and "reason=idle" in log
    assert "not sealed with the session's key" in log and "a replay" in log
    full_ids = re.findall(r"(?<![0-9a-f])[0-9a-f]{32}(?![0-9a-f])", log)
    assert full_ids == [], f"full 32-hex ids in the service log: {full_ids}"
