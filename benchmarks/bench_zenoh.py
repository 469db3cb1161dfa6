"""Benchmark of the controller service over Zenoh on this machine (loopback only).

Measured in one run, so the figures are comparable:

* ``pingpong_rtt_us``: a bare Zenoh ping-pong of 140-byte payloads (a sealed record's size,
  docs/protocol.md §5.4) between this process and an
  echo process (``python -m benchmarks.bench_zenoh --echo ENDPOINT``), with the same QoS and
  handler mode as the data plane: the floor any lockstep round trip sits on;
  ``pingpong_direct_rtt_us`` the same with the echo's callback on the Zenoh receive thread;
* ``querier_rtt_us``: the same exchange as a declared querier's ``get`` answered by a
  queryable (the alternative to publisher/subscriber the data plane did not take);
* ``lockstep_rtt_us`` / ``lockstep_steps_per_s``: lockstep round trips through
  :class:`orchestration.links.ZenohLink` and the service (HC law, 112-byte records sealed into
  140 bytes both ways),
  and their ratio to the ping-pong, measured in interleaved rounds (:func:`round_trips`;
  every figure measured in rounds is their median, its rounds under ``KEY_rounds``);
* ``realtime_miss_rate`` / ``realtime_p99_period_error_us``: a real-time session at 1 kHz
  (30 s, 2 s with ``quick``) fed by a 1 kHz publisher, beside ``pacing_floor_p99_us``, a bare
  1 kHz absolute-deadline loop in this process (the machine's jitter floor);
* ``sessions_scaling``: aggregate lockstep steps/s of 1, 2, 4 and 8 concurrent sessions
  (one thread each, one shared Zenoh session) on one service, in rounds, and
  ``sessions_4_vs_1`` the per-round ratio of 4 sessions to 1;
* ``lowlatency_*``: the ping-pong and the lockstep step again with both ends on Zenoh's
  low-latency transport (``--low-latency``), informational.

``python benchmarks/bench_zenoh.py [--quick] [--json FILE]`` prints the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Callable, Iterator

if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import zenoh

from controller_service.protocol import SEALED_COMMAND_SIZE, SEALED_MEASUREMENT_SIZE, session_tag
from controller_service.robot import RobotGeometry
from controller_service.pacing import Ticker
from controller_service.zenoh_config import make_config
from orchestration.links import EmbeddedService, ZenohLink, free_loopback_port, open_zenoh_session

from benchmarks.rounds import put, rounds_for

__all__ = ["run", "echo_main", "round_trips", "realtime", "pacing_floor", "sessions_scaling", "sessions_rounds"]

PING_KEY = "wmr/bench/ping"
PONG_KEY = "wmr/bench/pong"
PING_DIRECT_KEY = "wmr/bench/ping-direct"
PONG_DIRECT_KEY = "wmr/bench/pong-direct"
QUERY_KEY = "wmr/bench/query"
_DATA_QOS = dict(express=True, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.BLOCK)

# A representative state and reference sample (the test bench's start: x_d = t, y_d = sin(pi t)).
_Q = (-2.0, -1.0, math.atan(math.pi), 0.0)
_REF = (0.0, 1.0, 0.0, 0.0, 0.0, math.pi, 0.0, -math.pi ** 3)


def _percentile(values, q: float) -> float:
    ordered = sorted(values)
    if not ordered:
        return math.nan
    return ordered[max(0, math.ceil(q / 100.0 * len(ordered)) - 1)]


def echo_main(endpoint: str, low_latency: bool = False) -> int:
    """Echo process: republish every ping on its pong key until stdin closes."""
    with zenoh.open(make_config(mode="peer", listen=[endpoint], low_latency=low_latency)) as session:
        publisher = session.declare_publisher(PONG_KEY, **_DATA_QOS)
        direct_publisher = session.declare_publisher(PONG_DIRECT_KEY, **_DATA_QOS)
        # The baseline has the service's shape: a plain Python callback (zenoh-python's default
        # handler, run on a Python thread) that publishes from inside it. The direct key runs
        # its callback on the Zenoh receive thread instead (indirect=False), for comparison.
        subscriber = session.declare_subscriber(PING_KEY, lambda sample: publisher.put(sample.payload))
        direct = session.declare_subscriber(
            PING_DIRECT_KEY,
            zenoh.handlers.Callback(lambda sample: direct_publisher.put(sample.payload), indirect=False))
        # The querier alternative: a queryable answering each query with its payload.
        queryable = session.declare_queryable(QUERY_KEY, lambda query: query.reply(QUERY_KEY, query.payload))
        print("ready", flush=True)
        sys.stdin.read()
        for entity in (queryable, direct, subscriber, direct_publisher, publisher):
            entity.undeclare()
    return 0


@contextlib.contextmanager
def _echo_process(low_latency: bool = False) -> Iterator[str]:
    """Start the echo process; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    echo = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_zenoh", "--echo", endpoint,
                             *(["--low-latency"] if low_latency else [])],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        if echo.stdout.readline().strip() != "ready":
            raise RuntimeError("the echo process did not start")
        yield endpoint
    finally:
        echo.stdin.close()
        echo.wait(5.0)


@contextlib.contextmanager
def _echo_and_service(low_latency: bool = False) -> Iterator[tuple]:
    """An echo process and an embedded service, with a client session to each, on one transport.

    Yields ``(echo_session, service_session, service)``.
    """
    # The round trips' lockstep session waits while the ping-pongs of its round run: on a slow
    # machine longer than the service's idle timeout (5 s), which then closed it under the
    # benchmark (a slow day's run: ping-pongs of 2.7 ms, 4,000 a path and round): an hour here.
    service_args = ["--idle-timeout", "3600", *(["--zenoh-low-latency"] if low_latency else ())]
    with _echo_process(low_latency=low_latency) as echo_endpoint, \
            EmbeddedService(extra_args=service_args) as service, \
            open_zenoh_session(make_config(mode="peer", connect=[echo_endpoint], low_latency=low_latency)) as echo, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint],
                                           low_latency=low_latency)) as session:
        try:
            yield echo, session, service
        except Exception:   # what the service saw, for a failure that does not repeat
            print("bench_zenoh: the embedded service's log, last 30 lines:\n"
                  + "\n".join(service.output().splitlines()[-30:]), file=sys.stderr)
            raise


def _pingpong(session, ping_key: str, pong_key: str) -> Callable[[int], None]:
    """Prepare a ping-pong on ``ping_key``/``pong_key``; returns ``run(n)`` doing n round trips."""
    publisher = session.declare_publisher(ping_key, **_DATA_QOS)
    # The same waiting primitive as ZenohLink.step: recv() on a channel.
    subscriber = session.declare_subscriber(pong_key, zenoh.handlers.FifoChannel(256))
    payload = bytes(SEALED_MEASUREMENT_SIZE)
    deadline = time.monotonic() + 5.0
    while subscriber.try_recv() is None:   # wait until the echo's routes are in place
        publisher.put(payload)
        time.sleep(0.01)
        if time.monotonic() > deadline:
            raise RuntimeError("no echo from the echo process")
    while subscriber.try_recv() is not None:
        pass
    put, recv = publisher.put, subscriber.recv

    def run(n: int) -> None:
        for _ in range(n):
            put(payload)
            recv().payload.to_bytes()

    return run


def _querier_rtt_us(session, n: int) -> float:
    """Mean round trip in µs of a declared querier's ``get`` answered by the echo's queryable."""
    querier = session.declare_querier(QUERY_KEY, timeout=2.0, express=True, priority=zenoh.Priority.REAL_TIME,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
    payload = bytes(SEALED_MEASUREMENT_SIZE)
    for repeat in (min(500, n), n):
        started = time.perf_counter_ns()
        for _ in range(repeat):
            for reply in querier.get(payload=payload):
                reply.ok.payload.to_bytes()
        elapsed = time.perf_counter_ns() - started
    querier.undeclare()
    return elapsed / n / 1000.0


def round_trips(echo_session, service_session, service_id: str, n: int, rounds: int = 10,
                kind: str = "hc", direct: bool = True) -> dict:
    """Lockstep round trips beside the bare ping-pong, interleaved.

    ``rounds`` rounds (after a warm-up round) each time n / rounds bare ping-pongs (the
    service's handler mode), n / rounds direct-handler ping-pongs and n / rounds lockstep
    steps through :class:`ZenohLink` and the service, one after the other, so drift of the
    shared machine hits figure and baseline alike. Returns the median over rounds of each, in µs,
    with its rounds under ``NAME_rounds``, and ``ratio``, the median of the per-round ratio
    lockstep / ping-pong (``ratio_rounds``). ``direct=False`` leaves the direct-handler
    ping-pong out.
    """
    per_round = max(1, n // rounds)
    paths = {"pingpong": _pingpong(echo_session, PING_KEY, PONG_KEY)}
    if direct:
        paths["pingpong_direct"] = _pingpong(echo_session, PING_DIRECT_KEY, PONG_DIRECT_KEY)
    with ZenohLink(service_session, service_id) as link:
        link.open(kind=kind, gains=None, geometry=RobotGeometry(), h=1e-3)
        steps = 0

        def lockstep(count: int) -> None:
            nonlocal steps
            step = link.step
            for k in range(steps, steps + count):
                step(k, _Q, _REF)
            steps += count

        paths["lockstep"] = lockstep
        samples: dict[str, list[float]] = {name: [] for name in paths}
        for index in range(rounds + 1):
            for name, run in paths.items():
                started = time.perf_counter_ns()
                run(per_round)
                if index:   # round 0 warms every path up
                    samples[name].append((time.perf_counter_ns() - started) / per_round / 1000.0)
    result: dict = {}
    for name, values in samples.items():
        put(result, name, values)
    put(result, "ratio", [a / b for a, b in zip(samples["lockstep"], samples["pingpong"])])
    return result


def sessions_scaling(session, service_id: str, n_per_session: int, counts=(1, 2, 4, 8)) -> dict[str, float]:
    """Aggregate lockstep steps/s for each number of concurrent sessions (one thread each)."""
    results: dict[str, float] = {}
    for count in counts:
        links = [ZenohLink(session, service_id) for _ in range(count)]
        for link in links:
            link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
        barrier = threading.Barrier(count + 1)
        failures: list[BaseException] = []

        def drive(link: ZenohLink) -> None:
            try:
                for k in range(100):
                    link.step(k, _Q, _REF)
                barrier.wait()
                for k in range(100, 100 + n_per_session):   # k goes on (protocol v2 rules)
                    link.step(k, _Q, _REF)
            except BaseException as exc:   # reported after the join
                failures.append(exc)
                barrier.abort()

        threads = [threading.Thread(target=drive, args=(link,)) for link in links]
        for thread in threads:
            thread.start()
        barrier.wait()
        started = time.perf_counter_ns()
        for thread in threads:
            thread.join()
        elapsed = (time.perf_counter_ns() - started) * 1e-9
        for link in links:
            link.close()
        if failures:
            raise failures[0]
        results[str(count)] = count * n_per_session / elapsed
    return results


def sessions_rounds(session, service_id: str, n_per_session: int, rounds: int) -> dict:
    """:func:`sessions_scaling` in ``rounds`` rounds (after a warm-up round).

    Returns ``sessions_scaling`` (the median aggregate rate per session count, with
    ``sessions_scaling_rounds``) and ``sessions_4_vs_1``, the per-round ratio of 4 sessions'
    aggregate rate to 1 session's (median and ``_rounds``).
    """
    found = [sessions_scaling(session, service_id, n_per_session) for _ in range(rounds + 1)][1:]
    results = {"sessions_scaling": {count: statistics.median(r[count] for r in found) for count in found[0]},
               "sessions_scaling_rounds": found}
    put(results, "sessions_4_vs_1", [r["4"] / r["1"] for r in found])
    return results


def pacing_floor(seconds: float, period: float = 1e-3, spin_ns: int | None = None) -> dict:
    """A bare absolute-deadline loop paced as every paced loop of the project is: period error in µs.

    ``spin_ns``: default ``pacing.spin_margin_ns`` for this thread's scheduling policy.
    """
    ticker = Ticker(round(period * 1e9), spin_ns=spin_ns)
    errors = array("d")
    ticks = round(seconds / period)
    while len(errors) < ticks:
        _n, _woke, late = ticker.wait()
        errors.append(late / 1000.0)
    overruns = ticker.overruns
    return {"p99_us": _percentile(errors, 99.0), "mean_us": sum(errors) / len(errors), "overruns": overruns,
            "miss_rate": overruns / (overruns + len(errors))}


def realtime(session, service_id: str, seconds: float) -> dict:
    """A 1 kHz real-time session fed at 1 kHz for ``seconds``: the service's health figures."""
    with ZenohLink(session, service_id) as link:
        link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3, timing="realtime")
        period_ns = 1_000_000
        t0 = time.perf_counter_ns()
        k = 0
        end = t0 + round(seconds * 1e9)
        while True:
            now = time.perf_counter_ns()
            if now >= end:
                break
            link.publish(k, _Q, _REF)
            k += 1
            # The feeder only needs to be roughly periodic: plain sleeps, no spinning.
            next_deadline = t0 + k * period_ns
            remaining = next_deadline - time.perf_counter_ns()
            if remaining > 0:
                time.sleep(remaining * 1e-9)
        report = link.request({"op": "health"})["sessions"][session_tag(link.sid)]
        received = link.latest()
    ticks, overruns = report["ticks"], report["overruns"]
    return {"ticks": ticks, "overruns": overruns, "miss_rate": overruns / max(1, ticks + overruns),
            "p99_period_error_us": report["period_error_us"]["p99"],
            "mean_period_error_us": report["period_error_us"]["mean"],
            "exec_p99_us": report["exec_us"]["p99"], "no_new_measurement": report["no_new_measurement"],
            "measurements_sent": k, "last_command_seq": received[0].seq if received else None}


def _put_trips(results: dict, prefix: str, trips: dict) -> None:
    """The figures of :func:`round_trips` under their keys (``prefix`` ``lowlatency_`` or none)."""
    put(results, f"{prefix}pingpong_rtt_us", trips["pingpong_rounds"])
    put(results, f"{prefix}lockstep_rtt_us", trips["lockstep_rounds"])
    put(results, f"{prefix}lockstep_steps_per_s", [1e6 / us for us in trips["lockstep_rounds"]])
    put(results, f"{prefix}lockstep_vs_pingpong", trips["ratio_rounds"])


def run(quick: bool = False) -> dict:
    """Run every measurement; returns the figures (see the module docstring).

    Parameters
    ----------
    quick : bool, default False
        Fewer round trips and a 5 s real-time run instead of 30 s.
    """
    n = 3000 if quick else 20000
    rt_seconds = 2.0 if quick else 30.0
    sizes = [SEALED_MEASUREMENT_SIZE, SEALED_COMMAND_SIZE]   # on the wire, sealed
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "quick": quick,
                     "cpus": os.cpu_count(), "payload_bytes": sizes}
    rounds = rounds_for(quick)
    with _echo_and_service() as (echo_session, session, service):
        trips = round_trips(echo_session, session, service.service_id, n, rounds=rounds)
        _put_trips(results, "", trips)
        put(results, "pingpong_direct_rtt_us", trips["pingpong_direct_rounds"])
        results["querier_rtt_us"] = _querier_rtt_us(echo_session, max(1000, n // 4))
        results.update(sessions_rounds(session, service.service_id, n // 10, rounds))
        rt = realtime(session, service.service_id, rt_seconds)
    # Both ends on Zenoh's low-latency transport (--low-latency): informational, like for like.
    with _echo_and_service(low_latency=True) as (echo_session, session, service):
        trips = round_trips(echo_session, session, service.service_id, n // 2, rounds=rounds, direct=False)
        _put_trips(results, "lowlatency_", trips)
    floor = pacing_floor(min(rt_seconds, 10.0))
    results["realtime"] = rt
    results["realtime_miss_rate"] = rt["miss_rate"]
    results["realtime_p99_period_error_us"] = rt["p99_period_error_us"]
    results["pacing_floor_p99_us"] = floor["p99_us"]
    results["pacing_floor"] = floor
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (about 20 s)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--low-latency", action="store_true", help=argparse.SUPPRESS)   # the echo's transport
    args = parser.parse_args(argv)
    if args.echo:
        return echo_main(args.echo, low_latency=args.low_latency)
    results = run(quick=args.quick)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            out.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
