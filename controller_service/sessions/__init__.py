"""The sessions of the controller service (docs/protocol.md §6).

- :mod:`.base`: :class:`ControlSession`, a law behind its sealed data plane, its rules, reports,
  and :class:`Checkpointer`, its checkpoints;
- :mod:`.lockstep`: :class:`LockstepSession` (one command per measurement, on the service's
  dispatcher thread) and :class:`LockstepGroup` (several sessions' records in one frame);
- :mod:`.realtime`: :class:`RealtimeSession` (the law on its own thread at a fixed period, on
  the freshest measurement, with ros2_control-style timing statistics).

What an open request's law part means, without Zenoh, is ``controller_service.open_request``.
"""

from .base import ERR_QOS, Checkpointer, ControlSession, finite_command, peek_seq
from .lockstep import LockstepGroup, LockstepSession
from .realtime import MEASUREMENT_RING, RealtimeSession

__all__ = ["ControlSession", "Checkpointer", "LockstepSession", "LockstepGroup", "RealtimeSession", "MEASUREMENT_RING", "peek_seq",
           "finite_command", "ERR_QOS"]
