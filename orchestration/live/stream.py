"""The run's side of the live stream: a server process, fed decimated states without waiting.

The loop never waits for the stream. A sampled state (the step's raw values as the recorder
packed them, plus the deadline-miss and stale-command counts so far) goes to the server
process in one ``write`` of a few hundred bytes on a non-blocking pipe: below ``PIPE_BUF``, so
it goes whole or not at all, and when the pipe is full the state is dropped and counted. The
server process reads the pipe at once into a bounded queue that drops its oldest state
when full (counted there), and does everything else (deriving the errors, encoding, the
WebSocket server) on its own, off this process and its GIL.

Which steps are sampled (``--live-rate HZ``): in real time every ``round(1 / (HZ·h))``-th step;
in lockstep, which runs as fast as the controller answers, the step due when ``1/HZ`` s of
wall-clock time have passed, the stride re-estimated from the measured speed at each sample.
The steps in between are not streamed (they are in timeseries.csv and run.mcap).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import select
import struct
import subprocess
import sys
import time
from typing import TYPE_CHECKING, Any

from controller_service.scenario_tables import ScenarioError

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = ["LiveStream", "LiveError", "DEFAULT_RATE_HZ", "RECORD", "SAMPLE", "is_loopback"]

#: States per second of the stream by default.
DEFAULT_RATE_HZ = 50.0

#: A record on the pipe: kind (``S`` a state, ``J`` a JSON document, ``E`` the end), payload length.
RECORD = struct.Struct("<cI")
#: A state's payload before its raw row: step k, deadline misses so far, stale commands so far.
SAMPLE = struct.Struct("<QII")

#: How long to wait for the server process: to bind its port, to write a control record, to finish.
READY_TIMEOUT_S, CONTROL_TIMEOUT_S, END_TIMEOUT_S = 60.0, 2.0, 10.0


class LiveError(ScenarioError):
    """The live stream cannot start (``--live: ...``): a port in use, a host that cannot be bound.

    A :class:`ScenarioError`, so the command line exits 2 on it before anything runs.
    """

    def __init__(self, message: str) -> None:
        self.source, self.key = "--live", "--live"
        ValueError.__init__(self, f"--live: {message}")


def is_loopback(host: str) -> bool:
    """True when ``host`` is a loopback name or address (``localhost``, 127.0.0.0/8, ``::1``)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveStream:
    """A Foxglove WebSocket server process for one run or one sweep, and the pipe that feeds it.

    Construction starts the process and returns once its port is bound.

    Parameters
    ----------
    host, port : str, int
        Where the server listens (port 0: any free port; :attr:`port` says which).
    kind : {"run", "sweep"}
        Which channels it advertises (``orchestration.live.channels``).
    rate_hz : float
        States per second of wall-clock time at most (a run).
    name : str
        The server's name in its ``serverInfo``.
    scenario : Scenario, optional
        A run's scenario: its step, geometry and mode, for deriving each state's rows.

    Raises
    ------
    LiveError
        If the server cannot listen there (the port is in use, the address is not this
        machine's) or its process does not start.
    """

    def __init__(self, host: str, port: int, *, kind: str = "run", rate_hz: float = DEFAULT_RATE_HZ,
                 name: str = "wmr-cosim", scenario: "Scenario | None" = None) -> None:
        if kind not in ("run", "sweep"):
            raise ValueError(f"kind: got {kind!r}, expected 'run' or 'sweep'")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: got {rate_hz!r}, expected a number > 0")
        self.host, self.rate_hz, self.kind = host, float(rate_hz), kind
        parameters: dict[str, Any] = {"name": name}
        self._sample_size = self._stride = 0
        if scenario is not None:
            from ..recorders.derive import DeriveParameters

            # no L2 columns: the stream carries none, and a sample's integrals would be wrong anyway
            derive = dataclasses.replace(DeriveParameters.for_scenario(scenario, realtime=scenario.mode == "realtime"),
                                         l2=False)
            parameters["derive"] = derive.to_json()
            self._sample_size = SAMPLE.size + 8 * derive.raw_width
            self._stride = max(1, round(1.0 / (self.rate_hz * scenario.step))) if scenario.mode == "realtime" else 0
        self._interval_ns = round(1e9 / self.rate_hz)
        self.offered = self.dropped_full = 0
        self.problem: str | None = None
        self._summary: dict | None = None
        self._last: tuple[int, int] | None = None
        #: the next step to sample (a run's recorder compares every step with it), the last one offered
        self.next_k, self.last_k = 0, -1
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "orchestration.live._server", host, str(port), kind, json.dumps(parameters)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._fd = self._proc.stdin.fileno()
        answer = self._answer(READY_TIMEOUT_S)
        if "ready" not in answer:
            self._proc.kill()
            self._proc.wait()
            where = f"{host}:{port}"
            raise LiveError(f"cannot listen on {where}: {answer.get('error', 'the server process did not start')}"
                            + ("; is another --live run or a Foxglove bridge using that port? pick another with "
                               "--live HOST:PORT" if "in use" in answer.get("error", "") else ""))
        self.port = int(answer["ready"])
        os.set_blocking(self._fd, False)

    @property
    def pid(self) -> int:
        """The server process's pid."""
        return self._proc.pid

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the server (IPv6 hosts in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def _answer(self, timeout: float) -> dict:
        """The server process's next JSON line on its stdout (``{}`` if none came in time)."""
        stdout = self._proc.stdout
        ready, _, _ = select.select([stdout], [], [], timeout)
        line = stdout.readline() if ready else b""
        try:
            return json.loads(line) if line else {}
        except ValueError:
            return {}

    # -- the loop's side -------------------------------------------------------------------

    def offer(self, k: int, raw: bytes | bytearray, timing) -> None:
        """Hand step k's raw values to the server if the pipe has room (else count it dropped); never waits.

        ``timing`` is the run's ``TimingStats`` (its deadline-miss and stale-command counts).
        """
        self.offered += 1
        self.last_k = k
        try:
            os.write(self._fd, RECORD.pack(b"S", self._sample_size)
                     + SAMPLE.pack(k, timing.deadline_misses, timing.stale_commands) + raw)
        except BlockingIOError:
            self.dropped_full += 1
        except OSError as exc:   # the server process is gone: the run goes on without a stream
            self._lose(f"the server process is gone ({exc.strerror or exc})")
            return
        stride = self._stride
        if stride:
            self.next_k = (k // stride + 1) * stride
            return
        now = time.perf_counter_ns()
        last, self._last = self._last, (k, now)
        if last is not None:
            elapsed = now - last[1]
            if elapsed >= self._interval_ns // 2:   # lockstep: the steps that take one interval at this speed
                stride = (k - last[0]) * self._interval_ns // elapsed
            else:   # too soon to tell the speed (a block's rows are offered within µs): twice as far
                stride = 2 * (k - last[0])
        self.next_k = k + max(1, stride)

    def _lose(self, why: str) -> None:
        self.problem = self.problem or why
        self.next_k = sys.maxsize

    # -- control records (outside the loop) ------------------------------------------------

    def _control(self, kind: bytes, document: dict | None = None) -> None:
        """Write one control record whole, waiting at most ``CONTROL_TIMEOUT_S`` for room in the pipe."""
        if self.problem is not None:
            return
        payload = json.dumps(document, default=str).encode("utf-8") if document is not None else b""
        data = memoryview(RECORD.pack(kind, len(payload)) + payload)
        deadline = time.monotonic() + CONTROL_TIMEOUT_S
        while data:
            remaining = deadline - time.monotonic()
            if remaining <= 0:   # a record cut short would garble the rest: stop feeding instead
                self._lose("the server process stopped reading")
                return
            select.select([], [self._fd], [], remaining)
            try:
                data = data[os.write(self._fd, data):]
            except BlockingIOError:
                continue
            except OSError as exc:
                self._lose(f"the server process is gone ({exc.strerror or exc})")
                return

    def publish(self, topic: str, message: dict) -> None:
        """Publish a JSON message on one of the stream's JSON channels (the newest is replayed to new subscribers)."""
        self._control(b"J", {"op": "json", "topic": topic, "message": message})

    def begin_run(self, base: dict, scenario_toml: str, n_steps: int) -> None:
        """A run starts: its metadata (metrics.json as it is now, the resolved scenario) and status."""
        self._control(b"J", {"op": "metadata", "metrics": {**base, "status": "running", "steps": 0},
                             "scenario": scenario_toml})
        self._control(b"J", {"op": "status", "status": "running", "message": "", "steps": n_steps,
                             **{key: base.get(key) for key in ("scenario", "controller", "mode", "link")}})

    def end_run(self, document: dict, scenario_toml: str) -> dict:
        """The run ended: its final metrics and status go out, then the server stops; returns :meth:`close`'s summary."""
        self._control(b"J", {"op": "metadata", "metrics": document, "scenario": scenario_toml})
        self._control(b"J", {"op": "status", "status": document["status"], "message": document.get("message", ""),
                             "steps_done": document.get("steps")})
        return self.close()

    def close(self) -> dict:
        """Stop the server (its last messages are sent first); metrics.json's ``live`` block.

        Returns
        -------
        dict
            ``url``, ``rate_hz``, ``states_offered`` (handed to the pipe or dropped there),
            ``dropped_pipe_full``, and from the server process ``states_received``,
            ``states_published`` (sent to a subscriber of a state's topic or of the timing),
            ``dropped_oldest`` (its
            queue), ``clients`` (distinct clients that subscribed), ``subscriptions``,
            ``clients_cut_off`` (a client that did not close when the server stopped),
            ``cpu_s`` (the server process's CPU time while it served, s); and
            ``problem``: null, or what went wrong with the stream (the run went on).
        """
        if self._summary is not None:
            return self._summary
        self._control(b"E")
        server = self._answer(END_TIMEOUT_S) if self.problem is None else {}
        try:
            self._proc.stdin.close()
        except OSError:   # a server that died left the pipe broken; nothing more to say to it
            pass
        try:
            self._proc.wait(timeout=END_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
            self.problem = self.problem or f"the server process did not stop within {END_TIMEOUT_S:g} s (killed)"
        if not server and self.problem is None:
            self.problem = f"the server process ended with status {self._proc.returncode} before reporting"
        self._proc.stdout.close()
        self._summary = {"url": self.url, "rate_hz": self.rate_hz, "states_offered": self.offered,
                         "dropped_pipe_full": self.dropped_full,
                         **{key: server.get(key) for key in ("states_received", "states_published", "dropped_oldest",
                                                             "clients", "subscriptions", "clients_cut_off", "cpu_s")},
                         "problem": self.problem}
        return self._summary

    def __enter__(self) -> "LiveStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
