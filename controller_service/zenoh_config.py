"""The one place that turns options into a ``zenoh.Config``, for the service and the orchestrator.

Every command takes the same options (``--zenoh-mode``, ``--zenoh-config``, ``--zenoh-low-latency``,
``--listen``, ``--connect``, ``--scouting``) through :func:`add_zenoh_arguments` and
:func:`config_from_args`, so a
deployment is described the same way on either side. A JSON5 configuration file (TLS, access
control, authentication, anything Zenoh knows) is loaded first and the command-line options
are applied on top of it.

Multicast scouting and gossip are off unless asked for: the test bench names its endpoints,
and a controller must not start talking to whatever peer answers on the local network.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:   # imported where used: the in-process link and its argument types need no Zenoh
    import zenoh

__all__ = ["ZenohConfigError", "MODES", "LOW_LATENCY_SETTINGS", "make_config", "add_zenoh_arguments",
           "config_from_args", "parse_endpoint", "endpoint_argument", "configured_mode", "configured_endpoints",
           "configured_low_latency", "FILE_SETTINGS", "config_or_exit"]

#: Session modes a controller or orchestrator may run in (a router is zenohd's job).
MODES = ("peer", "client")

# proto/address, optionally followed by #config or ?metadata (Zenoh locator syntax). A socket
# or pipe address is a path, absolute ones included: unixsock-stream//tmp/wmr.sock.
_ENDPOINT = re.compile(r"^(?:(?:tcp|udp|tls|quic|ws|serial|vsock)/[^\s/]|(?:unixsock-stream|unixpipe)/[^\s])[^\s]*$")

_PORT = re.compile(r"^(?:tcp|udp|tls|quic|ws)/.*:(\d+)(?:[#?].*)?$")


class ZenohConfigError(ValueError):
    """A Zenoh option that cannot be used; ``option`` names it (e.g. ``"--listen"``)."""

    def __init__(self, option: str, message: str) -> None:
        super().__init__(f"{option}: {message}")
        self.option = option


def parse_endpoint(text: str) -> str:
    """Check that ``text`` looks like a Zenoh endpoint (``tcp/127.0.0.1:7447``) and return it.

    Raises
    ------
    ValueError
        If it does not; the message shows the expected form.
    """
    if not isinstance(text, str) or not _ENDPOINT.match(text):
        raise ValueError(f"{text!r} is not a Zenoh endpoint, expected e.g. tcp/127.0.0.1:7447")
    port = _PORT.search(text)
    if port is not None and not 0 <= int(port.group(1)) <= 65535:
        raise ValueError(f"{text!r}: port {port.group(1)} is out of range 0..65535")
    return text


#: Settings that name a file Zenoh reads: TLS certificates and keys, usrpwd's dictionary, pubkey's
#: keys. Zenoh reads them only when it opens a link, and then reports an unreadable one without
#: its name (a listener: "Invalid TLS private key file: Permission denied"; a peer's connection:
#: retried in the background, logged at debug only), so :func:`make_config` checks them first.
FILE_SETTINGS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
                 "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
                 "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file",
                 "transport/auth/pubkey/public_key_file", "transport/auth/pubkey/private_key_file",
                 "transport/auth/pubkey/known_keys_file")


def _check_named_files(conf: zenoh.Config, config_file: Path | None) -> None:
    """Raise :class:`ZenohConfigError` naming the first file of :data:`FILE_SETTINGS` that cannot be read."""
    import zenoh

    from .argtypes import unreadable

    for key in FILE_SETTINGS:
        try:
            value = json.loads(conf.get_json(key))
        except (zenoh.ZError, ValueError):   # a key this Zenoh version does not have
            continue
        if isinstance(value, str) and (reason := unreadable(value)) is not None:
            where = key if config_file is None else f"{key} in {config_file}"
            raise ZenohConfigError("--zenoh-config", f"{value}: cannot read: {reason} ({where})")


def _insert(conf: zenoh.Config, key: str, value: Any, option: str) -> None:
    import zenoh

    try:
        conf.insert_json5(key, json.dumps(value))
    except (zenoh.ZError, ValueError, TypeError) as exc:
        raise ZenohConfigError(option, f"cannot set {key} to {value!r}: {exc}") from None


#: What ``low_latency=True`` sets: Zenoh's low-latency unicast transport, which writes each
#: message to the link from the publishing thread instead of handing it to a transmit task.
#: Zenoh requires QoS off for it (priorities are then ignored) and it does not fragment, so a
#: message must fit one batch (64 KiB by default; a larger one is dropped without an error).
#: Both ends must enable it, or the session falls back to the ordinary transport.
#: docs/protocol.md §9 gives the reasons; docs/history/protocol-measurements.md the measurements.
LOW_LATENCY_SETTINGS = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}


def make_config(*, mode: str | None = "peer", connect: Iterable[str] = (), listen: Iterable[str] = (),
                config_file: str | Path | None = None, scouting: bool = False, low_latency: bool = False,
                extra_json5: Mapping[str, Any] | None = None) -> zenoh.Config:
    """Build a Zenoh configuration.

    Parameters
    ----------
    mode : {"peer", "client"} or None, default "peer"
        Session mode; None keeps the configuration file's (or Zenoh's default).
    connect, listen : iterable of str
        Endpoints to connect to / listen on; empty keeps the file's (or Zenoh's default).
    config_file : path, optional
        A Zenoh JSON5 configuration file, loaded first; everything else applies on top.
    scouting : bool, default False
        Leave multicast scouting and gossip as configured (Zenoh enables them by default);
        when False both are switched off.
    low_latency : bool, default False
        Use Zenoh's low-latency transport (:data:`LOW_LATENCY_SETTINGS`); the peer must too.
    extra_json5 : mapping, optional
        Further settings as ``{"key/path": python_value}``, applied last.

    Returns
    -------
    zenoh.Config

    Raises
    ------
    ZenohConfigError
        For an unreadable file (the configuration or a certificate, key or dictionary it names:
        ``FILE: cannot read: REASON``), an unknown mode, a malformed endpoint or a setting Zenoh
        refuses; ``option`` names the command-line option it came from.
    """
    import zenoh

    from .argtypes import unreadable

    path = None if config_file is None else Path(config_file)
    if path is not None:
        if (reason := unreadable(path)) is not None:
            raise ZenohConfigError("--zenoh-config", f"{path}: cannot read: {reason}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except (zenoh.ZError, ValueError) as exc:
            raise ZenohConfigError("--zenoh-config", f"cannot load {str(path)!r}: {exc}") from None
    else:
        conf = zenoh.Config()
    if mode is not None:
        if mode not in MODES:
            raise ZenohConfigError("--zenoh-mode", f"got {mode!r}, expected one of {', '.join(MODES)}")
        _insert(conf, "mode", mode, "--zenoh-mode")
    for option, key, endpoints in (("--connect", "connect/endpoints", connect),
                                   ("--listen", "listen/endpoints", listen)):
        endpoints = list(endpoints)
        for endpoint in endpoints:
            try:
                parse_endpoint(endpoint)
            except ValueError as exc:
                raise ZenohConfigError(option, str(exc)) from None
        if endpoints:
            _insert(conf, key, endpoints, option)
    if not scouting:
        _insert(conf, "scouting/multicast/enabled", False, "--scouting")
        _insert(conf, "scouting/gossip/enabled", False, "--scouting")
    if low_latency:
        for key, value in LOW_LATENCY_SETTINGS.items():
            _insert(conf, key, value, "--zenoh-low-latency")
    for key, value in (extra_json5 or {}).items():
        _insert(conf, key, value, key)
    _check_named_files(conf, path)
    return conf


def endpoint_argument(text: str) -> str:
    """argparse ``type=`` for a Zenoh endpoint option (``--listen``, ``--connect``)."""
    try:
        return parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, listen: bool = True, scouting: bool = True,
                        low_latency_default: bool | None = False, deprecated: bool = True,
                        connect_help: str = "endpoint to connect to, e.g. tcp/192.0.2.10:7447 (repeatable)",
                        config_help: str = "Zenoh JSON5 configuration file (TLS, auth, ...); the other options "
                                           "apply on top",
                        low_latency_help: str = "Zenoh's low-latency transport (QoS off, no fragmentation); the "
                                                "other end must use it too") -> argparse.ArgumentParser:
    """Add the Zenoh options every command shares, under the same names everywhere.

    ``--zenoh-mode``, ``--zenoh-config``, ``--zenoh-low-latency``, ``--connect`` and, with
    ``listen`` and ``scouting``, ``--listen`` and ``--scouting``. ``low_latency_default`` None
    makes ``--zenoh-low-latency`` three-valued (``--no-zenoh-low-latency``; None when not given).
    ``deprecated`` adds the old spellings ``--mode``, ``--config``, ``--low-latency`` (hidden,
    each says once that it is deprecated). Malformed endpoints and unreadable files are refused by
    argparse itself (exit 2, naming the option).
    """
    from .argtypes import add_deprecated_alias, existing_file

    group = parser.add_argument_group("zenoh")
    mode = group.add_argument("--zenoh-mode", choices=MODES, default=None,
                              help="Zenoh session mode (default: peer, or the config file's)")
    if listen:
        group.add_argument("--listen", action="append", default=[], type=endpoint_argument, metavar="ENDPOINT",
                           help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--connect", action="append", default=[], type=endpoint_argument, metavar="ENDPOINT",
                       help=connect_help)
    config = group.add_argument("--zenoh-config", type=existing_file, default=None, metavar="FILE.json5",
                                help=config_help)
    if scouting:
        group.add_argument("--scouting", action="store_true",
                           help="enable multicast scouting and gossip (off by default)")
    if low_latency_default is None:
        low_latency = group.add_argument("--zenoh-low-latency", action=argparse.BooleanOptionalAction, default=None,
                                         help=low_latency_help)
    else:
        low_latency = group.add_argument("--zenoh-low-latency", action="store_true", default=low_latency_default,
                                         help=low_latency_help)
    if deprecated:
        add_deprecated_alias(group, "--mode", mode)
        add_deprecated_alias(group, "--config", config)
        add_deprecated_alias(group, "--low-latency", low_latency)
    return parser


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the configuration from options added by :func:`add_zenoh_arguments`.

    Raises
    ------
    ZenohConfigError
        As :func:`make_config`.
    """
    mode = args.zenoh_mode
    if mode is None and args.zenoh_config is None:
        mode = "peer"
    return make_config(mode=mode, connect=args.connect, listen=getattr(args, "listen", ()),
                       config_file=args.zenoh_config, scouting=getattr(args, "scouting", False),
                       low_latency=bool(args.zenoh_low_latency))


def config_or_exit(parser: argparse.ArgumentParser, args: argparse.Namespace) -> zenoh.Config:
    """:func:`config_from_args`, or exit 2 through ``parser.error`` naming the option that is wrong."""
    try:
        return config_from_args(args)
    except ZenohConfigError as exc:
        parser.error(str(exc))


def configured_mode(conf: zenoh.Config) -> str:
    """The session mode a configuration will open in (Zenoh's default, ``peer``, if unset)."""
    mode = json.loads(conf.get_json("mode"))
    return mode if isinstance(mode, str) else "peer"


def configured_low_latency(conf: zenoh.Config) -> bool:
    """Whether a configuration puts its session on Zenoh's low-latency transport.

    Parameters
    ----------
    conf : zenoh.Config
        The configuration, as built by :func:`make_config` (``low_latency=True`` or a
        configuration file that sets ``transport/unicast/lowlatency``).

    Returns
    -------
    bool
        True when ``transport/unicast/lowlatency`` is ``true``.
    """
    return json.loads(conf.get_json("transport/unicast/lowlatency")) is True


def configured_endpoints(conf: zenoh.Config, which: str = "connect") -> list[str]:
    """The ``connect`` (or ``listen``) endpoints a configuration uses in its mode.

    Zenoh accepts a list or a per-mode table (``{peer: [...], client: [...]}``); for a table
    the entry of :func:`configured_mode` is returned.

    Parameters
    ----------
    conf : zenoh.Config
        The configuration, as built by :func:`make_config`.
    which : {"connect", "listen"}, default "connect"
        Which endpoints.
    """
    if which not in ("connect", "listen"):
        raise ValueError(f"which: got {which!r}, expected 'connect' or 'listen'")
    endpoints = json.loads(conf.get_json(f"{which}/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(configured_mode(conf), [])
    return [str(e) for e in endpoints] if isinstance(endpoints, list) else []
