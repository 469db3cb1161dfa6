"""The controller service as a subprocess on a free loopback port (tests, benchmarks, one-machine runs)."""

from __future__ import annotations

import collections
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from controller_service.laws import is_builtin
from controller_service.protocol import ServiceKeys

from .base import ControllerTimeout, LinkError

__all__ = ["EmbeddedPool", "EmbeddedService", "free_loopback_port", "law_service_arguments"]


def law_service_arguments(kind: str, folder: str | os.PathLike) -> list[str]:
    """``wmr-controller`` options that allow a scenario's own law: none for a built-in one.

    A run's embedded service serves the law its scenario names, imported from the scenario's
    ``folder`` (``--allow-law KIND --law-path FOLDER``), and nothing else.
    """
    if is_builtin(kind):
        return []
    return ["--allow-law", kind, "--law-path", os.path.abspath(folder)]


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the caller binds it soon)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class EmbeddedService:
    """Start ``python -m controller_service`` as a subprocess on a free loopback TCP port.

    :meth:`start` returns once the service's liveliness token is visible. Its log (stdout and
    stderr) is kept in :attr:`log_lines`. Connect with ``make_config(mode="peer", connect=[endpoint])``.

    Parameters
    ----------
    service_id : str, optional
        Service id (the pool); default ``embedded-`` and 8 random hex digits.
    instance_id : str, optional
        The instance's id; default the service's own choice.
    pool_key : path, optional
        The pool key file (``--pool-key``); default none (``--no-pool-key``): an embedded
        service is a pool of one, its sessions have nowhere to move.
    python : str
        Interpreter to run the service with.
    extra_args : sequence of str
        More command-line options for the service; without ``--rt-priority`` among them the
        service runs at the normal scheduler (``--rt-priority 0``).
    ready_timeout : float, default 20.0
        Seconds to wait for the service to be ready.
    """

    def __init__(self, *, service_id: str | None = None, instance_id: str | None = None,
                 pool_key: str | os.PathLike | None = None, python: str = sys.executable,
                 extra_args: Sequence[str] = (), ready_timeout: float = 20.0) -> None:
        self.service_id = service_id or f"embedded-{secrets.token_hex(4)}"
        self.instance_id = instance_id
        self.pool_key = pool_key
        self.python = python
        self.extra_args = tuple(extra_args)
        self.ready_timeout = ready_timeout
        self.endpoint = ""
        self.process: subprocess.Popen | None = None
        self.log_lines: collections.deque[str] = collections.deque(maxlen=20_000)
        self._ready = threading.Event()
        self._reader: threading.Thread | None = None

    @property
    def pid(self) -> int:
        if self.process is None:
            raise LinkError("the service is not started")
        return self.process.pid

    def output(self) -> str:
        """The service's log so far."""
        return "\n".join(self.log_lines)

    def _read_output(self, stream) -> None:
        for line in stream:
            line = line.rstrip("\n")
            self.log_lines.append(line)
            if "wmr-controller ready" in line:
                if self.instance_id is None and (found := re.search(r" instance=(\S+)", line)):
                    self.instance_id = found.group(1)
                self._ready.set()
        stream.close()

    def _spawn(self) -> bool:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        # --exit-on-stdin-eof: the pipe closes when this process dies, however it dies, so an
        # embedded service never outlives the run that started it.
        command = [self.python, "-m", "controller_service", "--service-id", self.service_id, "--listen", self.endpoint,
                   "--exit-on-stdin-eof",
                   *(("--pool-key", os.fspath(self.pool_key)) if self.pool_key is not None else ("--no-pool-key",)),
                   *(("--instance-id", self.instance_id) if self.instance_id is not None else ()),
                   # the normal scheduler unless asked (a lockstep run's service needs no privilege)
                   *(() if "--rt-priority" in self.extra_args else ("--rt-priority", "0")), *self.extra_args]
        self._ready.clear()
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True, bufsize=1,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._reader = threading.Thread(target=self._read_output, args=(self.process.stdout,),
                                        name=f"service-log-{self.service_id}", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + self.ready_timeout
        while not self._ready.wait(0.05):
            if self.process.poll() is not None:
                self._reader.join(timeout=1.0)
                return False
            if time.monotonic() > deadline:
                self.stop()
                raise ControllerTimeout(f"the controller service did not get ready within {self.ready_timeout:g} s:\n"
                                        + self.output(), code="timeout")
        return True

    def _wait_for_token(self, deadline: float) -> None:
        import zenoh

        from controller_service.zenoh_config import make_config

        alive = ServiceKeys(self.service_id).instance(self.instance_id).alive
        with zenoh.open(make_config(mode="client", connect=[self.endpoint])) as probe:
            while time.monotonic() < deadline:
                if any(reply.ok is not None for reply in probe.liveliness().get(alive, timeout=1.0)):
                    return
                time.sleep(0.05)
        self.stop()
        raise ControllerTimeout(f"no liveliness token on {alive} within {self.ready_timeout:g} s", code="timeout")

    def start(self) -> "EmbeddedService":
        """Start the service and wait for its liveliness token.

        Raises
        ------
        LinkError
            If the service exits before it is ready (its log is in the message).
        ControllerTimeout
            If it is not ready within ``ready_timeout``.
        """
        if self.process is not None and self.process.poll() is None:
            return self
        deadline = time.monotonic() + self.ready_timeout
        for _attempt in range(3):   # the free port may be taken between probing and binding
            if self._spawn():
                self._wait_for_token(deadline)
                return self
        raise LinkError(f"the controller service exited with {self.process.returncode}:\n{self.output()}",
                        code="service_failed")

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM, wait up to ``timeout``, SIGKILL if needed; returns the exit code."""
        process = self.process
        if process is None:
            raise LinkError("the service was never started")
        if process.poll() is None:
            try:
                process.send_signal(signal.SIGCONT)   # a stopped process cannot act on SIGTERM
                process.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if process.stdin is not None:
            process.stdin.close()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        return process.returncode

    def __enter__(self) -> "EmbeddedService":
        return self.start()

    def __exit__(self, *exc_info: Any) -> None:
        if self.process is not None:
            self.stop()


class EmbeddedPool:
    """``count`` instances of one pool as subprocesses on loopback (tests, benchmarks, trying failover).

    The instances share ``pool_key`` and are ``i0``, ``i1``, …; each after the first connects
    to the first, so that their notices reach each other (docs/reliability.md). A run reaches
    the pool with ``--service-id``:attr:`service_id` and :meth:`connect_args`.

    Parameters
    ----------
    service_id : str
        The pool's id.
    pool_key : path
        The pool key file shared by the instances.
    count : int, default 2
        How many instances.
    extra_args : sequence of str
        More ``wmr-controller`` options for every instance (:class:`EmbeddedService`).
    """

    def __init__(self, service_id: str, pool_key: str | os.PathLike, count: int = 2,
                 extra_args: Sequence[str] = ()) -> None:
        if count < 1:
            raise ValueError(f"a pool has at least one instance, not {count}")
        self.service_id = service_id
        self.instances: list[EmbeddedService] = []
        try:
            for index in range(count):
                connect = ("--connect", self.instances[0].endpoint) if self.instances else ()
                self.instances.append(EmbeddedService(service_id=service_id, pool_key=pool_key,
                                                      instance_id=f"i{index}",
                                                      extra_args=(*connect, *extra_args)).start())
        except BaseException:
            self.stop()
            raise

    @property
    def endpoints(self) -> list[str]:
        return [instance.endpoint for instance in self.instances]

    def connect_args(self) -> list[str]:
        """``--connect ENDPOINT`` for every instance: a run's options to reach each of them."""
        return [arg for endpoint in self.endpoints for arg in ("--connect", endpoint)]

    def sessions_taken(self) -> list[tuple[str, EmbeddedService]]:
        """``(time stamp, instance)`` of each session an instance's log says it opened or resumed."""
        return [(line[:23], instance) for instance in self.instances for line in list(instance.log_lines)
                if "session opened" in line or "session resumed" in line]

    def serving_now(self) -> EmbeddedService | None:
        """The instance that opened or resumed a session last (by its log's time stamps), or None:
        the one serving a single run, also after a move."""
        taken = self.sessions_taken()
        return max(taken, key=lambda event: event[0])[1] if taken else None

    def log(self) -> str:
        """Every instance's log so far, each under its id."""
        return "\n\n".join(f"[{i.instance_id}]\n{i.output()}" for i in self.instances)

    def continue_all(self) -> None:
        """SIGCONT every instance (a SIGSTOP must not outlive its test)."""
        for instance in self.instances:
            if instance.process is not None and instance.process.poll() is None:
                try:
                    os.kill(instance.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass

    def stop(self) -> None:
        """Stop every instance still running."""
        for instance in self.instances:
            if instance.process is not None and instance.process.poll() is None:
                instance.stop()

    def __enter__(self) -> "EmbeddedPool":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.stop()
