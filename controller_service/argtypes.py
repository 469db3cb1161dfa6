"""Command-line argument types: argparse ``type=`` callables shared by every command.

``wmr-cosim``, ``wmr-controller``, ``wmr-controller --ros2`` and ``wmr-health`` take the same
kinds of values (seconds, ids, files, priorities, CPU lists, log levels); each kind is checked
here, once, with one wording of its error (argparse prefixes the option)::

    wmr-controller: error: argument --idle-timeout: got '0', expected a number of seconds > 0
"""

from __future__ import annotations

import argparse
import math
import os
import stat
import sys
from collections.abc import Callable

__all__ = [
    "positive_number", "seconds", "non_negative_int", "positive_int", "int_in_range", "existing_folder",
    "existing_file", "unreadable", "MISSING", "NOT_A_FILE", "service_id", "cpu_list", "LOG_LEVELS", "log_level",
    "LIVE_HOST", "LIVE_PORT", "LIVE_ADDRESS_EXPECTED", "host_port", "DeprecatedOption", "add_deprecated_alias",
]

#: The log levels a command accepts (``--log-level``, any case).
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def _refuse(text: str, expected: str) -> argparse.ArgumentTypeError:
    return argparse.ArgumentTypeError(f"got {text!r}, expected {expected}")


def _finite_above_zero(text: str, expected: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _refuse(text, expected) from None
    if not (math.isfinite(value) and value > 0):
        raise _refuse(text, expected)
    return value


def positive_number(text: str) -> float:
    """A finite number > 0."""
    return _finite_above_zero(text, "a number > 0")


def seconds(text: str) -> float:
    """A duration: a finite number of seconds > 0."""
    return _finite_above_zero(text, "a number of seconds > 0")


def int_in_range(low: int, high: int | None = None) -> Callable[[str], int]:
    """An integer in ``low..high`` (``high`` None: no upper bound)."""
    expected = f"an integer in {low}..{high}" if high is not None else f"an integer >= {low}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise _refuse(text, expected) from None
        if value < low or (high is not None and value > high):
            raise _refuse(text, expected)
        return value

    parse.__name__ = f"integer {low}..{'' if high is None else high}"
    return parse


#: An integer >= 0 (a seed, a count).
non_negative_int = int_in_range(0)
#: An integer >= 1 (a number of workers).
positive_int = int_in_range(1)


def existing_folder(text: str) -> str:
    """A path to an existing folder."""
    if not os.path.isdir(text):
        raise _refuse(text, "an existing folder")
    return text


#: What :func:`unreadable` says of a path where there is no file, and of one that is not a regular file.
MISSING, NOT_A_FILE = "No such file or directory", "not a regular file"


def unreadable(path: str | os.PathLike) -> str | None:
    """Why this process cannot read the file ``path``, or None when it can.

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    str or None
        :data:`MISSING`, :data:`NOT_A_FILE`, or the system's reason (``"Permission denied"``:
        the file, or a folder on the way that this user may not enter); None for a regular file
        this process can open.
    """
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return MISSING
    except OSError as exc:
        return exc.strerror or str(exc)
    if not stat.S_ISREG(mode):
        return NOT_A_FILE
    try:
        with open(path, "rb"):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)


def existing_file(text: str) -> str:
    """A path to an existing, readable file (an unreadable one is named with the reason)."""
    reason = unreadable(text)
    if reason in (MISSING, NOT_A_FILE):
        raise _refuse(text, "an existing file")
    if reason is not None:
        raise argparse.ArgumentTypeError(f"{text}: cannot read: {reason}")
    return text


def service_id(text: str) -> str:
    """A service id: letters, digits, ``-``, ``_`` and ``.`` (a key expression chunk)."""
    from .protocol import is_service_id

    if not is_service_id(text):
        raise _refuse(text, "a service id (letters, digits, '-', '_', '.')")
    return text


def cpu_list(text: str) -> tuple[int, ...]:
    """A CPU list in taskset's ``-c`` syntax (``1``, ``0-1``, ``0,2``) of CPUs this machine has."""
    from .realtime import RealtimeError, parse_cpu_list

    try:
        return parse_cpu_list(text)
    except RealtimeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def log_level(text: str) -> str:
    """A log level in any case (``info``, ``INFO``), returned in upper case."""
    level = text.upper()
    if level not in LOG_LEVELS:
        raise _refuse(text, "one of " + ", ".join(LOG_LEVELS) + " (any case)")
    return level


#: Where ``--live`` listens when given bare: loopback, and the Foxglove app's default port.
LIVE_HOST, LIVE_PORT = "127.0.0.1", 8765
#: What ``--live`` expects, in every error about its value.
LIVE_ADDRESS_EXPECTED = "[HOST:]PORT with PORT in 1..65535"


def host_port(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8765``, ``127.0.0.1:8765``, ``[::1]:8765``) as ``(host, port)``; HOST defaults to loopback."""
    host, colon, port_text = text.rpartition(":")
    bracketed = host.startswith("[") and host.endswith("]")   # an IPv6 literal: [::1]
    if bracketed:
        host = host[1:-1]
    bad_host = colon and (not host or any(c.isspace() or c in "[]/" for c in host) or (":" in host and not bracketed))
    if bad_host or not (port_text.isascii() and port_text.isdigit()) or not 1 <= int(port_text) <= 65535:
        raise _refuse(text, LIVE_ADDRESS_EXPECTED)
    return (host if colon else LIVE_HOST), int(port_text)


class DeprecatedOption(argparse.Action):
    """An old spelling of an option: still works, says once that it is deprecated, hidden from ``--help``.

    Made by :func:`add_deprecated_alias`; stores into the new option's ``dest``.
    """

    def __init__(self, option_strings, dest, *, replacement: str, flag_value=None, **kwargs) -> None:
        self.replacement = replacement
        self.flag_value = flag_value
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{parser.prog}: {option_string} is deprecated and will be removed in the next release; "
              f"use {self.replacement}", file=sys.stderr)
        setattr(namespace, self.dest, self.flag_value if self.nargs == 0 else values)


def add_deprecated_alias(container, old: str, new: argparse.Action) -> argparse.Action:
    """Add ``old`` as a deprecated spelling of the option ``new`` (same type, choices and destination)."""
    flag = new.nargs == 0
    return container.add_argument(
        old, dest=new.dest, action=DeprecatedOption, replacement=new.option_strings[0],
        flag_value=(new.const if new.const is not None else True) if flag else None, nargs=0 if flag else None,
        type=None if flag else new.type, choices=None if flag else new.choices, default=argparse.SUPPRESS,
        help=argparse.SUPPRESS)
