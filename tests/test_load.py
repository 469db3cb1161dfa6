"""Load: eight lockstep orchestrators on one controller service, each bit-identical to a solo run.

Eight ``wmr-cosim run`` subprocesses of ``scenarios/paper_c2.toml`` (noise and disturbance on),
20 s of simulated time each (what issue #7 asks), seeds 1–8 (so any cross-talk between
sessions would show), all ``--connect`` to ONE service started by the test. Every run must
end with exit 0 and metrics (IAE, ISV, final position error, L2 integrals) and timeseries
columns exactly equal to the same scenario and seed run solo in process (``InprocLink``, what
``--link inproc`` runs).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from orchestration.links import EmbeddedService, InprocLink
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.scenario import apply_overrides, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_c2.toml"
N_RUNS = 8
DURATION = 20.0
TIMEOUT = 150.0
COMPARED = ("iae_paper", "isv_paper", "final_position_error", "l2", "iae", "ise", "isv", "steps")
COLUMNS_COMPARED = ("x", "y", "theta", "phi", "v1", "v2")


def solo_run(seed: int, out: Path) -> dict:
    """metrics.json of paper_c2 with ``seed`` run in process over :class:`InprocLink` into ``out``."""
    scenario = load_scenario(SCENARIO, apply_overrides([f"simulation.seed={seed}", f"simulation.duration={DURATION}"]))
    result = run_scenario(scenario, out, InprocLink(), link_name="inproc")
    assert result.status == "ok", result.metrics["message"]
    return result.metrics


def test_eight_orchestrators_on_one_service_match_their_solo_runs(tmp_path):
    with EmbeddedService() as service:
        started = time.monotonic()
        procs = {}
        for seed in range(1, N_RUNS + 1):
            out = tmp_path / f"zenoh-{seed}"
            procs[seed] = (out, subprocess.Popen(
                [sys.executable, "-m", "wmr_cosim", "run", str(SCENARIO), "--out", str(out), "--no-figures",
                 "--seed", str(seed), "--set", f"simulation.duration={DURATION}",
                 "--connect", service.endpoint, "--service-id", service.service_id],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        try:
            deadline = started + TIMEOUT
            codes = {}
            for seed, (_out, proc) in procs.items():
                codes[seed] = proc.wait(max(0.1, deadline - time.monotonic()))
        finally:
            for _out, proc in procs.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        wall = time.monotonic() - started
        stderr = {seed: proc.stderr.read().decode() for seed, (_out, proc) in procs.items()}
        for _out, proc in procs.values():
            proc.stderr.close()
        assert service.process.poll() is None, "the service died under load:\n" + service.output()
    print(f"load: {N_RUNS} x {DURATION:g} s lockstep runs on one service in {wall:.1f} s wall")
    assert codes == {seed: 0 for seed in procs}, stderr

    solo_started = time.monotonic()
    for seed, (out, _proc) in procs.items():
        zenoh_metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        assert zenoh_metrics["status"] == "ok" and zenoh_metrics["link"] == "zenoh"
        assert zenoh_metrics["seed"] == seed and zenoh_metrics["steps"] == round(DURATION * 1000)
        solo = solo_run(seed, tmp_path / f"solo-{seed}")
        for key in COMPARED:
            assert zenoh_metrics[key] == solo[key], f"seed {seed}: {key} differs from the solo run"
        zenoh_series = read_timeseries(out / "timeseries.csv")
        solo_series = read_timeseries(tmp_path / f"solo-{seed}" / "timeseries.csv")
        for column in COLUMNS_COMPARED:
            assert np.array_equal(zenoh_series[column], solo_series[column]), f"seed {seed}: column {column}"
    print(f"load: {N_RUNS} solo runs in process in {time.monotonic() - solo_started:.1f} s")
    # the seeds differ, so the runs must too (a link answering another session's records would not)
    assert len({json.dumps(json.loads((out / "metrics.json").read_text())["iae_paper"])
                for out, _proc in procs.values()}) == N_RUNS
