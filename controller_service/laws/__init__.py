"""The three control laws the paper compares, behind one interface, and the resolver of user laws.

``make_law(kind, gains, geometry, h)`` builds one; ``LAWS`` maps each built-in kind to its
class; ``registry.resolve_law`` finds a user law by import path or entry-point name
(``docs/laws.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..robot import RobotGeometry
from .base import DIAGNOSTIC_FIELDS, ControlLaw, GainError
from .feedback_linearization import FeedbackLinearizationController, FeedbackLinearizationGains
from .finite_time import FiniteTimeController, FiniteTimeGains
from .hinf import HInfController, HInfGains
from .registry import (BUILTIN_LAWS, ENTRY_POINT_GROUP, LawNotAllowedError, LawSpecError, allowed_laws, is_builtin,
                       lookup_allowed, resolve_law)

__all__ = [
    "ControlLaw", "GainError", "DIAGNOSTIC_FIELDS", "LAWS", "make_law",
    "ENTRY_POINT_GROUP", "LawSpecError", "LawNotAllowedError", "resolve_law", "allowed_laws", "lookup_allowed",
    "is_builtin",
    "HInfController", "HInfGains",
    "FeedbackLinearizationController", "FeedbackLinearizationGains",
    "FiniteTimeController", "FiniteTimeGains",
]

#: The built-in laws by kind (``registry.BUILTIN_LAWS``).
LAWS: dict[str, type[ControlLaw]] = BUILTIN_LAWS


def make_law(kind: str, gains: Mapping[str, Any] | None = None, geometry: RobotGeometry | None = None,
             h: float = 1e-3, *, laws: Mapping[str, type[ControlLaw]] | None = None) -> ControlLaw:
    """Build the law ``kind``.

    Parameters
    ----------
    kind : str
        ``"hc"``, ``"fc"``, ``"ftc"``, or a user law (``registry.resolve_law``).
    gains, geometry, h
        As for :class:`ControlLaw`.
    laws : mapping, optional
        The only laws to choose from, importing nothing (a service's allowed laws). Default:
        any kind ``resolve_law`` finds, imported if needed (the operator's own process).

    Raises
    ------
    GainError
        For an unknown kind (:class:`LawSpecError`, :class:`LawNotAllowedError` with ``laws``)
        or gains the law refuses; the message names the field.
    """
    cls = resolve_law(kind) if laws is None else lookup_allowed(kind, laws)
    return cls(gains, geometry, h)
