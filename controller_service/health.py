"""``wmr-health``: ask a deployed controller service for its ``health`` document.

For monitoring and for checking a deployment by hand: it takes the same Zenoh options as the
service (:func:`~controller_service.zenoh_config.add_zenoh_arguments`, so a plant machine's
``--zenoh-config`` reaches the service as a run would), prints the reply as JSON and exits 0; when no
service answers it says which service, where it looked and why that may be, and exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import zenoh

from .argtypes import add_deprecated_alias, log_level, seconds, service_id
from .logs import configure_logging, start_zenoh_log
from .protocol import ServiceKeys, no_service_message
from .zenoh_config import add_zenoh_arguments, config_or_exit

__all__ = ["HealthError", "NoService", "health", "build_parser", "main"]

EXIT_OK, EXIT_NO_SERVICE = 0, 1


class HealthError(RuntimeError):
    """No service answered the health request (or it answered with an error)."""


class NoService(HealthError):
    """No reply came; the command line adds the endpoints tried (:func:`no_service_message`)."""

    def __init__(self, service_id: str, timeout: float) -> None:
        super().__init__(f"no controller service {service_id!r} answered within {timeout:g} s")
        self.service_id = service_id
        self.timeout = timeout


def health(session: zenoh.Session, service_id: str, *, timeout: float = 5.0) -> dict:
    """The service's ``health`` reply (``{"ok": true, "service": ..., "open_sessions": ...}``).

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the service.
    service_id : str
        The service's ``--service-id``.
    timeout : float, default 5.0
        Seconds to wait for the reply.

    Raises
    ------
    NoService
        If no reply came within ``timeout``.
    HealthError
        If the reply is not ``ok``.
    """
    key = ServiceKeys(service_id).control
    for reply in session.get(key, payload=json.dumps({"op": "health"}), timeout=timeout):
        if reply.ok is not None:
            document = json.loads(reply.ok.payload.to_bytes())
            if not document.get("ok"):
                raise HealthError(f"service {service_id!r} answered with an error: {document.get('error')}")
            return document
    raise NoService(service_id, timeout)


def _endpoints(conf: zenoh.Config) -> list[str]:
    endpoints = json.loads(conf.get_json("connect/endpoints") or "[]")
    if isinstance(endpoints, dict):   # per-mode form
        endpoints = [e for values in endpoints.values() for e in values]
    return list(endpoints)


def build_parser() -> argparse.ArgumentParser:
    """The ``wmr-health`` command line."""
    parser = argparse.ArgumentParser(prog="wmr-health", description=__doc__.splitlines()[0])
    sid = parser.add_argument("--service-id", type=service_id, default="default", metavar="ID",
                              help="the service's --service-id (default: default)")
    timeout = parser.add_argument("--control-timeout", type=seconds, default=5.0, metavar="S",
                                  help="seconds to wait for the reply (default: 5)")
    add_deprecated_alias(parser, "--id", sid)
    add_deprecated_alias(parser, "--timeout", timeout)
    parser.add_argument("--log-level", type=log_level, default="WARNING", metavar="LEVEL",
                        help="Python log level, any case (default: warning; the reply goes to stdout, "
                             "log lines to stderr)")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print the health document; returns 0, or 1 when no service answered."""
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    conf = config_or_exit(parser, args)
    # Zenoh logs to stdout, which carries the JSON: only when asked for (RUST_LOG=warn).
    start_zenoh_log(when_asked=True)
    try:
        with zenoh.open(conf) as session:
            document = health(session, args.service_id, timeout=args.control_timeout)
    except (NoService, zenoh.ZError):
        print(f"wmr-health: {no_service_message(args.service_id, _endpoints(conf), args.control_timeout)}", file=sys.stderr)
        return EXIT_NO_SERVICE
    except HealthError as exc:
        print(f"wmr-health: {exc}", file=sys.stderr)
        return EXIT_NO_SERVICE
    print(json.dumps(document, indent=2))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
