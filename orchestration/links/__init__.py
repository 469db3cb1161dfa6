"""How the orchestrator talks to a controller: the family of controller links.

:class:`ControllerLink` (``base``) is the one interface the master loop drives; each link is
one control session:

- :class:`InprocLink` (``inproc``): the law in this process, the reference for bit-identity
  checks and the link of campaigns;
- :class:`ZenohLink` (``zenoh``): one session of the controller service over Zenoh, following
  ``docs/protocol.md``; :class:`EmbeddedService` (``embedded``) starts that service as a
  subprocess on a free loopback port, for tests, benchmarks and single-machine runs, and
  :class:`EmbeddedPool` several instances of one pool;
- :class:`Ros2RobotLink` (``ros2``): the plant as a ROS 2 robot for any ROS 2 controller
  (``docs/ros2.md``), real time only; imported from ``orchestration.links.ros2`` (it needs
  the ROS 2 message packages).

``connection`` picks the link of a run from the user's options (in process, an embedded or a
deployed service, ROS 2) and checks first that its controller answers.
"""

from .base import ControllerLink, ControllerLost, ControllerTimeout, LinkError
from .embedded import EmbeddedPool, EmbeddedService, free_loopback_port, law_service_arguments
from .inproc import InprocLink
from .zenoh import ZenohLink, open_zenoh_session

__all__ = [
    "LinkError", "ControllerTimeout", "ControllerLost", "ControllerLink", "InprocLink", "ZenohLink",
    "EmbeddedService", "EmbeddedPool", "open_zenoh_session", "law_service_arguments", "free_loopback_port",
]
