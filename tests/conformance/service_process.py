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


def write_pool_key(path: str) -> str:
    """A pool key file (64 hex digits, mode 0600) at ``path``; returns ``path``."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    return path


class ServiceProcess:
    """``python -m controller_service`` on a free loopback port; its log is kept in :attr:`lines`.

    Parameters
    ----------
    *extra_args : str
        More ``wmr-controller`` options.
    service_id : str, optional
        The pool (default: a fresh one, ``conformance-`` and 8 hex digits).
    instance_id : str, optional
        The instance's id (default: the service's own choice, read from its ready line).
    pool_key : path, optional
        The pool key file (``--pool-key``); default ``--no-pool-key``.
    """

    def __init__(self, *extra_args: str, service_id: str | None = None, instance_id: str | None = None,
                 pool_key: str | None = None) -> None:
        self.service_id = service_id or f"conformance-{secrets.token_hex(4)}"
        self.instance_id = instance_id
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            self.endpoint = f"tcp/127.0.0.1:{probe.getsockname()[1]}"
        self.lines: list[str] = []
        keys = ["--pool-key", pool_key] if pool_key is not None else ["--no-pool-key"]
        named = ["--instance-id", instance_id] if instance_id is not None else []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "controller_service", "--service-id", self.service_id, "--listen", self.endpoint,
             "--exit-on-stdin-eof", *keys, *named, *extra_args],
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
                self.instance_id = self.instance_id or line.split(" instance=", 1)[1].split()[0]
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
