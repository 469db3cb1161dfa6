"""controller_service/logs.py: the level in any case; Zenoh's log without colour off a terminal, with it on one."""

from __future__ import annotations

import os
import pty
import re
import subprocess
import sys

ANSI = "\x1b["
#: Zenoh's warning at every peer's start (docs/deployment.md §5): a Zenoh line that always comes.
GOSSIP = "Gossip is disabled: cannot de-duplicate data traversing region gateways"


def test_the_level_is_taken_in_any_case():
    code = ("from controller_service.logs import configure_logging; import logging; configure_logging('debug'); "
            "logging.getLogger('wmr').debug('seen')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert re.fullmatch(r"\d{4}-\d\d-\d\d [\d:,]+ DEBUG wmr: seen\n", result.stderr), result.stderr


def _service(stdout: int) -> subprocess.Popen:
    """``wmr-controller --log-level info`` that stops at once (stdin at EOF) after its ready line."""
    command = [sys.executable, "-m", "controller_service", "--log-level", "info", "--listen", "tcp/127.0.0.1:0",
               "--exit-on-stdin-eof"]
    env = {key: value for key, value in os.environ.items() if key != "NO_COLOR"}
    return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=stdout, stderr=subprocess.PIPE,
                            env={**env, "RUST_LOG": "warn"}, text=True)


def test_zenohs_log_has_no_colour_when_stdout_is_not_a_terminal():
    service = _service(subprocess.PIPE)
    stdout, stderr = service.communicate(timeout=60)
    assert service.returncode == 0, stderr
    assert "INFO controller_service: wmr-controller ready" in stderr   # --log-level info was taken
    assert GOSSIP in stdout, stdout   # Zenoh's log is there ...
    assert ANSI not in stdout + stderr, repr(stdout)   # ... without escapes


def test_zenohs_log_keeps_its_colour_on_a_terminal():
    leader, follower = pty.openpty()
    try:
        service = _service(follower)
        os.close(follower)
        _, stderr = service.communicate(timeout=60)
        chunks = []
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:   # EIO: the terminal's other side is closed and drained
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(leader)
    terminal = b"".join(chunks).decode(errors="replace")
    assert service.returncode == 0, stderr
    assert GOSSIP in terminal and ANSI in terminal, repr(terminal)
