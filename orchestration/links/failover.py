"""What a client keeps to move a session to another instance of its pool (docs/protocol.md §4.7).

* :class:`PoolView` watches the liveliness tokens of the pool's instances (``{prefix}/{id}/i/*/alive``):
  which instances are alive, and a call-back when the one serving a session vanishes; and it
  asks the pool for the instances' load (``health`` on the pool's key, every instance answers)
  to choose where to open, least loaded first.
* :class:`Journal` keeps the newest checkpoint the service sent and every measurement sent
  since (in lockstep with the command it got): what a ``resume`` replays.
* :class:`Failover` is one move, as metrics.json records it.
"""

from __future__ import annotations

import collections
import logging
import random
import threading
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Callable

from controller_service.checkpoints import CheckpointHeader
from controller_service.protocol import ServiceKeys

if TYPE_CHECKING:
    import zenoh

__all__ = ["PoolView", "Journal", "Failover", "JOURNAL_LIMIT"]

log = logging.getLogger("orchestration.links")

#: Measurements a journal holds at most beyond its checkpoint interval; past it the session
#: can no longer fail over (the service stopped sending checkpoints).
JOURNAL_LIMIT = 10_000


class PoolView:
    """The instances of one pool a client sees, and their load.

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session reaching the pool.
    keys : ServiceKeys
        The pool's keys.
    on_gone : callable, optional
        Called with an instance's id when its liveliness token vanishes (on a Zenoh thread).
    """

    def __init__(self, session: "zenoh.Session", keys: ServiceKeys,
                 on_gone: Callable[[str], None] | None = None) -> None:
        import zenoh

        self._z = zenoh
        self._session = session
        self.keys = keys
        self._on_gone = on_gone
        self._alive: set[str] = set()
        self._gone: set[str] = set()
        #: open_sessions per instance at the last :meth:`ranked`
        self.load: dict[str, int] = {}
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(keys.instances_alive, self._on_token,
                                                                   history=True)

    def _on_token(self, sample: "zenoh.Sample") -> None:
        instance = self.keys.instance_of(str(sample.key_expr))
        if instance is None:
            return
        with self._lock:
            if sample.kind == self._z.SampleKind.DELETE:
                self._alive.discard(instance)
                self._gone.add(instance)
            else:
                self._alive.add(instance)
                self._gone.discard(instance)
        if sample.kind == self._z.SampleKind.DELETE and self._on_gone is not None:
            self._on_gone(instance)

    @property
    def alive(self) -> set[str]:
        """The instances whose token is seen now."""
        with self._lock:
            return set(self._alive)

    def is_gone(self, instance: str) -> bool:
        """True once the instance's token vanished (and came back not since)."""
        with self._lock:
            return instance in self._gone

    def ranked(self, timeout: float, *, exclude: set[str] = frozenset()) -> list[str]:
        """The instances that answer ``health`` on the pool's key, least loaded first.

        Load is ``open_sessions``; ties are broken at random, so that concurrent clients spread.
        Instances in ``exclude`` are left out.
        """
        from controller_service.health import pool_replies   # zenoh: not for the in-process link

        expected = len(self.alive - set(exclude)) or None
        replies = pool_replies(self._session, self.keys.control, {"op": "health"}, timeout,
                               expected=None if expected is None else expected + len(exclude))
        load = {doc["instance"]: int(doc.get("open_sessions", 0)) for doc in replies
                if doc.get("ok") and isinstance(doc.get("instance"), str)}
        self.load.update(load)
        candidates = [instance for instance in load if instance not in exclude]
        random.shuffle(candidates)
        return sorted(candidates, key=load.__getitem__)

    def standby(self, exclude: set[str]) -> list[str]:
        """The living instances other than ``exclude``, least loaded (as last heard) first: no round trip."""
        candidates = [instance for instance in self.alive if instance not in exclude]
        random.shuffle(candidates)
        return sorted(candidates, key=lambda instance: self.load.get(instance, 0))

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except self._z.ZError:
            pass   # the Zenoh session was closed first


@dataclass
class Failover:
    """One move of a session to another instance (an entry of metrics.json's ``failovers``)."""

    #: the step (k) whose command the move delivered (lockstep) or the last one published (real time)
    k: int
    source: str
    target: str
    reason: str
    replayed: int
    wall_ms: float
    #: lockstep: the commands the new instance computed again matched those the old one sent
    replay_matches: bool | None = None
    #: real time: consecutive steps the plant went without a fresh command
    gap_steps: int | None = None

    def as_dict(self) -> dict:
        doc = asdict(self)
        doc["from"], doc["to"] = doc.pop("source"), doc.pop("target")
        return {key: value for key, value in doc.items() if value is not None}


class Journal:
    """The newest checkpoint of a session and the measurements sent since, oldest first.

    Each entry is ``(seq, measurement plaintext, command plaintext or None)``. A checkpoint
    record names the last measurement its law had stepped (its seq): :meth:`checkpoint` drops
    that one and every entry before it.

    Parameters
    ----------
    every : int
        The session's checkpoint interval; the journal holds at most ``every`` +
        :data:`JOURNAL_LIMIT` entries (then :attr:`overflowed`).
    """

    def __init__(self, every: int) -> None:
        self.entries: collections.deque[tuple[int, bytes, bytes | None]] = collections.deque()
        self.limit = every + JOURNAL_LIMIT
        self.header: CheckpointHeader | None = None
        self.blob: bytes | None = None
        self.overflowed = False

    def checkpoint(self, header: CheckpointHeader, blob: bytes) -> bool:
        """Take a newer checkpoint and drop what it covers; False (nothing changed) if it is not newer or unknown."""
        if self.header is not None and header.number <= self.header.number:
            return False
        entries = self.entries
        if header.stepped:
            if not any(entry[0] == header.seq for entry in entries):
                return False   # a measurement this journal never had: keep what it holds
            while entries.popleft()[0] != header.seq:
                pass
        self.header, self.blob = header, blob
        self.overflowed = False   # what it dropped, the checkpoint covers
        return True

    def reset(self, header: CheckpointHeader, blob: bytes) -> None:
        """After a resume: the new instance's first checkpoint covers every entry."""
        self.entries.clear()
        self.header, self.blob = header, blob
        self.overflowed = False

    def append(self, seq: int, measurement: bytes, command: bytes | None = None) -> None:
        entries = self.entries
        entries.append((seq, measurement, command))
        if len(entries) > self.limit and not self.overflowed:
            self.overflowed = True
            log.warning("no checkpoint for %d measurements: this session can no longer fail over", len(entries))
        if self.overflowed:
            entries.popleft()

    @property
    def ready(self) -> bool:
        """True if a resume is possible: a checkpoint and every measurement since."""
        return self.blob is not None and not self.overflowed
