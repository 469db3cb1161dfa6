"""The interface every control law implements, and the typed gain handling they share.

A law is a pure discrete-time map: built from gains, the robot geometry and the step h, it
takes the step index k, the measured state q̂ and a reference sample, and returns the command
v = (v1, v2) for [t_k, t_k+1). It knows nothing of networks, files or clocks.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from ..robot import ReferenceSample, RobotGeometry

__all__ = ["GainError", "ControlLaw", "DIAGNOSTIC_FIELDS", "NAN"]

NAN = float("nan")

#: Names of the diagnostics record every law fills each step, in wire order. Fields a law
#: does not define are NaN. x1…x4 are the controller's own tracking states (spec §3),
#: sigma_hat the observer's disturbance estimates, u = A v̇ its virtual inputs, u21/u22 the
#: H∞ parts of u (the z of the L2-gain metric, spec §8).
DIAGNOSTIC_FIELDS: tuple[str, ...] = (
    "x1", "x2", "x3", "x4", "sigma_hat1", "sigma_hat2", "u1", "u2", "u21", "u22",
)


class GainError(ValueError):
    """A gain, or a combination of gains, the law cannot work with. The message names it."""


class ControlLaw(ABC):
    """Base of every control law, built-in or a user's (``docs/laws.md``).

    A subclass sets two class attributes, ``kind`` (a short name used in messages) and
    ``Gains`` (a frozen dataclass of float gains; a field with a default is optional, one
    defaulting to None may be left unset), and implements :meth:`reset` and :meth:`step`.
    After each step ``diagnostics`` holds the 10 floats of ``DIAGNOSTIC_FIELDS`` (NaN where
    the law has no such quantity; :meth:`make_diagnostics` builds it by name). Gains ≤ 0 are
    refused unless the subclass overrides :meth:`check_gains`, which raises :class:`GainError`
    with a message starting ``gains.<name>: ``.

    Parameters
    ----------
    gains : Mapping[str, float] or the law's ``Gains`` dataclass, optional
        Gains by name; missing ones take the law's defaults (the paper's values).
    geometry : RobotGeometry, optional
        Wheelbase l, look-ahead δ and steering limit φ_max.
    h : float, default 1e-3
        Control step in s.

    Raises
    ------
    GainError
        For an unknown gain name, a non-numeric or non-finite value, or gains the law refuses.
    """

    kind: ClassVar[str]
    Gains: ClassVar[type]

    def __init__(self, gains: Mapping[str, Any] | Any = None, geometry: RobotGeometry | None = None,
                 h: float = 1e-3) -> None:
        if not isinstance(h, (int, float)) or isinstance(h, bool) or not math.isfinite(h) or h <= 0.0:
            raise GainError(f"h: got {h!r}, expected a step > 0 s")
        self.geometry = geometry if geometry is not None else RobotGeometry()
        self.h = float(h)
        self.gains = self.parse_gains(gains)
        self.diagnostics: tuple[float, ...] = (NAN,) * len(DIAGNOSTIC_FIELDS)
        self.reset()

    @classmethod
    def parse_gains(cls, gains: Mapping[str, Any] | Any = None) -> Any:
        """Build and validate the law's ``Gains`` from a mapping (or pass a ``Gains`` through)."""
        if gains is None:
            gains = {}
        if isinstance(gains, cls.Gains):
            parsed = gains
        else:
            if not isinstance(gains, Mapping):
                raise GainError(f"gains: got {type(gains).__name__}, expected a table of gains")
            known = {f.name: f for f in dataclasses.fields(cls.Gains)}
            for name, value in gains.items():
                if name not in known:
                    raise GainError(
                        f"gains.{name}: unknown gain for {cls.kind}, expected one of {', '.join(known)}")
                optional = known[name].default is None
                if value is None and optional:
                    continue
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise GainError(f"gains.{name}: got {value!r}, expected a finite number")
            for name, field in known.items():
                required = field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING
                if required and name not in gains:
                    raise GainError(f"gains.{name}: got nothing, expected a number ({cls.kind} has no default for it)")
            parsed = cls.Gains(**{k: (float(v) if v is not None else None) for k, v in gains.items()})
        cls.check_gains(parsed)
        return parsed

    @classmethod
    def check_gains(cls, gains: Any) -> None:
        """Refuse gains the law cannot work with; the default refuses any gain ≤ 0."""
        for field in dataclasses.fields(gains):
            value = getattr(gains, field.name)
            if value is not None and value <= 0.0:
                raise GainError(f"gains.{field.name}: got {value!r}, expected > 0")

    @abstractmethod
    def reset(self) -> None:
        """Return to the state before the first step."""

    @classmethod
    def checkpointable(cls) -> bool:
        """Whether the law's state can be checkpointed: it defines ``state()`` and ``restore(state)``.

        Both are optional. ``state()`` returns the law's whole internal state (everything
        :meth:`reset` clears) as bytes; ``restore(state)`` puts back what ``state()`` returned,
        so that the next :meth:`step` computes exactly what it would have computed; it raises
        ``ValueError`` for bytes that are not such a state. A session of a law with both can move
        to another instance of its pool when its instance dies (docs/laws.md, docs/protocol.md
        §4.7); without them it is served all the same and cannot.
        """
        return callable(getattr(cls, "state", None)) and callable(getattr(cls, "restore", None))

    @abstractmethod
    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        """Compute the command (v1, v2) for [t_k, t_k+1) and update ``diagnostics``.

        Parameters
        ----------
        k : int
            Step index; t_k = k·h.
        q : sequence of 4 floats
            Measured state (x, y, θ, φ), noise included.
        ref : ReferenceSample
            Flat outputs of the reference at t_k with derivatives to third order.

        Returns
        -------
        (float, float)
            Drive speed v1 (m/s) and steering rate v2 (rad/s), held over [t_k, t_k+1).
        """

    @staticmethod
    def make_diagnostics(**fields: float) -> tuple[float, ...]:
        """A diagnostics record from named fields of ``DIAGNOSTIC_FIELDS``, NaN for the others.

        Raises
        ------
        KeyError
            For a name that is not one of ``DIAGNOSTIC_FIELDS``.
        """
        unknown = set(fields) - set(DIAGNOSTIC_FIELDS)
        if unknown:
            raise KeyError(f"diagnostics: got {', '.join(sorted(unknown))}, expected names of {DIAGNOSTIC_FIELDS}")
        return tuple(float(fields.get(name, NAN)) for name in DIAGNOSTIC_FIELDS)


def sig(value: float, exponent: float) -> float:
    """sign(value)·|value|^exponent, the building block of finite-time laws."""
    return math.copysign(abs(value) ** exponent, value)


def require_hurwitz_cubic(kind: str, a2: tuple[str, float], a1: tuple[str, float], a0: tuple[str, float]) -> None:
    """Refuse s³ + a2 s² + a1 s + a0 unless Hurwitz (all > 0 and a2·a1 > a0), naming the gains."""
    (n2, v2), (n1, v1), (n0, v0) = a2, a1, a0
    if not v2 * v1 > v0:
        raise GainError(
            f"gains.{n2}, gains.{n1}, gains.{n0}: s^3 + {v2:g} s^2 + {v1:g} s + {v0:g} is not Hurwitz "
            f"for {kind} (need {n2}*{n1} > {n0}, got {v2 * v1:g} <= {v0:g})")
