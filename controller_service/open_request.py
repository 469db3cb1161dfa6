"""The law part of an ``open`` request: its timings, and the law it builds (docs/protocol.md §4).

Without Zenoh: the service's control plane builds a session's law here, and the in-process link
(``orchestration.links.inproc``) builds its law the same way, with the same errors, so a run gets
the same refusal in process as over the network.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .laws import LAWS, ControlLaw, GainError, LawNotAllowedError, make_law
from .protocol import ProtocolError
from .robot import RobotGeometry

__all__ = ["TIMINGS", "DEFAULT_PERIOD", "field_of_error", "build_law"]

TIMINGS = ("lockstep", "realtime")
#: Default real-time period in s (1 kHz).
DEFAULT_PERIOD = 1e-3


def field_of_error(exc: Exception) -> tuple[str | None, str]:
    """Split a law or geometry error message into (request field path, rest of the message).

    ``make_law`` and ``RobotGeometry`` start their messages with the field they refuse
    (``"gains.beta2: got -1.0, expected > 0"``, ``"robot.l: ..."``, ``"controller.kind: ..."``,
    ``"h: ..."``); gains live under ``controller`` in an open request, so ``gains.x`` becomes
    ``controller.gains.x``.
    """
    text = str(exc)
    head, sep, rest = text.partition(": ")
    if not sep or " " in head.replace(", ", ","):
        return None, text
    fields = []
    for name in head.split(", "):
        if name == "gains" or name.startswith("gains."):
            name = "controller." + name
        fields.append(name)
    return ", ".join(fields), rest


def build_law(kind: Any, gains: Any, robot: Any, h: Any,
              laws: Mapping[str, type[ControlLaw]] = LAWS) -> tuple[ControlLaw, RobotGeometry]:
    """Validate the law part of an open request and build the law.

    ``laws`` (default: the built-ins) are the only kinds served; nothing is imported here.

    Raises
    ------
    ProtocolError
        ``unknown_law`` for a kind not in ``laws`` (field ``controller.kind``); ``bad_field``,
        naming the request field (``controller.gains.beta2``, ``robot.l``, ``h``).
    """
    if robot is None:
        robot = {}
    if not isinstance(robot, Mapping):
        raise ProtocolError("bad_field", f"got {type(robot).__name__}, expected a table with l, delta, phi_max",
                            field="robot")
    known = ("l", "delta", "phi_max")
    for name in robot:
        if name not in known:
            raise ProtocolError("bad_field", f"unknown robot field, expected one of {', '.join(known)}",
                                field=f"robot.{name}")
    try:
        geometry = RobotGeometry(**robot)
        law = make_law(kind, gains, geometry, h, laws=laws)
    except LawNotAllowedError as exc:
        raise ProtocolError("unknown_law", field_of_error(exc)[1], field="controller.kind") from None
    except (GainError, ValueError, TypeError) as exc:
        field, message = field_of_error(exc)
        raise ProtocolError("bad_field", message, field=field) from None
    return law, geometry
