"""Smoke test of the benchmark command: it runs and reports every figure (no timing asserts)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.__main__ import MARK_BEGIN, MARK_END, TABLE, main, split_markers, write_markdown

ROOT = Path(__file__).resolve().parent.parent

KEYS = ("fmu_step_us", "fmu_bare_step_us", "hc_step_us", "inproc_steps_per_s", "lockstep_steps_per_s",
        "pingpong_rtt_us", "lockstep_vs_pingpong", "realtime_miss_rate", "realtime_p99_lateness_us",
        "pacing_floor_p99_us", "reproduce_wall_s", "reproduce_messaging_floor_s", "rss_mb_20s", "rss_growth_mb_long",
        "lowlatency_pingpong_rtt_us", "lowlatency_lockstep_steps_per_s", "lowlatency_lockstep_vs_pingpong",
        "rt_idle_miss_rate", "rt_idle_p99_lateness_us", "rt_idle_floor_p99_us", "rt_load_miss_rate",
        "rt_load_rt_miss_rate", "rt_load_rt_p99_lateness_us", "rt_load_rt_max_rate_hz")


def parse_markdown_table(block: str) -> dict[str, dict[str, str]]:
    """The rows of a ``--markdown`` table by figure, each a dict of its six cells; a figure
    seen twice fails the calling test."""
    lines = block.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("| figure |"))
    columns = [c.strip() for c in lines[header].strip("|").split("|")]
    assert columns == ["figure", "value", "baseline", "ratio", "target", "met"]
    assert re.fullmatch(r"\|(---\|){6}", lines[header + 1])
    rows: dict[str, dict[str, str]] = {}
    for line in lines[header + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == 6, line
        figure = cells[0].strip("`")
        assert figure not in rows, f"{figure} twice"
        rows[figure] = dict(zip(columns, cells))
    return rows


def test_quick_benchmarks_report_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    doc = tmp_path / "doc.md"
    doc.write_text(f"# Before\n\ntext\n{MARK_BEGIN}\nan old table\n{MARK_END}\nafter\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--json", str(out),
                           "--markdown", str(doc)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    for key in KEYS:
        assert isinstance(results[key], (int, float)) and math.isfinite(results[key]), key
    assert set(results["sessions_scaling"]) == {"1", "2", "4", "8"}
    assert all(math.isfinite(v) and v > 0 for v in results["sessions_scaling"].values())
    assert {row["figure"] for row in results["table"]} >= {"fmu_step_us", "inproc_steps_per_s", "rss_mb_20s"}
    assert "figure" in proc.stdout.splitlines()[0]       # the table header

    # the Markdown table went between the markers, the rest of the document kept
    text = doc.read_text(encoding="utf-8")
    assert text.startswith(f"# Before\n\ntext\n{MARK_BEGIN}\n") and text.endswith(f"\n{MARK_END}\nafter\n")
    assert "an old table" not in text
    head, tail = split_markers(text)
    block = text[len(head):len(text) - len(tail)]
    header_line = block.splitlines()[1]
    assert "quick run" in header_line and "commit `" in header_line and "cores" in header_line
    assert re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", header_line)
    rows = parse_markdown_table(block)
    assert list(rows) == [key for key, *_ in TABLE]          # every figure once, in the table's order
    for row in results["table"]:
        md = rows[row["figure"]]
        assert md["met"] == {True: "yes", False: "**no**", None: "—"}[row["met"]]
        if isinstance(row["value"], float) and math.isfinite(row["value"]):
            assert math.isclose(float(md["value"].replace(",", "")), row["value"], rel_tol=1e-3, abs_tol=0.5), row["figure"]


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
