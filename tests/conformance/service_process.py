"""The controller service as a subprocess, for the conformance suite (stdlib only)."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import threading

#: The idle timeout the suite's service runs with (``--idle-timeout``), short so §4.6 is testable.
IDLE_TIMEOUT = 2.0


class ServiceProcess:
    """``python -m controller_service`` on a free loopback port; its log is kept in :attr:`lines`."""

    def __init__(self, *extra_args: str) -> None:
        self.service_id = f"conformance-{secrets.token_hex(4)}"
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            self.endpoint = f"tcp/127.0.0.1:{probe.getsockname()[1]}"
        self.lines: list[str] = []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "controller_service", "--service-id", self.service_id, "--listen", self.endpoint,
             "--exit-on-stdin-eof", *extra_args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(30):
            self.stop()
            raise RuntimeError("the service did not get ready:\n" + self.log())

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            if "wmr-controller ready" in line:
                self._ready.set()

    def log(self) -> str:
        return "\n".join(self.lines)

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode
