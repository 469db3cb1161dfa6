"""A real-time run's start over Zenoh: the link's warm-up before the clock (docs/protocol.md §6.3).

The link's slot is a mock peer here (no service): an echoing controller that answers each
measurement it is put at once, or holds its answers back, as the test says.
"""

from __future__ import annotations

import collections
import time

import pytest

from controller_service.protocol import FLAG_RESET, decode_measurement, encode_command
from orchestration.links.zenoh import WARMUP_K, WARMUP_PERIODS, ZenohLink, _Channels

#: run alone by make test (the warm-up is paced to the clock)
pytestmark = pytest.mark.serial

PERIOD_NS = 1_000_000
Q = (0.0, 0.0, 0.0, 0.0)
REF = (0.0,) * 8


class _Sample:
    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes


class _EchoPeer:
    """The other end of a real-time slot: records each measurement put (and when), answers it with k echoed."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, object]] = []
        self.inbox: collections.deque = collections.deque()
        self.held: list[bytes] = []
        self.answering = True
        self.ticks = 0

    def _put(self, payload: bytes) -> None:
        measurement = decode_measurement(payload)
        self.sent.append((time.perf_counter_ns(), measurement))
        self.ticks += 1
        command = encode_command(self.ticks, measurement.k, (0.5, 0.1), (0.0,) * 10)
        (self.inbox.append if self.answering else self.held.append)(command)

    def channels(self) -> _Channels:
        return _Channels(put=self._put, seal=lambda b: b, open_cmd=lambda b: b, open_err=lambda b: b,
                         commands=lambda: _Sample(self.inbox.popleft()) if self.inbox else None,
                         errors=lambda: None, checkpoints=None, open_ckpt=lambda b: b)


@pytest.fixture
def link_and_peer():
    peer = _EchoPeer()
    link = ZenohLink(None, "warm-up")
    link.sid, link.timing, link._rt = "0" * 32, "realtime", peer.channels()
    return link, peer


def test_the_warm_up_sends_measurements_at_the_period_before_the_start_and_hands_back_none_of_their_commands(
        link_and_peer):
    link, peer = link_and_peer
    assert link.warmup_periods == WARMUP_PERIODS
    start = time.perf_counter_ns() + (WARMUP_PERIODS + 2) * PERIOD_NS
    link.warm_up(Q, REF, start, PERIOD_NS, 0)
    assert [m.k for _, m in peer.sent] == [WARMUP_K + j for j in range(WARMUP_PERIODS)]
    assert all(m.flags == 0 for _, m in peer.sent)
    for j, (at, _m) in enumerate(peer.sent):   # on the run's grid, never early, all before the start
        assert start - (WARMUP_PERIODS - j) * PERIOD_NS <= at < start
    assert link.latest() is None   # every warm-up command was answered and drained: none is the run's

    # the run's first measurement restarts the law; a warm-up answer that comes late is not taken
    peer.answering = False
    link.publish(0, Q, REF)
    _, first = peer.sent[-1]
    assert first.k == 0 and first.flags & FLAG_RESET
    peer.inbox.append(encode_command(99, WARMUP_K + WARMUP_PERIODS - 1, (9.0, 9.0), (0.0,) * 10))
    assert link.latest() is None
    peer.inbox.extend(peer.held)   # the answer to k = 0
    command, _received = link.latest()
    assert command.k == 0 and command.v == (0.5, 0.1)
    link.publish(1, Q, REF)
    assert peer.sent[-1][1].flags == 0   # one reset only


def test_with_no_time_left_before_the_start_there_is_no_warm_up_and_no_reset(link_and_peer):
    link, peer = link_and_peer
    link.warm_up(Q, REF, time.perf_counter_ns() + PERIOD_NS // 2, PERIOD_NS, 0)
    assert peer.sent == []
    link.publish(0, Q, REF)
    assert peer.sent[-1][1].flags == 0


def test_a_lockstep_link_wants_no_warm_up(link_and_peer):
    link, _peer = link_and_peer
    link.timing = "lockstep"
    assert link.warmup_periods == 0
