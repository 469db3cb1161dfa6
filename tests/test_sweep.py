"""Campaigns (orchestration/campaigns/): the sweep format, validation, results, resume, Dask."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w

from orchestration.campaigns import SweepError, load_sweep, resolve_runs, run_id, run_sweep, run_task
from orchestration.campaigns.execution import _SweepProgress
from orchestration.campaigns.results import read_progress, write_summary_csv
from wmr_cosim import cli

REPO = Path(__file__).resolve().parents[1]
BASE = REPO / "scenarios" / "paper_c2.toml"
HEADLINE = ("iae_paper", "isv_paper", "final_position_error")

#: Six short runs: three controllers, two seeds, one noise power (0.2 s = 200 steps each).
SMALL_SWEEP = f"""
base = {json.dumps(str(BASE))}
[set]
"simulation.duration" = 0.2
[[axis]]
key = "noise.power"
values = [1e-6, 1e-4]
log = true
[[axis]]
key = "simulation.seed"
start = 1
stop = 2
num = 2
[[axis]]
key = "controller.kind"
values = ["hc", "fc", "ftc"]
"""


def _write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _sweep_text(axes: str, head: str = "") -> str:
    return f"base = {json.dumps(str(BASE))}\n{head}\n{axes}"


def _read_csv(path: Path, drop_prefix: str | None = None) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if drop_prefix:
        rows = [{k: v for k, v in row.items() if not k.startswith(drop_prefix)} for row in rows]
    return rows


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    """The small sweep, run once on two local processes, keeping each run's files."""
    tmp = tmp_path_factory.mktemp("small_sweep")
    path = _write(tmp, SMALL_SWEEP)
    result = run_sweep(path, tmp / "out", workers=2, keep_runs=True, progress=False)
    return path, result


# -- the format ------------------------------------------------------------------------------------

@pytest.mark.parametrize("axis, values, log", [
    ('values = [0.1, 0.2, "x"]', (0.1, 0.2, "x"), False),
    ("start = 0.0\nstop = 1.0\nnum = 5", (0.0, 0.25, 0.5, 0.75, 1.0), False),
    ("start = 1\nstop = 20\nnum = 20", tuple(range(1, 21)), False),
    ("start = 0\nstop = 10\nnum = 3", (0, 5, 10), False),
    ("start = 0\nstop = 1\nnum = 3", (0.0, 0.5, 1.0), False),
    ("start = 1e-8\nstop = 1e-4\nnum = 5\nlog = true", (1e-8, 1e-7, 1e-6, 1e-5, 1e-4), True),
    ("start = 0.5\nstop = 0.5\nnum = 1", (0.5,), False),
    ("values = [1e-6, 1e-2]\nlog = true", (1e-6, 1e-2), True),
])
def test_axis_forms(tmp_path, axis, values, log):
    spec = load_sweep(_write(tmp_path, _sweep_text(f'[[axis]]\nkey = "robot.delta"\n{axis}')))
    (parsed,) = spec.axes
    assert parsed.values == pytest.approx(values) if parsed.numeric else parsed.values == values
    assert [type(v) for v in parsed.values] == [type(v) for v in values]
    assert parsed.log is log


@pytest.mark.parametrize("random, low, high, log", [
    ('{distribution = "uniform", low = 0.2, high = 0.4, n = 50, seed = 3}', 0.2, 0.4, False),
    ('{distribution = "loguniform", low = 1e-6, high = 1e-2, n = 50, seed = 3}', 1e-6, 1e-2, True),
    ('{distribution = "normal", mean = 0.3, std = 0.01, n = 50, seed = 3}', 0.2, 0.4, False),
])
def test_random_axis_is_reproducible_and_in_range(tmp_path, random, low, high, log):
    path = _write(tmp_path, _sweep_text(f'[[axis]]\nkey = "robot.delta"\nrandom = {random}'))
    first, again = load_sweep(path).axes[0], load_sweep(path).axes[0]
    assert first.values == again.values
    assert len(first.values) == 50 and len(set(first.values)) == 50
    assert all(low <= v <= high for v in first.values)
    assert first.log is log


def test_grid_runs_every_combination_last_axis_fastest(tmp_path):
    spec = load_sweep(_write(tmp_path, _sweep_text(
        '[[axis]]\nkey = "robot.delta"\nvalues = [0.2, 0.3]\n[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc", "ftc"]')))
    combos = spec.combinations()
    assert len(combos) == 6
    assert combos[:3] == [{"robot.delta": 0.2, "controller.kind": k} for k in ("hc", "fc", "ftc")]
    assert combos[3] == {"robot.delta": 0.3, "controller.kind": "hc"}


def test_zip_pairs_the_ith_values(tmp_path):
    spec = load_sweep(_write(tmp_path, _sweep_text(
        '[[axis]]\nkey = "robot.delta"\nvalues = [0.2, 0.3]\n[[axis]]\nkey = "simulation.seed"\nvalues = [7, 8]',
        head='combine = "zip"')))
    assert spec.combinations() == [{"robot.delta": 0.2, "simulation.seed": 7},
                                   {"robot.delta": 0.3, "simulation.seed": 8}]


def test_resolved_sweep_toml_is_a_sweep_with_the_same_runs(tmp_path):
    spec = load_sweep(_write(tmp_path, SMALL_SWEEP))
    again = load_sweep(_write(tmp_path, spec.to_toml(), name="resolved.toml"))
    assert [r.run_id for r in resolve_runs(again)] == [r.run_id for r in resolve_runs(spec)]
    assert again.axes == spec.axes and again.fixed == spec.fixed


def test_run_id_is_the_hash_of_the_resolved_data(tmp_path):
    runs = resolve_runs(load_sweep(_write(tmp_path, SMALL_SWEEP)))
    assert len({r.run_id for r in runs}) == len(runs) == 12
    assert all(r.run_id == run_id(r.data) and len(r.run_id) == 16 for r in runs)
    assert runs[0].data["simulation"]["duration"] == 0.2 and runs[0].data["noise"]["power"] == [1e-6] * 4


# -- validation ------------------------------------------------------------------------------------

_AXIS = '[[axis]]\nkey = "robot.delta"\n'


@pytest.mark.parametrize("text, match", [
    (_sweep_text(_AXIS + "values = [0.3]", head="colour = 1"), r"sweep\.toml: colour: got 1, expected a known key"),
    (_sweep_text(_AXIS + "values = [0.3]\nstep = 2"), r"axis\[0\]\.step: got 2, expected one of: key, values"),
    (_sweep_text(_AXIS + "values = [0.3]\nstart = 1"), r"axis\[0\] \(robot\.delta\): got 'values, range', "
                                                       r"expected exactly one of"),
    (_sweep_text(_AXIS), r"axis\[0\] \(robot\.delta\): got 'no values', expected exactly one of"),
    (_sweep_text(_AXIS + "start = 0.1\nstop = 0.4"), r"axis\[0\] \(robot\.delta\)\.num: got None, "
                                                     r"expected start, stop and num together"),
    (_sweep_text(_AXIS + "start = 0.1\nstop = 0.4\nnum = 2.5"), r"\.num: got 2\.5, expected an integer >= 1"),
    (_sweep_text(_AXIS + "start = 0.0\nstop = 0.4\nnum = 3\nlog = true"),
     r"\.start: got 0\.0, expected a number > 0 for a log range"),
    (_sweep_text(_AXIS + "values = []"), r"\.values: got \[\], expected a non-empty list"),
    (_sweep_text(_AXIS + 'values = [0.3]\nlog = "yes"'), r"\.log: got 'yes', expected true or false"),
    (_sweep_text(_AXIS + 'random = {distribution = "beta", n = 2, seed = 0}'),
     r"\.random\.distribution: got 'beta', expected one of 'uniform', 'loguniform', 'normal'"),
    (_sweep_text(_AXIS + 'random = {distribution = "uniform", low = 1, high = 0, n = 2, seed = 0}'),
     r"\.random\.high: got 0, expected a number > low = 1"),
    (_sweep_text(_AXIS + 'random = {distribution = "normal", mean = 0.3, n = 2, seed = 0}'),
     r"\.random\.std: got None, expected distribution, n, seed, mean, std"),
    (_sweep_text(_AXIS + "values = [0.3]\n" + _AXIS + "values = [0.2]"),
     r"axis\[1\]\.key: got 'robot\.delta', expected each key swept by one axis only"),
    (_sweep_text(_AXIS + "values = [0.3]", head='[set]\n"robot.delta" = 0.2'),
     r"axis\[0\]\.key: got 'robot\.delta', expected a key not also fixed in \[set\]"),
    (_sweep_text(_AXIS + 'values = [0.3]\n[[axis]]\nkey = "simulation.seed"\nvalues = [1, 2]', head='combine = "zip"'),
     r"axis\[1\] \(simulation\.seed\): got '2 values', expected 1 values, as axis\[0\]"),
    (_sweep_text(_AXIS + "values = [0.3]", head='combine = "product"'), r"combine: got 'product', expected one of"),
    (_sweep_text("", head=""), r"axis: got None, expected one or more \[\[axis\]\] tables"),
    (_sweep_text('[[axis]]\nkey = "noise power"\nvalues = [1]'), r"axis\[0\]\.key: got 'noise power', expected a dotted"),
    ('[[axis]]\nkey = "robot.delta"\nvalues = [0.3]', r"base: got None, expected the base scenario file"),
    ('base = "nowhere.toml"\n' + _AXIS + "values = [0.3]", r"base: got 'nowhere\.toml', expected an existing"),
    ("base = [", r"file: got 'invalid TOML', expected valid TOML"),
])
def test_bad_sweep_files_are_refused_with_file_key_got_expected(tmp_path, text, match):
    with pytest.raises(SweepError, match=match):
        load_sweep(_write(tmp_path, text))


@pytest.mark.parametrize("axis, match", [
    ('key = "noise.power"\nvalues = [1e-4, -1.0]',
     r"sweep\.toml: run 1 \(noise\.power = -1\.0\): .*paper_c2\.toml: noise\.power: got -1\.0, expected"),
    ('key = "controller.kind"\nvalues = ["hc", "pid"]',
     r"run 1 \(controller\.kind = 'pid'\): .*paper_c2\.toml: controller\.kind: got 'pid', expected one of"),
    ('key = "simulation.colour"\nvalues = [1]',
     r"run 0 \(simulation\.colour = 1\): .*paper_c2\.toml: simulation\.colour: got 1, expected a known key"),
])
def test_a_bad_value_fails_with_the_scenario_message_naming_the_run(tmp_path, axis, match):
    spec = load_sweep(_write(tmp_path, _sweep_text(f"[[axis]]\n{axis}")))
    with pytest.raises(SweepError, match=match):
        resolve_runs(spec)


def test_identical_runs_are_refused(tmp_path):
    spec = load_sweep(_write(tmp_path, _sweep_text('[[axis]]\nkey = "robot.delta"\nvalues = [0.3, 0.30]')))
    with pytest.raises(SweepError, match=r"run 1 \(robot\.delta = 0\.3\): got 'the same scenario as run 0'"):
        resolve_runs(spec)


@pytest.mark.parametrize("extra, axis, match", [
    ([], 'key = "noise.power"\nvalues = [1e-4, -1.0]', r"wmr-cosim: .*run 1 \(noise\.power = -1\.0\)"),
    ([], 'key = "robot.delta"\nvalue = [0.3]', r"wmr-cosim: .*axis\[0\]\.value: got \[0\.3\], expected one of"),
])
def test_cli_bad_input_exits_2_before_anything_runs(tmp_path, capsys, extra, axis, match):
    path = _write(tmp_path, _sweep_text(f"[[axis]]\n{axis}"))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet", *extra]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not out.exists()


def test_cli_refuses_zero_workers_naming_the_option(tmp_path, capsys):
    path = _write(tmp_path, _sweep_text('[[axis]]\nkey = "robot.delta"\nvalues = [0.3]'))
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", str(path), "--out", str(out), "--quiet", "--workers", "0"])
    assert exc.value.code == 2
    assert "argument --workers: got '0', expected an integer >= 1" in capsys.readouterr().err
    assert not out.exists()


# -- results ---------------------------------------------------------------------------------------

def test_sweep_writes_runs_summary_figures_and_run_directories(small_sweep):
    path, result = small_sweep
    out = result.out_dir
    rows = _read_csv(out / "runs.csv")
    assert [int(r["index"]) for r in rows] == list(range(12))
    assert [r["controller.kind"] for r in rows[:3]] == ["hc", "fc", "ftc"]
    assert all(r["status"] == "ok" for r in rows)
    for column in ("run_id", "noise.power", "simulation.seed", "message", "iae_paper.x", "isv_paper",
                   "l2.channel1.ratio", "timing.wall_s", "final_position_error"):
        assert column in rows[0]
    assert rows[0]["l2.channel1.ratio"] and not rows[1]["l2.channel1.ratio"]   # HC only
    assert "started" not in rows[0]

    summary = _read_csv(out / "summary.csv")
    assert [(s["controller"], s["axis"], s["value"]) for s in summary] == [
        (c, "noise.power", v) for c in ("hc", "fc", "ftc") for v in ("1e-06", "0.0001")]
    assert all(s["runs"] == "2" and s["ok"] == "2" for s in summary)
    # the median of two runs is their mean
    hc_rows = [r for r in rows if r["controller.kind"] == "hc" and r["noise.power"] == "1e-06"]
    assert float(summary[0]["iae_paper.x.median"]) == pytest.approx(
        sum(float(r["iae_paper.x"]) for r in hc_rows) / 2, rel=1e-12)

    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert figures == ["bands_noise_power.png", "box_noise_power.png"]
    assert all(0 < (out / "figures" / f).stat().st_size < 200_000 for f in figures)
    assert load_sweep(out / "sweep.toml").axes == load_sweep(path).axes
    for row in rows:
        kept = json.loads((out / "runs" / row["run_id"] / "metrics.json").read_text())
        assert kept["iae_paper"]["x"] == float(row["iae_paper.x"])
    assert len((out / "results.jsonl").read_text().splitlines()) == 12


def _toml_value(value) -> str:
    return tomli_w.dumps({"v": value}).partition("=")[2].strip()


def test_sweep_metrics_equal_individual_cli_runs(small_sweep, tmp_path, capsys):
    """Correct by construction: each sweep run is `wmr-cosim run BASE --link inproc --set ...`."""
    _, result = small_sweep
    spec = load_sweep(small_sweep[0])
    for record in result.records[:6] + result.records[-3:]:
        settings = {**spec.fixed, **record["values"]}
        out = tmp_path / record["run_id"]
        argv = ["run", str(BASE), "--link", "inproc", "--no-figures", "--out", str(out)]
        for key, value in settings.items():
            argv += ["--set", f"{key}={_toml_value(value)}"]
        assert cli.main(argv) == 0
        alone = json.loads((out / "metrics.json").read_text())
        assert alone["seed"] == record["values"]["simulation.seed"]
        for key in HEADLINE:
            assert alone[key] == record["metrics"][key], (record["values"], key)
    capsys.readouterr()


def test_sweep_through_a_dask_cluster_gives_the_same_metrics(small_sweep, tmp_path):
    distributed = pytest.importorskip("distributed")
    path, local = small_sweep
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        result = run_sweep(path, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    assert [r["run_id"] for r in result.records] == [r["run_id"] for r in local.records]
    assert all(r["status"] == "ok" for r in result.records)
    for mine, theirs in zip(result.records, local.records):
        assert {k: mine["metrics"][k] for k in HEADLINE} == {k: theirs["metrics"][k] for k in HEADLINE}
    assert (_read_csv(tmp_path / "dask" / "summary.csv")
            == _read_csv(local.out_dir / "summary.csv"))
    assert not (tmp_path / "dask" / "runs").exists()


def test_failed_runs_are_recorded_and_the_sweep_carries_on(tmp_path):
    path = _write(tmp_path, _sweep_text('[[axis]]\nkey = "faults.controller_crash_time"\nvalues = [0.05, 1.0]',
                                        head='[set]\n"simulation.duration" = 0.2'))
    result = run_sweep(path, tmp_path / "out", workers=1, progress=False)
    assert [r["status"] for r in result.records] == ["controller_lost", "ok"]
    assert result.complete and result.failed == 1
    rows = _read_csv(tmp_path / "out" / "runs.csv")
    assert rows[0]["status"] == "controller_lost" and "crash" in rows[0]["message"]
    summary = _read_csv(tmp_path / "out" / "summary.csv")
    assert [(s["value"], s["ok"], s["diverged"]) for s in summary] == [("0.05", "0", "1"), ("1.0", "1", "1")]


def test_a_worker_exception_is_recorded_as_error():
    task = {"index": 3, "run_id": "abc", "values": {"robot.delta": 0.3}, "data": {"simulation": {}},
            "source": str(BASE), "base_dir": str(BASE.parent), "out_dir": None}
    record = run_task(task)
    assert record["status"] == "error" and record["index"] == 3
    assert record["metrics"]["message"].startswith("KeyError")


def _record(status: str, fpe: float, iae: float, controller: str = "hc", power: float = 1e-4) -> dict:
    return {"index": 0, "run_id": "x", "values": {"noise.power": power, "controller.kind": controller},
            "status": status, "metrics": {"status": status, "final_position_error": fpe,
                                          "iae_paper": {"x": iae, "y": iae, "theta": iae, "phi": iae},
                                          "isv_paper": iae}}


def test_summary_counts_divergence_and_takes_statistics_over_finished_runs(tmp_path):
    spec = load_sweep(_write(tmp_path, _sweep_text(
        '[[axis]]\nkey = "noise.power"\nvalues = [1e-4]\n[[axis]]\nkey = "controller.kind"\nvalues = ["hc"]',
        head="divergence_threshold = 0.5")))
    records = [_record("ok", 0.1, 1.0), _record("ok", 0.2, 3.0), _record("ok", 0.7, 5.0),
               _record("ok", math.inf, 7.0), _record("diverged", 0.1, 1e9)]
    write_summary_csv(tmp_path / "summary.csv", spec, records, "hc")
    (row,) = _read_csv(tmp_path / "summary.csv")
    assert (row["runs"], row["ok"], row["diverged"]) == ("5", "4", "3")
    assert float(row["iae_paper.x.mean"]) == 4.0 and float(row["iae_paper.x.median"]) == 4.0
    assert float(row["iae_paper.x.std"]) == pytest.approx(math.sqrt(20 / 3))
    assert float(row["iae_paper.x.p95"]) == pytest.approx(6.7)
    assert float(row["final_position_error.mean"]) == pytest.approx(1.0 / 3)   # inf left out


# -- resume ----------------------------------------------------------------------------------------

RESUME_SWEEP = f"""
base = {json.dumps(str(BASE))}
[set]
"simulation.duration" = 1.5
[[axis]]
key = "simulation.seed"
start = 1
stop = 5
num = 5
[[axis]]
key = "controller.kind"
values = ["hc", "fc"]
"""


def test_a_killed_sweep_resumes_and_equals_an_uninterrupted_one(tmp_path):
    path = _write(tmp_path, RESUME_SWEEP)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "wmr_cosim", "sweep", str(path), "--out", str(killed),
                             "--workers", "1", "--quiet"], cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    progress = killed / "results.jsonl"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if progress.exists() and len(progress.read_bytes().splitlines()) >= 3:
                break
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)   # the sweep and its worker: a hard crash
        proc.wait()
    lines = progress.read_bytes().splitlines()
    assert 3 <= len(lines) < 10, proc.stderr.read().decode()
    with open(progress, "ab") as f:   # a run torn mid-write
        f.write(b'{"index": 9, "run_id": "torn", "sta')
    assert len(read_progress(progress)) == len(lines)
    assert progress.read_bytes().endswith(b"\n")

    resumed = run_sweep(path, killed, workers=2, progress=False)
    assert resumed.ran == 10 - len(lines)
    whole = run_sweep(path, tmp_path / "whole", workers=2, progress=False)
    assert whole.ran == 10
    assert _read_csv(killed / "runs.csv", "timing.") == _read_csv(tmp_path / "whole" / "runs.csv", "timing.")
    assert (killed / "summary.csv").read_bytes() == (tmp_path / "whole" / "summary.csv").read_bytes()
    assert len(progress.read_bytes().splitlines()) == 10
    assert not (killed / "runs").exists()

    again = run_sweep(path, killed, workers=1, progress=False)   # nothing left to do
    assert again.ran == 0 and (killed / "summary.csv").read_bytes() == (tmp_path / "whole" / "summary.csv").read_bytes()


def test_max_runs_leaves_a_partial_sweep_that_the_next_call_finishes(tmp_path):
    path = _write(tmp_path, _sweep_text('[[axis]]\nkey = "simulation.seed"\nvalues = [1, 2, 3]',
                                        head='[set]\n"simulation.duration" = 0.1'))
    first = run_sweep(path, tmp_path / "out", workers=1, progress=False, max_runs=1)
    assert first.ran == 1 and [r["index"] for r in first.records] == [0]
    second = run_sweep(path, tmp_path / "out", workers=1, progress=False)
    assert second.ran == 2 and [r["index"] for r in second.records] == [0, 1, 2]


# -- progress --------------------------------------------------------------------------------------

class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_in_a_log_prints_a_line_every_ten_percent():
    stream = io.StringIO()
    meter = _SweepProgress(total=40, already_done=0, stream=stream)
    for i in range(40):
        meter.update(failed=i % 10 == 0)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[0].startswith("sweep 4/40 ( 10.0%)") and lines[-1].startswith("sweep 40/40 (100.0%)")
    assert "runs/s" in lines[-1] and "s left" in lines[-1] and lines[-1].endswith("4 failed")


def test_progress_on_a_terminal_redraws_one_line_and_says_it_resumes():
    stream = _Tty()
    meter = _SweepProgress(total=10, already_done=4, stream=stream)
    for _ in range(6):
        meter.update(failed=False)
    meter.close()
    text = stream.getvalue()
    assert text.startswith("sweep: 4 of 10 runs already done, resuming\n")
    assert "\rsweep 10/10 (100.0%)" in text and text.endswith("\n")
    assert text.count("\n") == 2
