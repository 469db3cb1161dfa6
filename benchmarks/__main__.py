"""``python -m benchmarks [--quick] [--json FILE]``: every speed and memory figure, with baselines.

Each figure is printed beside the baseline it is judged against (measured in this same
invocation, since the machine is shared and noisy), the ratio, the target and whether it is
met. ``--quick`` trims repetitions and durations to finish within about a minute.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from . import bench_cosim, bench_fmu, bench_laws, bench_realtime, bench_zenoh

#: (key, baseline key or None, target text, check(value, ratio) -> bool or None)
TABLE = [
    ("fmu_step_us", "fmu_bare_step_us", "<= 10 us", lambda v, r: v <= 10.0),
    ("hc_step_us", None, "<= 15 us", lambda v, r: v <= 15.0),
    ("inproc_steps_per_s", None, ">= 30000", lambda v, r: v >= 30_000),
    ("step_loop_us", "step_parts_us", "ratio <= 2 (moonshot 1.3)", lambda v, r: r <= 2.0),
    ("cosim_zenoh_steps_per_s", "cosim_lockstep_bare_steps_per_s", "ratio >= 0.75 (moonshot 0.9)",
     lambda v, r: r >= 0.75),
    ("lockstep_steps_per_s", None, ">= 3500", lambda v, r: v >= 3_500),
    ("cosim_lockstep_steps_per_s", None, "(whole run)", None),
    ("lockstep_rtt_us", "pingpong_rtt_us", "ratio <= 1.3", lambda v, r: r <= 1.3),
    ("lowlatency_lockstep_steps_per_s", None, "(--low-latency)", None),
    ("lowlatency_lockstep_rtt_us", "lowlatency_pingpong_rtt_us", "(--low-latency)", None),
    ("realtime_miss_rate", None, "<= 0.01", lambda v, r: v <= 0.01),
    ("realtime_p99_lateness_us", "pacing_floor_p99_us", "<= 300 us", lambda v, r: v <= 300.0),
    # bench_realtime: paper_c1 paced at 1 kHz, idle / two CPU hogs / two hogs with --rt-priority 80,
    # against cyclictest at the same priority and period and the bare pacing loop (same run)
    ("rt_idle_miss_rate", None, "<= 0.01", lambda v, r: v <= 0.01),
    ("rt_idle_p99_lateness_us", "rt_idle_cyclictest_p99_us", "(vs cyclictest)", None),
    ("rt_idle_p99_over_floor_us", None, "<= 100 us over pacing floor", lambda v, r: v <= 100.0),
    ("rt_load_miss_rate", None, "(2 hogs, no priority)", None),
    ("rt_load_p99_lateness_us", "rt_load_cyclictest_p99_us", "(2 hogs, no priority)", None),
    ("rt_load_rt_miss_rate", None, "<= 0.005 (2 hogs, prio 80)", lambda v, r: v <= 0.005),
    ("rt_load_rt_p99_lateness_us", "rt_load_rt_cyclictest_p99_us", "<= 300 us (prio 80)", lambda v, r: v <= 300.0),
    ("rt_idle_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    ("rt_load_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    ("rt_load_rt_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    # against the same six sessions' round trips alone (bench_cosim.reproduce_messaging_floor_s)
    ("reproduce_wall_s", "reproduce_messaging_floor_s", "<= 30 s (20 s runs)", lambda v, r: v <= 30.0),
    # the same six sessions as one lockstep group against one record per session and step
    ("reproduce_messaging_floor_s", "reproduce_messaging_no_group_s", "(group / no group)", None),
    ("rss_mb_20s", None, "<= 200 MB", lambda v, r: v <= 200.0),
    ("rss_growth_mb_long", None, "<= 20 MB", lambda v, r: v <= 20.0),
    ("sessions_4_vs_1", None, ">= 1.5", lambda v, r: v >= 1.5),
]


#: figures whose ratio is measured directly (interleaved rounds) rather than value / baseline
RATIO_KEYS = {"lockstep_rtt_us": "lockstep_vs_pingpong", "step_loop_us": "step_loop_vs_parts",
              "cosim_zenoh_steps_per_s": "cosim_vs_lockstep",
              "lowlatency_lockstep_rtt_us": "lowlatency_lockstep_vs_pingpong"}


def run(quick: bool) -> dict:
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "quick": quick}
    for name, module in (("fmu", bench_fmu), ("laws", bench_laws), ("zenoh", bench_zenoh), ("cosim", bench_cosim),
                         ("realtime", bench_realtime)):
        t0 = time.perf_counter()
        results.update(module.run(quick=quick))
        results[f"{name}_bench_s"] = time.perf_counter() - t0
    scaling = results["sessions_scaling"]
    results["sessions_4_vs_1"] = scaling["4"] / scaling["1"]
    return results


def table(results: dict) -> list[dict]:
    rows = []
    for key, base_key, target, check in TABLE:
        value = results.get(key)
        base = results.get(base_key) if base_key else None
        ratio = value / base if (value is not None and base) else None
        ratio = results.get(RATIO_KEYS.get(key), ratio)
        met = check(value, ratio) if (check is not None and value is not None) else None
        shown = f"{base_key} = {base:.4g}" if base is not None else f"{base_key} missing"   # e.g. no cyclictest
        rows.append({"figure": key, "value": value, "baseline": base_key and shown,
                     "ratio": ratio, "target": target, "met": met})
    return rows


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short runs (about a minute)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    results = run(args.quick)
    rows = table(results)
    results["table"] = rows
    widths = (31, 10, 38, 7, 22, 4)
    header = ("figure", "value", "baseline", "ratio", "target", "met")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for row in rows:
        cells = (row["figure"], _fmt(row["value"]), row["baseline"] or "-", _fmt(row["ratio"]), row["target"],
                 _fmt(row["met"]))
        print("  ".join(str(c).ljust(w) for c, w in zip(cells, widths)))
    print("sessions_scaling (aggregate lockstep steps/s):",
          ", ".join(f"{n}: {v:.0f}" for n, v in results["sessions_scaling"].items()))
    for name, *_ in bench_realtime.CONDITIONS:
        rates = results.get(f"rt_{name}_miss_rate_by_rate") or {}
        print(f"rt_{name} ({results.get(f'rt_{name}_policy')}): miss rate by rate",
              ", ".join(f"{hz} Hz: {_fmt(v)}" for hz, v in rates.items()))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
