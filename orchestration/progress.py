"""The progress line of long commands (``reproduce``, ``sweep``), on stderr.

On a terminal one line is redrawn in place, at most four times a second; in a log (CI, a file)
a new line is written each time another tenth of the work is done, so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import Any

__all__ = ["ProgressLine"]


class ProgressLine:
    """Decides when to draw, and draws, one progress line.

    Parameters
    ----------
    total : float
        The amount of work (steps, runs) at 100 %.
    done : float
        Work already done when the display starts (a resumed sweep).
    stream : file, optional
        Where to write (default stderr).
    """

    def __init__(self, total: float, done: float = 0, stream: Any = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.total = total
        self.start = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_draw = 0.0
        self._last_decile = self._decile(done)

    def _decile(self, done: float) -> int:
        return int(10 * done / self.total) if self.total else 10

    def due(self, done: float) -> bool:
        """Whether a line should be drawn now for ``done`` units of work."""
        if self.tty:
            now = time.perf_counter()
            if now - self._last_draw < 0.25 and done < self.total:
                return False
            self._last_draw = now
            return True
        decile = self._decile(done)
        if decile == self._last_decile:
            return False
        self._last_decile = decile
        return True

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def write(self, line: str) -> None:
        self.stream.write(f"\r{line}   " if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the redrawn line on a terminal."""
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
