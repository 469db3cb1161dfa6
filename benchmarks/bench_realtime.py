"""Real time that holds: ``paper_c1`` paced to the wall clock, idle and under load, against the
machine's own wake-up latency floor measured the standard way, in the same run.

Three conditions, each with its floor measured right before its runs:

* ``idle``: as shipped (no priority option: SCHED_FIFO 50 and locked memory where the process
  may, docs/realtime.md);
* ``load``: two CPU-bound hog processes (one per core of a 2-core machine), ``--rt-priority 0``;
* ``load_rt``: the same hogs, ``--rt-priority 80``.

For each: ``cyclictest`` (Debian ``rt-tests``) at the condition's priority and period (the
kernel's wake-up latency, no Python), the pacing floor (a bare Python absolute-deadline loop
with the master's sleep-then-spin, at the same priority), then **five** ``wmr-cosim run
scenarios/paper_c1.toml --mode realtime`` of 20 s at 1 kHz, each in a fresh process: a
distribution, not a best run. The rows give the worst and the median of the five, and how many
ended ``ok``; the targets are on the worst (idle: every run ok, worst miss rate ≤ 1 %; two hogs
with priority: every run ok, worst ≤ 0.5 % and worst p99 ≤ cyclictest's p99 + 300 µs). Then
one run each at 2 and 5 kHz (``simulation.step`` and the FMU's ``plant.start.h_int`` 0.5 and
0.2 ms); a rate is *sustained* when its run ends ``ok`` within the condition's miss-rate target.
``rt_memory_locked_mb``: the most memory either process of any run pinned (≤ 256 MB).

Then the live stream's cost in real time: the idle 1 kHz run with ``--live`` and one Foxglove
client subscribed to every channel, against the same run without, in back-to-back pairs.

    python benchmarks/bench_realtime.py [--quick] [--json FILE]

Needs root (or CAP_SYS_NICE) for the priority; without it the runs are at normal priority and
``policy`` says so. Without ``cyclictest`` (``apt-get install rt-tests``) the benchmark says so
on stderr and the rows that compare with it are not met.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
C1 = ROOT / "scenarios" / "paper_c1.toml"

#: the priority of the ``load_rt`` condition (as in the targets)
RT_PRIORITY = 80
#: (name, hog processes, --rt-priority (None: as shipped), miss-rate target)
CONDITIONS = (("idle", 0, None, 0.01), ("load", 2, 0, 0.01), ("load_rt", 2, RT_PRIORITY, 0.005))
RATES_HZ = (1000, 2000, 5000)
#: fresh-process runs of each condition at 1 kHz
RUNS_PER_CONDITION = 5

__all__ = ["cpu_hogs", "cyclictest", "pacing_floor_at", "realtime_run", "run", "CONDITIONS", "RATES_HZ"]


@contextlib.contextmanager
def cpu_hogs(count: int) -> Iterator[list[int]]:
    """``count`` CPU-bound processes (a Python busy loop each) for the duration of the block.

    Yields their pids; each is killed by its pid on exit.
    """
    # at the normal scheduler whatever the caller's (a child inherits SCHED_FIFO from its thread)
    hog = "import os\nos.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\nwhile True: pass"
    procs = [subprocess.Popen([sys.executable, "-c", hog], stdin=subprocess.DEVNULL) for _ in range(count)]
    try:
        time.sleep(0.2 if count else 0.0)   # let them reach the busy loop
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _histogram_percentile(histogram: dict, q: float) -> float | None:
    counts = sorted((int(us), int(n)) for us, n in histogram.items())
    total = sum(n for _, n in counts)
    if not total:
        return None
    rank, seen = q / 100.0 * total, 0
    for us, n in counts:
        seen += n
        if seen >= rank:
            return float(us)
    return float(counts[-1][0])


def cyclictest(priority: int, period_us: int, seconds: float) -> dict | None:
    """The machine's wake-up latency: ``cyclictest -m -p PRIORITY -i PERIOD`` for ``seconds``.

    One measuring thread, memory locked, absolute clock_nanosleep on CLOCK_MONOTONIC
    (cyclictest's defaults); p99 from its 1-µs histogram. Returns None if cyclictest is not
    installed (Debian: ``apt-get install rt-tests``).
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ct.json"
        command = [exe, "-q", "-m", "-p", str(priority), "-i", str(period_us), "-D", f"{max(1, round(seconds))}",
                   "-h", "20000", f"--json={out}"]
        proc = subprocess.run(command, capture_output=True, text=True, timeout=seconds + 60)
        if proc.returncode != 0 or not out.exists():
            return {"error": (proc.stderr or proc.stdout).strip()[-300:]}
        thread = next(iter(json.loads(out.read_text())["thread"].values()))
    return {"p99_us": _histogram_percentile(thread["histogram"], 99.0), "max_us": float(thread["max"]),
            "avg_us": float(thread["avg"]), "cycles": int(thread["cycles"]), "priority": priority}


def pacing_floor_at(priority: int, seconds: float, period: float = 1e-3) -> dict:
    """The bare Python pacing loop (``bench_zenoh.pacing_floor``) with this thread at ``priority``,
    spinning as long before each deadline as the master's loop does at that policy."""
    from benchmarks.bench_zenoh import pacing_floor
    from controller_service.realtime import RealtimePrivileges, RealtimeSettings
    from controller_service.pacing import spin_margin_ns

    with RealtimePrivileges(RealtimeSettings(priority=priority)) as privileges:
        policy = privileges.report()["policy"]
        spin_ns = spin_margin_ns(round(period * 1e9), fifo=policy == "SCHED_FIFO")
        floor = pacing_floor(seconds, period, spin_ns=spin_ns)
        floor["policy"], floor["spin_us"] = policy, spin_ns / 1000
    return floor


def realtime_run(rate_hz: int, seconds: float, priority: int | None, *, live: bool = False) -> dict:
    """``wmr-cosim run paper_c1 --mode realtime`` at ``rate_hz`` in a fresh process; with ``live``,
    also ``--live`` on a free loopback port and one Foxglove client process subscribed to every
    channel (``benchmarks.live_client``, connecting as soon as the port is bound)."""
    from orchestration.links import free_loopback_port

    step = 1.0 / rate_hz
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "wmr_cosim", "run", str(C1), "--out", tmp, "--mode", "realtime",
                   "--no-figures", "--set", f"simulation.duration={seconds:g}", "--set", f"simulation.step={step!r}"]
        if priority is not None:   # None: as shipped
            command += ["--rt-priority", str(priority)]
        if step < 1e-3:   # the built-in FMU's RK4 step is 1 ms; a communication step must be a multiple of it
            command += ["--set", f"plant.start.h_int={step!r}"]
        client = None
        if live:
            url = f"127.0.0.1:{free_loopback_port()}"
            command += ["--live", url]
            client = subprocess.Popen([sys.executable, "-m", "benchmarks.live_client", f"ws://{url}"], cwd=ROOT,
                                      stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            proc = subprocess.run(command, capture_output=True, text=True, timeout=seconds * 4 + 120,
                                  env={**os.environ, "PYTHONPATH": str(ROOT)})
        finally:
            if client is not None:
                try:
                    client.wait(timeout=60)   # it ends when the server closes
                except subprocess.TimeoutExpired:
                    client.kill()
                    client.wait()
        metrics_file = Path(tmp) / "metrics.json"
        if not metrics_file.exists():
            return {"status": f"failed to run: {proc.stderr.strip()[-300:]}", "rate_hz": rate_hz}
        m = json.loads(metrics_file.read_text())
    timing = m["timing"]
    steps = max(1, m["steps"])
    obtained = timing.get("realtime") or {}
    return {"rate_hz": rate_hz, "status": m["status"], "message": m["message"], "steps": m["steps"],
            # what its processes said on stderr (a run that did not end ok: the writer's traceback, say)
            "stderr": proc.stderr.strip()[-2000:] if m["status"] != "ok" else None,
            "miss_rate": timing["deadline_misses"] / steps,
            "p99_lateness_us": (timing["lateness_us"] or {}).get("p99"),
            "max_lateness_us": (timing["lateness_us"] or {}).get("max"),
            "p99_cmd_age_us": (timing["cmd_age_us"] or {}).get("p99"),
            "stale_commands": timing["stale_commands"],
            "live": m.get("live"),
            "policy": f"{obtained.get('policy')} {obtained.get('priority')}",
            "memory_locked_mb": max((block.get("memory_locked_kb") or 0) / 1024
                                    for block in (obtained, timing.get("service_realtime") or {})),
            "service_policy": "{policy} {priority}".format(**(timing.get("service_realtime") or
                                                               {"policy": None, "priority": None}))}


def _as_shipped_priority() -> int:
    from controller_service.realtime import DEFAULT_PRIORITY

    return DEFAULT_PRIORITY


def run(quick: bool = False) -> dict:
    """Every condition; returns the figures (keys ``rt_<condition>_...``, see the module docstring)."""
    floor_s = 1.0 if quick else 10.0
    run_s = 1.5 if quick else 20.0
    rate_s = 0.5 if quick else 10.0
    repeats = 1 if quick else RUNS_PER_CONDITION
    have_cyclictest = shutil.which("cyclictest") is not None
    if not have_cyclictest:
        print("bench_realtime: cyclictest is NOT INSTALLED (apt-get install rt-tests): the machine's wake-up "
              "floor is not measured and the rows against it are not met", file=sys.stderr)
    results: dict = {"rt_quick": quick, "rt_load_hogs": 2, "rt_cpus": os.cpu_count(), "rt_runs": repeats,
                     "cyclictest_available": have_cyclictest}
    locked = []
    for name, hogs, priority, target in CONDITIONS:
        floor_priority = _as_shipped_priority() if priority is None else priority
        with cpu_hogs(hogs):
            ct = cyclictest(floor_priority, 1000, floor_s)
            floor = pacing_floor_at(floor_priority, floor_s)
            runs = [realtime_run(1000, run_s, priority) for _ in range(repeats)]
            rates = [realtime_run(rate, rate_s, priority) for rate in RATES_HZ[1:]]
        results.update(_condition_rows(name, runs, ct, floor, target))
        locked += [r["memory_locked_mb"] for r in runs + rates if r.get("memory_locked_mb") is not None]
        results[f"rt_{name}_runs"] = runs + rates
        by_rate = [_worst(runs), *rates]
        sustained = [r["rate_hz"] for r in by_rate if r["status"] == "ok" and (r.get("miss_rate") or 0) <= target]
        results[f"rt_{name}_max_rate_hz"] = max(sustained) if sustained else 0
        results[f"rt_{name}_miss_rate_by_rate"] = {str(r["rate_hz"]): r.get("miss_rate") for r in by_rate}
    results["rt_memory_locked_mb"] = max(locked) if locked else None
    results.update(live_against_bare(1 if quick else 2, run_s))
    return results


def _worst(runs: list[dict]) -> dict:
    """The run with the highest miss rate (one that did not end ok counts as the worst)."""
    return max(runs, key=lambda r: (r["status"] != "ok", r.get("miss_rate") if r.get("miss_rate") is not None
                                    else math.inf))


def _condition_rows(name: str, runs: list[dict], ct: dict | None, floor: dict, target: float) -> dict:
    """The rows of one condition: worst and median over its runs, how many ended ok, against the floors."""
    def values(key: str) -> list[float]:
        return [r[key] for r in runs if r.get(key) is not None]

    miss, p99 = values("miss_rate"), values("p99_lateness_us")
    ok = sum(r["status"] == "ok" for r in runs)
    ct_p99 = (ct or {}).get("p99_us")
    rows = {
        f"rt_{name}_cyclictest": ct,
        f"rt_{name}_cyclictest_p99_us": ct_p99,
        f"rt_{name}_floor": floor,
        f"rt_{name}_floor_p99_us": floor["p99_us"],
        f"rt_{name}_ok_runs": ok,
        f"rt_{name}_all_ok": ok == len(runs),
        f"rt_{name}_statuses": [r["status"] if r["status"] == "ok" else f"{r['status']}: {r.get('message')}"
                                for r in runs],
        # a run that ended early has no fair miss rate: it counts as missing every step
        f"rt_{name}_miss_rate": max(miss + [1.0] * (len(runs) - ok)) if runs else None,
        f"rt_{name}_miss_rate_median": statistics.median(miss) if miss else None,
        f"rt_{name}_p99_lateness_us": max(p99) if p99 else None,
        f"rt_{name}_p99_lateness_median_us": statistics.median(p99) if p99 else None,
        f"rt_{name}_policy": runs[0].get("policy") if runs else None,
        f"rt_{name}_met": ok == len(runs) and bool(miss) and max(miss) <= target,
    }
    if p99:
        rows[f"rt_{name}_p99_over_floor_us"] = max(p99) - floor["p99_us"]
        # without cyclictest there is no floor to be within: not met, and said on stderr
        rows[f"rt_{name}_p99_over_cyclictest_us"] = max(p99) - ct_p99 if ct_p99 is not None else math.inf
    return rows


def live_against_bare(pairs: int, seconds: float) -> dict:
    """The idle 1 kHz run with ``--live`` and one subscribed client against the same run without,
    in back-to-back pairs; medians over the pairs (``rt_idle_live_*`` and ``rt_idle_bare_*``)."""
    bare, live = [], []
    for _ in range(pairs):
        bare.append(realtime_run(1000, seconds, None))
        live.append(realtime_run(1000, seconds, None, live=True))
    results: dict = {"rt_idle_bare_runs": bare, "rt_idle_live_runs": live}
    for name, runs in (("bare", bare), ("live", live)):
        for key in ("miss_rate", "p99_lateness_us"):
            values = [r[key] for r in runs if r.get(key) is not None]
            results[f"rt_idle_{name}_{key}"] = statistics.median(values) if values else None
    streams = [r.get("live") or {} for r in live]
    results["rt_idle_live_clients"] = min((s.get("clients") or 0 for s in streams), default=0)
    results["rt_idle_live_dropped"] = sum((s.get("dropped_pipe_full") or 0) + (s.get("dropped_oldest") or 0)
                                          for s in streams)
    results["rt_idle_live_status"] = [r["status"] for r in live]
    cpu = [s["cpu_s"] for s in streams if s.get("cpu_s") is not None]
    results["rt_idle_live_server_cpu_s"] = statistics.median(cpu) if cpu else None   # of a run of `seconds`
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs, one of each condition (a smoke test)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = parser.parse_args(argv)
    results = run(quick=args.quick)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
