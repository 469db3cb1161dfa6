"""Logging of the project's commands: Python's log and Zenoh's own, set up in one place.

``wmr-controller``, ``wmr-controller --ros2``, ``wmr-health`` and ``wmr-cosim`` call
:func:`configure_logging`: Python's log goes to stderr, one line per event, at the
``--log-level`` given (any case). The commands that open Zenoh sessions for long also call
:func:`start_zenoh_log`: Zenoh's log (Rust, ``tracing``) follows ``RUST_LOG``, else the level
given, and Zenoh writes it to stdout. Zenoh colours its lines with ANSI escapes unless
``NO_COLOR`` is set; journald and log files are not terminals, so the colour is kept only when
stdout is one.
"""

from __future__ import annotations

import logging
import os
import sys

__all__ = ["FORMAT", "configure_logging", "start_zenoh_log"]

#: One line per event: ``2026-12-21 08:06:45,676 INFO controller_service: wmr-controller ready ...``.
FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str) -> None:
    """One log line per event on stderr, at ``level`` (``"info"`` or ``"INFO"``: any case).

    Raises
    ------
    ValueError
        If ``level`` is not a level Python's logging knows.
    """
    logging.basicConfig(stream=sys.stderr, level=level.upper(), format=FORMAT)


def start_zenoh_log(default: str = "error", *, when_asked: bool = False) -> None:
    """Start Zenoh's log (once per process): ``RUST_LOG``'s directives, else ``default``.

    Parameters
    ----------
    default : str, default "error"
        Zenoh's level when ``RUST_LOG`` is not set.
    when_asked : bool, default False
        Start it only when ``RUST_LOG`` is set: for a command whose stdout carries its output,
        since Zenoh writes its log there.
    """
    if when_asked and not os.environ.get("RUST_LOG"):
        return
    import zenoh

    if "NO_COLOR" in os.environ or (sys.stdout is not None and sys.stdout.isatty()):
        zenoh.init_log_from_env_or(default)
        return
    # Zenoh's logger reads NO_COLOR when it starts; the variable is not left to child processes.
    os.environ["NO_COLOR"] = "1"
    try:
        zenoh.init_log_from_env_or(default)
    finally:
        del os.environ["NO_COLOR"]
