"""Several lockstep runs on one thread (``master.run_lockstep_together``): the same numbers as
each run alone, steps interleaved across runs, each run ending on its own, and a clean end for
all on Ctrl-C; over the in-process law with a mock slave and over the embedded Zenoh service."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from orchestration.links import ControllerLost, ControllerTimeout, InprocLink
from orchestration.run import Run, run_lockstep_together, run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.scenario import load_scenario

from test_run import RK4Plant

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


class OverlappingLink(InprocLink):
    """The in-process law behind the split step a network link has: ``send`` returns at once,
    the law runs in ``receive``. Every call is logged as (name, link number, k)."""

    overlaps_steps = True

    def __init__(self, number: int, log: list, *, fail_at: int | None = None,
                 fail_with: type[BaseException] = RuntimeError) -> None:
        super().__init__()
        self.number, self.log = number, log
        self.fail_at, self.fail_with = fail_at, fail_with
        self._pending = None

    def send(self, k, q, ref, *, reset=False):
        self.log.append(("send", self.number, k))
        self._pending = (k, q, ref, reset)

    def receive(self):
        k, q, ref, reset = self._pending
        self.log.append(("receive", self.number, k))
        if k == self.fail_at:
            raise self.fail_with(f"link {self.number} fails at step {k}")
        return self.step(k, q, ref, reset=reset)


def _scenarios(duration: float = 0.3):
    return [load_scenario(SCENARIOS / f"paper_{case}.toml", {"simulation.duration": duration,
                                                             "controller.kind": kind})
            for case, kind in (("c1", "hc"), ("c2", "fc"), ("c2", "ftc"))]


def _runs(tmp_path, links, scenarios, **kwargs):
    return [Run(s, tmp_path / f"run{i}", link, plant_factory=RK4Plant, **kwargs)
            for i, (s, link) in enumerate(zip(scenarios, links))]


def test_runs_driven_together_give_each_runs_own_numbers(tmp_path):
    scenarios = _scenarios()
    alone = [run_scenario(s, tmp_path / f"alone{i}", InprocLink(), plant_factory=RK4Plant)
             for i, s in enumerate(scenarios)]
    log: list = []
    together = run_lockstep_together(_runs(tmp_path, [OverlappingLink(i, log) for i in range(3)], scenarios))
    for i, (a, t) in enumerate(zip(alone, together)):
        assert t.status == "ok" and t.metrics["steps"] == 300
        for key in ("iae", "isv", "iae_paper", "l2", "final_position_error"):
            assert t.metrics[key] == a.metrics[key], (i, key)
        ours, theirs = read_timeseries(tmp_path / f"run{i}" / "timeseries.csv"), \
            read_timeseries(tmp_path / f"alone{i}" / "timeseries.csv")
        for column in ours:
            if column != "rtt_us":   # a round trip's wall time, not a number of the run
                assert np.array_equal(ours[column], theirs[column], equal_nan=True), column


def test_every_run_has_its_measurement_out_before_any_answer_is_taken(tmp_path):
    log: list = []
    run_lockstep_together(_runs(tmp_path, [OverlappingLink(i, log) for i in range(3)], _scenarios(0.01)))
    assert log[:3] == [("send", 0, 0), ("send", 1, 0), ("send", 2, 0)]
    # then, round robin: run i's answer, run i's next measurement
    assert log[3:9] == [("receive", 0, 0), ("send", 0, 1), ("receive", 1, 0), ("send", 1, 1),
                        ("receive", 2, 0), ("send", 2, 1)]
    assert len(log) == 3 * 2 * 10


@pytest.mark.parametrize("fail_with, status", [(RuntimeError, "error"), (ControllerTimeout, "controller_timeout"),
                                               (ControllerLost, "controller_lost")])
def test_a_run_that_fails_ends_alone_and_the_others_go_on(tmp_path, fail_with, status):
    log: list = []
    links = [OverlappingLink(0, log), OverlappingLink(1, log, fail_at=50, fail_with=fail_with), OverlappingLink(2, log)]
    ended: list[str] = []
    results = run_lockstep_together(_runs(tmp_path, links, _scenarios()),
                                    on_finished=lambda run, result: ended.append(run.out_dir.name))
    assert [r.status for r in results] == ["ok", status, "ok"]
    assert "link 1 fails at step 50" in results[1].metrics["message"]
    assert results[1].metrics["steps"] == 50 and results[0].metrics["steps"] == results[2].metrics["steps"] == 300
    assert ended[0] == "run1" and sorted(ended) == ["run0", "run1", "run2"]   # the failed run ended first
    # its files say so, and its rows so far are on disk
    assert json.loads((tmp_path / "run1" / "metrics.json").read_text())["status"] == status
    assert len(read_timeseries(tmp_path / "run1" / "timeseries.csv")["time"]) == 50
    assert not any(name == "send" and number == 1 and k > 50 for name, number, k in log)


def test_a_law_that_blows_up_in_one_run_ends_that_run_diverged(tmp_path):
    class BlowsUpAt10(OverlappingLink):
        def step(self, k, q, ref, *, reset=False):
            v1, v2, diag = super().step(k, q, ref, reset=reset)
            return (math.inf if k >= 10 else v1), v2, diag

    log: list = []
    results = run_lockstep_together(_runs(tmp_path, [OverlappingLink(0, log), BlowsUpAt10(1, log)],
                                          _scenarios()[:2]))
    assert [r.status for r in results] == ["ok", "diverged"]
    assert "not finite at step 10" in results[1].metrics["message"]


def test_ctrl_c_ends_every_run_interrupted_with_its_files_readable(tmp_path):
    log: list = []
    links = [OverlappingLink(0, log), OverlappingLink(1, log, fail_at=20, fail_with=KeyboardInterrupt),
             OverlappingLink(2, log)]
    results = run_lockstep_together(_runs(tmp_path, links, _scenarios()))
    assert [r.status for r in results] == ["interrupted"] * 3
    for i, result in enumerate(results):
        metrics = json.loads((tmp_path / f"run{i}" / "metrics.json").read_text())
        assert metrics["status"] == "interrupted" and metrics["steps"] == result.metrics["steps"]
        assert 19 <= metrics["steps"] <= 21
        assert len(read_timeseries(tmp_path / f"run{i}" / "timeseries.csv")["time"]) == metrics["steps"]
    assert all(link.law is None for link in links)   # every link closed


def test_a_link_that_cannot_overlap_steps_is_refused_by_name(tmp_path):
    runs = _runs(tmp_path, [InprocLink(), InprocLink()], _scenarios()[:2])
    with pytest.raises(ValueError, match=r"run 0 \('paper_c1'\).*links that overlap steps; use run_scenario"):
        run_lockstep_together(runs)
    for run in runs:
        run.finish()


def test_a_run_whose_link_refuses_to_open_ends_alone(tmp_path):
    log: list = []
    scenarios = _scenarios()[:2]
    runs = _runs(tmp_path, [OverlappingLink(0, log), OverlappingLink(1, log)], scenarios)
    runs[1].link.open = lambda **kwargs: (_ for _ in ()).throw(RuntimeError("the service said no"))
    results = run_lockstep_together(runs)
    assert [r.status for r in results] == ["ok", "error"]
    assert results[1].metrics["steps"] == 0 and "the service said no" in results[1].metrics["message"]


def test_runs_over_the_embedded_service_together_match_the_in_process_law(tmp_path, service, zsession):
    """Over Zenoh, on one shared session: each run's numbers are its in-process numbers."""
    from orchestration.links.zenoh import ZenohLink

    session, service_id = zsession, service.service_id
    scenarios = _scenarios(0.5)
    alone = [run_scenario(s, None, InprocLink()) for s in scenarios]
    runs = [Run(s, tmp_path / f"z{i}", ZenohLink(session, service_id), link_name="zenoh")
            for i, s in enumerate(scenarios)]
    together = run_lockstep_together(runs)
    for a, t in zip(alone, together):
        assert t.status == "ok" and t.metrics["steps"] == 500
        assert t.metrics["iae"] == a.metrics["iae"] and t.metrics["isv"] == a.metrics["isv"]


def test_a_zenoh_link_receives_only_after_a_send(service, zsession):
    from orchestration.links import LinkError
    from orchestration.links.zenoh import ZenohLink

    scenario = _scenarios()[0]
    with ZenohLink(zsession, service.service_id) as link:
        link.open(kind="hc", gains=scenario.gains, geometry=scenario.geometry, h=scenario.step)
        with pytest.raises(LinkError, match="receive\\(\\) without a measurement sent"):
            link.receive()
        link.send(0, scenario.initial_state(), scenario.reference().sample(0.0))
        v1, v2, _ = link.receive()
        assert math.isfinite(v1) and math.isfinite(v2)
        with pytest.raises(LinkError, match="without a measurement sent"):
            link.receive()   # one answer per measurement


def test_a_reproduction_whose_third_link_cannot_be_made_leaves_the_first_two_saying_why(tmp_path):
    from orchestration.reproduce import reproduce

    made: list = []

    def link_factory():
        if len(made) == 2:
            raise RuntimeError("no third link")
        made.append(OverlappingLink(len(made), []))
        return made[-1]

    with pytest.raises(RuntimeError, match="no third link"):
        reproduce(tmp_path, link_factory, link_name="inproc", overrides={"simulation.duration": 0.01},
                  progress=False)
    written = sorted((tmp_path / "runs").glob("*/metrics.json"))
    assert len(written) == 2
    for path in written:
        metrics = json.loads(path.read_text())
        assert metrics["status"] == "error" and "not started" in metrics["message"]
        assert "no third link" in metrics["message"]


def test_a_reproduction_over_links_that_overlap_steps_runs_them_on_one_thread(tmp_path):
    import threading

    from orchestration import reproduce as paper

    threads: set[int] = set()

    class Recording(OverlappingLink):
        def receive(self):
            threads.add(threading.get_ident())
            return super().receive()

    results = paper.reproduce(tmp_path, lambda: Recording(0, []), link_name="inproc",
                              overrides={"simulation.duration": 0.05}, progress=False)
    assert threads == {threading.get_ident()} and len(results) == 6
    assert all(r.status == "ok" and r.metrics["steps"] == 50 for r in results.values())
    assert (tmp_path / "table1.md").is_file() and (tmp_path / "figures" / "fig5_l2_gain.png").is_file()
