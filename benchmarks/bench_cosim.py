"""Whole co-simulation figures: in-process and lockstep throughput, real-time pacing of the
plant, the reproduction's wall time, and memory (peak RSS, growth over a long run).

Memory and the reproduction run in subprocesses so that each figure is that of a fresh
``wmr-cosim`` process, not of this benchmark process.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
C1 = ROOT / "scenarios" / "paper_c1.toml"
C2 = ROOT / "scenarios" / "paper_c2.toml"


def _run(scenario: Path, link_factory, overrides: dict, out_dir: Path | None) -> dict:
    from orchestration.master import run_scenario
    from orchestration.scenario import load_scenario

    s = load_scenario(scenario, overrides)
    t0 = time.perf_counter()
    result = run_scenario(s, out_dir, link_factory(), link_name="bench")
    wall = time.perf_counter() - t0
    m = result.metrics
    m["bench_wall_s"] = wall
    return m


def inproc_steps_per_s(duration: float) -> float:
    """Steps/s of the in-process co-simulation: FMU via fmpy + HC + C2 noise and disturbance +
    metrics + streamed outputs, wall time of the whole run (FMU load included)."""
    from orchestration.links import InprocLink

    with tempfile.TemporaryDirectory() as tmp:
        m = _run(C2, InprocLink, {"simulation.duration": duration}, Path(tmp))
    return m["steps"] / m["bench_wall_s"]


def zenoh_runs(duration: float, rt_duration: float) -> dict:
    """Lockstep co-simulation over an embedded service, and a real-time run of ``rt_duration``."""
    from controller_service.zenoh_config import make_config
    from orchestration.links import EmbeddedService, ZenohLink, open_zenoh_session

    out: dict = {}
    with EmbeddedService() as service, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint])) as session, \
            tempfile.TemporaryDirectory() as tmp:
        factory = lambda: ZenohLink(session, service.service_id)   # noqa: E731
        m = _run(C2, factory, {"simulation.duration": duration}, Path(tmp) / "lockstep")
        out["cosim_lockstep_steps_per_s"] = m["steps"] / m["bench_wall_s"]
        m = _run(C1, factory, {"simulation.duration": rt_duration, "simulation.mode": "realtime",
                               "realtime.watchdog": 0.5}, Path(tmp) / "realtime")
        timing = m["timing"]
        out["realtime_status"] = m["status"]
        out["realtime_miss_rate"] = timing["deadline_misses"] / max(1, m["steps"])
        out["realtime_p99_lateness_us"] = timing["lateness_us"]["p99"]
        out["realtime_p99_cmd_age_us"] = timing["cmd_age_us"]["p99"]
        out["realtime_stale_commands"] = timing["stale_commands"]
    return out


def reproduce_wall_s(duration: float | None) -> float:
    """Wall time of ``wmr-cosim reproduce`` in a fresh process (the FMU already built)."""
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "orchestration.cli", "reproduce", "--out", tmp, "--quiet"]
        if duration is not None:
            command += ["--set", f"simulation.duration={duration}"]
        t0 = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True, timeout=600)
        return time.perf_counter() - t0


_MEMORY_PROBE = r"""
import json, resource, sys, tempfile
from orchestration.links import InprocLink
from orchestration.master import run_scenario
from orchestration.scenario import load_scenario

def rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0

duration = float(sys.argv[2])
s = load_scenario(sys.argv[1], {"simulation.duration": duration})
samples = []
with tempfile.TemporaryDirectory() as tmp:
    run_scenario(s, tmp, InprocLink(), progress=lambda k: samples.append((k, rss_mb())))
print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "samples": samples, "end_mb": rss_mb()}))
"""


def memory(duration: float) -> dict:
    """RSS of a fresh process running one in-process run of ``duration`` simulated seconds."""
    proc = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, str(C2), str(duration)], check=True,
                          capture_output=True, text=True, timeout=3600)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    long_s = 60.0 if quick else 600.0
    results: dict = {}
    # the first run in a process is cold (page cache, lazy imports): report it, and take the
    # figure as the better of it and a second, warm run
    duration = 5.0 if quick else 20.0
    results["inproc_steps_per_s_cold"] = inproc_steps_per_s(duration)
    results["inproc_steps_per_s"] = max(results["inproc_steps_per_s_cold"], inproc_steps_per_s(duration))
    results["inproc_steps_per_s_by_duration"] = {
        str(d): inproc_steps_per_s(d) for d in ((2.0, 10.0) if quick else (5.0, 20.0, 80.0))}
    results.update(zenoh_runs(5.0 if quick else 20.0, 5.0 if quick else 30.0))
    results["reproduce_wall_s"] = reproduce_wall_s(2.0 if quick else None)
    results["reproduce_duration_s"] = 2.0 if quick else 20.0
    short = memory(20.0)
    results["rss_mb_20s"] = short["peak_mb"]
    long = memory(long_s)
    samples = long["samples"]
    # growth after the first tenth, when imports, FMU and buffers are in place
    start = samples[len(samples) // 10][1]
    results["rss_growth_mb_long"] = max(mb for _, mb in samples) - start
    results["rss_long_duration_s"] = long_s
    return results


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
