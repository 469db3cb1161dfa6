"""The law in this process: the reference for bit-identity checks and the link of campaigns."""

from __future__ import annotations

import time

from controller_service.laws import GainError, make_law
from controller_service.laws.registry import DIAGNOSTIC_FIELDS, check_diagnostics, law_step_error
from controller_service.protocol import Command
from controller_service.robot import ReferenceSample, RobotGeometry
from controller_service.open_request import field_of_error

from .base import ControllerLink, LinkError, check_timing

_DIAGNOSTIC_COUNT = len(DIAGNOSTIC_FIELDS)

__all__ = ["InprocLink"]


class InprocLink(ControllerLink):
    """The law in this process: :meth:`step` is ``law.step``.

    Inputs are converted to Python floats first, as the wire would convert them to doubles,
    so results are bit-identical to a :class:`ZenohLink` session of the same law.
    """

    def __init__(self) -> None:
        self.law = None
        self.kind = ""
        self._seq = 0
        self._latest: tuple[Command, int] | None = None

    def open(self, *, kind: str, gains: dict | None, geometry: RobotGeometry, h: float,
             timing: str = "lockstep") -> None:
        check_timing(timing)
        try:
            self.law = make_law(kind, gains, geometry, h)
        except (GainError, ValueError) as exc:
            field, message = field_of_error(exc)
            raise LinkError(f"{field}: {message}" if field else message, code="bad_field", field=field) from None
        self.kind = kind
        self._seq = 0
        self._latest = None

    def step(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> tuple[float, float, tuple]:
        law = self.law
        if law is None:
            raise LinkError("the link is not open")
        if reset:
            law.reset()
        # the master already hands over floats in these types; anything else is converted as
        # the wire would convert it
        if type(ref) is not ReferenceSample:
            ref = ReferenceSample._make(map(float, ref))
        if type(q) is not tuple:
            q = tuple(map(float, q))
        try:
            v1, v2 = law.step(int(k), q, ref)
            diagnostics = law.diagnostics
            if len(diagnostics) != _DIAGNOSTIC_COUNT:   # the check's call only when it will raise
                check_diagnostics(diagnostics)
        except Exception as exc:   # as the service does: any exception of the law is a law_error
            raise LinkError(law_step_error(self.kind, int(k), exc), code="law_error") from exc
        return v1, v2, diagnostics

    def publish(self, k: int, q: tuple, ref: tuple) -> None:
        v1, v2, diagnostics = self.step(k, q, ref)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._latest = (Command(seq=self._seq, k=int(k), v=(v1, v2), diagnostics=diagnostics), time.perf_counter_ns())

    def latest(self) -> tuple[Command, int] | None:
        return self._latest

    def close(self) -> None:
        self.law = None
