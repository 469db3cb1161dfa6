"""``wmr-controller --ros2``: a control law as a ROS 2 node over Zenoh (rmw_zenoh wire format).

The node subscribes to the robot's ``nav_msgs/msg/Odometry`` (x, y, heading from the pose's
quaternion) and ``sensor_msgs/msg/JointState`` (the steering angle φ, joint name
configurable), and publishes on its own clock (absolute deadlines, 1 kHz by default) either

* ``ackermann_msgs/msg/AckermannDriveStamped``: speed = v1, steering_angle_velocity = v2,
  steering_angle = φ + v2·h, or
* ``geometry_msgs/msg/TwistStamped``: linear.x = v1, angular.z = v1·tan(φ + v2·h)/l.

The reference is a scenario file's ``[reference]`` or, with ``--path-topic``, waypoints from a
``nav_msgs/msg/Path`` (each pose's stamp is its time). Reference time t is chosen by
``--start``: ``stamp`` (the state's own stamp: a robot or bench on simulated time from 0),
``first-state`` (stamp minus the first state's stamp) or ``now`` (this node's clock since it
started). A state older than ``--watchdog`` gives v = 0 and a log line; a non-finite law
output gives v = 0, a log line and a law reset: a non-finite number is never published.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from ..argtypes import existing_folder, positive_number, seconds
from ..cli import add_common_arguments
from ..daemon import Lifetime
from ..laws import LAWS, GainError, allowed_laws, is_builtin, make_law
from ..logs import configure_logging
from ..pacing import Ticker
from ..realtime import add_realtime_arguments, settings_from_args
from ..robot import ReferenceSample, RobotGeometry
from ..scenario_tables import ScenarioError, load_controller_tables
from ..zenoh_config import ZenohConfigError, add_zenoh_arguments, make_config
from . import messages
from .graph import Ros2Node
from .wire import DEFAULT_TOPICS, Qos, WireError, domain_argument

__all__ = ["Ros2Controller", "build_parser", "main", "COMMAND_KINDS", "START_MODES", "ControllerStats"]

log = logging.getLogger("controller_service.ros2.controller")

COMMAND_KINDS = {"ackermann": "ackermann_msgs/msg/AckermannDriveStamped", "twist": "geometry_msgs/msg/TwistStamped"}
START_MODES = ("first-state", "stamp", "now")


class ControllerStats:
    """Counters of a running controller node (read by tests and the final log line)."""

    def __init__(self) -> None:
        self.ticks = 0
        self.commands = 0
        self.stale_ticks = 0
        self.stale_episodes = 0
        self.non_finite = 0
        self.reference_errors = 0
        self.overruns = 0

    def as_dict(self) -> dict:
        return dict(vars(self))


class Ros2Controller:
    """A law driving a ROS 2 robot.

    Parameters
    ----------
    session : zenoh.Session
        Open Zenoh session (not closed here).
    law : ControlLaw
        A freshly built law; its step h must be ``period``.
    geometry : RobotGeometry
        The robot's geometry (l for the Twist form).
    reference : object with ``sample(t) -> ReferenceSample``, optional
        The reference; None waits for a Path on ``path_topic``.
    namespace : str, default "/"
        The robot's namespace: relative topic names resolve in it.
    domain : int, default 0
        ROS domain id.
    command : {"ackermann", "twist"}, default "ackermann"
    period : float, default 1e-3
        Control period in s (the law's h).
    joint_name : str, default "steering"
        The JointState joint that carries φ.
    start : {"first-state", "stamp", "now"}, default "first-state"
        Origin of reference time (module docstring).
    watchdog : float, default 0.1
        A state older than this (s, by arrival time) is stale: v = 0.
    path_topic : str, optional
        Take waypoints from this ``nav_msgs/msg/Path`` topic.
    node_name : str, default "wmr_controller"
    topics : mapping, optional
        Override topic names (keys of ``DEFAULT_TOPICS``).
    """

    def __init__(self, session: Any, law: Any, geometry: RobotGeometry, reference: Any = None, *,
                 namespace: str = "/", domain: int = 0, command: str = "ackermann", period: float = 1e-3,
                 joint_name: str = "steering", start: str = "first-state", watchdog: float = 0.1,
                 path_topic: str | None = None, node_name: str = "wmr_controller",
                 topics: dict | None = None) -> None:
        if command not in COMMAND_KINDS:
            raise ValueError(f"command: got {command!r}, expected one of {', '.join(COMMAND_KINDS)}")
        if start not in START_MODES:
            raise ValueError(f"start: got {start!r}, expected one of {', '.join(START_MODES)}")
        if reference is None and path_topic is None:
            raise ValueError("reference: none given; pass a scenario's reference or a Path topic")
        self.law = law
        self.geometry = geometry
        self.reference = reference
        self.command = command
        self.period = float(period)
        self.joint_name = joint_name
        self.start_mode = start
        self.watchdog_ns = int(watchdog * 1e9)
        self.stats = ControllerStats()
        topics = {**DEFAULT_TOPICS, **(topics or {})}
        self.node = Ros2Node(session, node_name, namespace=namespace, domain=domain)
        # (stamp ns, x, y, heading, arrival ns) and (φ, arrival ns), each replaced whole
        self._odom: tuple | None = None
        self._phi: tuple | None = None
        self._first_stamp: int | None = None
        self._t0_ns = time.perf_counter_ns()
        self._stop = threading.Event()
        self._fresh = True   # False while the state is stale (one log line per episode)
        self._warned_joint = False
        sensor_qos = Qos(depth=1)
        self.odom_sub = self.node.create_subscription(topics["odom"], "nav_msgs/msg/Odometry", self._on_odom,
                                                      qos=sensor_qos)
        self.joint_sub = self.node.create_subscription(topics["joint_states"], "sensor_msgs/msg/JointState",
                                                       self._on_joint, qos=sensor_qos)
        self.path_sub = None
        if path_topic is not None:
            self.path_sub = self.node.create_subscription(path_topic, "nav_msgs/msg/Path", self._on_path, qos=Qos(depth=1))
        self.publisher = self.node.create_publisher(topics[command], COMMAND_KINDS[command], qos=Qos(depth=1))
        self._thread = threading.Thread(target=self._run, name="ros2-controller", daemon=True)

    # -- subscriptions ---------------------------------------------------------------------

    def _on_odom(self, msg: Any, _attachment: Any, arrival: int) -> None:
        t_ns, x, y, theta = messages.read_odometry(msg)
        if self._first_stamp is None:
            self._first_stamp = t_ns
        self._odom = (t_ns, x, y, theta, arrival)

    def _on_joint(self, msg: Any, _attachment: Any, arrival: int) -> None:
        phi = messages.read_joint_position(msg, self.joint_name)
        if phi is not None:
            self._phi = (phi, arrival)
        elif not self._warned_joint:
            self._warned_joint = True
            log.warning("JointState on %s has no joint %r (it has %s): no steering angle, no command; "
                        "set --joint-name", self.joint_sub.topic, self.joint_name, list(msg.name))

    def _on_path(self, msg: Any, _attachment: Any, _arrival: int) -> None:
        from ..references import TrajectoryError, Waypoints

        points = [(messages.stamp_ns(p.header.stamp) * 1e-9, p.pose.position.x, p.pose.position.y) for p in msg.poses]
        try:
            self.reference = Waypoints(points, source=f"{self.path_sub.topic} (nav_msgs/msg/Path)")
        except TrajectoryError as exc:
            self.stats.reference_errors += 1
            log.warning("ignored a Path: %s", exc)
            return
        log.info("reference: %d waypoints from %s", len(points), self.path_sub.topic)

    # -- the clock -------------------------------------------------------------------------

    def start(self) -> "Ros2Controller":
        self._t0_ns = time.perf_counter_ns()
        self._thread.start()
        return self

    def _reference_time(self, stamp: int, now: int) -> float:
        if self.start_mode == "stamp":
            return stamp * 1e-9
        if self.start_mode == "first-state":
            return (stamp - self._first_stamp) * 1e-9
        return (now - self._t0_ns) * 1e-9

    def _publish(self, stamp: int, v1: float, v2: float, phi: float) -> None:
        if self.command == "ackermann":
            msg = messages.ackermann_command(stamp, v1, v2, phi, self.period)
        else:
            msg = messages.twist_command(stamp, v1, v2, phi, self.period, self.geometry.l)
        self.publisher.publish(msg)
        self.stats.commands += 1

    def tick(self, n: int, now: int) -> None:
        """One control period: read the freshest state, step the law, publish (or v = 0)."""
        stats = self.stats
        stats.ticks += 1
        odom, phi_state = self._odom, self._phi
        if odom is None or phi_state is None:
            return   # nothing to control before the robot has spoken
        stamp, x, y, theta, odom_arrival = odom
        phi, phi_arrival = phi_state
        age = now - min(odom_arrival, phi_arrival)
        if age > self.watchdog_ns:
            if self._fresh:
                stats.stale_episodes += 1
                log.warning("robot state is %.1f ms old (watchdog %.0f ms): commanding v = 0",
                            age / 1e6, self.watchdog_ns / 1e6)
            self._fresh = False
            stats.stale_ticks += 1
            self._publish(stamp, 0.0, 0.0, phi)
            return
        if not self._fresh:
            log.info("robot state is fresh again: control resumes")
        self._fresh = True
        reference = self.reference
        if reference is None:
            self._publish(stamp, 0.0, 0.0, phi)
            return
        try:
            ref = reference.sample(self._reference_time(stamp, now))
        except ValueError as exc:   # e.g. past the last waypoint
            if stats.reference_errors == 0:
                log.warning("reference: %s: commanding v = 0", exc)
            stats.reference_errors += 1
            self._publish(stamp, 0.0, 0.0, phi)
            return
        v1, v2 = self.law.step(n, (x, y, theta, phi), ReferenceSample._make(ref))
        if not (math.isfinite(v1) and math.isfinite(v2)):
            stats.non_finite += 1
            log.error("the law's command v = (%r, %r) is not finite: commanding v = 0 and resetting the law", v1, v2)
            self.law.reset()
            self._publish(stamp, 0.0, 0.0, phi)
            return
        self._publish(stamp, v1, v2, phi)

    def _run(self) -> None:
        ticker = Ticker(max(1, round(self.period * 1e9)))   # built here: the spin follows this thread's policy
        stop = self._stop
        while not stop.is_set():
            n, now, _late = ticker.wait()   # ticks missed by a late wake-up are skipped, not caught up
            self.stats.overruns = ticker.overruns
            try:
                self.tick(n, now)
            except Exception:   # the clock must not die: log and go on
                log.exception("control tick %d failed", n)

    def close(self) -> None:
        """Stop the clock, then undeclare the node (its tokens vanish from the graph)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.node.close()

    def report(self) -> dict:
        return {**self.stats.as_dict(), "odom_received": self.odom_sub.received, "odom_malformed": self.odom_sub.malformed,
                "joint_received": self.joint_sub.received, "joint_malformed": self.joint_sub.malformed}


# -- command line ----------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The ``wmr-controller --ros2`` command line."""
    parser = argparse.ArgumentParser(
        prog="wmr-controller --ros2", description=__doc__.splitlines()[0],
        epilog="Zenoh: the session is a client unless --listen (or --zenoh-mode peer) is given; without any "
               "endpoint it connects to tcp/localhost:7447, rmw_zenohd's default. See docs/ros2.md.")
    parser.add_argument("--ros2-namespace", default="/", metavar="NS", help="the robot's namespace (default: /)")
    parser.add_argument("--ros2-domain", type=domain_argument, default=0, metavar="ID", help="ROS domain id (default: 0)")
    parser.add_argument("--node-name", default="wmr_controller", help="node name (default: wmr_controller)")
    parser.add_argument("--law", default=None, metavar="KIND",
                        help=f"control law: {', '.join(sorted(LAWS))} or a user law (package.module:ClassName "
                             "or an entry-point name, docs/laws.md); default: the scenario's controller.kind, else hc")
    parser.add_argument("--law-path", action="append", default=[], type=existing_folder, metavar="DIR",
                        help="folder to import a user law's module from, before the Python path (repeatable)")
    parser.add_argument("--scenario", default=None, metavar="FILE",
                        help="scenario TOML: its [reference], [robot] and [controller] gains")
    parser.add_argument("--path-topic", default=None, metavar="TOPIC",
                        help="take waypoints from a nav_msgs/msg/Path topic instead")
    parser.add_argument("--command", choices=sorted(COMMAND_KINDS), default="ackermann",
                        help="command message (default: ackermann)")
    parser.add_argument("--rate", type=positive_number, default=1000.0, metavar="HZ",
                        help="control rate (default: 1000)")
    parser.add_argument("--joint-name", default="steering", help="JointState joint carrying φ (default: steering)")
    parser.add_argument("--start", choices=START_MODES, default="first-state",
                        help="reference time origin (default: first-state)")
    parser.add_argument("--watchdog", type=seconds, default=0.1, metavar="S",
                        help="a state older than this gives v = 0 (default: 0.1)")
    add_common_arguments(parser)
    add_zenoh_arguments(parser)
    add_realtime_arguments(parser)
    return parser


def _law_setup(args: argparse.Namespace, parser: argparse.ArgumentParser, h: float):
    """(law, geometry, reference) from the options and the scenario file."""
    kind, gains, reference = args.law or "hc", None, None
    if args.scenario is not None:
        try:
            tables = load_controller_tables(args.scenario)
            reference = tables.reference()
        except ScenarioError as exc:
            print(f"wmr-controller: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        kind = args.law or tables.kind
        gains = tables.gains if args.law in (None, tables.kind) else None
        geometry = tables.geometry
    else:   # --path-topic alone: the default robot and gains
        geometry = RobotGeometry()
    try:
        # the operator names the law on this command line; nothing from the network does
        laws = allowed_laws([] if is_builtin(kind) else [kind], search_path=args.law_path)
        law = make_law(kind, gains, geometry, h, laws=laws)
    except (GainError, ValueError) as exc:
        parser.error(f"--law: {exc}")
    return law, geometry, reference


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node until SIGINT/SIGTERM (or stdin EOF with ``--exit-on-stdin-eof``)."""

    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    if args.scenario is None and args.path_topic is None:
        parser.error("--scenario or --path-topic: one is needed for the reference")
    h = 1.0 / args.rate
    law, geometry, reference = _law_setup(args, parser, h)
    # A client session through the router (rmw_zenohd) reaches every node; a peer only when it
    # listens itself (docs/ros2.md, "Client or peer"). No endpoint: rmw_zenoh's router on localhost.
    mode, connect = args.zenoh_mode, args.connect
    if mode is None and args.zenoh_config is None:
        mode = "peer" if args.listen else "client"
    if not args.connect and not args.listen and args.zenoh_config is None:
        connect = ["tcp/localhost:7447"]
    try:
        conf = make_config(mode=mode, connect=connect, listen=args.listen, config_file=args.zenoh_config,
                           scouting=args.scouting, low_latency=args.zenoh_low_latency)
    except ZenohConfigError as exc:
        parser.error(str(exc))
    with Lifetime("wmr-controller --ros2", exit_on_stdin_eof=args.exit_on_stdin_eof) as lifetime:
        session = lifetime.open_session(conf, settings_from_args(args))   # applied again once the clock runs
        if session is None:
            return 1
        with session:
            try:
                controller = Ros2Controller(session, law, geometry, reference, namespace=args.ros2_namespace,
                                            domain=args.ros2_domain, command=args.command, period=h,
                                            joint_name=args.joint_name, start=args.start, watchdog=args.watchdog,
                                            path_topic=args.path_topic, node_name=args.node_name)
            except (ValueError, WireError) as exc:
                parser.error(str(exc))
            controller.start()
            lifetime.privileges.apply()
            log.info("wmr-controller ros2 ready node=%s law=%s command=%s rate=%g Hz zid=%s",
                     controller.node.resolve(args.node_name), law.kind if hasattr(law, "kind") else args.law,
                     args.command, args.rate, controller.node.zid)
            lifetime.wait()
            controller.close()
            log.info("wmr-controller ros2 stopped: %s", controller.report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
