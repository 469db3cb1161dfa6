"""One run end to end: its files, its roles, its time algorithm, its result (:func:`run_scenario`).

A :class:`Run` is a run in parts (files and roles, start, loop, finish), so :func:`run_to_end`
(one run on this thread) and :func:`run_lockstep_together` (several lockstep runs interleaved
on one thread) end every run the same way; :class:`RunResult` is what a run produced, and what
the Python API returns.
"""

from __future__ import annotations

import collections
import datetime as _dt
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from controller_service.pacing import spin_margin_ns
from controller_service.realtime import RealtimePrivileges

from . import kernel
from .faults import FaultyLink, faults_active
from .injectors import DisturbanceStep, SampledDisturbance, make_noise
from .loops import RunStopped, lockstep_loop, lockstep_steps, realtime_loop
from .recorders.json_file import write_json_atomic
from .recorders.recorder import Recorder
from .scenario import Scenario

if TYPE_CHECKING:
    import numpy as np

    from .live import LiveStream

__all__ = ["RunResult", "Run", "run_scenario", "run_to_end", "run_lockstep_together", "STATUS_EXIT_CODES"]

#: Exit status of ``wmr-cosim run`` per run status (anything else: 1).
STATUS_EXIT_CODES = {"ok": 0, "controller_lost": 3, "controller_timeout": 3, "controller_stale": 3}



@dataclass(frozen=True)
class RunResult:
    """What one run produced: its status, its metrics and its whole time series.

    ``result["e_y"]`` is the column ``e_y`` as a NumPy array (one value per step k, at
    ``result.time`` = k·h); ``result.columns`` lists the columns (those of ``timeseries.csv``,
    docs/scenarios.md).

    Attributes
    ----------
    status : str
        ``ok``, ``diverged``, ``controller_lost``, ``controller_timeout``, ``controller_stale``,
        ``controller_error``, ``law_error``, ``error`` or ``interrupted``.
    metrics : dict
        The metrics.json document (IAE, ISE, ISV, L2 gain, timing, the ``service`` block).
    out_dir : Path or None
        Where the run's files are; None if it wrote none.
    scenario : Scenario
        The resolved scenario that ran.
    columns : tuple of str
        Column names of :attr:`series`.
    series : numpy.ndarray or None
        Shape (steps, len(columns)): every recorded step; None for a run made with
        ``keep_series=False``.
    figure_rows : list of tuple
        Every few steps' rows, for the figures (``orchestration.figures``).
    """

    status: str
    metrics: dict
    out_dir: Path | None
    scenario: Scenario
    columns: tuple[str, ...] = ()
    series: np.ndarray | None = field(default=None, repr=False)
    figure_rows: list = field(default_factory=list, repr=False)

    @property
    def exit_code(self) -> int:
        """The exit status ``wmr-cosim run`` gives this run (0 ok, 3 controller, 1 otherwise)."""
        return STATUS_EXIT_CODES.get(self.status, 1)

    @property
    def service(self) -> dict | None:
        """Which controller service answered (metrics.json ``service``); None in process."""
        return self.metrics.get("service")

    @property
    def time(self) -> np.ndarray:
        """t_k = k·h of every recorded step, in s."""
        return self["time"]

    def __getitem__(self, column: str) -> np.ndarray:
        try:
            index = self.columns.index(column)
        except ValueError:
            raise KeyError(f"{column!r} is not a column; expected one of {', '.join(self.columns)}") from None
        if self.series is None:
            raise KeyError(f"{column!r}: the run kept no series (keep_series=False); read timeseries.csv")
        return self.series[:, index]

    def __contains__(self, column: object) -> bool:
        return column in self.columns


def _warm_recorder(scenario: Scenario, plant, reference) -> None:
    """Derive one throwaway block before the clock starts.

    The first block of a process pays lazy imports and dispatch, tens of periods long; inside a
    real-time loop those would be late steps.
    """
    warm = Recorder(scenario, None, realtime=True, keep_series=False, block_rows=1)
    out = plant.outputs()
    warm.record(0, out[:4], out[:4], reference.sample(0.0), 0.0, 0.0, out[4:8], (math.nan,) * 10, None,
                (0.0, 0.0, 0))
    warm.close()


def _plant_for(scenario: Scenario):
    from .plant import FmuPlant

    setup = scenario.plant()
    fmi = scenario.data["simulation"]["fmi"]
    return FmuPlant(fmi=fmi, step=scenario.step, fmu_path=setup.fmu_path(fmi), variables=setup.variables,
                    parameters=setup.parameters)


def disturbance_input(scenario: Scenario):
    """What the loops send to the plant's d_ext inputs: the step, plus the profile for a plant
    that does not evaluate it itself (plant_spec.PlantSetup.profile_in_fmu)."""
    step_spec = scenario.disturbance_step()
    profiles = scenario.disturbance_profiles()
    if not scenario.plant().profile_in_fmu and any(p["bias"] or p["amp"] for p in profiles.values()):
        return SampledDisturbance(profiles, scenario.step, step_spec)
    return DisturbanceStep(*step_spec) if step_spec is not None else None


def model_document(scenario: Scenario) -> dict:
    """metrics.json's ``model`` block: the values each side used (they may differ on purpose)."""
    geometry = scenario.geometry
    return {"controller": {"l": geometry.l, "delta": geometry.delta, "phi_max": geometry.phi_max},
            "plant": scenario.plant().describe(scenario.data["simulation"]["fmi"])}


def run_scenario(scenario: Scenario, out_dir: str | Path | None, link, *, link_name: str = "inproc",
                 plant_factory: Callable[[Scenario], Any] | None = None,
                 progress: Callable[[int], None] | None = None,
                 on_crash: Callable[[], None] | None = None, keep_series: bool = False,
                 service: dict | None = None, live: "LiveStream | None" = None) -> RunResult:
    """Run one scenario into ``out_dir`` with an opened-on-demand controller ``link``.

    Writes ``scenario.toml`` (the resolved scenario), ``timeseries.csv`` as the run goes, and
    ``metrics.json`` (first with status ``running``, atomically replaced at the end with the
    final status). Figures are drawn by the caller from ``RunResult.figure_rows``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    out_dir : path or None
        Output directory, created if missing. None: write nothing, return the metrics only
        (campaigns that keep no per-run files).
    link : ControllerLink
        An unopened link; it is opened with the scenario's controller and closed at the end.
    link_name : str
        Recorded in metrics.json (``inproc`` or ``zenoh``).
    plant_factory : callable, optional
        Builds the plant adapter from the scenario (default: the FMU through fmpy). Tests
        pass a mock slave here.
    progress : callable, optional
        Called with the step index about 100 times per run.
    on_crash : callable, optional
        Kills the controller for the ``faults.controller_crash_time`` fault (the CLI passes one
        that kills its embedded service); without it the crash is simulated in the link.
    keep_series : bool, default False
        Keep every recorded row in memory and return it as ``RunResult.series`` (about 0.3 MB
        per simulated second at 1 kHz: 7 MB for 20 s, 180 MB for 10 minutes). Off by default:
        the rows always reach ``timeseries.csv``; the Python API turns it on.
    service : dict, optional
        Which controller service answers (``orchestration.links.connection``), recorded as the
        ``service`` block of metrics.json; None for the in-process link.
    live : LiveStream, optional
        Stream the run as it goes (``orchestration.live``): its sampled states, status and
        metadata; the stream's counters become metrics.json's ``live`` block, and the stream
        is stopped when the run ends. None: ``live`` is null.
    """
    return run_to_end(Run(scenario, out_dir, link, link_name=link_name, plant_factory=plant_factory,
                          progress=progress, on_crash=on_crash, keep_series=keep_series, service=service,
                          live=live))


def run_to_end(run: "Run") -> RunResult:
    """Start a built :class:`Run`, run its whole time algorithm on this thread, and finish it."""
    try:
        run.start()
        run.loop()
    except RUN_ENDINGS as exc:
        run.stopped(exc)
    except BaseException:
        run.close_roles()
        raise
    return run.finish()


#: What ends a run with a status of its own instead of propagating (Run.stopped).
RUN_ENDINGS = (Exception, KeyboardInterrupt)


class Run:
    """One run from its first file to its metrics: :func:`run_scenario` in parts.

    ``Run(...)`` writes ``scenario.toml`` and a ``running`` metrics.json and builds the roles;
    :meth:`start` builds the plant and opens the link; then either :meth:`loop` runs the whole
    time algorithm, or a caller drives :meth:`lockstep_steps` (several runs on one thread,
    :func:`run_lockstep_together`); :meth:`stopped` records why a run ended early and
    :meth:`finish` closes the roles and writes the final metrics.json. Parameters as
    :func:`run_scenario`.
    """

    def __init__(self, scenario: Scenario, out_dir: str | Path | None, link, *, link_name: str = "inproc",
                 plant_factory: Callable[[Scenario], Any] | None = None,
                 progress: Callable[[int], None] | None = None,
                 on_crash: Callable[[], None] | None = None, keep_series: bool = False,
                 service: dict | None = None, live: "LiveStream | None" = None) -> None:
        if out_dir is not None:
            out_dir = Path(out_dir).absolute()   # the files of a run never depend on a later cwd
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "scenario.toml").write_text(scenario.to_toml(), encoding="utf-8")
        self.scenario, self.out_dir, self.progress = scenario, out_dir, progress
        self._plant_factory = plant_factory or _plant_for
        self.realtime = realtime = scenario.mode == "realtime"
        self.base = {
            "controller": scenario.controller_kind,
            "scenario": scenario.name,
            "scenario_file": scenario.source,
            "seed": scenario.seed,
            "mode": scenario.mode,
            "link": link_name,
            "service": service,
            "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        self.metrics_path = out_dir / "metrics.json" if out_dir is not None else None
        if self.metrics_path is not None:
            write_json_atomic(self.metrics_path, {**self.base, "status": "running", "steps": 0})
        # Real time: a block every 0.1 s (at least 100 rows). A block is derived inside one step:
        # 1000 rows made every 1000th step late by more than a period, 100 rows fit in the slack
        # of a 1 ms period.
        self.faulty = None
        if faults_active(scenario.data["faults"]):
            link = self.faulty = FaultyLink(link, scenario.data["faults"], scenario.step, scenario.seed,
                                            on_crash=on_crash)
        self.recorder = Recorder(scenario, out_dir, realtime=realtime, keep_series=keep_series,
                                 fast_loop=kernel.expected(scenario, link),
                                 **({"block_rows": max(100, round(0.1 / scenario.step))} if realtime else {}))
        self.reference = scenario.reference()
        self.noise = make_noise(scenario.data["noise"], scenario.step, scenario.seed)
        if self.faulty is not None:
            self.noise = self.faulty.measurement_injector(self.noise)
        self.d_step = disturbance_input(scenario)
        self.link = link
        self.live = live
        self.recorder.live = live   # samples the steps as they are recorded
        self.status, self.message = "ok", ""
        self.plant = None
        self.privileges_report = None
        self._t_wall = time.perf_counter()
        self._wall_s: float | None = None

    def start(self) -> None:
        """Build the plant and open the link; the run's wall clock starts here."""
        scenario = self.scenario
        self.plant = self._plant_factory(scenario)
        scenario.law_class()   # a user law is imported from the scenario's folder in this process too
        self.link.open(kind=scenario.controller_kind, gains=scenario.gains, geometry=scenario.geometry,
                       h=scenario.step, timing=scenario.mode)
        if self.live is not None:
            self.live.begin_run(self.base, scenario.to_toml(), scenario.n_steps)
        self._t_wall = time.perf_counter()

    def loop(self) -> None:
        """The whole time algorithm on this thread: real time or lockstep over :attr:`link`."""
        scenario, recorder = self.scenario, self.recorder
        if self.realtime:
            rt = scenario.data["realtime"]
            # after link.open(): the threads that carry the loop's messages exist by now
            _warm_recorder(scenario, self.plant, self.reference)
            writer = getattr(recorder.csv, "writer_pid", None)
            with RealtimePrivileges(scenario.realtime_settings(), helper_pids=[writer] if writer else ()) as privileges:
                self.privileges_report = report = privileges.report()
                spin_ns = spin_margin_ns(int(round(scenario.step * 1e9)), fifo=report["policy"] == "SCHED_FIFO")
                report["spin_us"] = spin_ns / 1000   # the timing block says how the loop waited
                realtime_loop(scenario.n_steps, scenario.step, self.plant, self.link, self.reference, self.noise,
                              self.d_step, recorder, watchdog_s=rt["watchdog"], on_stale=rt["on_stale"],
                              startup_grace_s=scenario.data["link"]["step_timeout"], spin_ns=spin_ns,
                              progress=self.progress)
        else:
            lockstep_loop(scenario.n_steps, scenario.step, self.plant, self.link, self.reference, self.noise,
                          self.d_step, recorder, progress=self.progress, coupling=scenario.coupling)

    def lockstep_steps(self):
        """The lockstep loop as a generator (:func:`lockstep_steps`), for a caller that owns the link."""
        return lockstep_steps(self.scenario.n_steps, self.scenario.step, self.plant, self.reference, self.noise,
                              self.d_step, self.recorder, self.progress, coupling=self.scenario.coupling)

    def stopped(self, exc: BaseException) -> None:
        """Record why the run ended before its last step (the status of metrics.json)."""
        self.status, self.message = _status_of(exc)

    def close_roles(self) -> None:
        """Close the recorder, then the link, then the plant, whatever fails on the way."""
        if self._wall_s is not None:
            return
        self._wall_s = time.perf_counter() - self._t_wall
        try:
            self.recorder.close()
        except OSError as exc:   # the CSV writer died: the rows it wrote stay on disk
            if self.status == "ok":
                self.status, self.message = "error", (f"{exc}; the metrics cover only the steps derived before "
                                                      "it failed (none when the writer derived them)")
        finally:
            try:
                self.link.close()
            finally:
                if self.plant is not None:
                    self.plant.close()

    def finish(self) -> RunResult:
        """Close the roles and write the final metrics.json; the run's result."""
        self.close_roles()
        scenario, recorder, link = self.scenario, self.recorder, self.link
        document = {
            **self.base,
            "status": self.status,
            "message": self.message,
            "steps": recorder.steps,
            "duration_s": recorder.steps * scenario.step,
            **recorder.tracking.summary(),
            "l2": recorder.l2.summary(scenario.data["metrics"]["gamma"]) if recorder.l2 is not None else None,
            "metrics_parameters": dict(scenario.data["metrics"]),
            "timing": recorder.timing.summary(self._wall_s, recorder.steps),
            "faults": self.faulty.summary() if self.faulty is not None else None,
            "model": model_document(scenario),
            "finished": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        inner = getattr(link, "link", link)   # the link under a FaultyLink
        # which instances served the run, and each move between them (docs/reliability.md)
        failovers = [failover.as_dict() for failover in getattr(inner, "failovers", ())]
        document["failovers"] = failovers
        document["timing"]["failovers"] = len(failovers)
        if document["service"] is not None and hasattr(inner, "served"):
            document["service"] = {**document["service"], **inner.served()}
        if self.realtime:   # what the loop and the service actually got (docs/realtime.md)
            document["timing"]["realtime"] = self.privileges_report
            document["timing"]["service_realtime"] = getattr(inner, "service_realtime", None)
        # the viewers get the final document first; the stream's own counters then join it
        document["live"] = None
        if self.live is not None:
            recorder.offer_last()   # where the run ended, sampled or not
            document["live"] = self.live.end_run(document, scenario.to_toml())
        if self.metrics_path is not None:
            write_json_atomic(self.metrics_path, document)
        series = recorder.series[:recorder.steps] if recorder.series is not None else None
        return RunResult(status=self.status, metrics=document, out_dir=self.out_dir, scenario=scenario,
                         columns=recorder.columns, series=series, figure_rows=recorder.figures.rows)


def _status_of(exc: BaseException) -> tuple[str, str]:
    """The status and message of metrics.json for what ended a run early."""
    from .links.base import ControllerLost, ControllerTimeout, LinkError

    if isinstance(exc, RunStopped):
        return exc.status, str(exc)
    if isinstance(exc, ControllerLost):
        return "controller_lost", str(exc)
    if isinstance(exc, ControllerTimeout):
        return "controller_timeout", str(exc)
    if isinstance(exc, LinkError):   # a law that raised is law_error on every link
        return ("law_error" if exc.code == "law_error" else "controller_error"), str(exc)
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted", "interrupted by the user (SIGINT)"
    # a plant or law failure must still leave a readable run behind
    return "error", f"{type(exc).__name__}: {exc}"


def run_lockstep_together(runs, on_finished: Callable[[Run, RunResult], None] | None = None) -> list[RunResult]:
    """Drive several lockstep :class:`Run` objects on this one thread, interleaved step by step.

    Each run's measurement goes out with ``link.send`` and the loop turns to the next run
    while the controller computes; the answers are taken back with ``link.receive`` in the
    order the measurements went out. One thread instead of one per run: on a 2-core VM the
    threads' wake-ups and hand-offs of the GIL, not their Python work, bounded six concurrent
    Zenoh runs (docs/history/performance-rounds.md, "The reproduction, third round"). The links must overlap
    steps (``link.overlaps_steps``: ``send`` returns before the answer exists).

    Each run ends on its own (its status as :func:`run_scenario` would give it); the others go
    on. A KeyboardInterrupt ends every run still going with status ``interrupted``.

    Parameters
    ----------
    runs : sequence of Run
        Built, not started, lockstep runs.
    on_finished : callable, optional
        Called with ``(run, result)`` as each run ends (e.g. to draw its figures at once).

    Returns
    -------
    list of RunResult
        In the order of ``runs``.
    """
    for index, run in enumerate(runs):
        if run.realtime or not getattr(run.link, "overlaps_steps", False):
            raise ValueError(f"run {index} ({run.scenario.name!r}): run_lockstep_together needs lockstep runs "
                             "over links that overlap steps; use run_scenario")
    results: dict[int, RunResult] = {}
    generators: dict[int, Any] = {}
    sent_at: dict[int, int] = {}
    perf = time.perf_counter_ns

    def end(index: int, exc: BaseException | None) -> None:
        run = runs[index]
        if exc is not None:
            run.stopped(exc)
        results[index] = result = run.finish()
        if on_finished is not None:
            on_finished(run, result)

    def first(index: int) -> tuple:
        run = runs[index]
        run.start()
        generators[index] = steps = run.lockstep_steps()
        return next(steps)

    def following(index: int) -> tuple:
        v1, v2, diag = runs[index].link.receive()
        return generators[index].send((v1, v2, diag, perf() - sent_at[index]))

    def advance(index: int, next_measurement: Callable[[int], tuple]) -> bool:
        """Send the run's next measurement; False when the run ended instead (done or failed)."""
        try:
            k, qm, ref = next_measurement(index)
            sent_at[index] = perf()
            runs[index].link.send(k, qm, ref)
        except StopIteration:
            end(index, None)
        except Exception as exc:   # this run's end; a KeyboardInterrupt ends them all, below
            end(index, exc)
        else:
            return True
        return False

    going: collections.deque[int] = collections.deque()
    try:
        going.extend(index for index in range(len(runs)) if advance(index, first))
        while going:
            index = going.popleft()
            if advance(index, following):
                going.append(index)
    except KeyboardInterrupt as exc:
        for index in range(len(runs)):
            if index not in results:
                end(index, exc)
    return [results[i] for i in range(len(runs))]
