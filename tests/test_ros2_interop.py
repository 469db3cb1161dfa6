"""Interop with an independent implementation of the rmw_zenoh protocol: ``zenoh-ros2-sdk``.

``zenoh-ros2-sdk`` (PyPI, robotis-git/zenoh_ros2_sdk) computes type hashes with its own code
from ``.msg`` definitions, builds its own key expressions, liveliness tokens and attachments,
and opens its session with rmw_zenoh_cpp's default session configuration (a peer connecting
to a router, gossip on). Here it runs against our nodes through a Zenoh router, the topology
of a lab robot with ``rmw_zenohd``. Its CDR goes through ``rosbags`` as ours does, so CDR
bytes are checked by hand in test_ros2_wire.py instead.

The ``.msg`` files below are the ROS 2 Jazzy definitions (common_interfaces, rcl_interfaces'
builtin_interfaces, ros-drivers/ackermann_msgs) without their comments.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import zenoh

from controller_service.ros2 import messages as m
from controller_service.ros2.graph import Ros2Node
from controller_service.ros2.wire import (MESSAGE_TYPES, dds_type_name, decode_attachment, encode_attachment,
                                          endpoint_token, node_token, Qos, topic_key, type_hash)
from controller_service.zenoh_config import make_config
from orchestration.links import free_loopback_port

ROOT_SCENARIO = str(Path(__file__).resolve().parents[1] / "scenarios" / "paper_c1.toml")

import zenoh_ros2_sdk as sdk  # noqa: E402  (in the test extras: pip install -e '.[test]')
from zenoh_ros2_sdk import attachment as sdk_attachment  # noqa: E402
from zenoh_ros2_sdk import keyexpr as sdk_keyexpr  # noqa: E402
from zenoh_ros2_sdk import message_registry as sdk_registry  # noqa: E402
from zenoh_ros2_sdk import utils as sdk_utils  # noqa: E402
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity  # noqa: E402

DEFINITIONS = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String": "string data\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "std_msgs/msg/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/msg/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/msg/Float64MultiArray": "MultiArrayLayout layout\nfloat64[] data\n",
    "geometry_msgs/msg/Twist": "Vector3  linear\nVector3  angular\n",
    "geometry_msgs/msg/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/msg/TwistStamped": "std_msgs/Header header\nTwist twist\n",
    "nav_msgs/msg/Odometry": ("std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
                              "geometry_msgs/TwistWithCovariance twist\n"),
    "nav_msgs/msg/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    "sensor_msgs/msg/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                                   "float64[] effort\n"),
    "ackermann_msgs/msg/AckermannDrive": ("float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                                          "float32 acceleration\nfloat32 jerk\n"),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}


@pytest.fixture(scope="module")
def messages_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("msgs")
    for name, text in DEFINITIONS.items():
        pkg, _, msg = name.split("/")
        (root / pkg / "msg").mkdir(parents=True, exist_ok=True)
        (root / pkg / "msg" / f"{msg}.msg").write_text(text)
    # the SDK's registry is a process-wide singleton: point it at these files, never at git
    previous = sdk_registry._registry
    sdk_registry._registry = sdk_registry.MessageRegistry(str(root))
    yield root
    sdk_registry._registry = previous


@pytest.mark.parametrize("ros_type", MESSAGE_TYPES)
def test_type_hash_agrees_with_the_sdk(messages_dir, ros_type):
    registry = sdk_registry._registry
    dependencies = sdk_utils.load_dependencies_recursive(ros_type, DEFINITIONS[ros_type], registry)
    assert sdk_utils.get_type_hash(ros_type, DEFINITIONS[ros_type], dependencies) == type_hash(ros_type)
    assert sdk_utils.ros2_to_dds_type(ros_type) == dds_type_name(ros_type)


def test_keys_tokens_and_attachments_agree_with_the_sdk():
    h = type_hash("nav_msgs/msg/Odometry")
    dds = dds_type_name("nav_msgs/msg/Odometry")
    assert sdk_keyexpr.topic_keyexpr(0, "/robot1/odom", dds, h) == topic_key(0, "/robot1/odom", "nav_msgs/msg/Odometry")
    node = NodeEntity(domain_id=0, session_id="zid0", node_id=3, node_name="wmr", namespace="/robot1")
    assert sdk_keyexpr.node_liveliness_keyexpr(node) == node_token(0, "zid0", 3, "/robot1", "wmr")
    endpoint = EndpointEntity(node=node, entity_id=5, kind=EntityKind.SUBSCRIPTION, name="/robot1/odom",
                              dds_type_name=dds, type_hash=h, qos=sdk.qos.QosProfile(history_depth=1).encode())
    assert sdk_keyexpr.endpoint_liveliness_keyexpr(endpoint) == endpoint_token(
        0, "zid0", 3, 5, "MS", "/robot1", "wmr", "/robot1/odom", "nav_msgs/msg/Odometry", Qos(depth=1))
    ours = encode_attachment(12, 1_700_000_000_000_000_001, bytes(range(16)))
    theirs = sdk_attachment.Attachment.from_bytes(ours)
    assert (theirs.sequence_id, theirs.timestamp_ns, theirs.gid) == (12, 1_700_000_000_000_000_001, bytes(range(16)))
    assert decode_attachment(sdk_attachment.Attachment(3, 4, b"\x01" * 16).to_bytes()) == (3, 4, b"\x01" * 16)


@pytest.fixture(scope="module")
def router():
    """A Zenoh router on a free port, standing in for rmw_zenohd."""
    port = free_loopback_port()
    conf = make_config(mode=None, listen=[f"tcp/127.0.0.1:{port}"], scouting=True,
                       extra_json5={"mode": "router", "scouting/multicast/enabled": False})
    with zenoh.open(conf) as session:
        yield port, session


@pytest.fixture(scope="module")
def sdk_session(router, messages_dir):
    port, _ = router
    sdk.ZenohSession._instance = None
    instance = sdk.ZenohSession.get_instance("127.0.0.1", port)
    yield instance
    instance.close()
    sdk.ZenohSession._instance = None


@pytest.fixture(scope="module")
def our_session(router):
    port, _ = router
    with zenoh.open(make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])) as session:
        yield session


def _wait(predicate, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_sdk_subscriber_receives_our_odometry(router, sdk_session, our_session):
    port, _ = router
    received = []
    sub = sdk.ROS2Subscriber(topic="/robot1/odom", msg_type="nav_msgs/msg/Odometry", callback=received.append,
                             router_ip="127.0.0.1", router_port=port)
    node = Ros2Node(our_session, "wmr_robot", namespace="/robot1")
    try:
        pub = node.create_publisher("odom", "nav_msgs/msg/Odometry")
        _wait(lambda: received or pub.publish(m.odometry(2_500_000_000, 1.5, -0.5, 0.75)), what="the SDK to receive")
        msg = received[-1]
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 500_000_000)
        assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (1.5, -0.5)
        assert m.yaw_of(msg.pose.pose.orientation) == pytest.approx(0.75, abs=1e-15)
    finally:
        node.close()
        sub.close()


def test_we_receive_the_sdk_commands_with_their_attachment(router, sdk_session, our_session):
    port, _ = router
    node = Ros2Node(our_session, "wmr_robot2")
    got = []
    try:
        node.create_subscription("ackermann_cmd", "ackermann_msgs/msg/AckermannDriveStamped",
                                 lambda msg, attachment, arrival: got.append((msg, attachment)))
        pub = sdk.ROS2Publisher(topic="/ackermann_cmd", msg_type="ackermann_msgs/msg/AckermannDriveStamped",
                                router_ip="127.0.0.1", router_port=port)
        try:
            Header = sdk.get_message_class("std_msgs/msg/Header")
            Time = sdk.get_message_class("builtin_interfaces/msg/Time")
            Drive = sdk.get_message_class("ackermann_msgs/msg/AckermannDrive")
            header = Header(stamp=Time(sec=1, nanosec=5), frame_id="base_link")
            drive = Drive(steering_angle=0.25, steering_angle_velocity=-0.5, speed=1.5, acceleration=0.0, jerk=0.0)
            _wait(lambda: got or pub.publish(header=header, drive=drive), what="the SDK's command")
        finally:
            pub.close()
        msg, attachment = got[-1]
        assert (msg.drive.speed, msg.drive.steering_angle, msg.drive.steering_angle_velocity) == (1.5, 0.25, -0.5)
        assert attachment is not None and attachment.sequence_number >= 0 and len(attachment.gid) == 16   # the SDK counts from 0
        assert abs(attachment.source_timestamp - time.time_ns()) < 60e9
    finally:
        node.close()


def test_sdk_graph_query_lists_our_controller_topics(router, sdk_session, our_session):
    port, _ = router
    node = Ros2Node(our_session, "wmr_controller", namespace="/robot9")
    try:
        node.create_subscription("odom", "nav_msgs/msg/Odometry", lambda *a: None)
        node.create_subscription("joint_states", "sensor_msgs/msg/JointState", lambda *a: None)
        node.create_publisher("ackermann_cmd", "ackermann_msgs/msg/AckermannDriveStamped")
        expected = {("/robot9/odom", ("nav_msgs/msg/Odometry",)),
                    ("/robot9/joint_states", ("sensor_msgs/msg/JointState",)),
                    ("/robot9/ackermann_cmd", ("ackermann_msgs/msg/AckermannDriveStamped",))}

        def listed():
            topics = sdk.get_topic_names_and_types(domain_id=0, router_ip="127.0.0.1", router_port=port)
            return expected <= {(name, tuple(types)) for name, types in topics}

        _wait(listed, what="the SDK's topic list to show our topics")
        info = sdk.get_topic_info("/robot9/ackermann_cmd", domain_id=0, router_ip="127.0.0.1", router_port=port,
                                  verbose=True)
        assert (info.publisher_count, info.subscriber_count) == (1, 0)
        publisher = info.publishers[0]
        assert (publisher.node_name, publisher.node_namespace) == ("wmr_controller", "/robot9")
        assert publisher.type_hash == type_hash("ackermann_msgs/msg/AckermannDriveStamped")
    finally:
        node.close()


@pytest.mark.serial
def test_bench_plays_the_robot_for_an_sdk_controller(router, sdk_session, our_session, tmp_path):
    """An external ROS 2 controller written with the SDK drives the plant FMU through the router."""
    from orchestration.run import run_scenario
    from orchestration.links.ros2 import Ros2RobotLink
    from orchestration.scenario import load_scenario

    port, _ = router
    Header = sdk.get_message_class("std_msgs/msg/Header")
    Drive = sdk.get_message_class("ackermann_msgs/msg/AckermannDrive")
    pub = sdk.ROS2Publisher(topic="/lab/ackermann_cmd", msg_type="ackermann_msgs/msg/AckermannDriveStamped",
                            router_ip="127.0.0.1", router_port=port)

    def on_odom(msg):   # a trivial controller: straight ahead at 1 m/s, answered to every state
        pub.publish(header=Header(stamp=msg.header.stamp, frame_id="base_link"),
                    drive=Drive(steering_angle=0.0, steering_angle_velocity=0.0, speed=1.0, acceleration=0.0,
                                jerk=0.0))

    sub = sdk.ROS2Subscriber(topic="/lab/odom", msg_type="nav_msgs/msg/Odometry", callback=on_odom,
                             router_ip="127.0.0.1", router_port=port)
    try:
        scenario = load_scenario(ROOT_SCENARIO, {"simulation.mode": "realtime", "simulation.duration": 1.0,
                                                 "realtime.watchdog": 0.2, "realtime.on_stale": "hold",
                                                 "link.step_timeout": 5.0})
        result = run_scenario(scenario, tmp_path, Ros2RobotLink(our_session, namespace="/lab"), link_name="ros2",
                              keep_series=True)
    finally:
        sub.close()
        pub.close()
    assert result.status == "ok", result.metrics["message"]
    col = {c: i for i, c in enumerate(result.columns)}
    commanded = result.series[result.series[:, col["v1"]] != 0.0]
    assert len(commanded) > 900                      # every step but the first few
    assert set(commanded[:, col["v1"]]) == {1.0} and set(commanded[:, col["v2"]]) == {0.0}
    # straight ahead at 1 m/s: the plant moved along its initial heading
    first, last = result.series[0], result.series[-1]
    travelled = math.hypot(last[col["x"]] - first[col["x"]], last[col["y"]] - first[col["y"]])
    assert travelled == pytest.approx(len(commanded) * scenario.step, rel=0.02)
    assert result.metrics["iae_paper"]["x"] > 0
