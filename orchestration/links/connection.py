"""Which controller a run talks to: the law in this process, an embedded service, a deployed one,
or a ROS 2 controller (``--link ros2``: the plant plays a ROS 2 robot, docs/ros2.md).

The rule: a *deployed* service is meant whenever something names one — ``connect``
endpoints (given, or in the Zenoh configuration file) or an explicit service id. Only when
nothing names another is an *embedded* service started on a free loopback port. Before any
run the service is asked for its ``health`` (``docs/protocol.md``), so a run never starts
against a service that is not there:

* it answered: :attr:`Controller.service` is the ``service`` block of metrics.json (its id,
  embedded or deployed, the endpoints, the session mode, the configuration file, its uptime,
  the instances of its pool that answered; a run adds the instance that served it and its
  moves, ``Run.finish``);
* nothing answered within the control-plane timeout: :class:`NoControllerService`, whose
  message names the service id, the endpoints tried and the likely causes.

``wmr-cosim run | reproduce`` and ``wmr_cosim.run | reproduce`` both go through
:func:`open_controller`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller_service.protocol import ServiceKeys, is_service_id, no_service_message

from .base import ControllerLink, ControllerTimeout, LinkError
from .embedded import EmbeddedService
from .inproc import InprocLink
from .zenoh import DEFAULT_FAILOVER_AFTER, ZenohLink, ZenohLockstepGroup
from ..scenario import ScenarioError

if TYPE_CHECKING:
    import zenoh

__all__ = ["LINKS", "ROS2_DEFAULT_ROUTER", "DEFAULT_CONTROL_TIMEOUT", "ControllerOptionError", "NoControllerService",
           "ControllerOptions", "Controller", "open_controller", "describe_service", "embedded_low_latency"]

log = logging.getLogger("orchestration.links")

#: The controller links a run can use.
LINKS = ("inproc", "zenoh", "ros2")

#: Where ``--link ros2`` connects without ``--connect``: rmw_zenoh_cpp's router (docs/ros2.md).
ROS2_DEFAULT_ROUTER = "tcp/localhost:7447"

#: Seconds to wait for a service's control-plane answer (health, open) before giving up.
DEFAULT_CONTROL_TIMEOUT = 5.0


class ControllerOptionError(ScenarioError):
    """A controller option that cannot be used; the message reads ``OPTION: got X, expected Y``.

    A :class:`~orchestration.scenario.ScenarioError`, so the command line exits 2 on it before
    anything runs.
    """

    def __init__(self, option: str, got: Any, expected: str) -> None:
        self.source, self.key = option, option
        ValueError.__init__(self, f"{option}: got {got!r}, expected {expected}")


class NoControllerService(ControllerTimeout):
    """No controller service answered; nothing ran. The message is
    :func:`controller_service.protocol.no_service_message`'s.

    Attributes
    ----------
    service_id : str
        The service asked for.
    endpoints : tuple of str
        The endpoints tried (empty: scouting).
    timeout : float
        Seconds waited.
    detail : str
        What Zenoh said, if it refused to open the session (else "").
    """

    def __init__(self, service_id: str, endpoints: Sequence[str], timeout: float, detail: str = "") -> None:
        super().__init__(no_service_message(service_id, endpoints, timeout), code="no_service")
        self.service_id = service_id
        self.endpoints = tuple(endpoints)
        self.timeout = timeout
        self.detail = detail


@dataclass(frozen=True)
class ControllerOptions:
    """How a run reaches its controller (the link options of ``wmr-cosim run``).

    Parameters
    ----------
    link : {"inproc", "zenoh", "ros2"} or None, default None
        ``inproc``: the law in this process; ``zenoh``: a controller service; ``ros2``: the
        plant as a ROS 2 robot for a ROS 2 controller (real time). None: ``zenoh`` if any of
        the Zenoh options below is given, else ``inproc``.
    connect : sequence of str, default ()
        Endpoints of a deployed service (``ros2``: of the Zenoh router, default
        :data:`ROS2_DEFAULT_ROUTER`); they replace the configuration file's.
    service_id : str or None, default None
        The deployed service's ``--id``. None: ``default`` for a deployed service, a random id
        for an embedded one. Given, it means a deployed service.
    zenoh_config : path or None, default None
        A Zenoh JSON5 configuration (TLS, authentication, endpoints) for this side's session.
    zenoh_mode : {"peer", "client"} or None, default None
        Session mode; None keeps the configuration file's (Zenoh's default: ``peer``).
    low_latency : bool or None, default None
        Zenoh's low-latency transport (the embedded service gets it too; a deployed one must
        run ``wmr-controller --zenoh-low-latency``). None: on for an embedded service of lockstep
        runs when no ``zenoh_config`` is given (a private loopback pair of this command, whose
        messages are all small and share the link with nothing: QoS priorities and
        fragmentation, which the low-latency transport lacks, buy it nothing), off otherwise
        (:func:`embedded_low_latency`).
    control_timeout : float, default DEFAULT_CONTROL_TIMEOUT
        Seconds to wait for the service's control-plane answers.
    ros2_namespace : str, default "/"
        ``ros2``: the robot's namespace (``/robot1``).
    ros2_domain : int, default 0
        ``ros2``: the ROS domain id.
    """

    link: str | None = None
    connect: tuple[str, ...] = ()
    service_id: str | None = None
    zenoh_config: str | Path | None = None
    zenoh_mode: str | None = None
    low_latency: bool | None = None
    control_timeout: float = DEFAULT_CONTROL_TIMEOUT
    ros2_namespace: str = "/"
    ros2_domain: int = 0
    #: Further ``wmr-controller`` options for an embedded service.
    embedded_args: tuple[str, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "embedded_args", tuple(self.embedded_args))


@dataclass
class Controller:
    """The controller of one command, opened by :func:`open_controller`.

    Attributes
    ----------
    factory : callable
        Returns a new, unopened :class:`~orchestration.links.ControllerLink` per call.
    link : str
        ``inproc``, ``zenoh`` or ``ros2`` (metrics.json ``link``).
    service : dict or None
        The ``service`` block of metrics.json: ``id``, ``embedded``, ``endpoints``, ``mode``,
        ``config_file``, ``uptime_s`` (the service's, when it answered); None in process and
        over ROS 2.
    kill : callable or None
        Kills the embedded service (the ``controller_crash_time`` fault); None otherwise.
    group : callable or None
        Over Zenoh: returns a new, unopened :class:`~orchestration.links.zenoh.ZenohLockstepGroup`
        on the same session and service, for lockstep links stepped by one thread; None otherwise.
    description : str
        One line saying which controller answers, for the command's output.
    """

    factory: Callable[[], ControllerLink]
    link: str
    service: dict | None = None
    kill: Callable[[], None] | None = None
    group: Callable[[], ZenohLockstepGroup] | None = None
    description: str = ""

    def describe(self) -> str:
        """One line saying which controller answered, for the command's output."""
        return self.description or describe_service(self.service)


def describe_service(service: dict | None) -> str:
    """``controller: ...`` — which controller answered a run, from its ``service`` block."""
    if service is None:
        return "controller: in process (no service)"
    where = ", ".join(service["endpoints"]) or "scouting"
    extra = ", low-latency" if service.get("low_latency") else ""
    extra += f"; config {service['config_file']}" if service.get("config_file") else ""
    kind = "embedded" if service["embedded"] else "deployed"
    instances = service.get("instances") or []
    pool = f" (a pool of {len(instances)} instances: {', '.join(instances)})" if len(instances) > 1 else ""
    return f"controller: {kind} service {service['id']!r}{pool} answered on {where} ({service['mode']}{extra})"


def embedded_low_latency(options: ControllerOptions, *, lockstep: bool) -> bool:
    """Whether an embedded service and this side use Zenoh's low-latency transport.

    As asked; else on for lockstep runs unless a Zenoh configuration file is given (its
    settings, e.g. TLS or QoS, are the user's). Lockstep is bound by round trips, which this
    transport shortens; real-time runs keep the ordinary transport, on which their targets were
    measured (docs/history/performance-rounds.md).
    """
    if options.low_latency is not None:
        return bool(options.low_latency)
    return lockstep and options.zenoh_config is None


def _plan(options: ControllerOptions) -> tuple[str, bool]:
    """Validate the options; returns the link to use and whether a deployed service is named."""
    from controller_service.argtypes import unreadable
    from controller_service.zenoh_config import MODES, parse_endpoint

    if options.link is not None and options.link not in LINKS:
        raise ControllerOptionError("--link", options.link, "one of inproc, zenoh")
    for endpoint in options.connect:
        try:
            parse_endpoint(endpoint)
        except ValueError as exc:
            raise ControllerOptionError("--connect", endpoint, f"a Zenoh endpoint ({exc})") from None
    if options.service_id is not None and not is_service_id(options.service_id):
        raise ControllerOptionError("--service-id", options.service_id, "letters, digits, '-', '_', '.'")
    if options.zenoh_mode is not None and options.zenoh_mode not in MODES:
        raise ControllerOptionError("--zenoh-mode", options.zenoh_mode, f"one of {', '.join(MODES)}")
    if options.zenoh_config is not None and (reason := unreadable(options.zenoh_config)) is not None:
        raise ControllerOptionError("--zenoh-config", str(options.zenoh_config),
                                    f"a Zenoh JSON5 file it can read ({reason})")
    timeout = options.control_timeout
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not math.isfinite(timeout) \
            or timeout <= 0:
        raise ControllerOptionError("--control-timeout", timeout, "a number of seconds > 0")
    zenoh_options = [(option, value) for option, value in (
        ("--connect", list(options.connect)), ("--service-id", options.service_id),
        ("--zenoh-config", None if options.zenoh_config is None else str(options.zenoh_config)),
        ("--zenoh-mode", options.zenoh_mode), ("--zenoh-low-latency", options.low_latency or None)) if value]
    if options.link == "inproc" and zenoh_options:
        # the in-process link uses no service: an option for one would be silently ignored
        option, value = zenoh_options[0]
        raise ControllerOptionError(option, value, "nothing with --link inproc (the law runs in this process)")
    if options.link == "inproc" or (options.link is None and not zenoh_options):
        return "inproc", False
    if options.link == "ros2":
        from controller_service.ros2.wire import MAX_DOMAIN

        domain = options.ros2_domain
        if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN:
            raise ControllerOptionError("--ros2-domain", domain, f"an integer 0..{MAX_DOMAIN}")
        return "ros2", False
    deployed = bool(options.connect or options.service_id is not None or _file_endpoints(options.zenoh_config))
    return "zenoh", deployed


def _file_endpoints(config_file: str | Path | None) -> list[str]:
    """The connect endpoints a Zenoh configuration file names (in its mode)."""
    if config_file is None:
        return []
    from controller_service.zenoh_config import configured_endpoints

    return configured_endpoints(_make_config(mode=None, config_file=config_file, scouting=True))


def _make_config(**kwargs: Any) -> "zenoh.Config":
    from controller_service.zenoh_config import ZenohConfigError, make_config

    try:
        return make_config(**kwargs)
    except ZenohConfigError as exc:
        raise ControllerOptionError(exc.option, kwargs.get("config_file"),
                                    f"a configuration Zenoh accepts ({exc})") from None


def _close_session(session: "zenoh.Session", timeout: float = 0.5) -> None:
    """Close a Zenoh session without waiting on an unreachable peer.

    With the peer partitioned away and data queued, ``close()`` waits out Zenoh's own 10 s
    timeout and then raises; the run's results are on disk by then, so close in a daemon
    thread and move on after ``timeout`` (a healthy close takes milliseconds).
    """
    import zenoh

    def close() -> None:
        try:
            session.close()
        except zenoh.ZError:
            pass   # the peer is gone; nothing left to flush to it

    closer = threading.Thread(target=close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(timeout)


def _open_and_ask(conf: "zenoh.Config", service_id: str, endpoints: Sequence[str],
                  timeout: float) -> tuple["zenoh.Session", list[dict]]:
    """Open the session and ask the pool's instances for their health, retrying until ``timeout``.

    A client-mode session refuses to open while no endpoint answers (or TLS refuses it); a
    peer session opens and its query finds no queryable until the link is up. Both are
    retried, so the message's "within T s" is what was waited.

    Raises
    ------
    NoControllerService
        If no service answered within ``timeout``.
    """
    import zenoh

    from controller_service.health import pool_replies

    deadline = time.monotonic() + timeout
    session, detail = None, ""
    try:
        while True:
            remaining = deadline - time.monotonic()
            if session is None:
                try:
                    session = zenoh.open(conf)
                except zenoh.ZError as exc:
                    detail = str(exc)
            if session is not None:
                replies = pool_replies(session, ServiceKeys(service_id).control, {"op": "health"},
                                       max(remaining, 0.05))
                if replies:
                    return session, replies
            if time.monotonic() >= deadline:
                raise NoControllerService(service_id, endpoints, timeout, detail)
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
    except BaseException:
        if session is not None:
            _close_session(session)
        raise


def _ros2_controller(options: ControllerOptions) -> Iterator[Controller]:
    """The plant as a ROS 2 robot on a Zenoh session towards rmw_zenoh's router."""
    import zenoh

    from controller_service.zenoh_config import configured_endpoints

    from .ros2 import Ros2RobotLink

    conf = _make_config(mode=options.zenoh_mode, connect=options.connect or [ROS2_DEFAULT_ROUTER],
                        config_file=options.zenoh_config)
    endpoints = configured_endpoints(conf)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise LinkError(f"--link ros2: no Zenoh session towards {', '.join(endpoints)} (is the router running?): "
                        f"{exc}", code="no_service") from None
    try:
        yield Controller(factory=lambda: Ros2RobotLink(session, namespace=options.ros2_namespace,
                                                       domain=options.ros2_domain),
                         link="ros2", description=f"controller: a ROS 2 controller over Zenoh at "
                                                  f"{', '.join(endpoints)} (namespace {options.ros2_namespace}, "
                                                  f"domain {options.ros2_domain})")
    finally:
        _close_session(session)


@contextlib.contextmanager
def open_controller(options: ControllerOptions, *, step_timeout: float, lockstep: bool = False,
                    checkpoint_every: int = 0, failover_after: float = DEFAULT_FAILOVER_AFTER) -> Iterator[Controller]:
    """Reach the controller the options name, for the duration of a command.

    Owns the embedded service (if one is started) and the Zenoh session; both are closed on
    exit.

    Parameters
    ----------
    options : ControllerOptions
        Which controller (see the class for the rule).
    step_timeout : float
        Seconds a lockstep step waits for its command.
    lockstep : bool, default False
        Whether every run of the command is lockstep (the embedded service's transport then
        defaults to low-latency, :func:`embedded_low_latency`).
    checkpoint_every : int, default 0
        A deployed pool's links ask for a checkpoint every this many steps, so that a session
        moves to another instance when its own is lost (``link.checkpoint_every``); an embedded
        service is a pool of one and its links ask for none.
    failover_after : float
        Real time: how long without a fresh command moves a session (``link.failover_after``).

    Raises
    ------
    ControllerOptionError
        For an option that cannot be used (before anything starts).
    NoControllerService
        If no service answered its health request within ``options.control_timeout``; no
        embedded service is started when a deployed one was named.
    """
    link, deployed = _plan(options)
    if link == "inproc":
        yield Controller(factory=InprocLink, link="inproc")
        return
    from controller_service.zenoh_config import configured_endpoints, configured_mode

    if link == "ros2":
        yield from _ros2_controller(options)
        return
    timeout = float(options.control_timeout)
    with contextlib.ExitStack() as stack:
        kill = None
        if deployed:
            service_id = options.service_id or "default"
            probe = _make_config(mode=options.zenoh_mode, connect=options.connect, config_file=options.zenoh_config,
                                 scouting=True)
            low_latency = bool(options.low_latency)
            # nothing names an endpoint: scouting is the only way to find the named service
            conf = _make_config(mode=options.zenoh_mode, connect=options.connect, config_file=options.zenoh_config,
                                low_latency=low_latency, scouting=not configured_endpoints(probe))
        else:
            low_latency = embedded_low_latency(options, lockstep=lockstep)
            extra = ("--zenoh-low-latency",) if low_latency else ()
            service = stack.enter_context(EmbeddedService(extra_args=(*extra, *options.embedded_args)))
            service_id = service.service_id
            mode = options.zenoh_mode or (None if options.zenoh_config is not None else "peer")
            conf = _make_config(mode=mode, connect=[service.endpoint], config_file=options.zenoh_config,
                                low_latency=low_latency)
            kill = lambda: service.process.kill()   # noqa: E731 - a real crash: SIGKILL
        endpoints = configured_endpoints(conf)
        session, replies = _open_and_ask(conf, service_id, endpoints, timeout)
        stack.callback(_close_session, session)
        healthy = [reply for reply in replies if reply.get("ok")]
        described = {
            "id": service_id,
            "embedded": not deployed,
            "endpoints": endpoints,
            "mode": configured_mode(conf),
            "low_latency": low_latency,
            "config_file": str(options.zenoh_config) if options.zenoh_config is not None else None,
            "uptime_s": max((reply.get("uptime_s", 0.0) for reply in healthy), default=None),
            "instances": sorted(str(reply.get("instance")) for reply in healthy),
        }
        keys = {reply.get("pool_key_id") for reply in healthy}
        if deployed and len(healthy) > 1 and len(keys) > 1:
            log.warning("the instances of pool %r use %d different pool keys (%s): a session cannot move between "
                        "instances of different keys (docs/deployment.md)", service_id, len(keys),
                        ", ".join(sorted(str(key) for key in keys)))
        every = checkpoint_every if deployed else 0

        def factory() -> ZenohLink:
            return ZenohLink(session, service_id, step_timeout=step_timeout, open_timeout=timeout,
                             checkpoint_every=every, failover_after=failover_after)

        def group() -> ZenohLockstepGroup:
            return ZenohLockstepGroup(session, service_id, step_timeout=step_timeout, open_timeout=timeout,
                                      checkpoint_every=every)

        yield Controller(factory=factory, link="zenoh", service=described, kill=kill, group=group)
