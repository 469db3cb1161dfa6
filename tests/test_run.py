"""End-to-end runs: every output written, the three links give identical numbers, the master
works against a mock slave, and ``reproduce`` on shortened runs writes its table, claims and
figures."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller_service.laws import make_law
from wmr_cosim.cli import main as cli_main
from orchestration.injectors import make_noise
from orchestration.links import InprocLink
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import COLUMNS, read_timeseries
from controller_service.references import Sinusoid
from orchestration.scenario import load_scenario

from _plant_rk4 import closed_loop, rk4_step

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


class RK4Plant:
    """A mock slave with FmuPlant's interface: the plain-Python RK4 of the kinematics."""

    def __init__(self, scenario):
        self.q = scenario.initial_state()
        self.h = scenario.step
        self.geometry = scenario.geometry
        self.closed = False

    def outputs(self):
        return (*self.q, 0.0, 0.0, 0.0, 0.0)

    def step(self, v1, v2, d_ext=None):
        self.q = rk4_step(self.q, (v1, v2), self.h, l=self.geometry.l, phi_max=self.geometry.phi_max)
        return self.outputs()

    def close(self):
        self.closed = True


def test_master_against_a_mock_slave_matches_the_plain_closed_loop(tmp_path):
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 2.0})
    plants = []
    result = run_scenario(scenario, tmp_path, InprocLink(),
                          plant_factory=lambda s: plants.append(RK4Plant(s)) or plants[-1])
    assert result.status == "ok" and plants[0].closed
    reference = Sinusoid(amplitude=1.0, omega=math.pi)
    expected = [v for _, _, _, v, _ in closed_loop(make_law("hc"), 2000, reference=reference.sample)]
    ts = read_timeseries(tmp_path / "timeseries.csv")
    assert list(zip(ts["v1"], ts["v2"])) == expected        # CSV holds the exact numbers
    assert ts["time"][1] == 1e-3 and ts["time"][-1] == 1999 * 1e-3


def test_a_run_that_fails_keeps_its_rows_and_says_why(tmp_path):
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0})

    class BreaksAt500(RK4Plant):
        def step(self, v1, v2, d_ext=None):
            if len(self.calls) == 500:
                raise RuntimeError("actuator fault")
            self.calls.append(1)
            return super().step(v1, v2, d_ext)

    def factory(s):
        p = BreaksAt500(s)
        p.calls = []
        return p

    result = run_scenario(scenario, tmp_path, InprocLink(), plant_factory=factory)
    assert result.status == "error"
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["status"] == "error" and "actuator fault" in metrics["message"]
    assert metrics["steps"] == 501
    with open(tmp_path / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(COLUMNS) and len(rows) == 1 + 501
    assert all(len(r) == len(COLUMNS) for r in rows)


def _run_cli(scenario: Path, out: Path, *extra: str) -> int:
    return cli_main(["run", str(scenario), "--out", str(out), *extra])


def test_end_to_end_run_over_the_embedded_zenoh_link_writes_every_output(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIOS / "paper_c2.toml"),
                           "--out", str(out), "--set", "simulation.duration=1.5", "--seed", "3"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == str(out)
    for name in ("timeseries.csv", "metrics.json", "scenario.toml", "figures/errors.png", "figures/path.png",
                 "figures/commands.png", "figures/l2_gain.png"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    for key in ("controller", "scenario", "seed", "steps", "status", "iae_paper", "isv_paper", "iae", "ise", "isv",
                "final_position_error", "l2", "timing"):
        assert key in m, key
    assert m["status"] == "ok" and m["link"] == "zenoh" and m["seed"] == 3 and m["steps"] == 1500
    assert set(m["l2"]) == {"channel1", "channel2"}
    assert set(m["l2"]["channel1"]) >= {"int_zz", "int_ww", "ratio"}
    assert set(m["timing"]) >= {"wall_s", "steps_per_s", "rtt_us", "deadline_misses", "stale_commands"}
    assert set(m["timing"]["rtt_us"]) >= {"p50", "p99", "max"}
    ts = read_timeseries(out / "timeseries.csv")
    assert len(ts["time"]) == 1500 and list(ts) == list(COLUMNS)
    assert np.std(ts["x_meas"] - ts["x"]) == pytest.approx(math.sqrt(0.1), rel=0.1)   # C2's noise is in q̂
    assert load_scenario(out / "scenario.toml").seed == 3


@pytest.mark.parametrize("kind", ["hc", "fc", "ftc"])
def test_the_three_links_give_identical_numbers(tmp_path, service, kind):
    scenario = SCENARIOS / "paper_c2.toml"
    common = ["--set", "simulation.duration=1", "--set", f"controller.kind={kind}", "--no-figures"]
    assert _run_cli(scenario, tmp_path / "inproc", "--link", "inproc", *common) == 0
    assert _run_cli(scenario, tmp_path / "embedded", *common) == 0
    assert _run_cli(scenario, tmp_path / "connect", "--connect", service.endpoint,
                    "--service-id", service.service_id, *common) == 0
    # The embedded service and this client both on Zenoh's low-latency transport.
    assert _run_cli(scenario, tmp_path / "lowlatency", "--zenoh-low-latency", *common) == 0
    remote = ("embedded", "connect", "lowlatency")
    metrics = {name: json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("inproc", *remote)}
    keys = ("iae_paper", "isv_paper", "iae", "ise", "isv", "final_position_error", "l2", "steps", "status")
    for name in remote:
        assert {k: metrics[name][k] for k in keys} == {k: metrics["inproc"][k] for k in keys}
    series = {name: read_timeseries(tmp_path / name / "timeseries.csv") for name in metrics}
    for column in COLUMNS:
        if column == "rtt_us":
            continue
        for name in remote:
            assert np.array_equal(series["inproc"][column], series[name][column], equal_nan=True), (name, column)


def test_same_seed_same_numbers_other_seed_other_numbers(tmp_path):
    scenario = SCENARIOS / "paper_c2.toml"
    common = ["--link", "inproc", "--set", "simulation.duration=0.5", "--no-figures"]
    for name, seed in (("a", "1"), ("b", "1"), ("c", "2")):
        assert _run_cli(scenario, tmp_path / name, "--seed", seed, *common) == 0
    m = {n: json.loads((tmp_path / n / "metrics.json").read_text())["iae_paper"] for n in "abc"}
    assert m["a"] == m["b"] and m["a"] != m["c"]


def test_reproduce_on_shortened_runs_writes_table_claims_and_figures(tmp_path):
    out = tmp_path / "rep"
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "reproduce", "--out", str(out),
                           "--set", "simulation.duration=1"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    table = (out / "table1.md").read_text()
    for run in ("HC C1", "HC C2", "FTC C1", "FTC C2", "FC C1", "FC C2"):
        assert f"| {run} | ok |" in table
    with open(out / "table1.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    hc_c1 = next(r for r in rows if r["run"] == "HC C1")
    assert float(hc_c1["IAE e_x paper"]) == 1237.6
    ours = json.loads((out / "runs" / "hc_c1" / "metrics.json").read_text())["iae_paper"]["x"]
    assert float(hc_c1["IAE e_x ours"]) == pytest.approx(ours)
    assert float(hc_c1["IAE e_x ratio"]) == pytest.approx(ours / 1237.6)
    claims = (out / "claims.md").read_text()
    assert "C1: FTC has the lowest IAE of e_x" in claims and "C2: HC has the lowest ISV" in claims
    for name in ("fig3_c1_errors.png", "fig4_c2_errors.png", "fig5_l2_gain.png", "paths_c1.png", "paths_c2.png"):
        assert (out / "figures" / name).stat().st_size > 10_000, name
    assert "reproduce" in proc.stderr          # the progress display


def test_a_reproduction_whose_runs_all_fail_writes_its_table_and_claims_and_says_why(tmp_path):
    # the embedded service killed before the first step: every run ends controller_lost at its
    # first step, with sums of nothing (C2/C1 ratios 0/0)
    out = tmp_path / "rep"
    proc = subprocess.run([sys.executable, "-m", "wmr_cosim", "reproduce", "--out", str(out),
                           "--set", "faults.controller_crash_time=0", "--set", "simulation.duration=0.05", "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    table = (out / "table1.md").read_text()
    for run in ("HC C1", "HC C2", "FTC C1", "FTC C2", "FC C1", "FC C2"):
        assert f"| {run} | controller_lost |" in table
    claims = (out / "claims.md").read_text()
    assert "**6 of 6 runs did not end ok:** hc_c1 (controller_lost, 0 steps)" in claims
    assert claims.index("did not end ok") < claims.index("| claim | verdict |")
    assert re.search(r"\| C2: HC stays close to C1 \(C2/C1 IAE of e_y, e_theta, e_phi ≤ 2×\) \| does not hold \| "
                     r"geometric mean n/a× \(\S+×, \S+×, \S+×\) \|", claims), claims


@pytest.mark.serial
def test_realtime_run_is_paced_and_records_its_timing(tmp_path):
    out = tmp_path / "rt"
    # a generous watchdog: this test checks the pacing and the records, not the machine's jitter
    code = _run_cli(SCENARIOS / "paper_c1.toml", out, "--mode", "realtime", "--set", "simulation.duration=2",
                    "--set", "realtime.watchdog=0.5", "--no-figures")
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "realtime" and m["status"] == "ok" and m["steps"] == 2000
    timing = m["timing"]
    # paced to the wall clock: a run that is not paced takes ~0.1 s for its 2,000 steps. Not an
    # upper bound near 2 s: on a loaded 2-core machine the run's start-up and a late tick made it
    # 2.43 and 2.88 s in two fresh-clone CI runs; 3x catches a loop that no longer keeps time.
    assert 2.0 * 0.95 <= timing["wall_s"] <= 3 * 2.0
    assert timing["rtt_us"] is None                                  # no round trips in real time
    for key in ("lateness_us", "cmd_age_us"):
        assert set(timing[key]) == {"p50", "p99", "max", "mean"}
        assert 0.0 <= timing[key]["p50"] <= timing[key]["p99"] <= timing[key]["max"]
    assert isinstance(timing["deadline_misses"], int) and isinstance(timing["stale_commands"], int)
    ts = read_timeseries(out / "timeseries.csv")
    assert len(ts["time"]) == 2000 and np.isnan(ts["rtt_us"]).all()
    assert set(np.unique(ts["stale"])) <= {0.0, 1.0}
    assert (ts["cmd_age_us"] >= 0).all()
    assert m["final_position_error"] < 0.2                           # and it still tracks


def test_a_law_that_blows_up_ends_the_run_diverged(tmp_path):
    class BlowsUpAt10(InprocLink):
        def step(self, k, q, ref, *, reset=False):
            v1, v2, diag = super().step(k, q, ref, reset=reset)
            return (math.inf if k >= 10 else v1), v2, diag

    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0})
    result = run_scenario(scenario, tmp_path, BlowsUpAt10(), plant_factory=RK4Plant)
    assert result.status == "diverged" and result.exit_code == 1
    assert "not finite at step 10" in result.metrics["message"]
    assert result.metrics["steps"] == 10
    assert len(read_timeseries(tmp_path / "timeseries.csv")["time"]) == 10


def test_the_series_of_a_run_is_its_csv_number_for_number(tmp_path):
    from orchestration.recorders.timeseries import read_timeseries

    scenario = load_scenario(SCENARIOS / "paper_c2.toml", {"simulation.duration": 0.8})
    result = run_scenario(scenario, tmp_path, InprocLink(), link_name="inproc", keep_series=True)
    csv = read_timeseries(tmp_path / "timeseries.csv")
    assert result.columns == tuple(csv)
    assert result.series.shape == (800, len(result.columns))
    for j, name in enumerate(result.columns):
        assert np.array_equal(result.series[:, j], csv[name], equal_nan=True), name
    bare = run_scenario(scenario, None, InprocLink(), keep_series=False)
    assert bare.series is None and bare.metrics["iae"] == result.metrics["iae"]


def test_jacobi_coupling_gives_the_controller_the_last_measurement_and_the_plant_the_last_command(tmp_path):
    """simulation.coupling = "jacobi": step k's law sees q̂_{k-1} (q̂_0 at k = 0); the plant holds v_{k-1}, 0 first."""
    import wmr_cosim

    base = {"simulation.duration": 0.05}
    feed = wmr_cosim.run(SCENARIOS / "paper_c2.toml", link="inproc", overrides=base)
    jac = wmr_cosim.run(SCENARIOS / "paper_c2.toml", link="inproc", overrides={**base, "simulation.coupling": "jacobi"})
    assert jac["v1"][0] == 0.0 and jac["v2"][0] == 0.0
    # the measurement the controller saw: q + n of the step before, from the run's own noise
    noise = make_noise(jac.scenario.data["noise"], jac.scenario.step, jac.scenario.seed)
    for k in range(1, 10):
        q_prev = tuple(jac[c][k - 1] for c in ("x", "y", "theta", "phi"))
        assert tuple(jac[f"{c}_meas"][k] for c in ("x", "y", "theta", "phi")) == noise.apply(k - 1, q_prev)
    assert tuple(jac[f"{c}_meas"][0] for c in ("x", "y", "theta", "phi")) == \
        tuple(feed[f"{c}_meas"][0] for c in ("x", "y", "theta", "phi"))
    # the first law step is the same in both couplings: feedthrough applies it at once, jacobi one step later
    assert (jac["v1"][1], jac["v2"][1]) == (feed["v1"][0], feed["v2"][0])


@pytest.mark.serial
def test_ctrl_c_on_a_real_time_run_keeps_what_it_derived(tmp_path):
    """Ctrl-C reaches the whole process group, the CSV writer too (which derives a real-time
    run's rows): the writer lives on to write them and hand the sums back."""
    import os
    import signal

    out = tmp_path / "rt"
    proc = subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", str(SCENARIOS / "paper_c1.toml"), "--out",
                             str(out), "--mode", "realtime", "--link", "inproc", "--rt-priority", "0", "--no-figures",
                             "--set", "simulation.duration=30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            # as a terminal's foreground job has it, however pytest was started: a
                            # process started in the background of a script inherits SIGINT ignored
                            # (POSIX), and Python then installs no KeyboardInterrupt for it
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:   # until the run is under way
            if (out / "timeseries.csv").exists() and len((out / "timeseries.csv").read_text().splitlines()) > 500:
                break
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)   # as a terminal's Ctrl-C: every process of the group
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted", stderr
    steps = metrics["steps"]
    assert 0 < steps < 30000
    assert len(read_timeseries(out / "timeseries.csv")["time"]) == steps
    assert all(value > 0 for value in metrics["iae_paper"].values()), metrics["iae_paper"]


class OneStepBehindLink(InprocLink):
    """A real-time link whose commands arrive a step after their measurement, as over a network:
    latest() is the command of the measurement before the last one, come when that one went out."""

    def open(self, **kwargs):
        super().open(**kwargs)
        self._arrived = None

    def publish(self, k, q, ref):
        self._arrived = self._latest   # what had come by the time this measurement goes out, when it came
        super().publish(k, q, ref)

    def latest(self):
        return self._arrived


class FallsSilent(OneStepBehindLink):
    """A real-time link whose controller answers nothing from step 300 on."""

    def publish(self, k, q, ref):
        if k < 300:
            super().publish(k, q, ref)


@pytest.mark.serial
def test_a_stall_of_the_loop_itself_is_not_a_stale_controller(tmp_path):
    """The loop sleeps 60 ms at step 500 (its process stalled): the command it then holds is
    60 ms old, but the controller was never given the time to answer; the run goes on, the
    stall is counted, and the recorded age is the true one."""
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0, "simulation.mode": "realtime",
                                                           "realtime.priority": 0})
    stalled = []

    def stall(k):
        if k >= 500 and not stalled:
            stalled.append(k)
            time.sleep(0.06)

    result = run_scenario(scenario, tmp_path, OneStepBehindLink(), progress=stall)
    assert stalled and result.status == "ok", result.metrics["message"]
    timing = result.metrics["timing"]
    assert timing["loop_stalls"] == 1 and timing["stale_commands"] == 0
    ages = read_timeseries(tmp_path / "timeseries.csv")["cmd_age_us"]
    assert ages.max() > 50_000   # the true age of the command held after the stall


@pytest.mark.serial
def test_a_dead_controller_is_found_on_a_loop_that_misses_deadlines_again_and_again(tmp_path):
    """Seen on a stalling VM: a loop late by more than a period every few steps. Each late
    wake-up used to restart the controller's age, so a controller that had died was never
    stale; a wake-up now counts for at most two periods of the age, and the run stops."""
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0, "simulation.mode": "realtime",
                                                           "realtime.priority": 0})
    def stall(k):   # called every 10th step: the loop held 2.5 ms, its next wake-up more than a period late
        time.sleep(0.0025)

    result = run_scenario(scenario, tmp_path, FallsSilent(), progress=stall)
    assert result.status == "controller_stale", result.metrics["message"]
    assert result.metrics["timing"]["deadline_misses"] >= 25   # the loop missed deadlines as it went
    assert 300 < result.metrics["steps"] < 400   # within the watchdog's 20 ms, at 1-2 ms a step


@pytest.mark.serial
def test_a_controller_silent_for_longer_than_the_watchdog_still_stops_the_run(tmp_path):
    scenario = load_scenario(SCENARIOS / "paper_c1.toml", {"simulation.duration": 1.0, "simulation.mode": "realtime",
                                                           "realtime.priority": 0})
    result = run_scenario(scenario, tmp_path, FallsSilent())
    assert result.status == "controller_stale"
    assert result.metrics["timing"]["loop_stalls"] == 0
    steps = result.metrics["steps"]
    assert 300 + 19 <= steps <= 300 + 40, steps   # the watchdog's 20 ms after the last command
    rows = read_timeseries(tmp_path / "timeseries.csv")
    assert len(rows["time"]) == steps and rows["v1"][-1] == 0.0 and rows["stale"][-1] == 1.0   # the safe stop, recorded
