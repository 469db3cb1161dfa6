"""Bad input everywhere: the controller service under random data-plane and control-plane traffic.

Two campaigns against one service subprocess, each with a healthy lockstep session running
meanwhile in another thread (its results must stay bit-identical to a solo in-process run):

* 10,000 data-plane payloads (random lengths and bytes; right-length records with random
  bytes; valid headers carrying NaN, ±inf, huge finite values such as 1e308), most sealed with
  the session's key, some not, to a session's meas key, to a slot without session and to random
  keys under ``slot/``: each is answered exactly as docs/protocol.md §5.3/§6.1 say (a command or
  a sealed error document; nothing for an unsealed record or a replay; a plaintext
  ``unknown_session`` on the free slot; nothing on a key that names no slot of the pool), and
  the service's own counters (steps, errors, unauthenticated, replays) agree;
* 1,000 malformed control-plane documents (random JSON, wrong types, missing fields, unknown
  ops, deep nesting, huge numbers, non-UTF-8 bytes): each gets an ``ok: false`` reply with a
  known error code, and no session is opened by any of them.

The service stays up and its RSS (``/proc/PID/status`` VmRSS, after a warm-up) grows by less
than 10 MB over each campaign. Hypothesis runs derandomized (no database), so CI is reproducible.
"""

from __future__ import annotations

import base64
import json
import math
import random
import struct
import threading
import time

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from controller_service.protocol import (ERROR_CODES, FLAG_RESET, MEASUREMENT_SIZE, PROTOCOL_VERSION,
                                         SessionCipher, SessionKeys, encode_measurement, seq_follows)
from controller_service.service import CLOSED_GRACE
from controller_service.sessions import peek_seq
from orchestration.links import InprocLink, ZenohLink, open_zenoh_session

from _zenoh_helpers import GEOMETRY, H, bits, client_config, closed_loop

N_DATA = 10_000
N_HYPOTHESIS = 2_000    # of N_DATA
BATCH = 50
N_CONTROL = 1_000
RSS_LIMIT_KB = 10 * 1024
EPISODE = 400            # steps per healthy-session episode (law reset at the start of each)
WINDOW = 64              # data-plane payloads in flight before waiting for their answers
_MEAS = struct.Struct("<BBHIq12d")


def rss_kb(pid: int) -> int:
    """Resident set size of process ``pid`` in kB (``VmRSS`` of ``/proc/PID/status``)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS in /proc/{pid}/status")


def poll(predicate, timeout: float, what: str) -> None:
    """Poll ``predicate`` every 2 ms until it is true; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"{what}: not within {timeout} s"
        time.sleep(0.002)


class Counter:
    """Thread-safe counts of samples per key, fed by Zenoh subscriber callbacks."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.codes: dict[str, int] = {}

    def add(self, name: str, code: str | None = None) -> None:
        with self._lock:
            self.counts[name] = self.counts.get(name, 0) + 1
            if code is not None:
                self.codes[code] = self.codes.get(code, 0) + 1

    def __getitem__(self, name: str) -> int:
        return self.counts.get(name, 0)


class HealthySession(threading.Thread):
    """A lockstep session stepping a closed loop in episodes of ``EPISODE`` steps until stopped.

    Each episode resets the law at its first step, so each must give exactly the bits of
    :attr:`solo`, the same episode run in-process. Runs on a Zenoh session of its own.
    """

    solo: bytes = b""

    def __init__(self, endpoint: str, service_id: str) -> None:
        super().__init__(name="healthy-session", daemon=True)
        self.endpoint = endpoint
        self.service_id = service_id
        self.stop = threading.Event()
        self.episodes: list[bytes] = []
        self.error: BaseException | None = None
        if not HealthySession.solo:
            inproc = InprocLink()
            inproc.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
            HealthySession.solo = bits(closed_loop(inproc, EPISODE, reset_at=0))

    def run(self) -> None:
        try:
            with open_zenoh_session(client_config(self.endpoint)) as session:
                with ZenohLink(session, self.service_id, step_timeout=5.0) as link:
                    link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
                    while not self.stop.is_set() and len(self.episodes) < 10_000:
                        self.episodes.append(bits(closed_loop(link, EPISODE, reset_at=0)))
        except BaseException as exc:   # noqa: BLE001 - reported by the test thread
            self.error = exc

    def finish(self, min_episodes: int = 2) -> None:
        """Stop after the current episode and check every episode against the solo run."""
        poll(lambda: len(self.episodes) >= min_episodes or self.error is not None or not self.is_alive(), 60,
             f"{min_episodes} healthy episodes")
        self.stop.set()
        self.join(timeout=30)
        assert not self.is_alive(), "the healthy session did not finish its episode"
        assert self.error is None, f"the healthy session failed: {self.error!r}"
        assert len(self.episodes) >= min_episodes
        assert all(episode == self.solo for episode in self.episodes), "a healthy episode differs from solo"


@pytest.fixture(scope="module")
def session(service):
    with open_zenoh_session(client_config(service.endpoint)) as z:
        yield z


def _health(session, service_id: str) -> dict:
    link = ZenohLink(session, service_id)
    reply = link.request({"op": "health"}, timeout=5.0)
    assert reply["ok"], reply
    return reply


# -- data plane ---------------------------------------------------------------------------------

_SPECIAL = [math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308, -1.7976931348623157e308,
            5e-324, -5e-324, 0.0, -0.0, 1e154, 1e200, math.pi / 2, -math.pi / 2]
_doubles = st.one_of(st.sampled_from(_SPECIAL), st.floats(allow_nan=True, allow_infinity=True),
                     st.floats(-10.0, 10.0))
# flags and k mostly within the rules (a reset allows any k >= 0), so many records reach the law;
# the rest break the flags or k rules (bad_flags, bad_k), or the seq rule (replays, unanswered)
_valid_header_records = st.builds(
    lambda flags, seq, k, numbers: _MEAS.pack(PROTOCOL_VERSION, 1, flags, seq, k, *numbers),
    st.sampled_from([0, FLAG_RESET, FLAG_RESET, FLAG_RESET, 0xFFFF]), st.integers(0, 2**32 - 1),
    st.one_of(st.integers(-2**63, 2**63 - 1), st.integers(0, 2**62), st.integers(0, 2**62)),
    st.lists(_doubles, min_size=12, max_size=12))
_payloads = st.one_of(
    st.binary(min_size=0, max_size=300),                                     # random length and bytes
    st.binary(min_size=MEASUREMENT_SIZE, max_size=MEASUREMENT_SIZE),         # right length, random bytes
    st.binary(min_size=MEASUREMENT_SIZE - 2, max_size=MEASUREMENT_SIZE - 2).map(
        lambda b: bytes([PROTOCOL_VERSION, 1]) + b),
    _valid_header_records,                                                   # NaN, ±inf, 1e308 ...
    _valid_header_records.map(lambda b: b[:-1]),                             # one byte short
)
_SID_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_."
# a chunk under slot/ that names no slot (an "x" first: never a canonical slot number), or a
# slot number far beyond the pool: neither is answered
_no_slots = st.one_of(st.text(_SID_CHARS, min_size=0, max_size=39).map(lambda t: "x" + t),
                      st.integers(10**6, 10**9).map(str))
#: targets: None = the fuzzed session, sealed (three in five); UNSEALED = the session, unsealed;
#: SPARE = the slot without session; any other string = a key under slot/ naming no slot
UNSEALED, SPARE = "<unsealed>", "<spare>"
_targets = st.one_of(st.none(), st.none(), st.none(), st.just(UNSEALED), st.just(SPARE), _no_slots)


def random_payload(rng: random.Random) -> bytes:
    """One data-plane payload of the kinds of ``_payloads``, from a seeded generator."""
    kind = rng.randrange(5)
    if kind == 0:
        return rng.randbytes(rng.randrange(301))
    if kind == 1:
        return rng.randbytes(MEASUREMENT_SIZE)
    if kind == 2:
        return bytes([PROTOCOL_VERSION, 1]) + rng.randbytes(MEASUREMENT_SIZE - 2)
    numbers = [rng.choice(_SPECIAL) if rng.random() < 0.3 else rng.uniform(-10.0, 10.0) for _ in range(12)]
    k = rng.randrange(-2**63, 2**63) if rng.random() < 0.3 else rng.randrange(2**62)
    record = _MEAS.pack(PROTOCOL_VERSION, 1, rng.choice([0, FLAG_RESET, FLAG_RESET, FLAG_RESET, 0xFFFF]),
                        rng.getrandbits(32), k, *numbers)
    return record if kind == 3 else record[:rng.randrange(MEASUREMENT_SIZE)]


def random_target(rng: random.Random) -> str | None:
    """The kinds of ``_targets``, from a seeded generator."""
    draw = rng.random()
    if draw < 0.6:
        return None
    if draw < 0.7:
        return UNSEALED
    if draw < 0.85:
        return SPARE
    if draw < 0.93:
        return str(rng.randrange(10**6, 10**9))
    return "x" + "".join(rng.choice(_SID_CHARS) for _ in range(rng.randrange(0, 40)))


class DataPlaneCampaign:
    """Send payloads to one lockstep session's meas key, a free slot or no slot, and count the answers.

    The seq rule decides which sealed records are answered (a replay is not), so the campaign
    keeps the newest sealed seq as the service does (one publisher: the service sees the
    records in the order they were put).
    """

    def __init__(self, session, service_id: str) -> None:
        self.session = session
        self.service_id = service_id
        self.link = ZenohLink(session, service_id, step_timeout=5.0)
        self.link.open(kind="hc", gains=None, geometry=GEOMETRY, h=H)
        cipher = SessionCipher(self.link.sid, self.link.keys)
        self._seal, open_cmd, open_err = cipher.sealer("meas"), cipher.opener("cmd"), cipher.opener("err")
        self._open_cmd, self._open_err = open_cmd, open_err
        # a slot without session that no new session takes: a (hung) client's token stays on it
        spare = self.link.request({"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "fc"}})
        self.spare = SessionKeys(**spare["keys"])
        self._spare_token = session.liveliness().declare_token(self.spare.client)
        assert self.link.request({"op": "close", "session": spare["session"]})["ok"]
        time.sleep(CLOSED_GRACE + 0.1)
        self.counter = Counter()
        self.expected = 0            # payloads that must get exactly one answer
        self.sent = {"sealed": 0, "unsealed": 0, "replays": 0, "spare": 0, "no_slot": 0}
        self.last_sealed_seq: int | None = None   # the service's seq rule, kept on this side
        keys = self.link.keys
        self.instance_id = self.link.instance
        self._subs = [
            session.declare_subscriber(keys.cmd, self._on_command),
            session.declare_subscriber(f"wmr/ctl/{service_id}/i/{self.instance_id}/slot/*/err", self._on_error),
        ]
        self._err_key = keys.err

    def _on_command(self, sample) -> None:
        self._open_cmd(sample.payload.to_bytes())   # raises (and fails the count) if not sealed
        self.counter.add("cmd")

    def _on_error(self, sample) -> None:
        key = str(sample.key_expr)
        if key == self._err_key:
            self.counter.add("session_err", json.loads(self._open_err(sample.payload.to_bytes())).get("code"))
        elif key == self.spare.err:
            self.counter.add("unknown_err", json.loads(sample.payload.to_bytes()).get("code"))
        else:
            self.counter.add("other_err", key)

    @property
    def answered(self) -> int:
        c = self.counter
        return c["cmd"] + c["session_err"] + c["unknown_err"]

    def _answers(self, plaintext: bytes) -> bool:
        """Whether the service answers this sealed plaintext (docs/protocol.md §6.1, rule 1)."""
        seq = peek_seq(plaintext)
        if seq is None:
            return True
        if self.last_sealed_seq is not None and not seq_follows(seq, self.last_sealed_seq):
            return False
        self.last_sealed_seq = seq
        return True

    def send(self, payload: bytes, target: str | None) -> None:
        # a bounded window of unanswered payloads, so the DROP-QoS error documents are not dropped
        poll(lambda: self.expected - self.answered < WINDOW, 10.0, "answers to the payloads in flight")
        if target is None:
            self.session.put(self.link.keys.meas, self._seal(payload))
            answered = self._answers(payload)
            self.sent["sealed" if answered else "replays"] += 1
            self.expected += answered
        elif target == UNSEALED:
            self.session.put(self.link.keys.meas, payload)
            self.sent["unsealed"] += 1
        elif target == SPARE:
            self.session.put(self.spare.meas, payload)
            self.sent["spare"] += 1
            self.expected += 1
        else:
            self.session.put(f"wmr/ctl/{self.service_id}/i/{self.instance_id}/slot/{target}/meas", payload)
            self.sent["no_slot"] += 1

    @property
    def total(self) -> int:
        return sum(self.sent.values())

    def drain(self) -> None:
        poll(lambda: self.answered >= self.expected, 10.0, "answers to every payload")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._spare_token.undeclare()
        self.link.close()


def test_data_plane_fuzz_every_payload_is_answered_and_the_service_keeps_serving(service, session):
    campaign = DataPlaneCampaign(session, service.service_id)
    try:
        # warm-up: allocations that happen once (key caches, pools) before the RSS baseline
        for i in range(500):
            campaign.send(bytes([i % 256]) * (i % 130), (None, UNSEALED, SPARE, f"xwarmup{i}")[i % 4])
        campaign.drain()
        rss_before = rss_kb(service.pid)
        healthy = HealthySession(service.endpoint, service.service_id)
        healthy.start()
        warm = dict(campaign.sent)
        warm_total = campaign.total
        warm_cmd = campaign.counter["cmd"]

        # Hypothesis draws are slow (~1.5 ms per payload here), so it makes the first N_HYPOTHESIS
        # payloads, in batches, and a seeded generator of the same kinds makes the rest.
        @settings(max_examples=N_HYPOTHESIS // BATCH, derandomize=True, database=None, deadline=None,
                  phases=[Phase.generate], suppress_health_check=list(HealthCheck))
        @given(st.lists(st.tuples(_payloads, _targets), min_size=BATCH, max_size=BATCH))
        def send_batch(batch: list[tuple[bytes, str | None]]) -> None:
            for payload, unknown in batch:
                campaign.send(payload, unknown)

        started = time.monotonic()
        send_batch()
        rng = random.Random(20261214)
        for _ in range(N_DATA - (campaign.total - warm_total)):
            campaign.send(random_payload(rng), random_target(rng))
        campaign.drain()
        time.sleep(0.2)   # anything answered that should not be has arrived by now
        elapsed = time.monotonic() - started
        healthy.finish()
        assert service.process.poll() is None, "the service died:\n" + service.output()
        rss_after = rss_kb(service.pid)
        c = campaign.counter
        sent = {name: count - warm[name] for name, count in campaign.sent.items()}
        print(f"data plane: {sent} payloads in {elapsed:.1f} s; commands {c['cmd'] - warm_cmd}, error codes "
              f"{c.codes}; RSS {rss_before} -> {rss_after} kB; healthy episodes {len(healthy.episodes)}")
        assert sum(sent.values()) == N_DATA
        assert sent["sealed"] > 2500 and sent["replays"] > 300 and sent["unsealed"] > 500
        assert sent["spare"] > 800 and sent["no_slot"] > 300
        # exactly one answer per answerable payload: a command or an error document, each on its own key
        assert c["cmd"] + c["session_err"] == campaign.sent["sealed"]
        assert c["unknown_err"] == campaign.sent["spare"] == c.codes["unknown_session"]
        assert c["other_err"] == 0
        assert set(c.codes) <= set(ERROR_CODES)
        assert c.codes.get("not_finite", 0) > 100 and c.codes.get("bad_length", 0) > 100
        # huge-but-finite values within the rules are stepped, not refused (a command or law_error)
        assert c["cmd"] - warm_cmd + c.codes.get("law_error", 0) > 50
        assert all(c.codes.get(code, 0) > 10 for code in ("bad_flags", "bad_k")), c.codes
        # the service's own counters agree: every sealed payload stepped the law, was counted as
        # an error or as a replay; every unsealed one as unauthenticated
        entry = _health(session, service.service_id)["sessions"][campaign.link.sid[:8]]
        assert entry["steps"] + entry["errors"] == campaign.sent["sealed"]
        assert entry["steps"] == c["cmd"]
        assert (entry["replays"], entry["unauthenticated"]) == (campaign.sent["replays"], campaign.sent["unsealed"])
        assert rss_after - rss_before < RSS_LIMIT_KB
        # and the fuzzed session itself still answers a valid measurement (law reset) after all that
        commands = c["cmd"]
        next_seq = (campaign.last_sealed_seq + 1) & 0xFFFFFFFF   # seq must follow the last sealed one
        campaign.send(encode_measurement(next_seq, 0, (0.0, 0.0, 0.0, 0.0),
                                         (0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0), FLAG_RESET), None)
        poll(lambda: c["cmd"] == commands + 1, 5.0, "a command for a valid measurement")
    finally:
        campaign.close()


# -- control plane ------------------------------------------------------------------------------

_VALID_OPEN = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": "hc", "gains": {"beta2": 700.0}},
               "robot": {"l": 0.5, "delta": 0.3, "phi_max": 1.45}, "h": 0.001, "timing": "lockstep"}
_json_leaves = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                         st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
_json = st.recursive(_json_leaves, lambda children: st.one_of(
    st.lists(children, max_size=4), st.dictionaries(st.text(max_size=8), children, max_size=4)), max_leaves=12)
_not_op = _json.filter(lambda v: v not in ("open", "open_group", "resume", "close", "list", "health"))
_not_a_number = st.one_of(st.none(), st.booleans(), st.text(max_size=8), st.lists(_json_leaves, max_size=2),
                          st.dictionaries(st.text(max_size=4), _json_leaves, max_size=2))


def _mutated(path: tuple[str, ...], value) -> dict:
    """A copy of the valid open request with ``path`` set to ``value`` (``...`` deletes it)."""
    doc = json.loads(json.dumps(_VALID_OPEN))
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is ...:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


def _dumps(doc) -> bytes:
    return json.dumps(doc).encode()


_bad_opens = st.one_of(
    st.sampled_from([("version",), ("controller",), ("controller", "kind")]).map(lambda p: _mutated(p, ...)),
    _json.filter(lambda v: v != PROTOCOL_VERSION or isinstance(v, bool)).map(lambda v: _mutated(("version",), v)),
    _json.filter(lambda v: not isinstance(v, dict)).map(lambda v: _mutated(("controller",), v)),
    _json.filter(lambda v: v not in ("hc", "fc", "ftc")).map(lambda v: _mutated(("controller", "kind"), v)),
    _not_a_number.filter(lambda v: v is not None).map(lambda v: _mutated(("controller", "gains", "beta2"), v)),
    st.floats(max_value=0.0).map(lambda v: _mutated(("controller", "gains", "beta2"), v)),
    st.text(min_size=1, max_size=10).map(lambda n: _mutated(("controller", "gains", "zz_" + n), 1.0)),
    _json.filter(lambda v: not isinstance(v, dict) and v is not None).map(lambda v: _mutated(("robot",), v)),
    st.text(min_size=1, max_size=10).map(lambda n: _mutated(("robot", "zz_" + n), 1.0)),
    _not_a_number.map(lambda v: _mutated(("robot", "l"), v)),
    st.floats(max_value=0.0).map(lambda v: _mutated(("robot", "l"), v)),
    _not_a_number.map(lambda v: _mutated(("h",), v)),
    st.floats(max_value=0.0).map(lambda v: _mutated(("h",), v)),
    _json.filter(lambda v: v not in ("lockstep", "realtime")).map(lambda v: _mutated(("timing",), v)),
    st.one_of(st.floats(max_value=9e-5), st.floats(min_value=1.01), _not_a_number.filter(lambda v: v is not None))
    .map(lambda v: {**_mutated(("timing",), "realtime"), "period": v}),
)
_documents = st.one_of(
    _json.filter(lambda v: not isinstance(v, dict)).map(_dumps),                     # not an object
    st.dictionaries(st.text(max_size=8).filter(lambda k: k != "op"), _json, max_size=5).map(_dumps),   # no op
    st.builds(lambda op, rest: _dumps({**rest, "op": op}),
              _not_op, st.dictionaries(st.text(max_size=8), _json, max_size=3)),      # unknown / mistyped op
    _bad_opens.map(_dumps),                                                          # open, one field wrong
    st.one_of(st.text(max_size=40), _json).map(lambda s: _dumps({"op": "close", "session": s})),   # no such session
    st.builds(lambda blob, proof: _dumps({"op": "resume", "version": PROTOCOL_VERSION,   # a checkpoint nobody issued
                                          "checkpoint": base64.b64encode(blob).decode(), "proof": proof}),
              st.binary(max_size=300), st.one_of(st.binary(max_size=200).map(lambda b: base64.b64encode(b).decode()),
                                                 _json)),
    st.integers(1000, 200_000).map(lambda n: b"[" * n + b"]" * n),                   # deep nesting
    st.integers(1000, 100_000).map(lambda n: b'{"op":' * n + b"1" + b"}" * n),
    st.integers(4301, 20_000).map(lambda n: b'{"op": "open", "version": ' + b"9" * n + b"}"),   # huge numbers
    st.sampled_from([b'{"op": "open", "version": 1e400}', b'{"op": "open", "version": 1, "controller": '
                     b'{"kind": "hc"}, "h": 1e400}', b'{"op": "open", "version": -Infinity}', b"NaN"]),
    st.binary(max_size=60).map(lambda b: b"\xff" + b),                               # not UTF-8
    st.binary(max_size=60).map(lambda b: b'{"op": "' + b + b'\xc3"}'),
    st.binary(max_size=200).filter(lambda b: not _is_json_object_with_op(b)),        # random bytes
)


def _is_json_object_with_op(data: bytes) -> bool:
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(doc, dict) and doc.get("op") in ("open", "open_group", "resume", "close", "list", "health")


def test_control_plane_fuzz_every_malformed_document_gets_an_error(service, session):
    control_key = f"wmr/ctl/{service.service_id}/i/{service.instance_id}/control"
    open_before = _health(session, service.service_id)["open_sessions"]

    replies: list[dict] = []
    unanswered: list[bytes] = []

    def ask(payload: bytes) -> None:
        answer = None
        for reply in session.get(control_key, payload=payload, timeout=5.0):
            if reply.ok is not None:
                answer = json.loads(reply.ok.payload.to_bytes())
        if answer is None:
            unanswered.append(payload[:80])
        else:
            replies.append(answer)

    # warm-up, one of each kind at the campaign's largest sizes: the first deeply nested
    # documents make the service's RSS step up by ~20 MB once (then flat over thousands more)
    for n in (1000, 20_000, 100_000, 200_000):
        ask(b"[" * n + b"]" * n)
        ask(b'{"op":' * min(n, 100_000) + b"1" + b"}" * min(n, 100_000))
    for payload in (b"9" * 20_000, b"\xff", b'{"op": ["open"]}', _dumps(_mutated(("h",), -1.0))):
        ask(payload)
    healthy = HealthySession(service.endpoint, service.service_id)
    healthy.start()
    warm = len(replies)
    # The baseline is taken after the campaign's first quarter: a one-time step of ~20 MB (the
    # deep documents' stack, a thread's malloc arena) sometimes lands inside the campaign
    # despite the warm-up (3 of ~12 runs with the lockstep dispatcher, under load); a leak per
    # document still shows over the other three quarters (10 kB a document would be 7.5 MB).
    baseline: list[int] = []

    @settings(max_examples=N_CONTROL, derandomize=True, database=None, deadline=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(payload=_documents)
    def ask_one(payload: bytes) -> None:
        ask(payload)
        if not baseline and len(replies) - warm >= N_CONTROL // 4:
            baseline.append(rss_kb(service.pid))

    started = time.monotonic()
    ask_one()
    elapsed = time.monotonic() - started
    healthy.finish()
    assert service.process.poll() is None, "the service died:\n" + service.output()
    rss_after = rss_kb(service.pid)
    rss_before = baseline[0]
    codes: dict[str, int] = {}
    for reply in replies:
        code = reply.get("error", {}).get("code") if isinstance(reply.get("error"), dict) else None
        codes[code] = codes.get(code, 0) + 1
    print(f"control plane: {len(replies) - warm} documents in {elapsed:.1f} s, error codes {codes}, "
          f"RSS {rss_before} -> {rss_after} kB over the last three quarters, healthy episodes {len(healthy.episodes)}")
    assert not unanswered, f"{len(unanswered)} documents got no reply, e.g. {unanswered[:3]}"
    assert len(replies) - warm >= N_CONTROL * 0.95
    wrong = [r for r in replies if r.get("ok") is not False or not isinstance(r.get("error"), dict)
             or r["error"].get("code") not in ERROR_CODES or not isinstance(r["error"].get("message"), str)]
    assert not wrong, f"{len(wrong)} malformed documents were not refused with an error, e.g. {wrong[:3]}"
    # an internal failure is answered too, but must not be how a malformed document is refused
    assert not [r for r in replies if r["error"]["message"].startswith("internal error")]
    assert codes.get("bad_request", 0) > 100 and codes.get("bad_field", 0) > 100
    # nothing was opened by a malformed open (the healthy session has closed its own)
    assert _health(session, service.service_id)["open_sessions"] == open_before
    assert rss_after - rss_before < RSS_LIMIT_KB * 3 // 4
