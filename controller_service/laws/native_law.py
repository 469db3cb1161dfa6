"""The built-in laws' steps in C: the Python class keeps the interface, the C file does the math.

A :class:`NativeLaw` is a :class:`~controller_service.laws.base.ControlLaw` whose :meth:`step`
and :meth:`reset` call ``controller_service/native/laws/<kind>.c`` through ctypes: the one
implementation of the law, which the service, the in-process link, the ROS 2 node and the
controller FMU all run. Gains are parsed and checked in Python (the law's ``Gains`` dataclass
and ``check_gains``), then copied once into the C gains struct.
"""

from __future__ import annotations

import ctypes
import dataclasses
from collections.abc import Sequence
from typing import ClassVar

from .. import native
from ..robot import ReferenceSample, native_geometry
from .base import ControlLaw

__all__ = ["NativeLaw"]


class NativeLaw(ControlLaw):
    """A law whose step is C; subclasses name it (``kind``) and its C structs.

    Class attributes
    ----------------
    native_name : str
        The law's C name: ``wmr_<native_name>_step`` (kept by a subclass that renames ``kind``).
    native_gains, native_state : ctypes.Structure subclasses
        The law's ``Wmr<Kind>Gains`` and ``Wmr<Kind>State`` (``controller_service.native``);
        every field of ``native_gains`` is a field of the law's ``Gains`` of the same name.
    """

    native_name: ClassVar[str]
    native_gains: ClassVar[type[ctypes.Structure]]
    native_state: ClassVar[type[ctypes.Structure]]
    _reset_c = None

    def _bind(self) -> None:
        lib = native.library()
        self._reset_c = getattr(lib, f"wmr_{self.native_name}_reset")
        self._gains_c = self.native_gains(*(getattr(self.gains, name) for name, _ in self.native_gains._fields_))
        self._state_c = self.native_state()
        # The step is called with its arguments made once (a fresh function object without
        # argtypes, so ctypes converts nothing per call): in q[4] and ref[8], out v[2] and
        # diag[10], all in one array.
        self._io = io = (ctypes.c_double * (12 + 2 + native.DIAGNOSTICS))()
        base = ctypes.addressof(io)
        double = ctypes.sizeof(ctypes.c_double)
        self._step_c = lib[f"wmr_{self.native_name}_step"]
        self._step_c.restype = ctypes.c_int
        self._step_args = (ctypes.byref(self._state_c), ctypes.byref(self._gains_c),
                           ctypes.byref(native_geometry(self.geometry)), ctypes.c_double(self.h),
                           *(ctypes.c_void_p(base + offset * double) for offset in (0, 4, 12, 14)))

    def reset(self) -> None:
        if self._reset_c is None:   # the first reset, from ControlLaw.__init__ once the gains are parsed
            self._bind()
        self._reset_c(self._state_c, self._gains_c)

    def step(self, k: int, q: Sequence[float], ref: ReferenceSample) -> tuple[float, float]:
        io = self._io
        io[0:4] = q
        io[4:12] = ref
        if self._step_c(*self._step_args) != native.OK:
            raise ValueError(f"reference: speed is zero at x={ref[0]!r}, y={ref[4]!r}; heading is undefined")
        out = io[12:]
        self.diagnostics = tuple(out[2:])
        return out[0], out[1]

    def state_fields(self) -> dict[str, float]:
        """The law's state by the C struct's field names (a flag as 0.0 or 1.0)."""
        return {name: float(getattr(self._state_c, name)) for name, _ in self.native_state._fields_}

    def state(self) -> bytes:
        """The law's state (everything :meth:`reset` clears), as bytes."""
        return bytes(self._state_c)

    def restore(self, state: bytes) -> None:
        """Put back a state :meth:`state` returned for this law."""
        size = ctypes.sizeof(self._state_c)
        if not isinstance(state, (bytes, bytearray)) or len(state) != size:
            raise ValueError(f"state: got {len(state) if isinstance(state, (bytes, bytearray)) else type(state).__name__}"
                             f", expected {size} bytes of a {self.kind} state")
        ctypes.memmove(ctypes.addressof(self._state_c), bytes(state), size)


def native_gain_names(law: type[NativeLaw]) -> tuple[str, ...]:
    """The gains the C step reads, in struct order (all fields of the law's ``Gains`` of those names)."""
    names = tuple(name for name, _ in law.native_gains._fields_)
    known = {field.name for field in dataclasses.fields(law.Gains)}
    missing = [name for name in names if name not in known]
    if missing:
        raise TypeError(f"{law.__name__}: C gains {missing} are not fields of {law.Gains.__name__}")
    return names
