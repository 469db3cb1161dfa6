"""The one interface the master loop drives, and the errors every link raises."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from controller_service.protocol import Command
from controller_service.robot import RobotGeometry
from controller_service.open_request import TIMINGS

__all__ = ["LinkError", "ControllerTimeout", "ControllerLost", "ControllerLink", "check_timing", "error_from_document"]


class LinkError(RuntimeError):
    """A controller link failed.

    Attributes
    ----------
    code : str or None
        The service's error code (``docs/protocol.md``), where it sent one.
    field : str or None
        The request or record field the service named.
    seq : int or None
        The measurement ``seq`` an error document referred to.
    """

    def __init__(self, message: str, *, code: str | None = None, field: str | None = None,
                 seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.field = field
        self.seq = seq


class ControllerTimeout(LinkError):
    """No command (or control-plane reply) arrived within the timeout."""


class ControllerLost(LinkError):
    """The service's liveliness token vanished: the service died or the network parted."""


def error_from_document(error: Any, default_code: str) -> LinkError:
    if not isinstance(error, dict):
        return LinkError(f"malformed error document: {error!r}", code=default_code)
    field = error.get("field")
    message = error.get("message", "")
    text = f"{field}: {message}" if field else str(message)
    return LinkError(text, code=error.get("code", default_code), field=field, seq=error.get("seq"))


class ControllerLink(ABC):
    """One control session. Context manager (close on exit).

    Lockstep use: :meth:`open`, then :meth:`step` per control step; a link whose
    :attr:`overlaps_steps` is true also offers its two halves, ``send(k, q, ref, *, reset=False)``
    and ``receive() -> (v1, v2, diagnostics)``. Real-time use: :meth:`open` with ``timing="realtime"``,
    then :meth:`publish` measurements and read the freshest command with :meth:`latest`.
    """

    #: True when the link has ``send`` and ``receive`` and ``send`` returns before the answer
    #: exists (the controller computes elsewhere), so one thread can drive several runs
    #: (``master.run_lockstep_together``).
    overlaps_steps = False

    @abstractmethod
    def open(self, *, kind: str, gains: dict | None, geometry: RobotGeometry, h: float,
             timing: str = "lockstep") -> None:
        """Open the session.

        Raises
        ------
        LinkError
            If the law, its gains or the geometry are refused; the message starts with the field.
        """

    @abstractmethod
    def step(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> tuple[float, float, tuple]:
        """One lockstep round trip: the command (v1, v2) for step k and the law's diagnostics."""

    @abstractmethod
    def publish(self, k: int, q: tuple, ref: tuple) -> None:
        """Real time: send a measurement without waiting."""

    @abstractmethod
    def latest(self) -> tuple[Command, int] | None:
        """Real time: the freshest command and its receive time (``time.perf_counter_ns()``), or None."""

    #: Real time: how many periods before the clock's start :meth:`warm_up` wants (0: none).
    warmup_periods = 0

    def warm_up(self, q: tuple, ref: tuple, start_ns: int, period_ns: int, spin_ns: int) -> None:
        """Real time, before the clock starts at ``start_ns``: exercise the path to the controller.

        A link whose controller is elsewhere sends measurements at the period until the start,
        so that the first steps of the run meet a data path that is already running (on a
        machine whose idle CPUs halt, the first exchanges after idling come late); the first
        :meth:`publish` after it restarts the law, and :meth:`latest` returns no command that
        answered the warm-up. This default does nothing.
        """
        return None

    @abstractmethod
    def close(self) -> None:
        """Close the session; idempotent."""

    def __enter__(self) -> "ControllerLink":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def check_timing(timing: str) -> None:
    if timing not in TIMINGS:
        raise LinkError(f"timing: got {timing!r}, expected one of {', '.join(TIMINGS)}",
                        code="bad_field", field="timing")
