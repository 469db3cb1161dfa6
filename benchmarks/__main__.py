"""``python -m benchmarks [--quick] [--json FILE] [--markdown FILE]``: every speed and memory figure.

Each figure is printed beside the baseline it is judged against (measured in this same
invocation, since the machine is shared and noisy), the ratio, the target and whether it is
met. ``--quick`` trims repetitions and durations to finish within about a minute.
``--markdown FILE`` also writes the table as Markdown, headed by the date, the git commit and
the machine, between the markers ``<!-- benchmarks:begin -->`` and ``<!-- benchmarks:end -->``:
in place of what is between them if FILE has them, as the whole file if FILE does not exist.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from . import bench_cosim, bench_fmu, bench_laws, bench_pool, bench_realtime, bench_zenoh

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
    # bench_pool: eight lockstep sessions on a pool of two instances against the same on one
    ("pool_8_sessions_1_instance_steps_per_s", None, "(8 sessions, 1 instance)", None),
    ("pool_8_sessions_2_instances_steps_per_s", "pool_8_sessions_1_instance_steps_per_s", "(2 instances / 1)", None),
    ("failover_lockstep_ms", None, "(SIGKILL, lockstep)", None),
    ("failover_realtime_ms", None, "(SIGKILL, 1 kHz)", None),
    ("failover_realtime_gap_steps", None, "<= 20 steps", lambda v, r: v <= 20),
]


#: figures whose ratio is measured directly (interleaved rounds) rather than value / baseline
RATIO_KEYS = {"lockstep_rtt_us": "lockstep_vs_pingpong", "step_loop_us": "step_loop_vs_parts",
              "cosim_zenoh_steps_per_s": "cosim_vs_lockstep",
              "lowlatency_lockstep_rtt_us": "lowlatency_lockstep_vs_pingpong"}


#: the lines between which ``--markdown`` writes its table
MARK_BEGIN = "<!-- benchmarks:begin -->"
MARK_END = "<!-- benchmarks:end -->"

ROOT = Path(__file__).resolve().parent.parent


def run(quick: bool) -> dict:
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "quick": quick,
                     "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                     "loadavg_start": os.getloadavg()[0]}
    for name, module in (("fmu", bench_fmu), ("laws", bench_laws), ("zenoh", bench_zenoh), ("cosim", bench_cosim),
                         ("realtime", bench_realtime), ("pool", bench_pool)):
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


def markdown(results: dict, rows: list[dict], commit: str, machine_text: str) -> str:
    """The table of a run as a Markdown block, markers included.

    Parameters
    ----------
    results : dict
        What :func:`run` returned (its ``date_utc``, ``quick``, ``loadavg_start``,
        ``sessions_scaling``, ``rt_<cond>_miss_rate_by_rate`` and ``*_bench_s`` are used).
    rows : list of dict
        What :func:`table` returned for those results.
    commit : str
        The git commit measured (:func:`git_commit`).
    machine_text : str
        The machine (:func:`machine`).

    Returns
    -------
    str
        ``MARK_BEGIN``, a header line (date, full or quick run, commit, machine, load at the
        start, duration), the table with one row per entry of ``TABLE`` (figure, value,
        baseline, ratio, target, met), two lines on session scaling and the real-time rates,
        and ``MARK_END``, each on its own line, ending in a newline.
    """
    minutes = sum(v for k, v in results.items() if k.endswith("_bench_s")) / 60.0
    kind = "quick run (`--quick`)" if results.get("quick") else "full run"
    lines = [MARK_BEGIN,
             f"`python -m benchmarks`, {kind} of {results.get('date_utc', 'unknown date')}, commit "
             f"`{commit}`, {machine_text}, load average {results.get('loadavg_start', float('nan')):.2f} "
             f"at the start, {minutes:.1f} min.",
             "",
             "| figure | value | baseline | ratio | target | met |",
             "|---|---|---|---|---|---|"]
    for row, (_key, base_key, *_rest) in zip(rows, TABLE):
        base = results.get(base_key) if base_key else None
        baseline = "—" if base_key is None else f"`{base_key}` {_md_value(base) if base is not None else 'missing'}"
        target = row["target"].replace("<=", "≤").replace(">=", "≥").replace("|", "\\|")
        lines.append(f"| `{row['figure']}` | {_md_value(row['value'])} | {baseline} | {_md_value(row['ratio'])} "
                     f"| {target} | {_md_value(row['met'])} |")
    scaling = results.get("sessions_scaling") or {}
    lines += ["", "Aggregate lockstep steps/s by concurrent sessions: "
              + ", ".join(f"{n}: {v:.0f}" for n, v in scaling.items()) + "."]
    for name, *_ in bench_realtime.CONDITIONS:
        rates = results.get(f"rt_{name}_miss_rate_by_rate") or {}
        lines.append(f"Miss rate by rate, `rt_{name}` ({results.get(f'rt_{name}_policy')}): "
                     + ", ".join(f"{hz} Hz {_md_value(v)}" for hz, v in rates.items()) + ".")
    lines.append(MARK_END)
    return "\n".join(lines) + "\n"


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
    parser.add_argument("--quick", action="store_true", help="short runs (about a minute)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--markdown", metavar="FILE", type=Path,
                        help=f"also write the table as Markdown: between the {MARK_BEGIN} and {MARK_END} "
                             "lines of FILE, or as a new FILE")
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
    if args.markdown is not None:
        write_markdown(args.markdown, markdown(results, rows, commit, machine_text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
