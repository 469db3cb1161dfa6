"""``wmr-health``: ask a deployed controller service pool for its ``health``, every instance's.

For monitoring and for checking a deployment by hand: it takes the same Zenoh options as the
service (:func:`~controller_service.zenoh_config.add_zenoh_arguments`, so a plant machine's
``--zenoh-config`` reaches the service as a run would), prints the pool's document as JSON
(each instance's reply under ``instances``, docs/protocol.md §4.5) and exits 0; when no
instance answers it says which service, where it looked and why that may be, and exits 1.
:func:`pool_replies` is how any client hears every instance of a pool.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from collections.abc import Sequence

import zenoh

from .argtypes import add_deprecated_alias, log_level, seconds, service_id
from .logs import configure_logging, start_zenoh_log
from .protocol import ServiceKeys, no_service_message
from .zenoh_config import add_zenoh_arguments, config_or_exit

__all__ = ["HealthError", "NoService", "health", "pool_health", "pool_replies", "POOL_SETTLE", "build_parser", "main"]

#: After the first instance's reply, wait at most this long (s) for the others' (docs/protocol.md §4.1).
POOL_SETTLE = 0.2

_DONE = object()


def pool_replies(session: zenoh.Session, key: str, request: dict, timeout: float, *,
                 settle: float = POOL_SETTLE, expected: int | None = None) -> list[dict]:
    """Every instance's reply to one request on the pool's control key (docs/protocol.md §4.1).

    The query asks for every replier's answer, unconsolidated. It returns when the query is
    over (every instance it reached answered), when ``expected`` replies came, or ``settle``
    seconds after the first: a route to an instance that just died can keep a query open until
    its timeout.

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the pool.
    key : str
        The pool's control key (``ServiceKeys.control``).
    request : dict
        The request (``{"op": "health"}``, ``{"op": "list"}``).
    timeout : float
        Seconds to wait for the first reply.
    settle : float, default POOL_SETTLE
        Seconds to wait for more once one came.
    expected : int, optional
        Stop once this many replied (the instances whose tokens the client sees).

    Returns
    -------
    list of dict
        The replies' JSON documents, in arrival order (empty: none within ``timeout``).
    """
    arrived: queue.SimpleQueue = queue.SimpleQueue()

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            try:
                arrived.put(json.loads(reply.ok.payload.to_bytes()))
            except (UnicodeDecodeError, json.JSONDecodeError):
                pass   # not an instance's document

    session.get(key, payload=json.dumps(request), timeout=timeout, target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                handler=zenoh.handlers.Callback(on_reply, lambda: arrived.put(_DONE)))
    replies: list[dict] = []
    deadline = time.monotonic() + timeout
    while expected is None or len(replies) < expected:
        wait = deadline - time.monotonic()
        if wait <= 0:
            break
        try:
            document = arrived.get(timeout=wait)
        except queue.Empty:
            break
        if document is _DONE:
            break
        if isinstance(document, dict):
            if not replies:
                deadline = min(deadline, time.monotonic() + settle)
            replies.append(document)
    return replies


EXIT_OK, EXIT_NO_SERVICE = 0, 1


class HealthError(RuntimeError):
    """No service answered the health request (or it answered with an error)."""


class NoService(HealthError):
    """No reply came; the command line adds the endpoints tried (:func:`no_service_message`)."""

    def __init__(self, service_id: str, timeout: float) -> None:
        super().__init__(f"no controller service {service_id!r} answered within {timeout:g} s")
        self.service_id = service_id
        self.timeout = timeout


def health(session: zenoh.Session, service_id: str, *, timeout: float = 5.0, instance: str | None = None) -> dict:
    """One instance's ``health`` reply (``{"ok": true, "service": ..., "instance": ..., ...}``).

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the service.
    service_id : str
        The pool's ``--service-id``.
    timeout : float, default 5.0
        Seconds to wait for the reply.
    instance : str, optional
        Ask this instance (on its own control key); default: the first instance of the pool to answer.

    Raises
    ------
    NoService
        If no reply came within ``timeout``.
    HealthError
        If the reply is not ``ok``.
    """
    keys = ServiceKeys(service_id)
    key = keys.instance(instance).control if instance is not None else keys.control
    for reply in session.get(key, payload=json.dumps({"op": "health"}), timeout=timeout):
        if reply.ok is not None:
            document = json.loads(reply.ok.payload.to_bytes())
            if not document.get("ok"):
                raise HealthError(f"service {service_id!r} answered with an error: {document.get('error')}")
            return document
    raise NoService(service_id, timeout)


def pool_health(session: zenoh.Session, service_id: str, *, timeout: float = 5.0,
                settle: float = POOL_SETTLE) -> dict:
    """The pool's ``health``: every instance's reply (:func:`pool_replies`), and the sums.

    Returns
    -------
    dict
        ``{"ok": true, "service": ID, "open_sessions": total, "instances": {instance: its
        health document, ...}}``; ``pool_keys`` lists the pool key ids the instances use (more
        than one: they cannot take each other's sessions).

    Raises
    ------
    NoService
        If no instance answered within ``timeout``.
    HealthError
        If an instance answered with an error.
    """
    replies = pool_replies(session, ServiceKeys(service_id).control, {"op": "health"}, timeout, settle=settle)
    if not replies:
        raise NoService(service_id, timeout)
    for document in replies:
        if not document.get("ok"):
            raise HealthError(f"service {service_id!r} answered with an error: {document.get('error')}")
    instances = {document.get("instance"): document for document in replies}
    return {"ok": True, "service": service_id, "open_sessions": sum(d.get("open_sessions", 0) for d in replies),
            "pool_keys": sorted({d.get("pool_key_id") for d in replies if d.get("pool_key_id")}),
            "instances": dict(sorted(instances.items()))}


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
    parser.add_argument("--instance-id", type=service_id, default=None, metavar="NAME",
                        help="ask this instance of the pool only, and print its own document "
                             "(default: every instance that answers)")
    parser.add_argument("--log-level", type=log_level, default="WARNING", metavar="LEVEL",
                        help="Python log level, any case (default: warning; the reply goes to stdout, "
                             "log lines to stderr)")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print the pool's (or one instance's) health document; returns 0, or 1 when none answered."""
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    conf = config_or_exit(parser, args)
    # Zenoh logs to stdout, which carries the JSON: only when asked for (RUST_LOG=warn).
    start_zenoh_log(when_asked=True)
    try:
        with zenoh.open(conf) as session:
            if args.instance_id is not None:
                document = health(session, args.service_id, timeout=args.control_timeout, instance=args.instance_id)
            else:
                document = pool_health(session, args.service_id, timeout=args.control_timeout)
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
