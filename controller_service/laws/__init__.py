"""The three control laws the paper compares, behind one interface.

``make_law(kind, gains, geometry, h)`` builds one; ``LAWS`` maps each kind to its class.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..robot import RobotGeometry
from .base import DIAGNOSTIC_FIELDS, ControlLaw, GainError
from .feedback_linearization import FeedbackLinearizationController, FeedbackLinearizationGains
from .finite_time import FiniteTimeController, FiniteTimeGains
from .hinf import HInfController, HInfGains

__all__ = [
    "ControlLaw", "GainError", "DIAGNOSTIC_FIELDS", "LAWS", "make_law",
    "HInfController", "HInfGains",
    "FeedbackLinearizationController", "FeedbackLinearizationGains",
    "FiniteTimeController", "FiniteTimeGains",
]

LAWS: dict[str, type[ControlLaw]] = {
    HInfController.kind: HInfController,
    FeedbackLinearizationController.kind: FeedbackLinearizationController,
    FiniteTimeController.kind: FiniteTimeController,
}


def make_law(kind: str, gains: Mapping[str, Any] | None = None, geometry: RobotGeometry | None = None,
             h: float = 1e-3) -> ControlLaw:
    """Build the law ``kind`` (``"hc"``, ``"fc"`` or ``"ftc"``).

    Raises
    ------
    GainError
        For an unknown kind or gains the law refuses; the message names the field.
    """
    try:
        cls = LAWS[kind]
    except (KeyError, TypeError):
        raise GainError(f"controller.kind: got {kind!r}, expected one of {', '.join(LAWS)}") from None
    return cls(gains, geometry, h)
