"""The paper reproduction: HC, FTC and FC in cases C1 and C2, Table I, the claims, Figs. 3–5.

The six runs go to the controller as concurrent sessions (one link each), driven by one thread
that steps one run's plant while the controller computes another's command
(``master.run_lockstep_together``; links that cannot overlap steps get a thread each). The
scenarios are ``scenarios/paper_c1.toml`` and ``scenarios/paper_c2.toml`` with only
``controller.kind`` changed, so ``wmr-cosim run scenarios/paper_c2.toml --set controller.kind=fc``
reproduces any one row alone.
"""

from __future__ import annotations

import atexit
import contextlib
import csv
import logging
import math
import multiprocessing
import os
import sys
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from .faults import faults_active
from .figures import compare_errors_figure, keep_figures, l2_figure, paths_figure, rows_to_columns, run_figures
from .links.base import LinkError
from .run import Run, RunResult, run_lockstep_together, run_to_end
from .progress import ProgressLine
from .scenario import Scenario, load_scenario

__all__ = ["PAPER_TABLE1", "CONTROLLERS", "CASES", "scenario_path", "paper_scenarios", "reproduce", "table1_rows",
           "claims", "figure_pool"]

log = logging.getLogger("orchestration.reproduce")

CONTROLLERS = ("hc", "ftc", "fc")
CASES = ("c1", "c2")

#: Table I of the paper in sample sums (spec §8): IAE e_x, e_y, e_θ, e_φ and ISV.
PAPER_TABLE1: dict[tuple[str, str], dict[str, float]] = {
    ("hc", "c1"): {"x": 1237.6, "y": 0.3e3, "theta": 0.4e3, "phi": 0.050e4, "isv": 3.8e5},
    ("hc", "c2"): {"x": 1560.5, "y": 0.5e3, "theta": 0.6e3, "phi": 0.060e4, "isv": 3.9e5},
    ("ftc", "c1"): {"x": 378.1, "y": 0.7e3, "theta": 0.7e3, "phi": 0.060e4, "isv": 4.2e5},
    ("ftc", "c2"): {"x": 519.6, "y": 8.1e3, "theta": 13.1e3, "phi": 3280e4, "isv": 9.3e7 * 1e5},
    ("fc", "c1"): {"x": 1201.0, "y": 0.6e3, "theta": 0.5e3, "phi": 0.051e4, "isv": 3.7e5},
    ("fc", "c2"): {"x": 1576.4, "y": 5.6e3, "theta": 5.1e3, "phi": 8.3e4, "isv": 7.7e2 * 1e5},
}

#: Units of Table I's columns: (metric key, header, scale the paper divides by).
TABLE_COLUMNS = (("x", "IAE e_x", 1.0), ("y", "IAE e_y (1e3)", 1e3), ("theta", "IAE e_theta (1e3)", 1e3),
                 ("phi", "IAE e_phi (1e4)", 1e4), ("isv", "ISV (1e5)", 1e5))

#: "Degrades strongly" and "stays close" in the paper's C2 claim, as C2/C1 ratios of the IAE
#: of e_y, e_θ, e_φ (geometric mean). The paper's own table gives 1.4 for HC, 20 for FC and
#: 600 for FTC.
STRONG_DEGRADATION = 5.0
STAYS_CLOSE = 2.0

_SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def scenario_path(case: str) -> Path:
    """The shipped scenario file of a paper case (``c1`` or ``c2``)."""
    return _SCENARIO_DIR / f"paper_{case}.toml"


class _Progress:
    """Progress across the parallel runs: overall %, time left, each run's %."""

    def __init__(self, total: int, runs: int) -> None:
        self.total, self.runs = total, runs
        self.done: dict[str, int] = {}
        self.lock = threading.Lock()
        self.line = ProgressLine(total)

    def update(self, name: str, k: int) -> None:
        with self.lock:
            self.done[name] = k
            if self.line.due(sum(self.done.values())):
                self._draw()

    def finish(self, name: str, steps: int) -> None:
        with self.lock:
            self.done[name] = steps
            self._draw()

    def _draw(self) -> None:
        total_done = sum(self.done.values())
        frac = total_done / self.total if self.total else 1.0
        elapsed = self.line.elapsed
        left = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        per_run = max(1, self.total // self.runs)
        runs = " ".join(f"{n}:{100 * v // per_run:3.0f}%" for n, v in sorted(self.done.items()))
        self.line.write(f"reproduce {100 * frac:5.1f}%  {elapsed:5.1f}s elapsed  ~{left:4.0f}s left  {runs}")


def paper_scenarios(overrides: Mapping[str, Any] | None = None) -> dict[tuple[str, str], Scenario]:
    """The six runs' scenarios, ``{(controller, case): Scenario}``, each validated.

    Raises
    ------
    ScenarioError
        For an override that does not validate in any of them.
    """
    return {(kind, case): load_scenario(scenario_path(case), {**(overrides or {}), "controller.kind": kind})
            for case in CASES for kind in CONTROLLERS}


def reproduce(out_dir: str | Path, link_factory: Callable[[], Any], *, link_name: str,
              overrides: Mapping[str, Any] | None = None, workers: int = 6,
              progress: bool = True, service: dict | None = None,
              scenarios: Mapping[tuple[str, str], Scenario] | None = None,
              keep_series: bool = False, group: Callable[[], Any] | None = None,
              drawing: Executor | None = None) -> dict[tuple[str, str], RunResult]:
    """Run the six paper runs into ``out_dir`` and write the table, claims and figures.

    Parameters
    ----------
    out_dir : path
        Output directory; each run gets ``runs/<controller>_<case>/``.
    link_factory : callable
        Returns a new, unopened ``ControllerLink`` (one per run).
    link_name : str
        ``zenoh`` or ``inproc``, recorded in each run's metrics.
    overrides : mapping, optional
        Scenario overrides applied to all six (e.g. a shorter ``simulation.duration`` for tests).
    workers : int, default 6
        Threads for runs whose links cannot share one (``overlaps_steps`` false: in-process,
        ROS 2, fault-injecting links; real-time runs).
    progress : bool, default True
        Show the progress line on stderr.
    service : dict, optional
        The ``service`` block of each run's metrics.json (which controller service answers).
    scenarios : mapping, optional
        The six scenarios as :func:`paper_scenarios` returns them (already validated by the
        caller); default: ``paper_scenarios(overrides)``.
    keep_series : bool, default False
        Keep each run's rows in memory (``RunResult.series``, ~7 MB a run).
    group : callable, optional
        Returns a new, unopened ``ZenohLockstepGroup`` (``Controller.group``). If the six runs
        are lockstep, their links are opened into one group, so each step crosses the network
        as one frame each way instead of six records (docs/protocol.md §5.5); a service that
        has no groups gets the links of ``link_factory``.
    drawing : Executor, optional
        Where the figures are drawn (:func:`figure_pool`, started by the caller so that its
        processes' imports overlap the caller's own set-up); default: a pool of this call's.
    """
    # absolute before the runs start: fmpy changes the process's working directory for a moment
    # while it loads an FMU (orchestration.plant._load_slave), and the six runs load theirs at once
    out_dir = Path(out_dir).absolute()
    scenarios = dict(scenarios) if scenarios is not None else paper_scenarios(overrides)
    out_dir.mkdir(parents=True, exist_ok=True)
    meter = _Progress(sum(s.n_steps for s in scenarios.values()), len(scenarios)) if progress else None

    gamma = next(iter(scenarios.values())).data["metrics"]["gamma"]
    with contextlib.ExitStack() as stack:
        # a group's links are stepped by one thread: only where run_lockstep_together drives
        # all six (lockstep, no fault-injecting link, which gets a thread of its own)
        if group is not None and all(s.mode == "lockstep" and not faults_active(s.data["faults"])
                                     for s in scenarios.values()):
            link_factory = _group_links(stack, group) or link_factory
        if drawing is None:
            drawing = stack.enter_context(figure_pool())
        return _reproduce(out_dir, scenarios, link_factory, link_name=link_name, workers=workers, meter=meter,
                          service=service, keep_series=keep_series, gamma=gamma, drawing=drawing)


def _group_links(stack: contextlib.ExitStack, group: Callable[[], Any]) -> Callable[[], Any] | None:
    """The link factory of a lockstep group opened on ``stack``, or None if the service has no groups."""
    opened = group()
    try:
        opened.open()
    except LinkError as exc:
        if exc.code != "bad_request":
            raise
        log.info("the controller service has no lockstep groups (%s): one record per run and step", exc)
        return None
    stack.callback(opened.close)   # after the runs' links: run_lockstep_together closes them
    return opened.link


def _reproduce(out_dir: Path, scenarios: Mapping[tuple[str, str], Scenario], link_factory: Callable[[], Any], *,
               link_name: str, workers: int, meter: "_Progress | None", service: dict | None, keep_series: bool,
               gamma: float, drawing: Executor) -> dict[tuple[str, str], RunResult]:
    # Drawing is a third of a reproduction's time and needs no controller: each run's figures
    # are drawn in worker processes as soon as it ends, while the other runs go on.
    figures = []

    keys: dict[Run, tuple[str, str]] = {}

    def finished(run: Run, result: RunResult) -> None:
        kind, case = keys[run]
        if meter is not None:
            meter.finish(f"{kind}_{case}", result.metrics["steps"])
        figures.append(drawing.submit(run_figures, result.figure_rows, result.out_dir / "figures",
                                      title=f"{kind.upper()} {case.upper()}", gamma=gamma))

    def run_of(key: tuple[str, str]) -> Run:
        name = "_".join(key)
        callback = (lambda k: meter.update(name, k)) if meter is not None else None
        return Run(scenarios[key], out_dir / "runs" / name, link_factory(), link_name=link_name,
                   progress=callback, service=service, keep_series=keep_series)

    runs: list[Run] = []
    try:
        for key in scenarios:
            runs.append(run_of(key))
            keys[runs[-1]] = key
    except Exception as exc:   # the runs built so far end with their files saying why
        for run in runs:
            run.stopped(RuntimeError(f"not started: another run could not be set up: {exc}"))
            run.finish()
        raise
    if all(getattr(run.link, "overlaps_steps", False) and not run.realtime for run in runs):
        # one thread for all six: the controller computes one run's step while this thread
        # steps the others' plants (docs/history/performance-rounds.md, "The reproduction, third round")
        done = run_lockstep_together(runs, on_finished=finished)
    else:
        def one(run: Run) -> RunResult:
            result = run_to_end(run)
            finished(run, result)
            return result

        with ThreadPoolExecutor(max_workers=workers) as pool:
            done = list(pool.map(one, runs))
    results = dict(zip(scenarios, done))
    if meter is not None:
        meter.line.close()
    write_table1(results, out_dir)
    (out_dir / "claims.md").write_text(claims_markdown(results, gamma), encoding="utf-8")
    figures += _paper_figures(results, out_dir / "figures", gamma, drawing)
    for figure in figures:
        figure.result()   # a figure that failed raises here
    return results


def figure_pool(workers: int = 2) -> ProcessPoolExecutor:
    """Drawing processes, spawned (this process runs Zenoh's threads: no fork), started now.

    Each imports matplotlib as it starts, so that its second of imports runs while the runs
    go on instead of when the six runs' figures are due at once, and draws each figure into
    the one it drew last of that kind (:func:`figures.keep_figures`), in half the time.
    """
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_drawing_process)
    for _ in range(workers):   # a process is spawned per submitted job while none is idle
        pool.submit(os.getpid)
    return pool


def _drawing_process() -> None:
    """How a drawing process starts: matplotlib imported, figures kept, no teardown at exit."""
    keep_figures()
    # Tearing down matplotlib's objects as the interpreter exits took 0.2-0.25 s at the end of
    # every reproduction (pool.shutdown waits for it); what a drawing process writes is closed
    # when its job returns, and its pool is shut down only after every job returned.
    atexit.register(_exit_now)


def _exit_now() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _paper_figures(results: Mapping[tuple[str, str], RunResult], fig_dir: Path, gamma: float,
                   drawing: Executor) -> list[Future]:
    """Figs. 3–5 and the x–y paths, submitted to ``drawing``; returns their futures."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    columns = {key: rows_to_columns(r.figure_rows) for key, r in results.items()}
    futures = []
    for case, number in (("c1", 3), ("c2", 4)):
        runs = {kind: columns[(kind, case)] for kind in CONTROLLERS}
        futures.append(drawing.submit(compare_errors_figure, runs, fig_dir / f"fig{number}_{case}_errors.png",
                                      title=f"Fig. {number}: error signals, case {case.upper()}"))
        futures.append(drawing.submit(paths_figure, runs, fig_dir / f"paths_{case}.png",
                                      title=f"x–y paths, case {case.upper()}"))
    futures.append(drawing.submit(l2_figure, {case.upper(): columns[("hc", case)] for case in CASES},
                                  fig_dir / "fig5_l2_gain.png", gamma=gamma))
    return futures


def table1_rows(results: Mapping[tuple[str, str], RunResult]) -> list[dict[str, Any]]:
    """Our numbers beside the paper's, in the paper's units, with ratio = ours / paper."""
    rows = []
    for kind in CONTROLLERS:
        for case in CASES:
            m = results[(kind, case)].metrics
            ours = {**m["iae_paper"], "isv": m["isv_paper"]}
            paper = PAPER_TABLE1[(kind, case)]
            row: dict[str, Any] = {"run": f"{kind.upper()} {case.upper()}", "status": m["status"]}
            for key, header, scale in TABLE_COLUMNS:
                row[f"{header} ours"] = ours[key] / scale
                row[f"{header} paper"] = paper[key] / scale
                row[f"{header} ratio"] = ours[key] / paper[key] if paper[key] else math.nan
            rows.append(row)
    return rows


def _fmt(value: float) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-2):
        return f"{value:.3g}"
    return f"{value:.3f}".rstrip("0").rstrip(".") if abs(value) < 10 else f"{value:.1f}"


def write_table1(results: Mapping[tuple[str, str], RunResult], out_dir: Path) -> None:
    rows = table1_rows(results)
    with open(out_dir / "table1.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        "# Table I: IAE and ISV, ours beside the paper's",
        "",
        "Sample sums over k = 0…N−1 (spec §8), in the paper's units: IAE e_y and e_θ in 10³, "
        "e_φ in 10⁴, ISV in 10⁵. Each cell: ours / paper (ratio ours÷paper).",
        "",
        "| run | status | " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |",
        "|---|---|" + "---|" * len(TABLE_COLUMNS),
    ]
    for row in rows:
        cells = [f"{_fmt(row[f'{h} ours'])} / {_fmt(row[f'{h} paper'])} ({_fmt(row[f'{h} ratio'])}×)"
                 for _, h, _ in TABLE_COLUMNS]
        lines.append(f"| {row['run']} | {row['status']} | " + " | ".join(cells) + " |")
    durations = {r.metrics["duration_s"] for r in results.values()}
    lines += ["", f"Simulated duration per run: {', '.join(f'{d:g} s' for d in sorted(durations))}."]
    (out_dir / "table1.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def claims(results: Mapping[tuple[str, str], RunResult], gamma: float) -> list[tuple[str, bool, str]]:
    """Each claim of the paper (spec §8): (claim, holds, the numbers behind the verdict)."""
    def iae(kind, case, c):
        return results[(kind, case)].metrics["iae_paper"][c]

    def isv(kind, case):
        return results[(kind, case)].metrics["isv_paper"]

    def lowest(case, c):
        values = {k: iae(k, case, c) for k in CONTROLLERS}
        return min(values, key=values.get), values

    def degradation(kind):
        # NaN where a sum is 0 or not finite (a run that failed at its first step sums nothing):
        # the claim then does not hold and its numbers say n/a
        ratios = [_ratio(iae(kind, "c2", c), iae(kind, "c1", c)) for c in ("y", "theta", "phi")]
        if not all(r > 0 and math.isfinite(r) for r in ratios):
            return math.nan, ratios
        return math.exp(sum(math.log(r) for r in ratios) / 3), ratios

    out = []
    best, values = lowest("c1", "x")
    out.append(("C1: FTC has the lowest IAE of e_x", best == "ftc", _values(values)))
    for c in ("y", "theta", "phi"):
        best, values = lowest("c1", c)
        out.append((f"C1: HC has the lowest IAE of e_{c}", best == "hc", _values(values)))
    for kind in ("ftc", "fc"):
        g, ratios = degradation(kind)
        out.append((f"C2: {kind.upper()} degrades strongly (C2/C1 IAE of e_y, e_theta, e_phi ≥ {STRONG_DEGRADATION:g}×)",
                    g >= STRONG_DEGRADATION, f"geometric mean {_sig(g, 3)}× (" + ", ".join(f"{_sig(r, 3)}×" for r in ratios) + ")"))
    g, ratios = degradation("hc")
    out.append((f"C2: HC stays close to C1 (C2/C1 IAE of e_y, e_theta, e_phi ≤ {STAYS_CLOSE:g}×)",
                g <= STAYS_CLOSE, f"geometric mean {_sig(g, 3)}× (" + ", ".join(f"{_sig(r, 3)}×" for r in ratios) + ")"))
    best, values = lowest("c2", "x")
    out.append(("C2: FTC still has the lowest IAE of e_x", best == "ftc", _values(values)))
    for c in ("y", "theta", "phi"):
        best, values = lowest("c2", c)
        out.append((f"C2: HC has the lowest IAE of e_{c}", best == "hc", _values(values)))
    values = {k: isv(k, "c2") for k in CONTROLLERS}
    out.append(("C2: HC has the lowest ISV", min(values, key=values.get) == "hc", _values(values)))
    for case in CASES:
        l2 = results[("hc", case)].metrics["l2"]
        if l2 is None:
            continue
        for ch in ("channel1", "channel2"):
            entry = l2[ch]
            out.append((f"{case.upper()}: HC's ∫zᵀz ≤ γ²∫wᵀw on {ch} (γ = {gamma:g}, Fig. 5)", bool(entry["holds"]),
                        f"∫zᵀz = {_sig(entry['int_zz'], 4)}, γ²∫wᵀw = {_sig(entry['gamma_sq_int_ww'], 4)}, "
                        f"ratio ∫zᵀz/∫wᵀw = {_sig(entry['ratio'], 4)} (γ² = {gamma * gamma:g})"))
    return out


def _ratio(numerator: float, denominator: float) -> float:
    """numerator / denominator, NaN where the denominator is 0 or either is not finite."""
    if denominator == 0 or not (math.isfinite(numerator) and math.isfinite(denominator)):
        return math.nan
    return numerator / denominator


def _sig(value: float | None, digits: int) -> str:
    """``digits`` significant digits; "n/a" where there is no number (a ratio over ∫wᵀw = 0, a
    C2/C1 ratio over a sum of 0)."""
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


def _values(values: Mapping[str, float]) -> str:
    return ", ".join(f"{k.upper()} {_fmt(v)}" for k, v in sorted(values.items(), key=lambda kv: kv[1]))


def claims_markdown(results: Mapping[tuple[str, str], RunResult], gamma: float) -> str:
    items = claims(results, gamma)
    held = sum(1 for _, ok, _ in items if ok)
    lines = ["# The paper's claims, checked against this reproduction", "",
             f"{held} of {len(items)} hold. Numbers are sample sums (paper units), smallest first.", ""]
    failed = [f"{kind}_{case} ({r.status}, {r.metrics['steps']} steps)"
              for (kind, case), r in results.items() if r.status != "ok"]
    if failed:
        # before the table: a verdict on a run that stopped early says nothing about its controller
        lines += [f"**{len(failed)} of {len(results)} runs did not end ok:** " + ", ".join(failed)
                  + ". Their sums cover only the steps they ran; the verdicts on them are not the paper's "
                    "claims checked.", ""]
    lines += ["| claim | verdict | numbers |", "|---|---|---|"]
    for text, ok, numbers in items:
        lines.append(f"| {text} | {'holds' if ok else 'does not hold'} | {numbers} |")
    return "\n".join(lines) + "\n"
