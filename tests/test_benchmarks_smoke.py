"""Smoke test of the benchmark command: it runs and reports every figure (no timing asserts),
and the rule and report logic on synthetic figures (rounds, the two runs' Markdown)."""

from __future__ import annotations

import json
import math
import re
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.__main__ import (MARK_BEGIN, MARK_END, MARK_RUN, RATIO_KEYS, TABLE, main, previous_record, rows_of,
                                 run_record, split_markers, update_markdown, write_markdown)
from benchmarks.rounds import QUICK_ROUNDS, allowed_misses, judge, put

ROOT = Path(__file__).resolve().parent.parent

KEYS = ("fmu_step_us", "fmu_bare_step_us", "hc_step_us", "inproc_steps_per_s", "lockstep_steps_per_s",
        "pingpong_rtt_us", "lockstep_vs_pingpong", "realtime_miss_rate", "realtime_p99_lateness_us",
        "pacing_floor_p99_us", "reproduce_wall_s", "reproduce_messaging_floor_s", "rss_mb_20s", "rss_growth_mb_long",
        "lowlatency_pingpong_rtt_us", "lowlatency_lockstep_steps_per_s", "lowlatency_lockstep_vs_pingpong",
        "rt_idle_miss_rate", "rt_idle_p99_lateness_us", "rt_idle_floor_p99_us", "rt_load_miss_rate",
        "rt_load_rt_miss_rate", "rt_load_rt_p99_lateness_us", "rt_load_rt_max_rate_hz",
        "peers_bench_step_s", "peers_bench_run_s", "peers_ecos_step_s", "peers_libcosim_step_s", "peers_vs_ecos",
        "peers_vs_libcosim", "peers_run_vs_ecos", "peers_run_vs_libcosim", "peers_ecos_max_abs_diff",
        "peers_libcosim_max_abs_diff", "reproduce_failed_attempts", "sweep_1w_runs_per_min_per_worker", "sweep_2w_runs_per_min_per_worker",
        "sweep_2w_steps_per_s", *(f"sweep_{w}w_{part}" for w in (1, 2)
                                  for part in ("process_ms", "setup_ms", "steps_ms", "write_ms")))

#: figures measured in rounds: the median of as many rounds as a --quick run has
ROUND_KEYS = ("fmu_step_us", "fmu_vs_bare", "hc_step_us", "inproc_steps_per_s", "step_loop_us", "step_parts_us",
              "step_loop_vs_parts", "cosim_zenoh_steps_per_s", "cosim_vs_lockstep", "lockstep_rtt_us",
              "lockstep_steps_per_s", "pingpong_rtt_us", "lockstep_vs_pingpong", "reproduce_wall_s",
              "reproduce_messaging_floor_s", "reproduce_vs_floor", "sessions_4_vs_1", "peers_vs_ecos",
              "peers_vs_libcosim", "sweep_1w_runs_per_min_per_worker", "sweep_2w_runs_per_min_per_worker")

COLUMNS = ["figure", "target", "baseline (this · previous run)", "value", "ratio", "met", "previous value",
           "previous ratio", "previous met"]


#: the columns a table with the slowest day on record beside this run and the previous one has
SLOW_COLUMNS = [*COLUMNS[:2], "baseline (this · previous · slowest day)", *COLUMNS[3:], "slowest-day value",
                "slowest-day ratio", "slowest-day met"]


def parse_markdown_table(block: str, columns_expected: list[str] = COLUMNS) -> dict[str, dict[str, str]]:
    """The rows of a ``--markdown`` table by figure, each a dict of its cells (``columns_expected``,
    nine or twelve); a figure seen twice fails the calling test."""
    lines = block.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("| figure |"))
    columns = [c.strip() for c in lines[header].strip("|").split("|")]
    assert columns == columns_expected
    assert re.fullmatch(r"\|(---\|){%d}" % len(columns_expected), lines[header + 1])
    rows: dict[str, dict[str, str]] = {}
    for line in lines[header + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == len(columns_expected), line
        figure = cells[0].strip("`")
        assert figure not in rows, f"{figure} twice"
        rows[figure] = dict(zip(columns, cells))
    return rows


def median_of(cell: str) -> float:
    """The median of a value cell (``32.2 (31–35)`` or ``46,227``)."""
    return float(cell.split(" (")[0].replace(",", ""))


def block_of(text: str) -> str:
    head, tail = split_markers(text)
    return text[len(head):len(text) - len(tail)]


@pytest.mark.serial
def test_quick_benchmarks_report_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    doc = tmp_path / "doc.md"
    doc.write_text(f"# Before\n\ntext\n{MARK_BEGIN}\nan old table\n{MARK_END}\nafter\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--json", str(out),
                           "--markdown", str(doc)], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    for key in KEYS:
        assert isinstance(results[key], (int, float)) and math.isfinite(results[key]), key
    for key in ROUND_KEYS:
        rounds = results[f"{key}_rounds"]
        assert len(rounds) == QUICK_ROUNDS and all(math.isfinite(v) for v in rounds), key
        assert results[key] == pytest.approx(statistics.median(rounds)), key
    assert results["peers_ecos_max_abs_diff"] <= 1e-9 and results["peers_libcosim_max_abs_diff"] <= 1e-9
    # the real-time failover's rounds are its runs' gaps (one run in --quick), each run recorded
    assert results["failover_realtime_gap_steps_rounds"] == [run["gap_steps"] for run in results["failover_realtime"]]
    assert all(run["status"] and isinstance(run["moves"], list) for run in results["failover_realtime"])
    assert set(results["sessions_scaling"]) == {"1", "2", "4", "8"}
    assert all(math.isfinite(v) and v > 0 for v in results["sessions_scaling"].values())
    for when in ("day_start", "day_end"):
        assert results[when]["reference_loop_ms"] > 0 and results[when]["syscall_loop_ms"] > 0
    assert {row["figure"] for row in results["table"]} == {key for key, *_ in TABLE}
    assert "figure" in proc.stdout.splitlines()[0]       # the table header

    # the Markdown table went between the markers, the rest of the document kept
    text = doc.read_text(encoding="utf-8")
    assert text.startswith(f"# Before\n\ntext\n{MARK_BEGIN}\n") and text.endswith(f"\n{MARK_END}\nafter\n")
    assert "an old table" not in text
    block = block_of(text)
    header_line = block.splitlines()[1]
    assert header_line.startswith("**This run**: quick run") and "commit `" in header_line and "cores" in header_line
    assert re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", header_line)
    assert re.search(r"reference loop \d+ → \d+ ms, syscall loop \d+ → \d+ ms", header_line)
    assert "Previous run" not in block                      # the markers held no run
    rows = parse_markdown_table(block)
    assert list(rows) == [key for key, *_ in TABLE]          # every figure once, in the table's order
    for row in results["table"]:
        md = rows[row["figure"]]
        met = {True: "yes", False: "**no**", None: "—"}[row["met"]]
        if row["met"] is not None and row["rounds"]:
            met += f" ({row['passed']}/{row['rounds']} rounds)"
        assert md["met"] == met, row["figure"]
        if isinstance(row["value"], float) and math.isfinite(row["value"]):
            assert math.isclose(median_of(md["value"]), row["value"], rel_tol=1e-3, abs_tol=0.5), row["figure"]
        assert md["previous value"] == "—"
    assert previous_record(block)["figures"]["inproc_steps_per_s"]["value_rounds"] is not None


def always(v, r) -> bool:
    return True


@pytest.mark.parametrize("rounds, met, passed", [
    ([1.0, 1.1, 1.2, 1.1, 1.0], True, 5),        # every round meets it
    ([1.0, 1.1, 1.9, 1.1, 1.0], True, 4),        # one round in five misses: still met
    ([1.0, 1.1, 1.9, 1.8, 1.0], False, 3),       # two miss: not met, though the median meets it
    ([1.6, 1.7, 1.9, 1.1, 1.0], False, 2),       # the median misses
])
def test_a_target_is_met_by_the_median_and_all_but_one_round_in_five(rounds, met, passed):
    check = lambda v, r: r <= 1.5                # a ratio target, as step_loop's
    verdict = judge(check, 1.0, statistics.median(rounds), None, rounds)
    assert verdict == {"met": met, "median_met": statistics.median(rounds) <= 1.5, "rounds": 5, "passed": passed}
    # the same on the value, through the table's rows
    figures = {"hc_step_us": {"value": 10 * statistics.median(rounds), "value_rounds": [10 * v for v in rounds]}}
    row = next(r for r in rows_of(figures) if r["figure"] == "hc_step_us")        # target ≤ 15 us
    assert (row["met"], row["passed"], row["rounds"]) == (verdict["met"], passed, 5)
    assert row["value_range"] == (10 * min(rounds), 10 * max(rounds))


def test_the_rule_without_rounds_and_with_fewer_or_more():
    assert [allowed_misses(n) for n in (1, 3, 4, 5, 9, 10)] == [0, 0, 0, 1, 1, 2]
    assert judge(lambda v, r: v <= 1, 0.5, None) == {"met": True, "median_met": True, "rounds": 0, "passed": 0}
    assert not judge(lambda v, r: v <= 1, 0.5, None, [0.5, 0.5, 2.0])["met"]   # 1 miss of 3 rounds is too many
    with pytest.raises(ValueError):
        judge(always, 1.0, 1.0, [1.0] * 5, [1.0] * 4)
    put(results := {}, "x", [3, 1, 2])
    assert results == {"x": 2.0, "x_rounds": [3.0, 1.0, 2.0]}
    # a reproduction none of whose attempts succeeded is an infinite round: a miss, and no more
    ratios = [1.0, 1.1, math.inf, 1.0, 1.1]
    figures = {"reproduce_wall_s": {"value": 20.0, "value_rounds": [20.0] * 5, "base": 18.0,
                                    "ratio": statistics.median(ratios), "ratio_rounds": ratios}}
    row = next(r for r in rows_of(figures) if r["figure"] == "reproduce_wall_s")     # ratio ≤ 1.2
    assert (row["met"], row["passed"], row["ratio_range"]) == (True, 4, (1.0, math.inf))


def synthetic_results(scale: float, date: str) -> dict:
    """Results with every figure of the table in five rounds, ``scale`` times a fixed pattern."""
    results: dict = {"date_utc": date, "quick": False, "loadavg_start": 1.0, "fmu_bench_s": 60.0,
                     "day_start": {"reference_loop_ms": 100.0 * scale, "syscall_loop_ms": 40.0, "wakeup_avg_us": 8.0,
                                   "loadavg": 1.0},
                     "day_end": {"reference_loop_ms": 101.0 * scale, "syscall_loop_ms": 41.0, "wakeup_avg_us": 9.0,
                                 "loadavg": 1.5},
                     "day_steal": 0.01, "sessions_scaling": {"1": 1000.0 * scale}}
    for key, base_key, *_ in TABLE:
        put(results, key, [scale * v for v in (1.0, 2.0, 3.0, 4.0, 5.0)])
        if base_key:
            results[base_key] = 2.0
        if key in RATIO_KEYS:
            put(results, RATIO_KEYS[key], [scale * v for v in (0.5, 1.0, 1.5, 2.0, 2.5)])
    return results


def test_markdown_shows_this_run_beside_the_previous_one(tmp_path):
    doc = tmp_path / "perf.md"
    doc.write_text(f"intro\n{MARK_BEGIN}\n{MARK_END}\nrest\n", encoding="utf-8")
    days = [(1.0, "2027-01-04 08:00 UTC", "aaaaaaa"), (2.0, "2027-01-05 08:00 UTC", "bbbbbbb"),
            (3.0, "2027-01-06 08:00 UTC", "ccccccc")]
    for scale, date, commit in days:
        update_markdown(doc, run_record(synthetic_results(scale, date), commit, "Some CPU, 2 cores"))
        text = doc.read_text(encoding="utf-8")
        assert text.startswith(f"intro\n{MARK_BEGIN}\n") and text.endswith(f"{MARK_END}\nrest\n")
        block = block_of(text)
        rows = parse_markdown_table(block)
        assert list(rows) == [key for key, *_ in TABLE]
        assert rows["step_loop_us"]["value"] == f"{3 * scale:.4g} ({scale:.4g}–{5 * scale:.4g})"
        assert rows["step_loop_us"]["ratio"] == f"{1.5 * scale:.4g} ({0.5 * scale:.4g}–{2.5 * scale:.4g})"
        assert sum(line.startswith(MARK_RUN) for line in block.splitlines()) == (1 if scale == 1.0 else 2)
        assert f"**This run**: full run of {date}, commit `{commit[:7]}`" in block
        assert f"reference loop {100 * scale:.0f} → {101 * scale:.0f} ms" in block
    # the third run's block: the second run beside it, the first dropped
    assert "commit `bbbbbbb`" in block and "aaaaaaa" not in block
    assert "**Previous run**: full run of 2027-01-05 08:00 UTC" in block
    assert rows["step_loop_us"]["previous value"] == "6 (2–10)" and rows["step_loop_us"]["previous ratio"] == "3 (1–5)"
    # step_loop's ratio ≤ 2: 4.5 this run (1 of 5 rounds meets it); 3 the previous run (2 of 5)
    assert rows["step_loop_us"]["met"] == "**no** (1/5 rounds)"
    assert rows["step_loop_us"]["previous met"] == "**no** (2/5 rounds)"
    assert rows["fmu_step_us"]["baseline (this · previous run)"] == "`fmu_bare_step_us` 2 · 2"
    assert "- This run: Aggregate lockstep steps/s by concurrent sessions: 1: 3000." in block
    assert "- Previous run: Aggregate lockstep steps/s by concurrent sessions: 1: 2000." in block


def test_the_slowest_day_on_record_stays_beside_this_run_and_the_previous_one(tmp_path):
    """A slow day (reference loop 300 ms) then two fast ones (100 ms): the third table shows the
    slow day beside them, and keeps it; a quick run is never that day; a slower one takes its place."""
    doc = tmp_path / "perf.md"
    doc.write_text(f"{MARK_BEGIN}\n{MARK_END}\n", encoding="utf-8")

    def add(scale: float, date: str, commit: str, quick: bool = False) -> str:
        results = synthetic_results(scale, date)
        results["quick"] = quick
        update_markdown(doc, run_record(results, commit, "Some CPU, 2 cores"))
        return block_of(doc.read_text(encoding="utf-8"))

    add(3.0, "2027-01-04 08:00 UTC", "slowday")
    block = add(1.0, "2027-01-05 08:00 UTC", "fast111")
    assert "Slowest day on record" not in block        # the slow day is the previous run: shown as such
    parse_markdown_table(block)
    block = add(1.0, "2027-01-06 08:00 UTC", "fast222")
    rows = parse_markdown_table(block, SLOW_COLUMNS)
    assert "**Slowest day on record**: full run of 2027-01-04 08:00 UTC, commit `slowday`" in block
    assert "reference loop 300 → 303 ms" in block
    assert sum(line.startswith(MARK_RUN) for line in block.splitlines()) == 3
    assert rows["step_loop_us"]["slowest-day value"] == "9 (3–15)" and rows["step_loop_us"]["value"] == "3 (1–5)"
    assert rows["fmu_step_us"]["baseline (this · previous · slowest day)"] == "`fmu_bare_step_us` 2 · 2 · 2"
    assert "- Slowest day: Aggregate lockstep steps/s by concurrent sessions: 1: 3000." in block
    block = add(5.0, "2027-01-07 08:00 UTC", "quick55", quick=True)   # slower, but a quick run
    assert "commit `slowday`" in block and "commit `fast222`" in block and "commit `fast111`" not in block
    add(1.0, "2027-01-08 08:00 UTC", "fast333")
    block = add(4.0, "2027-01-09 08:00 UTC", "slower4")                # the new slowest: shown as this run
    assert "Slowest day on record" not in block and "slowday" not in block
    block = add(1.0, "2027-01-10 08:00 UTC", "fast444")
    assert "Slowest day on record" not in block                        # it is the previous run now
    block = add(1.0, "2027-01-11 08:00 UTC", "fast555")
    assert "**Slowest day on record**: full run of 2027-01-09 08:00 UTC, commit `slower4`" in block


def test_a_table_from_before_runs_kept_their_data_is_shown_as_the_previous_run(tmp_path):
    doc = tmp_path / "perf.md"
    doc.write_text(f"{MARK_BEGIN}\n`python -m benchmarks`, full run of 2026-12-21 08:11 UTC, commit `b322611`.\n\n"
                   "| figure | value | baseline | ratio | target | met |\n|---|---|---|---|---|---|\n"
                   "| `step_loop_us` | 32.2 | `step_parts_us` 10.99 | 3.204 | ratio ≤ 2 (moonshot 1.3) | **no** |\n"
                   "| `inproc_steps_per_s` | 146,227 | — | — | ≥ 30000 | yes |\n\n"
                   f"Aggregate lockstep steps/s by concurrent sessions: 1: 3541.\n{MARK_END}\n", encoding="utf-8")
    update_markdown(doc, run_record(synthetic_results(1.0, "2027-01-04 08:00 UTC"), "aaaaaaa", "Some CPU, 2 cores"))
    block = block_of(doc.read_text(encoding="utf-8"))
    rows = parse_markdown_table(block)
    assert "**Previous run**: `python -m benchmarks`, full run of 2026-12-21 08:11 UTC, commit `b322611`." in block
    assert (rows["step_loop_us"]["previous value"], rows["step_loop_us"]["previous ratio"]) == ("32.2", "3.204")
    assert rows["step_loop_us"]["previous met"] == "**no**"            # judged again by today's target
    assert rows["inproc_steps_per_s"]["previous met"] == "yes"         # 146,227 ≥ 100,000
    assert rows["step_loop_us"]["baseline (this · previous run)"] == "`step_parts_us` 2 · 10.99"
    assert rows["hc_step_us"]["previous value"] == "—"                 # not in that table
    assert "- Previous run: Aggregate lockstep steps/s by concurrent sessions: 1: 3541." in block


def test_markdown_replaces_only_between_the_markers(tmp_path):
    doc = tmp_path / "perf.md"
    write_markdown(doc, f"{MARK_BEGIN}\none\n{MARK_END}\n")             # a new file: the block alone
    assert doc.read_text(encoding="utf-8") == f"{MARK_BEGIN}\none\n{MARK_END}\n"
    doc.write_text(f"intro\n\n{MARK_BEGIN}\none\n{MARK_END}\n\n## Next\n", encoding="utf-8")
    write_markdown(doc, f"{MARK_BEGIN}\ntwo\n{MARK_END}\n")
    write_markdown(doc, f"{MARK_BEGIN}\nthree\n{MARK_END}\n")            # re-running updates it again
    assert doc.read_text(encoding="utf-8") == f"intro\n\n{MARK_BEGIN}\nthree\n{MARK_END}\n\n## Next\n"


@pytest.mark.parametrize("text", ["no markers\n", f"{MARK_END}\n{MARK_BEGIN}\n",
                                  f"{MARK_BEGIN}\n{MARK_END}\n{MARK_BEGIN}\n{MARK_END}\n"])
def test_markdown_refuses_a_file_without_one_pair_of_markers(tmp_path, text):
    doc = tmp_path / "perf.md"
    doc.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match="expected one"):
        write_markdown(doc, f"{MARK_BEGIN}\nx\n{MARK_END}\n")
    assert doc.read_text(encoding="utf-8") == text
    with pytest.raises(SystemExit) as exc:        # the command refuses it before measuring anything
        main(["--markdown", str(doc)])
    assert exc.value.code == 2
