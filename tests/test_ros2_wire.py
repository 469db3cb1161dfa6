"""The rmw_zenoh wire format: key expressions, attachments, tokens, QoS, type hashes, CDR bytes.

Expected values come from outside this code: the examples of rmw_zenoh_cpp's docs/design.md,
type hashes published by ROS 2 tools and other implementations (sources below), and CDR
bytes written out by hand from the CDR rules (little endian, 4-byte encapsulation header,
each primitive aligned to its size counted from after the header).
"""

from __future__ import annotations

import math
import struct

import pytest

from controller_service.ros2 import messages as m
from controller_service.ros2.wire import (MESSAGE_TYPES, Qos, WireError, decode_attachment, deserialize,
                                          dds_type_name, encode_attachment, endpoint_token,
                                          fully_qualified_name, node_token, qos_field, serialize,
                                          topic_key, type_hash)

# (type, hash, where that value is published)
PUBLISHED_HASHES = [
    # rmw_zenoh_cpp docs/design.md, the chatter example
    ("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    # `ros2 topic info -v` outputs and rmw_zenoh key expressions captured from Jazzy systems,
    # found with the code search tool in several unrelated repositories (e.g. a TurtleBot3/Nav2
    # capture, Rust and Go rmw_zenoh clients)
    ("nav_msgs/msg/Odometry", "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"),
    ("sensor_msgs/msg/JointState", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
    ("geometry_msgs/msg/TwistStamped", "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"),
    ("nav_msgs/msg/Path", "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"),
    ("geometry_msgs/msg/PoseStamped", "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"),
    # a list of Jazzy type hashes in another rmw_zenoh client (found with the code search tool)
    ("std_msgs/msg/Float64MultiArray", "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f"),
    # a C++ CDR type table generated for rmw_zenoh (CdrTopicInfo<msg::AckermannDriveStamped>)
    ("ackermann_msgs/msg/AckermannDriveStamped",
     "RIHS01_48ca7612a08d3bb72744fd98b71b7cf2ea24c6ad50fa4e1aa0bbad963c90d8cf"),
]


@pytest.mark.parametrize(("ros_type", "expected"), PUBLISHED_HASHES, ids=[t for t, _ in PUBLISHED_HASHES])
def test_type_hash_matches_the_published_value(ros_type, expected):
    assert type_hash(ros_type) == expected


def test_every_message_type_used_has_a_published_hash_here():
    # and test_ros2_interop.py cross-checks each with an independent implementation
    assert set(MESSAGE_TYPES) <= {t for t, _ in PUBLISHED_HASHES}


@pytest.mark.parametrize(("ros_type", "match"), [
    ("nav_msgs/Odometry", "got 'nav_msgs/Odometry', expected pkg/msg/Name"),
    ("not_a_pkg/msg/Nothing", "'not_a_pkg/msg/Nothing' is not a known message type"),
])
def test_type_hash_refuses_unknown_types(ros_type, match):
    with pytest.raises(WireError, match=match):
        type_hash(ros_type)


def test_dds_type_name():
    assert dds_type_name("ackermann_msgs/msg/AckermannDriveStamped") == \
        "ackermann_msgs::msg::dds_::AckermannDriveStamped_"


@pytest.mark.parametrize(("domain", "topic", "ros_type", "expected"), [
    # docs/design.md examples
    (0, "/chatter", "std_msgs/msg/String",
     "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (0, "/robot1/chatter", "std_msgs/msg/String",
     "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (3, "/robot1/odom", "nav_msgs/msg/Odometry",
     "3/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"),
])
def test_topic_key(domain, topic, ros_type, expected):
    assert topic_key(domain, topic, ros_type) == expected


@pytest.mark.parametrize(("name", "namespace", "expected"), [
    ("odom", "/", "/odom"), ("odom", "/robot1", "/robot1/odom"), ("/odom", "/robot1", "/odom"),
    ("cmd/ackermann", "/r1/", "/r1/cmd/ackermann"),
])
def test_fully_qualified_name(name, namespace, expected):
    assert fully_qualified_name(name, namespace) == expected


@pytest.mark.parametrize(("name", "namespace", "match"), [
    ("", "/", "topic: got ''"), ("~/x", "/", "topic: got '~/x'"), ("odom", "robot1", "namespace: got 'robot1'"),
    ("a//b", "/", "not a valid ROS 2 name"), ("/odom/", "/", "not a valid ROS 2 name"),
])
def test_fully_qualified_name_refuses(name, namespace, match):
    with pytest.raises(WireError, match=match):
        fully_qualified_name(name, namespace)


def test_attachment_bytes():
    gid = bytes(range(16))
    data = encode_attachment(7, 1_700_000_000_123_456_789, gid)
    # 8 bytes seq, 8 bytes timestamp, little endian; length byte 16; the GID (docs/design.md)
    assert data == (b"\x07\x00\x00\x00\x00\x00\x00\x00" + (1_700_000_000_123_456_789).to_bytes(8, "little")
                    + b"\x10" + gid)
    assert decode_attachment(data) == (7, 1_700_000_000_123_456_789, gid)


@pytest.mark.parametrize(("data", "match"), [
    (b"\x00" * 32, "got 32 bytes, expected 33"),
    (b"\x00" * 16 + b"\x0f" + b"\x00" * 16, "GID length byte is 15, expected 16"),
])
def test_attachment_refuses(data, match):
    with pytest.raises(WireError, match=match):
        decode_attachment(data)


@pytest.mark.parametrize(("qos", "expected"), [
    (Qos(depth=10), "::,10:,:,:,,"),     # design.md: listener's subscription
    (Qos(depth=7), "::,7:,:,:,,"),       # design.md: talker's publisher
    (Qos(reliability=2, depth=1), "2::,1:,:,:,,"),   # best effort, depth 1 (e.g. ros2 topic echo of sensor data)
    (Qos(durability=1, depth=42), ":1:,:,:,:,,"),    # transient local, rmw_zenoh's default depth
])
def test_qos_field(qos, expected):
    assert qos_field(qos) == expected


def test_liveliness_tokens_as_in_design_md():
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert node_token(2, zid, 0, "/", "listener") == f"@ros2_lv/2/{zid}/0/0/NN/%/%/listener"
    assert endpoint_token(2, zid, 0, 10, "MS", "/", "listener", "/chatter", "std_msgs/msg/String", Qos(depth=10)) == (
        f"@ros2_lv/2/{zid}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,")


def test_namespaced_tokens_mangle_slashes():
    token = endpoint_token(0, "z", 1, 4, "MP", "/lab/robot1", "wmr", "/lab/robot1/odom", "nav_msgs/msg/Odometry",
                           Qos())
    assert token.startswith("@ros2_lv/0/z/1/4/MP/%/%lab%robot1/wmr/%lab%robot1%odom/nav_msgs::msg::dds_::Odometry_/")


@pytest.mark.parametrize(("kind", "name", "match"), [("XX", "n", "kind: got 'XX'"), ("MP", "a/b", "node name: got 'a/b'")])
def test_tokens_refuse(kind, name, match):
    with pytest.raises(WireError, match=match):
        endpoint_token(0, "z", 0, 1, kind, "/", name, "/t", "std_msgs/msg/String", Qos())


# -- CDR bytes, written out by hand -----------------------------------------------------------

class _Cdr:
    """Little-endian CDR writer for the expected bytes; alignment counts from after the header."""

    def __init__(self) -> None:
        self.body = bytearray()

    def _align(self, n: int) -> None:
        self.body += b"\x00" * (-len(self.body) % n)

    def i32(self, v): self._align(4); self.body += struct.pack("<i", v); return self   # noqa: E704
    def u32(self, v): self._align(4); self.body += struct.pack("<I", v); return self   # noqa: E704
    def f32(self, v): self._align(4); self.body += struct.pack("<f", v); return self   # noqa: E704
    def f64(self, *vs):   # noqa: E301
        for v in vs:
            self._align(8)
            self.body += struct.pack("<d", v)
        return self

    def string(self, s: str):
        data = s.encode() + b"\x00"
        self.u32(len(data))
        self.body += data
        return self

    def header(self, sec: int, nanosec: int, frame: str):
        return self.i32(sec).u32(nanosec).string(frame)

    def bytes(self) -> bytes:
        return b"\x00\x01\x00\x00" + bytes(self.body)


def _expected_odometry() -> bytes:
    th = 0.5
    c = _Cdr().header(3, 250_000_000, "odom").string("base_link")
    c.f64(1.25, -2.5, 0.0, 0.0, 0.0, math.sin(th / 2), math.cos(th / 2)).f64(*[0.0] * 36)
    c.f64(0.75, 0.0, 0.0, 0.0, 0.0, 0.125).f64(*[0.0] * 36)
    return c.bytes()


def _expected_joint_state() -> bytes:
    c = _Cdr().header(3, 250_000_000, "").u32(2).string("steering").string("rear_wheel")
    c.u32(2).f64(0.1, 2.0).u32(0).u32(0)
    return c.bytes()


def _expected_ackermann() -> bytes:
    c = _Cdr().header(3, 250_000_000, "base_link")
    return c.f32(0.25).f32(-0.5).f32(1.5).f32(0.0).f32(0.0).bytes()


def _expected_twist() -> bytes:
    return _Cdr().header(3, 250_000_000, "base_link").f64(1.5, 0.0, 0.0, 0.0, 0.0, -0.75).bytes()


def _expected_path() -> bytes:
    c = _Cdr().header(3, 250_000_000, "odom").u32(2)
    for t_sec, x, y in ((0, 0.0, 0.0), (1, 1.0, 0.5)):
        c.header(t_sec, 0, "odom").f64(x, y, 0.0, 0.0, 0.0, 0.0, 1.0)
    return c.bytes()


def _expected_float64_array() -> bytes:
    c = _Cdr().u32(1).string("e_x,e_y").u32(2).u32(2).u32(0)
    return c.u32(2).f64(0.5, -1.25).bytes()


T = 3_250_000_000
CDR_CASES = [
    ("std_msgs/msg/String", lambda: m.string("hi"), lambda: b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00"),
    ("geometry_msgs/msg/PoseStamped", lambda: m.pose_stamped(T, 1.0, 0.5, 0.0),
     lambda: _Cdr().header(3, 250_000_000, "odom").f64(1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0).bytes()),
    ("std_msgs/msg/Float64MultiArray", lambda: m.float64_array([0.5, -1.25], "e_x,e_y"), _expected_float64_array),
    ("nav_msgs/msg/Odometry", lambda: m.odometry(T, 1.25, -2.5, 0.5, v=0.75, omega=0.125), _expected_odometry),
    ("sensor_msgs/msg/JointState", lambda: m.joint_state(T, ["steering", "rear_wheel"], [0.1, 2.0]),
     _expected_joint_state),
    ("ackermann_msgs/msg/AckermannDriveStamped",
     lambda: m.ackermann(T, speed=1.5, steering_angle=0.25, steering_angle_velocity=-0.5), _expected_ackermann),
    ("geometry_msgs/msg/TwistStamped", lambda: m.twist_stamped(T, linear_x=1.5, angular_z=-0.75), _expected_twist),
    ("nav_msgs/msg/Path", lambda: m.path(T, [m.pose_stamped(0, 0.0, 0.0, 0.0), m.pose_stamped(1_000_000_000, 1.0, 0.5, 0.0)]),
     _expected_path),
]


@pytest.mark.parametrize(("ros_type", "build", "expected"), CDR_CASES, ids=[c[0] for c in CDR_CASES])
def test_cdr_bytes(ros_type, build, expected):
    data = serialize(build(), ros_type)
    assert data == expected()
    again = deserialize(data, ros_type)
    assert serialize(again, ros_type) == data


def test_odometry_reads_back_heading_from_the_quaternion():
    for theta in (0.0, 0.5, -2.0, 3.0):
        msg = deserialize(serialize(m.odometry(T, 1.0, 2.0, theta), "nav_msgs/msg/Odometry"), "nav_msgs/msg/Odometry")
        t_ns, x, y, heading = m.read_odometry(msg)
        assert (t_ns, x, y) == (T, 1.0, 2.0)
        assert heading == pytest.approx(theta, abs=1e-15)


@pytest.mark.parametrize(("payload", "match"), [
    (b"", "does not start with a CDR encapsulation header"),
    (b"\x07\x07\x00\x00abcd", "does not start with a CDR encapsulation header"),
    (b"\x00\x01\x00\x00\x01", "malformed CDR payload of 5 bytes"),
    (b"\x00\x01\x00\x00" + b"\xff" * 12, "malformed CDR payload"),
])
def test_deserialize_refuses_malformed_payloads(payload, match):
    with pytest.raises(WireError, match=match):
        deserialize(payload, "nav_msgs/msg/Odometry")


def test_joint_position_by_name():
    msg = m.joint_state(0, ["rear_wheel", "steering"], [5.0, -0.2])
    assert m.read_joint_position(msg, "steering") == -0.2
    assert m.read_joint_position(msg, "front") is None
    short = m.joint_state(0, ["a", "steering"], [1.0])
    with pytest.raises(WireError, match="joint 'steering' is name #1 but there are only 1 positions"):
        m.read_joint_position(short, "steering")
