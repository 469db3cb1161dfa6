"""``wmr-controller``: one instance of a controller service pool, serving sessions until SIGINT or SIGTERM.

Every ``wmr-controller --service-id ID`` is an instance of the pool ``ID``; with the pool's key
(``--pool-key``, the same file for every instance) the sessions of an instance that dies go on
on another one (docs/protocol.md §4.7, docs/deployment.md). ``wmr-controller --ros2 ...`` runs
a law as a ROS 2 node instead (``controller_service/ros2/controller.py``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from .argtypes import add_deprecated_alias, existing_folder, log_level, seconds, service_id
from .daemon import Lifetime
from .laws import LawSpecError, allowed_laws
from .logs import configure_logging
from .pool import PoolKeyError, default_pool_key_path, load_pool_key
from .protocol import ServiceKeys
from .realtime import DEFAULT_PRIORITY, add_realtime_arguments, observe, settings_from_args
from .zenoh_config import add_zenoh_arguments, config_or_exit, configured_low_latency

__all__ = ["build_parser", "main", "add_common_arguments"]

log = logging.getLogger("controller_service")


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` (any case) and ``--exit-on-stdin-eof``: what every long-running command takes."""
    parser.add_argument("--log-level", type=log_level, default="INFO", metavar="LEVEL",
                        help="Python log level: debug, info, warning or error, any case (default: info)")
    parser.add_argument("--exit-on-stdin-eof", action="store_true",
                        help="shut down when standard input closes: a service embedded by a run dies with it")


def _listen_endpoints(conf) -> str:
    """The configured listen endpoints, comma-separated, for the ready line."""
    endpoints = conf.get_json("listen/endpoints")
    if isinstance(endpoints, str):
        try:
            endpoints = json.loads(endpoints)
        except json.JSONDecodeError:
            return endpoints
    if isinstance(endpoints, dict):   # per-mode form: {"peer": [...], "router": [...]}
        endpoints = [e for values in endpoints.values() for e in values]
    return ",".join(map(str, endpoints)) if isinstance(endpoints, list) else str(endpoints)


def build_parser() -> argparse.ArgumentParser:
    """The ``wmr-controller`` command line."""
    from .service import DEFAULT_IDLE_TIMEOUT

    parser = argparse.ArgumentParser(prog="wmr-controller", description=__doc__.splitlines()[0])
    sid = parser.add_argument("--service-id", type=service_id, default="default", metavar="ID",
                              help="the pool this instance serves in: every instance started with the same ID "
                                   "(default: default)")
    add_deprecated_alias(parser, "--id", sid)
    parser.add_argument("--instance-id", type=service_id, default=None, metavar="NAME",
                        help="this instance's name within the pool, unique in it (default: 8 random hex digits)")
    keys = parser.add_mutually_exclusive_group()
    keys.add_argument("--pool-key", type=Path, default=None, metavar="FILE",
                      help="the pool key shared by the pool's instances: 64 hex digits, not readable by others "
                           f"(default: {default_pool_key_path()}, made on first use)")
    keys.add_argument("--no-pool-key", action="store_true",
                      help="serve without a pool key: no checkpoints, so sessions cannot fail over")
    parser.add_argument("--idle-timeout", type=seconds, default=DEFAULT_IDLE_TIMEOUT, metavar="S",
                        help="close a session after this long without a measurement "
                             f"(default: {DEFAULT_IDLE_TIMEOUT:g})")
    add_common_arguments(parser)
    parser.add_argument("--ros2", action="store_true",
                        help="run a law as a ROS 2 node instead (see `wmr-controller --ros2 --help`)")
    laws = parser.add_argument_group("user control laws (docs/laws.md)")
    laws.add_argument("--allow-law", action="append", default=[], metavar="SPEC",
                      help="serve this law besides hc, fc, ftc: an import path package.module:ClassName or an "
                           "entry-point name of wmr_cosim.laws (repeatable); imported at startup")
    laws.add_argument("--law-path", action="append", default=[], type=existing_folder, metavar="DIR",
                      help="folder to import --allow-law modules from, before the Python path (repeatable)")
    add_zenoh_arguments(parser)
    # Real time as shipped, as `wmr-cosim run` has it: a real-time session's tick and a pool's
    # move must not wait behind a real-time run's threads on the same machine (docs/realtime.md).
    add_realtime_arguments(parser, default_help=f"default {DEFAULT_PRIORITY}, the normal scheduler where the "
                                                "process may not use SCHED_FIFO; 0 opts out")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the service until SIGINT or SIGTERM; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--ros2" in argv:   # a law as a ROS 2 node instead: controller_service/ros2/controller.py
        from .ros2.controller import main as ros2_main

        return ros2_main([a for a in argv if a != "--ros2"])
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    conf = config_or_exit(parser, args)
    try:
        laws = allowed_laws(args.allow_law, search_path=args.law_path)
    except LawSpecError as exc:
        parser.error(f"--allow-law: {exc}")   # exits 2 before anything is served
    pool_key = _pool_key(parser, args)
    from .service import ControllerService, new_instance_id

    instance_id = args.instance_id or new_instance_id()

    with Lifetime("wmr-controller", exit_on_stdin_eof=args.exit_on_stdin_eof) as lifetime:
        # the privileges for the service's whole life (docs/realtime.md)
        zenoh_session = lifetime.open_session(conf, settings_from_args(args, default_priority=DEFAULT_PRIORITY))
        if zenoh_session is None:
            return 1
        privileges = lifetime.privileges
        alive = ServiceKeys(args.service_id).instance(instance_id).alive
        if any(reply.ok is not None for reply in zenoh_session.liveliness().get(alive, timeout=1.0)):
            zenoh_session.close()
            log.error("--instance-id: instance %r of pool %r is running already (its token %s answered); "
                      "expected a name no instance of the pool uses", instance_id, args.service_id, alive)
            return 2
        with zenoh_session, ControllerService(zenoh_session, args.service_id, instance_id=instance_id,
                                              pool_key=pool_key, laws=laws, idle_timeout=args.idle_timeout,
                                              low_latency=configured_low_latency(conf)) as service:
            if args.allow_law:
                log.info("user laws allowed: %s", ", ".join(args.allow_law))
            service.privileges = privileges.apply()
            if privileges.settings.enabled or privileges.settings.cpus:
                got = observe()
                log.info("real-time privileges: %s priority %d on CPUs %s, memory locked %d kB (threads: %s)",
                         got["policy"], got["priority"], got["cpus"], got["memory_locked_kb"], got["threads"])
            log.info("wmr-controller ready id=%s instance=%s pool_key=%s listen=%s idle_timeout=%g", args.service_id,
                     instance_id, service.pool.key_id if service.pool is not None else "none",
                     _listen_endpoints(conf), args.idle_timeout)
            lifetime.wait()
            log.info("closing %d session(s)", service.open_sessions)
    log.info("wmr-controller stopped id=%s instance=%s", args.service_id, instance_id)
    return 0


def _pool_key(parser: argparse.ArgumentParser, args: argparse.Namespace) -> bytes | None:
    """The pool key the options name: exit 2 for a ``--pool-key`` that cannot be used.

    Without ``--pool-key`` the default file is used, made on first use; if that fails the
    instance serves without one (its sessions cannot fail over) and says so.
    """
    if args.no_pool_key:
        return None
    try:
        key, path = load_pool_key(args.pool_key, create=args.pool_key is None)
    except PoolKeyError as exc:
        if args.pool_key is not None:
            parser.error(f"--pool-key: {exc}")
        log.warning("no pool key (%s): this instance's sessions cannot fail over; give --pool-key FILE", exc)
        return None
    log.info("pool key %s", path)
    return key


if __name__ == "__main__":
    sys.exit(main())
