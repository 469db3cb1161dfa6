"""The standard messages this bench exchanges, built from and read into plain numbers.

Stamps are integers in ns (``builtin_interfaces/Time`` is sec + nanosec); a planar pose's
heading is the yaw of its quaternion (rotation about z only: z = sin(θ/2), w = cos(θ/2)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .wire import WireError, typestore

__all__ = ["stamp", "stamp_ns", "header", "yaw_of", "odometry", "read_odometry", "joint_state",
           "read_joint_position", "ackermann", "ackermann_command", "twist_command", "twist_stamped", "pose_stamped", "path",
           "float64_array", "string"]

_ZERO_COVARIANCE = np.zeros(36, dtype=np.float64)


def _t(name: str) -> Any:
    return typestore().types[name]


def stamp(t_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of an integer time in ns (≥ 0)."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return _t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)


def stamp_ns(time_msg: Any) -> int:
    """The integer ns of a ``builtin_interfaces/msg/Time``."""
    return int(time_msg.sec) * 1_000_000_000 + int(time_msg.nanosec)


def header(t_ns: int, frame_id: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=stamp(t_ns), frame_id=frame_id)


def _quaternion(theta: float) -> Any:
    return _t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def yaw_of(q: Any) -> float:
    """Yaw (rotation about z, in (−π, π]) of a ``geometry_msgs/Quaternion`` (any, not only planar)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _vector3(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return _t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))


def odometry(t_ns: int, x: float, y: float, theta: float, *, v: float = 0.0, omega: float = 0.0,
             frame_id: str = "odom", child_frame_id: str = "base_link") -> Any:
    """``nav_msgs/msg/Odometry``: pose (x, y, heading θ) in ``frame_id``, twist (v, ω) in the body frame."""
    pose = _t("geometry_msgs/msg/Pose")(position=_t("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
                                        orientation=_quaternion(float(theta)))
    twist = _t("geometry_msgs/msg/Twist")(linear=_vector3(v), angular=_vector3(0.0, 0.0, omega))
    return _t("nav_msgs/msg/Odometry")(
        header=header(t_ns, frame_id), child_frame_id=child_frame_id,
        pose=_t("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=_ZERO_COVARIANCE),
        twist=_t("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=_ZERO_COVARIANCE))


def read_odometry(msg: Any) -> tuple[int, float, float, float]:
    """(stamp ns, x, y, heading) of an Odometry; the heading is the yaw of the pose's quaternion."""
    pose = msg.pose.pose
    return stamp_ns(msg.header.stamp), float(pose.position.x), float(pose.position.y), yaw_of(pose.orientation)


def joint_state(t_ns: int, names: Sequence[str], positions: Sequence[float], *,
                velocities: Sequence[float] = ()) -> Any:
    """``sensor_msgs/msg/JointState`` with the given joints (no effort)."""
    return _t("sensor_msgs/msg/JointState")(
        header=header(t_ns, ""), name=list(names), position=np.asarray(positions, dtype=np.float64),
        velocity=np.asarray(velocities, dtype=np.float64), effort=np.zeros(0, dtype=np.float64))


def read_joint_position(msg: Any, joint: str) -> float | None:
    """The position of ``joint`` in a JointState, or None if it is not in it.

    Raises
    ------
    WireError
        If the joint is named but has no position (the arrays are shorter than the names).
    """
    try:
        index = list(msg.name).index(joint)
    except ValueError:
        return None
    if index >= len(msg.position):
        raise WireError(f"JointState: joint {joint!r} is name #{index} but there are only "
                        f"{len(msg.position)} positions")
    return float(msg.position[index])


def ackermann(t_ns: int, *, speed: float, steering_angle: float, steering_angle_velocity: float,
              frame_id: str = "base_link") -> Any:
    """``ackermann_msgs/msg/AckermannDriveStamped`` (acceleration and jerk 0: not commanded)."""
    drive = _t("ackermann_msgs/msg/AckermannDrive")(
        steering_angle=float(steering_angle), steering_angle_velocity=float(steering_angle_velocity),
        speed=float(speed), acceleration=0.0, jerk=0.0)
    return _t("ackermann_msgs/msg/AckermannDriveStamped")(header=header(t_ns, frame_id), drive=drive)


def ackermann_command(t_ns: int, v1: float, v2: float, phi: float, h: float) -> Any:
    """The command (v1, v2) of a law as AckermannDriveStamped: speed = v1,
    steering_angle_velocity = v2, steering_angle = φ + v2·h (where φ will be after one period)."""
    return ackermann(t_ns, speed=v1, steering_angle=phi + v2 * h, steering_angle_velocity=v2)


def twist_command(t_ns: int, v1: float, v2: float, phi: float, h: float, l: float) -> Any:
    """The command (v1, v2) as TwistStamped, the form ros2_controllers' steering controllers take:
    linear.x = v1, angular.z = v1·tan(φ + v2·h)/l (the yaw rate at the steering angle reached)."""
    return twist_stamped(t_ns, linear_x=v1, angular_z=v1 * math.tan(phi + v2 * h) / l)


def twist_stamped(t_ns: int, *, linear_x: float, angular_z: float, frame_id: str = "base_link") -> Any:
    """``geometry_msgs/msg/TwistStamped`` with only linear.x and angular.z set."""
    twist = _t("geometry_msgs/msg/Twist")(linear=_vector3(linear_x), angular=_vector3(0.0, 0.0, angular_z))
    return _t("geometry_msgs/msg/TwistStamped")(header=header(t_ns, frame_id), twist=twist)


def pose_stamped(t_ns: int, x: float, y: float, theta: float, *, frame_id: str = "odom") -> Any:
    """``geometry_msgs/msg/PoseStamped`` of a planar pose."""
    pose = _t("geometry_msgs/msg/Pose")(position=_t("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
                                        orientation=_quaternion(float(theta)))
    return _t("geometry_msgs/msg/PoseStamped")(header=header(t_ns, frame_id), pose=pose)


def path(t_ns: int, poses: Sequence[Any], *, frame_id: str = "odom") -> Any:
    """``nav_msgs/msg/Path`` of PoseStamped."""
    return _t("nav_msgs/msg/Path")(header=header(t_ns, frame_id), poses=list(poses))


def float64_array(values: Sequence[float], labels: str) -> Any:
    """``std_msgs/msg/Float64MultiArray`` of a few numbers; ``labels`` (comma-separated names)
    goes in the one dimension's label, so a viewer shows what each index is."""
    layout = _t("std_msgs/msg/MultiArrayLayout")(
        dim=[_t("std_msgs/msg/MultiArrayDimension")(label=labels, size=len(values), stride=len(values))],
        data_offset=0)
    return _t("std_msgs/msg/Float64MultiArray")(layout=layout, data=np.asarray(values, dtype=np.float64))


def string(text: str) -> Any:
    """``std_msgs/msg/String``."""
    return _t("std_msgs/msg/String")(data=text)
