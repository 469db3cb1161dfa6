"""The life of a long-running command: serve until SIGINT or SIGTERM, or until standard input closes.

``wmr-controller`` and ``wmr-controller --ros2`` both run this way::

    with Lifetime("wmr-controller", exit_on_stdin_eof=args.exit_on_stdin_eof) as lifetime:
        ...            # start serving
        lifetime.wait()
        ...            # stop serving

``exit_on_stdin_eof`` is how a parent ties a child's life to its own: a service embedded by a
run reads its stdin pipe, which closes when the run's process dies, even by SIGKILL.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

__all__ = ["Lifetime"]

log = logging.getLogger("controller_service.daemon")

#: How often the main thread wakes while it waits: it must stay responsive to signals.
WAKE_PERIOD = 0.2


class Lifetime:
    """Stop on SIGINT or SIGTERM (and, with ``exit_on_stdin_eof``, when stdin closes).

    Parameters
    ----------
    name : str
        The command, for the log lines.
    exit_on_stdin_eof : bool, default False
        Also stop when standard input closes (the parent process is gone).

    Notes
    -----
    The signal handlers are installed on ``__enter__`` (main thread only) and the previous ones
    put back on ``__exit__``.
    """

    def __init__(self, name: str, *, exit_on_stdin_eof: bool = False) -> None:
        self.name = name
        self.exit_on_stdin_eof = exit_on_stdin_eof
        self.stop = threading.Event()
        #: the real-time privileges :meth:`open_session` took (None before)
        self.privileges = None
        self._previous: dict[int, Any] = {}

    def _on_signal(self, signum: int, _frame: Any) -> None:
        log.info("%s: received %s, shutting down", self.name, signal.Signals(signum).name)
        self.stop.set()

    def _watch_stdin(self) -> None:
        # os.read, not sys.stdin.buffer: a daemon thread blocked inside the buffered reader holds
        # its lock, and interpreter shutdown after SIGTERM would then abort on it.
        try:
            fd = sys.stdin.fileno()
            while os.read(fd, 4096):
                pass
        except (OSError, ValueError):
            pass   # a closed, broken or missing stdin means the same: the parent is gone
        log.info("%s: standard input closed (the parent process is gone), shutting down", self.name)
        self.stop.set()

    def __enter__(self) -> "Lifetime":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._on_signal)
        if self.exit_on_stdin_eof:
            threading.Thread(target=self._watch_stdin, name="stdin-watch", daemon=True).start()
        return self

    def open_session(self, conf, settings) -> "zenoh.Session | None":
        """Take the command's real-time privileges, then open its Zenoh session; None (logged) if it cannot open.

        The privileges come first so that Zenoh's threads inherit them; the caller applies them
        again (``self.privileges.apply()``) once its own threads exist.
        """
        import zenoh

        from .logs import start_zenoh_log
        from .realtime import RealtimePrivileges

        start_zenoh_log()
        self.privileges = RealtimePrivileges(settings, who=self.name, hold_gc=False).apply()
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            log.error("%s: cannot open the Zenoh session (check --listen/--connect/--zenoh-config): %s",
                      self.name, exc)
            return None

    def wait(self) -> None:
        """Block until a stop is asked for."""
        while not self.stop.wait(WAKE_PERIOD):
            pass

    def __exit__(self, *exc_info) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        if self.privileges is not None:   # the command was called as a function: its caller's threads get theirs back
            self.privileges.release()
            self.privileges = None
