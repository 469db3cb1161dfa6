"""The bench plays the robot: the plant as a ROS 2 robot for any ROS 2 controller (real time).

:class:`Ros2RobotLink` is a :class:`~orchestration.links.ControllerLink` for
``realtime_loop``: :meth:`publish` sends the measured (noisy) state of step k as
``nav_msgs/msg/Odometry`` and ``sensor_msgs/msg/JointState`` stamped with simulated time
k·h, and :meth:`latest` hands back the freshest command received, on either topic:

* ``ackermann_msgs/msg/AckermannDriveStamped``: v1 = speed, v2 = steering_angle_velocity
  (a controller that commands a steering rate, as ``wmr-controller --ros2`` does); a zero
  rate means, as ackermann_msgs defines it, "as fast as possible": the steering_angle is
  reached in one step from the φ last published, v2 = (steering_angle − φ)/h;
* ``geometry_msgs/msg/TwistStamped``: v1 = linear.x and the steering angle
  φ_c = atan(angular.z·l / v1) the twist implies, reached in one step from the φ last
  published: v2 = (φ_c − φ)/h (φ held when v1 = 0).

The controller's own diagnostics do not travel over ROS 2, so they are recorded as NaN.
"""

from __future__ import annotations

import math
import time
from typing import Any

from controller_service.protocol import Command
from controller_service.robot import RobotGeometry
from controller_service.ros2 import messages
from controller_service.ros2.graph import Ros2Node, graph_tokens
from controller_service.ros2.wire import DEFAULT_TOPICS, Qos, serialize

from .base import ControllerLink, ControllerTimeout, LinkError

__all__ = ["Ros2RobotLink"]

_NAN_DIAGNOSTICS = (math.nan,) * 10


class Ros2RobotLink(ControllerLink):
    """The plant as a ROS 2 robot node on a Zenoh session (real time only).

    Parameters
    ----------
    session : zenoh.Session
        An open Zenoh session (not closed by the link).
    namespace : str, default "/"
        The robot's namespace, e.g. ``/robot1``.
    domain : int, default 0
        ROS domain id.
    joint_name : str, default "steering"
        Name of the steering joint in JointState.
    node_name : str, default "wmr_robot"
    topics : mapping, optional
        Override topic names (keys of ``DEFAULT_TOPICS``).
    wait_for_controller : float, default 30.0
        :meth:`open` waits this long (s) for a controller in the ROS 2 graph: a subscription
        to the odometry topic and a publisher on a command topic. The plant starts only
        then, as a robot stands still until it is driven. 0: do not wait.
    """

    def __init__(self, session: Any, *, namespace: str = "/", domain: int = 0, joint_name: str = "steering",
                 node_name: str = "wmr_robot", topics: dict | None = None,
                 wait_for_controller: float = 30.0) -> None:
        self.wait_for_controller = float(wait_for_controller)
        self._session = session
        self.namespace = namespace
        self.domain = domain
        self.joint_name = joint_name
        self.node_name = node_name
        self.topics = {**DEFAULT_TOPICS, **(topics or {})}
        self.node: Ros2Node | None = None
        self._latest: tuple[Command, int] | None = None
        self._phi = 0.0
        self._k = -1
        self._h = 1e-3
        self._period_ns = 1_000_000
        self._l = RobotGeometry().l
        self.commands_received = 0

    def open(self, *, kind: str, gains: dict | None, geometry: RobotGeometry, h: float,
             timing: str = "lockstep") -> None:
        if timing != "realtime":
            raise LinkError(f"timing: got {timing!r}, expected 'realtime' (a ROS 2 robot runs in real time)",
                            code="bad_field", field="timing")
        if self.node is not None:
            raise LinkError("this link is already open; use a new Ros2RobotLink")
        self._h = float(h)
        self._period_ns = round(h * 1e9)
        self._l = geometry.l
        node = self.node = Ros2Node(self._session, self.node_name, namespace=self.namespace, domain=self.domain)
        sensor_qos = Qos(depth=1)
        self._odom = node.create_publisher(self.topics["odom"], "nav_msgs/msg/Odometry", qos=sensor_qos)
        self._joints = node.create_publisher(self.topics["joint_states"], "sensor_msgs/msg/JointState", qos=sensor_qos)
        self.ackermann_sub = node.create_subscription(self.topics["ackermann"], "ackermann_msgs/msg/AckermannDriveStamped",
                                                      self._on_ackermann, qos=sensor_qos)
        self.twist_sub = node.create_subscription(self.topics["twist"], "geometry_msgs/msg/TwistStamped",
                                                  self._on_twist, qos=sensor_qos)
        # the first serialization of a type is slow (rosbags, numpy): not in the first step
        serialize(messages.odometry(0, 0.0, 0.0, 0.0), "nav_msgs/msg/Odometry")
        serialize(messages.joint_state(0, [self.joint_name], [0.0]), "sensor_msgs/msg/JointState")
        if self.wait_for_controller > 0:
            self._wait_for_controller()

    def _wait_for_controller(self) -> None:
        """Until the graph has a subscription to our odometry and a publisher on a command topic."""
        node = self.node
        odom = node.resolve(self.topics["odom"])
        commands = {node.resolve(self.topics["ackermann"]), node.resolve(self.topics["twist"])}
        deadline = time.monotonic() + self.wait_for_controller
        while True:
            tokens = [t for t in graph_tokens(self._session, self.domain, timeout=0.5) if t.zid != node.zid]
            if (any(t.kind == "MS" and t.topic == odom for t in tokens)
                    and any(t.kind == "MP" and t.topic in commands for t in tokens)):
                return
            if time.monotonic() > deadline:
                self.close()
                raise ControllerTimeout(f"no ROS 2 controller within {self.wait_for_controller:g} s: nothing in "
                                        f"domain {self.domain} subscribes to {odom} and publishes on "
                                        f"{' or '.join(sorted(commands))}", code="timeout")
            time.sleep(0.05)

    def step(self, k: int, q: tuple, ref: tuple, *, reset: bool = False) -> tuple[float, float, tuple]:
        raise LinkError("a ROS 2 robot runs in real time: use publish() and latest()", code="bad_field",
                        field="timing")

    def publish(self, k: int, q: tuple, ref: tuple) -> None:
        """Publish the measured state of step k, stamped k·h (simulated time)."""
        x, y, theta, phi = q
        stamp = k * self._period_ns
        last = self._latest
        v1 = last[0].v[0] if last is not None else 0.0
        self._phi, self._k = float(phi), k
        self._odom.publish(messages.odometry(stamp, x, y, theta, v=v1))
        self._joints.publish(messages.joint_state(stamp, [self.joint_name], [phi]))

    def _store(self, v1: float, v2: float) -> None:
        self.commands_received += 1
        self._latest = (Command(seq=self.commands_received, k=self._k, v=(v1, v2), diagnostics=_NAN_DIAGNOSTICS),
                        time.perf_counter_ns())

    def _on_ackermann(self, msg: Any, _attachment: Any, _arrival: int) -> None:
        drive = msg.drive
        rate = float(drive.steering_angle_velocity)
        if rate == 0.0:
            # ackermann_msgs: zero means "reach steering_angle as fast as possible": in one step
            rate = (float(drive.steering_angle) - self._phi) / self._h
        self._store(float(drive.speed), rate)

    def _on_twist(self, msg: Any, _attachment: Any, _arrival: int) -> None:
        v1 = float(msg.twist.linear.x)
        phi = self._phi
        if v1 != 0.0:
            phi_c = math.atan(float(msg.twist.angular.z) * self._l / v1)
            v2 = (phi_c - phi) / self._h
        else:
            v2 = 0.0
        self._store(v1, v2)

    def latest(self) -> tuple[Command, int] | None:
        return self._latest

    def close(self) -> None:
        if self.node is not None:
            self.node.close()
            self.node = None
