"""The controller as a ROS 2 node and the bench as a ROS 2 robot, in one process over loopback.

A stand-in robot (a Ros2Node with the robot's publishers) drives ``Ros2Controller``; a
stand-in controller drives ``Ros2RobotLink``. Discovery is checked by querying the liveliness
tokens, as ``ros2 node list`` over rmw_zenoh does.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest
import zenoh

from _zenoh_helpers import client_config
from controller_service.laws import make_law
from controller_service.robot import RobotGeometry
from controller_service.ros2 import messages as m
from controller_service.ros2.controller import Ros2Controller
from controller_service.ros2.graph import Ros2Node, graph_tokens
from controller_service.ros2.wire import Qos, WireError, endpoint_token, node_token, parse_token, topic_key
from controller_service.zenoh_config import make_config
from orchestration.links import ControllerTimeout, LinkError, free_loopback_port
from controller_service.references import make_reference
from orchestration.links.ros2 import Ros2RobotLink

#: run alone by make test (the robot link runs in real time)
pytestmark = pytest.mark.serial

GEOMETRY = RobotGeometry()
PERIOD = 5e-3      # 200 Hz keeps the shared test machine's CPU free
REFERENCE = make_reference("sinusoid", {"amplitude": 1.0, "omega": math.pi})


def wait_until(predicate, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def endpoint():
    return f"tcp/127.0.0.1:{free_loopback_port()}"


@pytest.fixture(scope="module")
def controller_session(endpoint):
    with zenoh.open(make_config(mode="peer", listen=[endpoint])) as session:
        yield session


@pytest.fixture(scope="module")
def robot_session(endpoint, controller_session):
    with zenoh.open(client_config(endpoint)) as session:
        yield session


class FakeRobot:
    """Publishes Odometry + JointState like a robot and collects the commands it receives."""

    def __init__(self, session, namespace="/", joint="steering"):
        self.node = Ros2Node(session, "fake_robot", namespace=namespace)
        self.odom = self.node.create_publisher("odom", "nav_msgs/msg/Odometry")
        self.joints = self.node.create_publisher("joint_states", "sensor_msgs/msg/JointState")
        self.joint = joint
        self.commands: list = []
        self.node.create_subscription("ackermann_cmd", "ackermann_msgs/msg/AckermannDriveStamped",
                                      lambda msg, att, arr: self.commands.append(("ackermann", msg, att)))
        self.node.create_subscription("cmd_vel", "geometry_msgs/msg/TwistStamped",
                                      lambda msg, att, arr: self.commands.append(("twist", msg, att)))

    def send(self, k, q):
        stamp = round(k * PERIOD * 1e9)
        self.odom.publish(m.odometry(stamp, q[0], q[1], q[2]))
        self.joints.publish(m.joint_state(stamp, ["rear", self.joint], [0.0, q[3]]))

    def close(self):
        self.node.close()


@pytest.fixture
def controller(controller_session):
    made = []

    def make(**kwargs):
        kwargs.setdefault("period", PERIOD)
        law = make_law(kwargs.pop("law", "hc"), None, GEOMETRY, kwargs["period"])
        ctl = Ros2Controller(controller_session, law, GEOMETRY, kwargs.pop("reference", REFERENCE), **kwargs)
        made.append(ctl)
        return ctl.start()

    yield make
    for ctl in made:
        ctl.close()


def test_controller_node_is_visible_in_the_ros2_graph(controller, robot_session, controller_session):
    ctl = controller(namespace="/robot1", node_name="hc_node", domain=7)
    zid = str(controller_session.info.zid())
    expected_node = node_token(7, zid, ctl.node.node_id, "/robot1", "hc_node")
    assert ctl.node.token_key == expected_node == f"@ros2_lv/7/{zid}/{ctl.node.node_id}/{ctl.node.node_id}/NN/%/%robot1/hc_node"
    keys = lambda: {str(r.ok.key_expr) for r in robot_session.liveliness().get("@ros2_lv/7/**", timeout=1.0)  # noqa: E731
                    if r.ok is not None}
    wait_until(lambda: expected_node in keys(), what="the node token")

    def node_tokens():
        return [t for t in graph_tokens(robot_session, 7) if t.zid == zid and t.node_name == "hc_node"]

    # the endpoint tokens are declared after the node's and may reach the robot a moment later
    wait_until(lambda: len(node_tokens()) >= 4, what="the node's endpoint tokens")
    tokens = node_tokens()
    assert sorted((t.kind, t.topic, t.dds_type, t.qos) for t in tokens) == [
        ("MP", "/robot1/ackermann_cmd", "ackermann_msgs::msg::dds_::AckermannDriveStamped_", "::,1:,:,:,,"),
        ("MS", "/robot1/joint_states", "sensor_msgs::msg::dds_::JointState_", "::,1:,:,:,,"),
        ("MS", "/robot1/odom", "nav_msgs::msg::dds_::Odometry_", "::,1:,:,:,,"),
        ("NN", "", "", ""),
    ]
    assert all(t.namespace == "/robot1" and t.domain == 7 for t in tokens)
    # the exact key of the publisher's token, rebuilt from the wire module's definition
    publisher = ctl.publisher
    assert publisher.token_key == endpoint_token(7, zid, ctl.node.node_id, int(parse_token(publisher.token_key).entity_id),
                                                 "MP", "/robot1", "hc_node", "/robot1/ackermann_cmd",
                                                 "ackermann_msgs/msg/AckermannDriveStamped", Qos(depth=1))
    ctl.close()
    wait_until(lambda: not any(t.zid == zid and t.node_name == "hc_node" for t in graph_tokens(robot_session, 7)),
               what="the tokens to vanish")


@pytest.mark.parametrize("command", ["ackermann", "twist"])
def test_controller_commands_follow_the_law(controller, robot_session, command):
    robot = FakeRobot(robot_session)
    try:
        ctl = controller(command=command, start="stamp")
        q = (-2.0, -1.0, math.atan(math.pi), 0.1)
        wait_until(lambda: ctl.odom_sub.received > 0 or robot.send(0, q), what="the controller to hear the robot")
        wait_until(lambda: len(robot.commands) > 3 or robot.send(0, q), what="commands")
        kind, msg, attachment = robot.commands[-1]
        assert kind == command
        # a twin law from its initial state, given the same state and reference (t = stamp = 0)
        twin = make_law("hc", None, GEOMETRY, PERIOD)
        v1, v2 = twin.step(0, q, REFERENCE.sample(0.0))
        phi_next = q[3] + v2 * PERIOD
        if command == "ackermann":
            drive = msg.drive
            # float32 fields; the law's state has moved on by a few ticks on the same input
            assert drive.speed == pytest.approx(v1, rel=0.2)
            assert drive.steering_angle == pytest.approx(q[3] + drive.steering_angle_velocity * PERIOD, abs=1e-6)
        else:
            v1_sent, wz = msg.twist.linear.x, msg.twist.angular.z
            assert v1_sent == pytest.approx(v1, rel=0.2)
            phi_c = math.atan(wz * GEOMETRY.l / v1_sent)
            assert math.isfinite(phi_c) and abs(phi_c - phi_next) < 0.5
        assert attachment is not None and attachment.gid == ctl.publisher.gid
        assert attachment.sequence_number == ctl.publisher.sequence_number or attachment.sequence_number > 0
    finally:
        robot.close()


def test_silent_robot_gets_v_zero_and_a_log_line(controller, robot_session, caplog):
    robot = FakeRobot(robot_session)
    try:
        with caplog.at_level(logging.WARNING, logger="controller_service.ros2.controller"):
            ctl = controller(watchdog=0.05, start="first-state")
            q = (-2.0, -1.0, 1.0, 0.0)
            k = 0

            def feed():
                nonlocal k
                robot.send(k, q)
                k += 1
                return False

            wait_until(lambda: (ctl.stats.commands > 5) or feed(), what="commands while the robot talks")
            moving = [c for c in robot.commands if c[1].drive.speed != 0.0]
            assert moving, "the controller commanded nothing but zero while the robot was talking"
            # the robot goes silent
            wait_until(lambda: ctl.stats.stale_ticks > 5, what="the watchdog")
            count = len(robot.commands)
            wait_until(lambda: len(robot.commands) > count + 3, what="commands after silence")
            assert all(c[1].drive.speed == 0.0 and c[1].drive.steering_angle_velocity == 0.0
                       for c in robot.commands[count:])
        assert ctl.stats.stale_episodes == 1
        assert any("robot state is" in r.getMessage() and "v = 0" in r.getMessage() for r in caplog.records)
    finally:
        robot.close()


def test_malformed_cdr_is_logged_counted_and_not_fatal(controller, robot_session, caplog):
    robot = FakeRobot(robot_session)
    try:
        with caplog.at_level(logging.WARNING, logger="controller_service.ros2"):
            ctl = controller()
            key = topic_key(0, "/odom", "nav_msgs/msg/Odometry")
            wait_until(lambda: ctl.odom_sub.malformed >= 3 or robot_session.put(key, b"\x00\x01\x00\x00garbage")
                       or False, what="malformed payloads to be counted")
            q = (0.0, 0.0, 0.0, 0.0)
            wait_until(lambda: len(robot.commands) > 0 or robot.send(0, q), what="a command after the garbage")
        assert ctl.odom_sub.malformed >= 3
        assert any("malformed" in r.getMessage() for r in caplog.records)
    finally:
        robot.close()


def test_non_finite_law_output_is_never_published(controller, robot_session, caplog):
    robot = FakeRobot(robot_session)
    try:
        with caplog.at_level(logging.ERROR, logger="controller_service.ros2.controller"):
            ctl = controller()
            q = (math.nan, 0.0, 0.0, 0.0)   # a broken odometry: the law's output is NaN
            wait_until(lambda: ctl.stats.non_finite > 2 or robot.send(0, q), what="non-finite outputs")
            wait_until(lambda: len(robot.commands) > 2, what="commands")
        assert all(math.isfinite(c[1].drive.speed) and math.isfinite(c[1].drive.steering_angle_velocity)
                   and math.isfinite(c[1].drive.steering_angle) for c in robot.commands)
        assert any("not finite" in r.getMessage() for r in caplog.records)
    finally:
        robot.close()


def test_path_topic_gives_the_reference(controller, robot_session):
    robot = FakeRobot(robot_session)
    planner = Ros2Node(robot_session, "planner")
    try:
        ctl = controller(reference=None, path_topic="plan")
        pub = planner.create_publisher("plan", "nav_msgs/msg/Path")
        poses = [m.pose_stamped(round(i * 1e9), float(i), 0.5 * i, 0.0) for i in range(8)]
        wait_until(lambda: ctl.reference is not None or pub.publish(m.path(0, poses)), what="the Path")
        assert ctl.reference.sample(3.0)[0] == pytest.approx(3.0)
        assert ctl.reference.sample(3.0)[4] == pytest.approx(1.5)
        bad = [m.pose_stamped(0, 0.0, 0.0, 0.0)] * 8    # times not increasing
        errors = ctl.stats.reference_errors
        wait_until(lambda: ctl.stats.reference_errors > errors or pub.publish(m.path(0, bad)), what="a refused Path")
        assert ctl.reference.sample(3.0)[0] == pytest.approx(3.0)   # the good reference is kept
    finally:
        planner.close()
        robot.close()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"command": "joystick"}, "command: got 'joystick', expected one of ackermann, twist"),
    ({"start": "later"}, "start: got 'later', expected one of first-state, stamp, now"),
    ({"reference": None}, "reference: none given"),
])
def test_controller_refuses_bad_options(controller_session, kwargs, match):
    law = make_law("hc", None, GEOMETRY, PERIOD)
    with pytest.raises(ValueError, match=match):
        Ros2Controller(controller_session, law, GEOMETRY, kwargs.pop("reference", REFERENCE), **kwargs)


# -- the bench as the robot -------------------------------------------------------------------

class FakeController:
    """Subscribes to the robot's state and publishes a fixed command of the chosen form."""

    def __init__(self, session, command: str):
        self.node = Ros2Node(session, "fake_controller")
        self.states: list = []
        self.node.create_subscription("odom", "nav_msgs/msg/Odometry", lambda msg, a, r: self.states.append(msg))
        self.node.create_subscription("joint_states", "sensor_msgs/msg/JointState", lambda msg, a, r: None)
        if command == "ackermann":
            self.pub = self.node.create_publisher("ackermann_cmd", "ackermann_msgs/msg/AckermannDriveStamped")
        else:
            self.pub = self.node.create_publisher("cmd_vel", "geometry_msgs/msg/TwistStamped")

    def close(self):
        self.node.close()


@pytest.mark.parametrize("command", ["ackermann", "ackermann_angle", "twist"])
def test_robot_link_publishes_state_and_applies_commands(controller_session, robot_session, command):
    fake = FakeController(controller_session, command.partition("_")[0])
    link = Ros2RobotLink(robot_session, wait_for_controller=5.0)
    try:
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=1e-3, timing="realtime")
        q = (1.0, 2.0, 0.5, 0.2)
        wait_until(lambda: fake.states or link.publish(42, q, ()), what="the robot's state")
        t_ns, x, y, theta = m.read_odometry(fake.states[-1])
        assert (t_ns, x, y) == (42_000_000, 1.0, 2.0) and theta == pytest.approx(0.5, abs=1e-15)
        if command == "ackermann":
            msg = m.ackermann(0, speed=1.5, steering_angle=0.2 + 0.25e-3, steering_angle_velocity=0.25)
            expected = (1.5, 0.25)
        elif command == "ackermann_angle":   # rate 0: "as fast as possible", in one step
            msg = m.ackermann(0, speed=1.5, steering_angle=0.25, steering_angle_velocity=0.0)
            expected = (1.5, (float(np.float32(0.25)) - 0.2) / 1e-3)
        else:
            phi_c = 0.3
            msg = m.twist_stamped(0, linear_x=2.0, angular_z=2.0 * math.tan(phi_c) / GEOMETRY.l)
            expected = (2.0, (phi_c - 0.2) / 1e-3)
        wait_until(lambda: link.latest() is not None or fake.pub.publish(msg), what="a command")
        command_record, received = link.latest()
        assert command_record.v == pytest.approx(expected, rel=1e-6)
        assert all(math.isnan(d) for d in command_record.diagnostics)
    finally:
        link.close()
        fake.close()


def test_robot_link_refuses_lockstep_and_times_out_without_controller(robot_session):
    link = Ros2RobotLink(robot_session, namespace="/nobody_here", wait_for_controller=0.3)
    with pytest.raises(LinkError, match="timing: got 'lockstep', expected 'realtime'"):
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=1e-3, timing="lockstep")
    with pytest.raises(ControllerTimeout, match="no ROS 2 controller within 0.3 s: nothing in domain 0 subscribes "
                                                "to /nobody_here/odom"):
        link.open(kind="hc", gains=None, geometry=GEOMETRY, h=1e-3, timing="realtime")


@pytest.mark.parametrize(("key", "match"), [
    ("@ros2_lv/0/z/0/0/NN/%/%", "9 or 13 non-empty chunks"),
    ("@ros2_lv/0/z/0/0/XX/%/%/n", "entity kind 'XX'"),
    ("@ros2_lv/x/z/0/0/NN/%/%/n", "domain 'x'"),
    ("@ros2_lv/0/z/0/1/MP/%/%/n", "a node token has 9 chunks, an endpoint token 13"),
])
def test_parse_token_refuses(key, match):
    with pytest.raises(WireError, match=match):
        parse_token(key)


def test_wrong_joint_name_is_logged_and_nothing_is_commanded(controller, robot_session, caplog):
    robot = FakeRobot(robot_session, joint="front_steer")
    try:
        with caplog.at_level(logging.WARNING, logger="controller_service.ros2.controller"):
            ctl = controller()
            wait_until(lambda: ctl.joint_sub.received > 3 or robot.send(0, (0.0, 0.0, 0.0, 0.1)), what="joint states")
            time.sleep(0.05)
        assert ctl.stats.commands == 0 and robot.commands == []
        assert any("has no joint 'steering' (it has ['rear', 'front_steer'])" in r.getMessage() for r in caplog.records)
    finally:
        robot.close()
