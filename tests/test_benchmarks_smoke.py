"""Smoke test of the benchmark command: it runs and reports every figure (no timing asserts)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

KEYS = ("fmu_step_us", "fmu_bare_step_us", "hc_step_us", "inproc_steps_per_s", "lockstep_steps_per_s",
        "pingpong_rtt_us", "lockstep_vs_pingpong", "realtime_miss_rate", "realtime_p99_lateness_us",
        "pacing_floor_p99_us", "reproduce_wall_s", "reproduce_messaging_floor_s", "rss_mb_20s", "rss_growth_mb_long",
        "lowlatency_pingpong_rtt_us", "lowlatency_lockstep_steps_per_s", "lowlatency_lockstep_vs_pingpong",
        "rt_idle_miss_rate", "rt_idle_p99_lateness_us", "rt_idle_floor_p99_us", "rt_load_miss_rate",
        "rt_load_rt_miss_rate", "rt_load_rt_p99_lateness_us", "rt_load_rt_max_rate_hz")


def test_quick_benchmarks_report_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--json", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    for key in KEYS:
        assert isinstance(results[key], (int, float)) and math.isfinite(results[key]), key
    assert set(results["sessions_scaling"]) == {"1", "2", "4", "8"}
    assert all(math.isfinite(v) and v > 0 for v in results["sessions_scaling"].values())
    assert {row["figure"] for row in results["table"]} >= {"fmu_step_us", "inproc_steps_per_s", "rss_mb_20s"}
    assert "figure" in proc.stdout.splitlines()[0]       # the table header
