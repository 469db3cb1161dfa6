"""Shared pieces of the controller-service tests: a simple plant, the reference, comparisons.

The plant is plain RK4 of the car-like kinematics with the steering clamped after each step;
it only has to be deterministic, so that two links giving the same commands give the same
trajectory.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import time
from collections.abc import Iterator

import zenoh

from controller_service.health import pool_health
from controller_service.protocol import SealError, ServiceKeys, SessionCipher
from controller_service.robot import RobotGeometry
from controller_service.zenoh_config import make_config
from orchestration.links import ControllerLink, EmbeddedService, ZenohLink

H = 1e-3
GEOMETRY = RobotGeometry()
START = (-2.0, -1.0, math.atan(math.pi), 0.0)


def reference(t: float) -> tuple[float, ...]:
    """x_d = t, y_d = sin(pi t) with exact derivatives to third order (x, dx, ddx, dddx, y, ...)."""
    pi = math.pi
    s, c = math.sin(pi * t), math.cos(pi * t)
    return (t, 1.0, 0.0, 0.0, s, pi * c, -pi * pi * s, -pi ** 3 * c)


def plant_step(q: tuple[float, ...], v1: float, v2: float, h: float = H,
               geometry: RobotGeometry = GEOMETRY) -> tuple[float, ...]:
    """One RK4 step of xdot = cos(th) v1, ydot = sin(th) v1, thdot = tan(phi)/l v1, phidot = v2."""
    l = geometry.l

    def f(s):
        _, _, th, phi = s
        return (math.cos(th) * v1, math.sin(th) * v1, math.tan(phi) / l * v1, v2)

    def add(s, d, a):
        return tuple(si + a * di for si, di in zip(s, d))

    k1 = f(q)
    k2 = f(add(q, k1, h / 2))
    k3 = f(add(q, k2, h / 2))
    k4 = f(add(q, k3, h))
    x, y, th, phi = (qi + h / 6 * (a + 2 * b + 2 * c + d) for qi, a, b, c, d in zip(q, k1, k2, k3, k4))
    phi = max(-geometry.phi_max, min(geometry.phi_max, phi))
    return (x, y, th, phi)


def closed_loop(link: ControllerLink, steps: int, *, reset_at: int | None = None, k0: int = 0,
                q0: tuple[float, ...] = START) -> list[tuple]:
    """Drive ``link`` for ``steps`` lockstep steps; returns every (v1, v2, diagnostics)."""
    q = q0
    results = []
    for i in range(steps):
        k = k0 + i
        v1, v2, diagnostics = link.step(k, q, reference(k * H), reset=(i == reset_at))
        results.append((v1, v2, tuple(diagnostics)))
        q = plant_step(q, v1, v2)
    return results


def bits(results: list[tuple]) -> bytes:
    """The exact bits of a run's results: equal bits ⇔ bit-identical commands and diagnostics (NaN included)."""
    out = bytearray()
    for v1, v2, diagnostics in results:
        out += struct.pack("<2d", v1, v2)
        out += struct.pack(f"<{len(diagnostics)}d", *diagnostics)
    return bytes(out)


def client_config(endpoint: str) -> zenoh.Config:
    """A peer connecting to the service, listening on loopback only."""
    return make_config(mode="peer", connect=[endpoint], listen=["tcp/127.0.0.1:0"])


@contextlib.contextmanager
def running_service(**kwargs) -> Iterator[EmbeddedService]:
    """An :class:`EmbeddedService` that is stopped (and reaped) whatever happens."""
    service = EmbeddedService(**kwargs)
    try:
        yield service.start()
    finally:
        if service.process is not None and service.process.poll() is None:
            service.stop()


def control(session: zenoh.Session, service_id: str, payload: bytes | str, timeout: float = 5.0, *,
            instance: str | None = None) -> dict:
    """Send a raw control-plane payload to an instance (default: the first of the pool to answer); the JSON reply."""
    keys = ServiceKeys(service_id)
    if instance is None:
        instance = next(iter(pool_health(session, service_id, timeout=timeout)["instances"]))
    replies = session.get(keys.instance(instance).control, payload=payload, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no control-plane reply")


def cipher_of(link: ZenohLink) -> SessionCipher:
    """The sealing of an open link's session (what a client holding the session id can do)."""
    return SessionCipher(link.sid, link.keys)


class SealedPublisher:
    """Puts plaintext records on an open link's meas key, sealed with its session's key."""

    def __init__(self, session: zenoh.Session, link: ZenohLink, **qos) -> None:
        self._publisher = session.declare_publisher(link.keys.meas, **qos)
        self._seal = cipher_of(link).sealer("meas")

    def put(self, plaintext: bytes) -> None:
        self._publisher.put(self._seal(plaintext))

    def put_raw(self, payload: bytes) -> None:
        """Put a payload as it is (not sealed)."""
        self._publisher.put(payload)

    def undeclare(self) -> None:
        self._publisher.undeclare()


class ErrorCollector:
    """Subscribe to an err key and collect the error documents.

    With ``link``, documents that open with its session's key go to :attr:`documents` and the
    others (plaintext, unauthenticated) to :attr:`plaintext`; without, every document is plaintext
    JSON and goes to :attr:`documents` (an ``unknown_session`` on a slot with no session).
    """

    def __init__(self, session: zenoh.Session, key: str, link: ZenohLink | None = None) -> None:
        self.documents: list[dict] = []
        self.plaintext: list[dict] = []
        self._open = cipher_of(link).opener("err") if link is not None else None
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if self._open is None:
            self.documents.append(json.loads(payload))
            return
        try:
            self.documents.append(json.loads(self._open(payload)))
        except SealError:
            self.plaintext.append(json.loads(payload))

    def wait_for(self, count: int, timeout: float = 5.0) -> list[dict]:
        deadline = time.monotonic() + timeout
        while len(self.documents) < count and time.monotonic() < deadline:
            time.sleep(0.01)
        return list(self.documents)

    def close(self) -> None:
        self._subscriber.undeclare()


def wait_until(predicate, timeout: float = 5.0, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` passes; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return bool(value)
        time.sleep(interval)
