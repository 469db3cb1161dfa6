"""A pool of controller service instances: what it serves, and what a move costs.

* ``pool_8_sessions_1_instance_steps_per_s`` / ``pool_8_sessions_2_instances_steps_per_s``:
  aggregate lockstep steps/s of eight sessions (checkpoints every 50 steps, as a run over a pool
  asks) driven from one thread, ``send`` then ``receive`` round robin as ``wmr-cosim reproduce``
  drives its runs, on a pool of one instance and on a pool of two (the sessions spread 4–4);
* ``failover_lockstep_ms``: a lockstep session whose instance is SIGKILLed: the move's wall time,
  from the link noticing the loss to the answer of the step that was waiting;
* ``failover_realtime_gap_steps``, ``failover_realtime_ms``: ``wmr-cosim run paper_c1 --mode
  realtime`` (10 s, 1 kHz, SCHED_FIFO 90 on both sides when the process may have it, the
  instances without locked memory) on a pool of three whose serving instance is SIGKILLed at
  5 s, five fresh runs (one with ``--quick``): the consecutive steps the plant went without a
  fresh command, and the move's wall time, in rounds (a run that did not end ``ok`` with a
  move of the fault counts as going without one from the fault to its end); ``--figure FILE``
  draws the first run's move. tests/test_failover.py tests the move itself; how long it takes
  is a time, judged here.

    python benchmarks/bench_pool.py [--quick] [--figure FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

if __package__ in (None, ""):   # run as a script: the project's root on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.rounds import ROUNDS, put
from controller_service.realtime import fifo_allowed
from controller_service.robot import RobotGeometry
from controller_service.zenoh_config import make_config
from orchestration.links import EmbeddedPool, EmbeddedService, ZenohLink, open_zenoh_session

__all__ = ["run", "pool", "eight_sessions", "lockstep_failover", "realtime_failover"]

ROOT = Path(__file__).resolve().parent.parent
_Q = (-2.0, -1.0, 1.2626272556789118, 0.0)
_REF = (0.0, 1.0, 0.0, 0.0, 0.0, 3.141592653589793, 0.0, -31.006276680299816)


@contextlib.contextmanager
def pool(count: int, key: Path, extra: tuple[str, ...] = ()) -> Iterator[EmbeddedPool]:
    """``count`` instances of one fresh pool sharing ``key``."""
    with EmbeddedPool(f"bench-pool-{os.getpid()}-{time.monotonic_ns() % 10**6}", key, count, extra) as started:
        yield started


def eight_sessions(instances: list[EmbeddedService], rounds: int) -> tuple[float, dict[str, int]]:
    """Aggregate lockstep steps/s of eight sessions on ``instances``, and how many each instance got."""
    with open_zenoh_session(make_config(mode="peer", connect=[i.endpoint for i in instances])) as session:
        links = [ZenohLink(session, instances[0].service_id, checkpoint_every=50, step_timeout=5.0) for _ in range(8)]
        try:
            for link in links:
                link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
            for k in range(200):   # warm up every path
                for link in links:
                    link.send(k, _Q, _REF)
                for link in links:
                    link.receive()
            started = time.perf_counter_ns()
            for k in range(200, 200 + rounds):
                for link in links:
                    link.send(k, _Q, _REF)
                for link in links:
                    link.receive()
            elapsed = (time.perf_counter_ns() - started) * 1e-9
            spread = {i.instance_id: sum(link.instance == i.instance_id for link in links) for i in instances}
        finally:
            for link in links:
                link.close()
    return 8 * rounds / elapsed, spread


def lockstep_failover(instances: list[EmbeddedService]) -> dict:
    """SIGKILL a lockstep session's instance after 2,000 steps: the move as the link recorded it."""
    with open_zenoh_session(make_config(mode="peer", connect=[i.endpoint for i in instances])) as session:
        with ZenohLink(session, instances[0].service_id, checkpoint_every=50) as link:
            link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
            for k in range(2000):
                link.step(k, _Q, _REF)
            next(i for i in instances if i.instance_id == link.instance).process.kill()
            for k in range(2000, 2200):
                link.step(k, _Q, _REF)
            (failover,) = link.failovers
    return failover.as_dict()


def realtime_failover(key: Path, figure: Path | None = None, seconds: float = 10.0) -> dict:
    """A real-time run of paper_c1 on a pool of three whose serving instance is SIGKILLed halfway.

    Returns the run's ``status``, ``moves`` (every move: one before the fault is a stall of the
    machine's), ``gap_steps`` of the fault's move (from the fault to the run's end when the run
    did not end ``ok`` with one), ``longest_stale_run`` from the fault on, and the move's
    ``wall_ms``.
    """
    fifo = fifo_allowed()
    priority = ("--rt-priority", "90") if fifo else ()   # above what other real-time work on the machine uses
    with pool(3, key, priority) as instances, tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        command = [sys.executable, "-m", "wmr_cosim", "run", str(ROOT / "scenarios" / "paper_c1.toml"), "--out",
                   str(out), "--no-figures", "--mode", "realtime", "--set", f"simulation.duration={seconds:g}",
                   "--service-id", instances.service_id, *priority, *instances.connect_args()]
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        steps = int(round(seconds * 1000))
        half = steps // 2 - 100   # rows reach the file in blocks of 0.1 s
        while True:
            try:
                rows = (out / "timeseries.csv").read_bytes().count(b"\n") - 1
            except FileNotFoundError:
                rows = 0
            if rows >= half or proc.poll() is not None:
                break
            time.sleep(0.005)
        serving = instances.serving_now()
        if serving is not None and proc.poll() is None:
            os.kill(serving.pid, signal.SIGKILL)
        _, stderr = proc.communicate(timeout=seconds * 4 + 60)
        metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        from orchestration.recorders.timeseries import read_timeseries

        columns = read_timeseries(out / "timeseries.csv")
        longest = run = 0
        for stale in columns["stale"][half:]:
            run = run + 1 if stale else 0
            longest = max(longest, run)
        moves = [move for move in metrics["failovers"] if move["k"] >= half]
        if metrics["status"] == "ok" and len(moves) == 1:
            (failover,) = moves
            gap, wall_ms = failover["gap_steps"], failover["wall_ms"]
            if figure is not None:
                from orchestration.figures import failover_figure

                failover_figure(columns, failover, figure, title=f"paper_c1 at 1 kHz: instance {failover['from']} "
                                                                 f"SIGKILLed, the session moved to {failover['to']}")
        else:   # no fresh command from the fault to the end
            gap, wall_ms = max(0, steps - half), None
            print(f"bench_pool: a real-time failover run ended {metrics['status']} with {len(moves)} moves of "
                  f"the fault: {metrics.get('message')} {stderr[-2000:]}", file=sys.stderr)
    return {"fifo": fifo, "status": metrics["status"], "moves": metrics["failovers"], "gap_steps": gap,
            "longest_stale_run": longest, "wall_ms": wall_ms}


def run(quick: bool = False, figure: Path | None = None) -> dict:
    """Every pool figure (see the module docstring)."""
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "pool.key"
        descriptor = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(descriptor, "w") as f:
            f.write(os.urandom(32).hex() + "\n")
        rounds = 300 if quick else 2000
        for count, name in ((1, "pool_8_sessions_1_instance_steps_per_s"),
                            (2, "pool_8_sessions_2_instances_steps_per_s")):
            with pool(count, key) as started:
                results[name], results[f"{name}_spread"] = eight_sessions(started.instances, rounds)
        with pool(2, key) as started:
            moved = lockstep_failover(started.instances)
        results["failover_lockstep_ms"] = moved["wall_ms"]
        results["failover_lockstep"] = moved
        runs = [realtime_failover(key, figure if index == 0 else None, seconds=4.0 if quick else 10.0)
                for index in range(1 if quick else ROUNDS)]
        put(results, "failover_realtime_gap_steps", [moved["gap_steps"] for moved in runs])
        moves_ms = [moved["wall_ms"] for moved in runs if moved["wall_ms"] is not None]
        if moves_ms:
            put(results, "failover_realtime_ms", moves_ms)
        results["failover_realtime"] = runs
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds, a 4 s real-time run")
    parser.add_argument("--figure", type=Path, default=None, metavar="FILE",
                        help="draw the real-time move (v1, v2, e_y around it) into FILE (PNG)")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.quick, args.figure), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
