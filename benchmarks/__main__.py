"""``python -m benchmarks [--quick] [--json FILE] [--markdown FILE]``: every speed and memory figure.

Each figure is printed beside the baseline it is judged against (measured in this same
invocation, since the machine is shared and noisy), the ratio, the target and whether it is
met. A figure measured in rounds is the median of its rounds, shown with their range, and
meets its target when the median does and at most one round in five misses it
(``benchmarks.rounds``). ``--quick`` trims repetitions, rounds and durations (a smoke test,
never a verdict). ``--markdown FILE`` also writes the table as Markdown between the markers
``<!-- benchmarks:begin -->`` and ``<!-- benchmarks:end -->`` (in place of what is between
them if FILE has them, as the whole file if FILE does not exist): a header per run (date,
commit, machine and the day's speed, ``benchmarks.day``), one table with this run's figures
beside the previous run's and the slowest day's on record (read back from what the markers
held) and each run's data as a comment line, so that the next run can put it beside its own.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

from . import (
    bench_cosim,
    bench_fmu,
    bench_laws,
    bench_peers,
    bench_pool,
    bench_realtime,
    bench_sweep,
    bench_zenoh,
    day,
)
from .rounds import judge, spread


def at_most(limit: float):
    """The check of a target ``value <= limit``."""
    return lambda v, r: v <= limit


def at_least(limit: float):
    """The check of a target ``value >= limit``."""
    return lambda v, r: v >= limit


def below(limit: float):
    """The check of a target ``value < limit``."""
    return lambda v, r: v < limit


def ratio_at_most(limit: float):
    """The check of a target ``ratio <= limit`` (not met without a ratio: a baseline missing)."""
    return lambda v, r: r is not None and r <= limit


def ratio_at_least(limit: float):
    """The check of a target ``ratio >= limit`` (not met without a ratio)."""
    return lambda v, r: r is not None and r >= limit


#: (key, baseline key or None, target text, check(value, ratio) -> bool or None)
TABLE = [
    ("fmu_step_us", "fmu_bare_step_us", "<= 10 us", at_most(10.0)),
    ("hc_step_us", None, "<= 15 us", at_most(15.0)),
    ("inproc_steps_per_s", None, ">= 100000, 20 s C2 with CSV (moonshot 200000)", at_least(100_000)),
    ("step_loop_us", "step_parts_us", "ratio <= 2 (moonshot 1.3)", ratio_at_most(2.0)),
    ("cosim_zenoh_steps_per_s", "cosim_lockstep_bare_steps_per_s", "ratio >= 0.75 (moonshot 0.9)",
     ratio_at_least(0.75)),
    # the same in-process lockstep run with --live and one subscribed client, interleaved rounds
    ("live_lockstep_steps_per_s", "live_lockstep_bare_steps_per_s", "ratio >= 0.9", ratio_at_least(0.9)),
    # no client: the same 10 % in wall time; "costs nothing measurable" in CPU time, which the
    # VM's noise (rounds ±5-10 % in wall time) does not hide
    ("live_lockstep_noclient_steps_per_s", "live_lockstep_bare_steps_per_s", "ratio >= 0.9 (no client)",
     ratio_at_least(0.9)),
    ("live_lockstep_noclient_server_cpu_share", None, "<= 0.01 (server CPU / loop time, no client)",
     at_most(0.01)),
    ("live_lockstep_stream_s", None, "(server start + stop, per run)", None),
    ("lockstep_steps_per_s", None, ">= 3500", at_least(3_500)),
    ("cosim_lockstep_steps_per_s", None, "(whole run)", None),
    ("lockstep_rtt_us", "pingpong_rtt_us", "ratio <= 1.3 in median and in 4 of 5 rounds (moonshot 1.1)",
     ratio_at_most(1.3)),
    ("lowlatency_lockstep_steps_per_s", None, "(--low-latency)", None),
    ("lowlatency_lockstep_rtt_us", "lowlatency_pingpong_rtt_us", "(--low-latency)", None),
    ("realtime_miss_rate", None, "<= 0.01", at_most(0.01)),
    ("realtime_p99_lateness_us", "pacing_floor_p99_us", "<= 300 us", at_most(300.0)),
    # bench_realtime: paper_c1 paced at 1 kHz, idle / two CPU hogs / two hogs with --rt-priority 80,
    # against cyclictest at the same priority and period and the bare pacing loop (same run)
    # five fresh runs a condition: the worst of them against the target, every run ok
    # (a run that did not end ok counts as a miss rate of 1)
    ("rt_idle_miss_rate", None, "worst <= 0.01, all ok (as shipped)", at_most(0.01)),
    ("rt_idle_miss_rate_median", None, "(median of the runs)", None),
    ("rt_idle_p99_lateness_us", "rt_idle_cyclictest_p99_us", "(worst, vs cyclictest)", None),
    ("rt_idle_p99_over_floor_us", None, "<= 100 us over pacing floor", at_most(100.0)),
    ("rt_load_miss_rate", None, "(2 hogs, no priority; worst)", None),
    ("rt_load_p99_lateness_us", "rt_load_cyclictest_p99_us", "(2 hogs, no priority)", None),
    ("rt_load_rt_miss_rate", None, "worst <= 0.005, all ok (2 hogs, prio 80)", at_most(0.005)),
    ("rt_load_rt_p99_over_cyclictest_us", None, "worst p99 <= cyclictest p99 + 300 us", at_most(300.0)),
    ("rt_memory_locked_mb", None, "<= 256 MB a process", at_most(256.0)),
    ("rt_idle_live_miss_rate", "rt_idle_bare_miss_rate", "(--live, 1 client)", None),
    ("rt_idle_live_p99_lateness_us", "rt_idle_bare_p99_lateness_us", "(--live, 1 client)", None),
    ("rt_idle_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    ("rt_load_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    ("rt_load_rt_max_rate_hz", None, "(of 1, 2, 5 kHz)", None),
    # against the same six sessions' round trips alone (bench_cosim.reproduce_messaging_floor_s)
    ("reproduce_wall_s", "reproduce_messaging_floor_s", "ratio <= 1.2", ratio_at_most(1.2)),
    ("reproduce_failed_attempts", None, "(of reproduce_attempts, as shipped)", None),
    # the same six sessions as one lockstep group against one record per session and step
    ("reproduce_messaging_floor_s", "reproduce_messaging_no_group_s", "(group / no group)", None),
    ("rss_mb_20s", None, "<= 200 MB", at_most(200.0)),
    ("rss_growth_mb_long", None, "<= 20 MB", at_most(20.0)),
    ("sessions_4_vs_1", None, ">= 1.5", at_least(1.5)),
    # bench_peers: the bench's stepping of C2 (jacobi) over Ecos's and libcosim's of its SSP
    ("peers_vs_ecos", None, "<= 3 (moonshot 1.5)", at_most(3.0)),
    ("peers_vs_libcosim", None, "< 1 (ahead of libcosim)", below(1.0)),
    ("peers_run_vs_ecos", None, "(whole runs)", None),
    ("peers_run_vs_libcosim", None, "(whole runs)", None),
    # bench_sweep: 100 C2 runs, against the tree before this work (benchmarks/baselines/sweep.json)
    ("sweep_1w_runs_per_min_per_worker", "sweep_baseline_1w_runs_per_min_per_worker", "(vs stored baseline)", None),
    ("sweep_2w_runs_per_min_per_worker", "sweep_baseline_2w_runs_per_min_per_worker", "(vs stored baseline)", None),
    ("sweep_2w_steps_per_s", None, "(100 runs of 2 s)", None),
    # bench_pool: eight lockstep sessions on a pool of two instances against the same on one
    ("pool_8_sessions_1_instance_steps_per_s", None, "(8 sessions, 1 instance)", None),
    ("pool_8_sessions_2_instances_steps_per_s", "pool_8_sessions_1_instance_steps_per_s", "(2 instances / 1)", None),
    ("failover_lockstep_ms", None, "(SIGKILL, lockstep)", None),
    ("failover_realtime_ms", None, "(SIGKILL, 1 kHz)", None),
    ("failover_realtime_gap_steps", None, "<= 20 steps (five runs)", at_most(20)),
]


#: figures whose ratio is measured per round (interleaved) rather than value / baseline
RATIO_KEYS = {"fmu_step_us": "fmu_vs_bare", "lockstep_rtt_us": "lockstep_vs_pingpong",
              "step_loop_us": "step_loop_vs_parts", "cosim_zenoh_steps_per_s": "cosim_vs_lockstep",
              "lowlatency_lockstep_rtt_us": "lowlatency_lockstep_vs_pingpong",
              "live_lockstep_steps_per_s": "live_lockstep_vs_bare",
              "live_lockstep_noclient_steps_per_s": "live_lockstep_noclient_vs_bare",
              "reproduce_wall_s": "reproduce_vs_floor",
              "sweep_1w_runs_per_min_per_worker": "sweep_1w_vs_baseline",
              "sweep_2w_runs_per_min_per_worker": "sweep_2w_vs_baseline"}

#: the benchmarks in the order they run: (name, module with run(quick) -> dict)
MODULES = (("fmu", bench_fmu), ("laws", bench_laws), ("zenoh", bench_zenoh), ("cosim", bench_cosim),
           ("peers", bench_peers), ("sweep", bench_sweep), ("realtime", bench_realtime), ("pool", bench_pool))

#: the lines between which ``--markdown`` writes its table
MARK_BEGIN = "<!-- benchmarks:begin -->"
MARK_END = "<!-- benchmarks:end -->"
#: the start of the comment line that holds one run's data inside the markers
MARK_RUN = "<!-- benchmarks:run "

ROOT = Path(__file__).resolve().parent.parent


def run(quick: bool) -> dict:
    """Every benchmark of :data:`MODULES`, between two readings of the day's speed.

    Returns
    -------
    dict
        Every figure of every module, ``<name>_bench_s`` (each module's time),
        ``day_start`` / ``day_end`` (``benchmarks.day.measure``), ``day_steal`` (the CPU
        time stolen over the run), ``date_utc``, ``quick`` and ``loadavg_start``.
    """
    jiffies = day.cpu_jiffies()
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "quick": quick,
                     "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                     "loadavg_start": os.getloadavg()[0], "day_start": day.measure(quick)}
    for name, module in MODULES:
        t0 = time.perf_counter()
        results.update(module.run(quick=quick))
        results[f"{name}_bench_s"] = time.perf_counter() - t0
    results["day_end"] = day.measure(quick)
    results["day_steal"] = day.steal_fraction(jiffies, day.cpu_jiffies())
    results["quick"] = quick   # a module's own "quick" key must not stand for the run's
    return results


def figures_of(results: dict) -> dict[str, dict]:
    """What a table row needs of each figure of :data:`TABLE`, from :func:`run`'s results.

    Returns
    -------
    dict
        Per key of ``TABLE``: ``value``, ``value_rounds``, ``base`` (the baseline's value),
        ``ratio`` (measured per round where ``RATIO_KEYS`` names it, else value / base) and
        ``ratio_rounds``; None where the results have none. This is what ``--markdown``
        stores of a run, so that a later run can judge it again beside its own.
    """
    found = {}
    for key, base_key, _target, _check in TABLE:
        value = results.get(key)
        base = results.get(base_key) if base_key else None
        ratio_key = RATIO_KEYS.get(key)
        ratio = results.get(ratio_key) if ratio_key else None
        if ratio is None and value is not None and base:
            ratio = value / base
        found[key] = {"value": value, "value_rounds": results.get(f"{key}_rounds"), "base": base, "ratio": ratio,
                      "ratio_rounds": results.get(f"{ratio_key}_rounds") if ratio_key else None}
    return found


def rows_of(figures: dict[str, dict]) -> list[dict]:
    """The rows of the table, one per entry of :data:`TABLE`, each judged by ``rounds.judge``.

    Parameters
    ----------
    figures : dict
        What :func:`figures_of` returned (a key may be missing: a run from before the row).

    Returns
    -------
    list of dict
        ``figure``, ``value``, ``value_range``, ``baseline`` (the key), ``base``, ``ratio``,
        ``ratio_range``, ``target``, ``met`` (None without a target or a value), ``rounds``
        (0: not measured in rounds) and ``passed`` (rounds that meet the target on their own).
    """
    rows = []
    for key, base_key, target, check in TABLE:
        f = figures.get(key) or {}
        value, ratio = f.get("value"), f.get("ratio")
        verdict = {"met": None, "rounds": len(f.get("value_rounds") or f.get("ratio_rounds") or ()), "passed": None}
        if check is not None and value is not None:
            verdict = judge(check, value, ratio, f.get("value_rounds"), f.get("ratio_rounds"))
        rows.append({"figure": key, "value": value, "value_range": spread(f.get("value_rounds")),
                     "baseline": base_key, "base": f.get("base"), "ratio": ratio,
                     "ratio_range": spread(f.get("ratio_rounds")), "target": target, "met": verdict["met"],
                     "rounds": verdict["rounds"], "passed": verdict["passed"]})
    return rows


def table(results: dict) -> list[dict]:
    """The rows of the table for :func:`run`'s results (:func:`rows_of` of :func:`figures_of`)."""
    return rows_of(figures_of(results))


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def git_commit(root: Path = ROOT) -> str:
    """The short hash of the checkout at ``root``, with ``+changes`` if its tracked files differ.

    Parameters
    ----------
    root : Path
        A folder inside the git work tree.

    Returns
    -------
    str
        For example ``5fab184`` or ``5fab184+changes``; ``unknown`` where git or the
        repository is not there.
    """
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{head}+changes" if dirty else head


def machine() -> str:
    """The CPU model and the number of logical CPUs, e.g. ``AMD EPYC, 2 cores``.

    Returns
    -------
    str
        The first ``model name`` of ``/proc/cpuinfo`` (else :func:`platform.processor`) and
        :func:`os.cpu_count`.
    """
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    return f"{model}, {os.cpu_count()} cores"


def _md_value(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, (int, float)) and math.isfinite(v) and abs(v) >= 1000:
        return f"{v:,.0f}"                                   # 61,590 rather than 6.159e+04
    return _fmt(v)


def _md_cell(value, extent) -> str:
    """A value with the range of its rounds: ``32.2 (31.0–35.1)``."""
    if value is None or extent is None:
        return _md_value(value)
    return f"{_md_value(value)} ({_md_value(extent[0])}–{_md_value(extent[1])})"


def _md_met(row: dict | None) -> str:
    """``yes`` / ``**no**`` / ``—``, with ``(k/n rounds)`` for a row judged over rounds."""
    if row is None or row["met"] is None:
        return "—"
    verdict = _md_value(row["met"])
    return f"{verdict} ({row['passed']}/{row['rounds']} rounds)" if row["rounds"] else verdict


def _rounded(v):
    """Six significant digits, recursively: a run's data small enough for one comment line."""
    if isinstance(v, float):   # an infinite round (a reproduction that never succeeded) stays one
        return float(f"{v:.6g}") if math.isfinite(v) else v
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_rounded(x) for x in v]
    return v


def notes(results: dict) -> list[str]:
    """The lines under the table for one run: session scaling, real-time rates, peers, sweep."""
    lines = []
    scaling = results.get("sessions_scaling") or {}
    if scaling:
        lines.append("Aggregate lockstep steps/s by concurrent sessions: "
                     + ", ".join(f"{n}: {v:.0f}" for n, v in scaling.items()) + ".")
    for name, *_ in bench_realtime.CONDITIONS:
        rates = results.get(f"rt_{name}_miss_rate_by_rate") or {}
        if rates:
            lines.append(f"Miss rate by rate, `rt_{name}` ({results.get(f'rt_{name}_policy')}): "
                         + ", ".join(f"{hz} Hz {_md_value(v)}" for hz, v in rates.items()) + ".")
    failures = results.get("reproduce_failures") or []
    if failures:
        lines.append(f"Reproduction: {len(failures)} of {results.get('reproduce_attempts')} attempts failed "
                     f"(the first: {failures[0][:240]}…).")
    if results.get("peers_missing"):
        lines.append(f"Peers: {results['peers_missing']}.")
    elif results.get("peers_bench_step_s") is not None:
        sides = ", ".join(f"{label} {results[f'peers_{side}_step_s']:.3g} s (whole run {results[f'peers_{side}_run_s']:.3g})"
                          for side, label in (("bench", "the bench's loop"), ("ecos", "Ecos"),
                                              ("libcosim", "libcosim")))
        lines.append(f"Peers, C2 {results['peers_duration_s']:g} s, jacobi, stepping (medians): {sides}; "
                     f"largest pose difference from the bench: Ecos {results['peers_ecos_max_abs_diff']:.2g}, "
                     f"libcosim {results['peers_libcosim_max_abs_diff']:.2g}.")
    for prefix, label in (("sweep_", "sweep"), ("sweep_baseline_", "baseline")):
        parts = []
        for workers in bench_sweep.WORKER_COUNTS:
            values = [results.get(f"{prefix}{workers}w_{part}") for part in bench_sweep.PARTS]
            if None not in values:
                parts.append(f"{workers} worker{'s' * (workers > 1)} " + " · ".join(f"{v:.0f}" for v in values))
        if parts:
            if label == "sweep":
                what = f"Sweep, {results.get('sweep_runs')} runs of {results.get('sweep_run_duration_s'):g} s"
            else:
                then = " · ".join(f"{results[k]:.3g}" for k in (f"sweep_{w}w_vs_baseline_then" for w in
                                                                 bench_sweep.WORKER_COUNTS) if k in results)
                what = (f"Its baseline, `{results.get('sweep_baseline_commit')}` (stored, measured "
                        f"{results.get('sweep_baseline_date_utc')} interleaved with the tree of that day, "
                        f"`{results.get('sweep_baseline_then_commit')}`, which ran {then} times its runs/min "
                        "per worker at 1 · 2 workers)")
            lines.append(f"{what}, ms per run (process start · set-up · steps · writing): " + ", ".join(parts) + ".")
    return lines


def run_record(results: dict, commit: str, machine_text: str) -> dict:
    """What ``--markdown`` keeps of a run: when, where, on what kind of day, its figures and notes.

    Parameters
    ----------
    results : dict
        What :func:`run` returned.
    commit, machine_text : str
        :func:`git_commit` and :func:`machine` as the run started.

    Returns
    -------
    dict
        ``date_utc``, ``quick``, ``commit``, ``machine``, ``minutes``, ``day`` (``start`` and
        ``end`` of ``benchmarks.day.measure``, ``steal``), ``figures`` (:func:`figures_of`)
        and ``notes`` (:func:`notes`), floats to six digits.
    """
    return _rounded({
        "date_utc": results.get("date_utc"), "quick": bool(results.get("quick")), "commit": commit,
        "machine": machine_text,
        "minutes": sum(v for k, v in results.items() if k.endswith("_bench_s")) / 60.0,
        "day": {"start": results.get("day_start"), "end": results.get("day_end"), "steal": results.get("day_steal")},
        "figures": figures_of(results), "notes": notes(results)})


def _pair(day_: dict, key: str, unit: str, digits: str = ".0f") -> str:
    values = [(day_.get(when) or {}).get(key) for when in ("start", "end")]
    return " → ".join("—" if v is None else f"{v:{digits}}" for v in values) + f" {unit}"


def day_text(record: dict, label: str) -> str:
    """The header paragraph of one run in the Markdown block (``label``: this run or the previous one)."""
    if "header_text" in record:   # read back from a table written before runs kept their data
        return (f"**{label}**: {record['header_text']} Its day's speed was not measured, and its figures "
                "have no rounds.")
    kind = "quick run (`--quick`)" if record.get("quick") else "full run"
    d = record.get("day") or {}
    steal = d.get("steal")
    return (f"**{label}**: {kind} of {record.get('date_utc') or 'an unknown date'}, commit `{record.get('commit')}`, "
            f"{record.get('machine')}, {record.get('minutes') or 0:.1f} min. The day (at the start → at the end): "
            f"reference loop {_pair(d, 'reference_loop_ms', 'ms')}, syscall loop {_pair(d, 'syscall_loop_ms', 'ms')}, "
            f"cyclictest average wake-up {_pair(d, 'wakeup_avg_us', 'µs')}, load average "
            f"{_pair(d, 'loadavg', '', '.2f').rstrip()}, CPU time stolen "
            f"{'—' if steal is None else f'{100 * steal:.1f} %'} over the run.")


def markdown(record: dict, previous: dict | None = None, slowest: dict | None = None) -> str:
    """This run's table beside the previous run's (and the slowest day's), as a Markdown block, markers included.

    Parameters
    ----------
    record : dict
        This run (:func:`run_record`).
    previous : dict, optional
        The previous run (:func:`previous_record` of what the markers held), judged again
        here by today's ``TABLE``; None leaves its columns empty.
    slowest : dict, optional
        The full run of the slowest day the markers held (:func:`slowest_day`), when it is
        neither this run nor the previous one: three more columns, judged again the same way,
        so that the table shows a slow day's figures beside a fast day's.

    Returns
    -------
    str
        ``MARK_BEGIN``; a header paragraph per run (:func:`day_text`); one table with a row
        per entry of ``TABLE``: figure, target, baseline (its key, this run's value · the
        previous run's), then value, ratio and met of this run and of the previous run (a
        figure measured in rounds as ``median (min–max)``, met as ``yes (k/n rounds)``); the
        notes of each run; one ``MARK_RUN`` comment line per run holding its record as JSON
        (this run first); ``MARK_END``. Each on its own line, ending in a newline.
    """
    rows = rows_of(record["figures"])
    before = {row["figure"]: row for row in rows_of(previous["figures"])} if previous else {}
    slow = {row["figure"]: row for row in rows_of(slowest["figures"])} if slowest else {}
    lines = [MARK_BEGIN, day_text(record, "This run"), ""]
    if previous:
        lines += [day_text(previous, "Previous run"), ""]
    if slowest:
        lines += [day_text(slowest, "Slowest day on record"), ""]
        lines += ["| figure | target | baseline (this · previous · slowest day) | value | ratio | met "
                  "| previous value | previous ratio | previous met | slowest-day value | slowest-day ratio "
                  "| slowest-day met |", "|---" * 12 + "|"]
    else:
        lines += ["| figure | target | baseline (this · previous run) | value | ratio | met "
                  "| previous value | previous ratio | previous met |",
                  "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        others = [(before.get(row["figure"]), previous)] + ([(slow.get(row["figure"]), slowest)] if slowest else [])
        baseline = "—"
        if row["baseline"]:
            shown = [_md_value(r["base"]) if r and r["base"] is not None else "missing"
                     for r in (row, *(other for other, _ in others))]
            baseline = f"`{row['baseline']}` {shown[0]}" + "".join(
                f" · {value}" for value, (_, run_) in zip(shown[1:], others) if run_)
        target = row["target"].replace("<=", "≤").replace(">=", "≥").replace("|", "\\|")
        cells = [f"`{row['figure']}`", target, baseline, _md_cell(row["value"], row["value_range"]),
                 _md_cell(row["ratio"], row["ratio_range"]), _md_met(row)]
        for other, _ in others:
            cells += ([_md_cell(other["value"], other["value_range"]), _md_cell(other["ratio"], other["ratio_range"]),
                       _md_met(other)] if other else ["—", "—", "—"])
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for label, each in (("This run", record), ("Previous run", previous), ("Slowest day", slowest)):
        for note in (each or {}).get("notes", []):
            lines.append(f"- {label}: {note}")
    lines += ["", *(MARK_RUN + json.dumps(each, ensure_ascii=False, separators=(",", ":")).replace(">", "\\u003e")
                    + " -->" for each in (record, previous, slowest) if each), MARK_END]
    return "\n".join(lines) + "\n"


def slowness(record: dict) -> float:
    """How slow a run's day was: its reference loop's longer time (start or end), ms; -inf unknown."""
    day_ = record.get("day") or {}
    times = [(day_.get(when) or {}).get("reference_loop_ms") for when in ("start", "end")]
    times = [t for t in times if isinstance(t, (int, float))]
    return max(times) if times else -math.inf


def held_records(block: str) -> list[dict]:
    """Every run a Markdown block holds (its ``MARK_RUN`` lines, the one shown as this run first).

    A block written before runs kept their data is read back from its table (:func:`previous_record`).
    """
    held = [json.loads(line[len(MARK_RUN):-3]) for line in block.splitlines()
            if line.startswith(MARK_RUN) and line.endswith("-->")]
    if held:
        return held
    old = _table_record(block)
    return [old] if old else []


def slowest_day(record: dict, held: list[dict]) -> dict | None:
    """The full run of the slowest day among ``record`` and ``held``, unless it is ``record`` or
    ``held[0]`` (the previous run), which the table shows anyway; None then."""
    full = [each for each in (record, *held) if not each.get("quick") and slowness(each) > -math.inf]
    if not full:
        return None
    slowest = max(full, key=slowness)
    return None if slowest is record or (held and slowest is held[0]) else slowest


def previous_record(block: str) -> dict | None:
    """The run a Markdown block shows as this run (its first ``MARK_RUN`` line), or None.

    A block written before runs kept their data (no ``MARK_RUN`` line) is read back from its
    table: its header line and the value, baseline and ratio of each row (no rounds).
    """
    for line in block.splitlines():
        if line.startswith(MARK_RUN) and line.endswith("-->"):
            return json.loads(line[len(MARK_RUN):-3])
    return _table_record(block)


def _number(cell: str) -> float | None:
    cell = cell.strip().strip("`")
    try:
        return float(cell.replace(",", ""))
    except ValueError:
        return None


def _table_record(block: str) -> dict | None:
    """A run record from a table with the six columns figure, value, baseline, ratio, target, met."""
    lines = block.splitlines()
    header = next((i for i, line in enumerate(lines) if line.startswith("| figure | value | baseline |")), None)
    if header is None:
        return None
    figures, end = {}, len(lines)
    for i in range(header + 2, len(lines)):
        if not lines[i].startswith("|"):
            end = i
            break
        figure, value, baseline, ratio = (c.strip() for c in lines[i].strip("|").split("|")[:4])
        base = re.fullmatch(r"`[^`]+` (\S+)", baseline)
        figures[figure.strip("`")] = {"value": _number(value), "value_rounds": None,
                                      "base": _number(base.group(1)) if base else None, "ratio": _number(ratio),
                                      "ratio_rounds": None}
    text = next((line for line in lines[:header] if line.startswith("`python -m benchmarks`")), "An older run.")
    notes_ = [line for line in lines[end:] if line.strip() and not line.startswith("<!--")]
    return {"header_text": text, "figures": figures, "notes": notes_}


def write_markdown(path: Path, block: str) -> None:
    """Put ``block`` (from :func:`markdown`) into ``path``.

    Parameters
    ----------
    path : Path
        A file holding one ``MARK_BEGIN`` line and one later ``MARK_END`` line: what is
        between them, the markers included, is replaced and the rest kept byte for byte. A
        file that does not exist is written with the block alone.
    block : str
        The Markdown block, markers included.

    Raises
    ------
    ValueError
        If ``path`` exists but does not hold each marker exactly once, begin before end.
    """
    if not path.exists():
        path.write_text(block, encoding="utf-8")
        return
    head, tail = split_markers(path.read_text(encoding="utf-8"), path)
    path.write_text(head + block + tail, encoding="utf-8")


def split_markers(text: str, path: Path | str = "the text") -> tuple[str, str]:
    """What comes before ``MARK_BEGIN`` and after ``MARK_END`` (and its newline) in ``text``.

    Parameters
    ----------
    text : str
        A document holding each marker once, begin before end.
    path : Path or str
        Its name, for the error message.

    Returns
    -------
    tuple of str
        The head (up to the begin marker) and the tail (after the end marker's line).

    Raises
    ------
    ValueError
        If a marker is missing, repeated, or the end comes first.
    """
    if text.count(MARK_BEGIN) != 1 or text.count(MARK_END) != 1 or text.index(MARK_BEGIN) > text.index(MARK_END):
        raise ValueError(f"{path}: expected one {MARK_BEGIN} line before one {MARK_END} line")
    head, rest = text.split(MARK_BEGIN, 1)
    tail = rest.split(MARK_END, 1)[1]
    return head, tail[1:] if tail.startswith("\n") else tail


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short runs, fewer rounds (a smoke test)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--markdown", metavar="FILE", type=Path,
                        help=f"also write the table as Markdown: between the {MARK_BEGIN} and {MARK_END} "
                             "lines of FILE (beside the run they held), or as a new FILE")
    args = parser.parse_args(argv)
    if args.markdown is not None and args.markdown.exists():
        try:                                              # refuse before minutes of measuring, not after
            split_markers(args.markdown.read_text(encoding="utf-8"), args.markdown)
        except ValueError as exc:
            parser.error(str(exc))
    commit, machine_text = git_commit(), machine()          # the tree and machine as the run starts
    results = run(args.quick)
    results["commit"], results["machine"] = commit, machine_text
    rows = table(results)
    results["table"] = rows
    print_table(rows)
    for note in notes(results):
        print(note)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2, default=str)
    if args.markdown is not None:
        update_markdown(args.markdown, run_record(results, commit, machine_text))
    return 0


def update_markdown(path: Path, record: dict) -> None:
    """Write a run's block into ``path`` beside the run the block showed as this run, and the
    slowest day's full run of those it held (:func:`slowest_day`); any other is dropped.

    Parameters
    ----------
    path : Path
        As :func:`write_markdown`.
    record : dict
        This run (:func:`run_record`); the previous one is :func:`previous_record` of what is
        between the markers of ``path``, if it exists.
    """
    held: list[dict] = []
    if path.exists():
        text = path.read_text(encoding="utf-8")
        head, tail = split_markers(text, path)
        held = held_records(text[len(head):len(text) - len(tail)])
    write_markdown(path, markdown(record, held[0] if held else None, slowest_day(record, held)))


def print_table(rows: list[dict]) -> None:
    """The table on stdout: a figure measured in rounds as ``median (min-max)``, met with ``k/n``."""
    def cell(value, extent) -> str:
        return _fmt(value) + (f" ({_fmt(extent[0])}-{_fmt(extent[1])})" if extent else "")

    widths = (34, 24, 48, 22, 28, 8)
    print("  ".join(h.ljust(w) for h, w in zip(("figure", "value", "baseline", "ratio", "target", "met"), widths)))
    for row in rows:
        baseline = f"{row['baseline']} = {_fmt(row['base'])}" if row["baseline"] else "-"
        met = _fmt(row["met"]) + (f" {row['passed']}/{row['rounds']}" if row["met"] is not None and row["rounds"] else "")
        cells = (row["figure"], cell(row["value"], row["value_range"]), baseline,
                 cell(row["ratio"], row["ratio_range"]), row["target"], met)
        print("  ".join(str(c).ljust(w) for c, w in zip(cells, widths)))


if __name__ == "__main__":
    sys.exit(main())
