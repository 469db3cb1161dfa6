"""The co-simulation master: the time algorithms (lockstep, real time) and one run end to end.

The loops read like the data flow of one step k (docs/architecture.md):

    plant outputs q_k, d_k → reference r_k → noise q̂_k → controller link (q̂_k, r_k) → v_k
    → recorder (everything) → plant.step(v_k) over [t_k, t_k+1)

Everything else is a role the loops call: the plant adapter, the controller link, the
injectors, and the recorder (metrics, CSV, figure buffer). Time is the integer step k;
t_k = k·h is computed, never accumulated.
"""

from __future__ import annotations

import collections
import datetime as _dt
import math
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from controller_service.pacing import sleep_until_ns, spin_margin_ns
from controller_service.realtime import RealtimePrivileges

from .derive import RAW_RTT, BlockDeriver, DeriveParameters
from .faults import FaultyLink, faults_active
from .injectors import DisturbanceStep, SampledDisturbance, make_noise
from .metrics import TimingStats
from .observers import FigureBuffer, write_json_atomic
from .recorders.csv import TimeseriesCsv
from .scenario import Scenario

__all__ = [
    "RunResult", "Recorder", "Run", "run_scenario", "run_to_end", "run_lockstep_together",
    "lockstep_steps", "lockstep_loop", "realtime_loop", "RunStopped",
    "STATUS_EXIT_CODES"]

LOCKSTEP_BLOCK_ROWS, REALTIME_BLOCK_ROWS = 1000, 100
#: A lockstep run of at least this many steps has its blocks derived by the CSV writer process
#: (a real-time run always): the loop saves ~1.2 µs a step, the writer starts ~0.15 s later
#: (numpy) and derives and formats ~3.8 µs a row, so the whole run ends sooner from ~20,000
#: steps on (measured 2026-12-16: 5 s runs 40k -> 22k steps/s, 20 s runs even).
WRITER_DERIVES_FROM_STEPS = 20_000

#: Exit status of ``wmr-cosim run`` per run status (anything else: 1).
STATUS_EXIT_CODES = {"ok": 0, "controller_lost": 3, "controller_timeout": 3, "controller_stale": 3}


class RunStopped(RuntimeError):
    """The run ended before its last step; ``status`` says why (written to metrics.json)."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class RunResult:
    """What a run produced: its status, its metrics document, where its files are, and its rows.

    ``series`` holds one row per recorded step in the order of ``columns`` (the columns of
    ``timeseries.csv``), or None for a run made with ``keep_series=False``.
    """

    status: str
    metrics: dict
    out_dir: Path | None
    figure_rows: list = field(default_factory=list, repr=False)
    columns: tuple[str, ...] = ()
    series: Any = field(default=None, repr=False)

    @property
    def exit_code(self) -> int:
        return STATUS_EXIT_CODES.get(self.status, 1)


class Recorder:
    """Observer of every step: errors and metrics, the CSV stream, the figure buffer, the series.

    :meth:`record` only packs the step's raw values (states, reference, command, disturbance,
    diagnostics) into a preallocated block; every ``block_rows`` steps the block is derived at
    once (``orchestration.derive.BlockDeriver``: reference state, errors, metric sums, L2
    integrals; bit-identical to the per-step formulas) and streamed to the CSV, the figure
    buffer and, with ``keep_series``, the run's in-memory series. A run that writes a CSV, keeps
    no series and is long (``WRITER_DERIVES_FROM_STEPS``) or real time hands its raw blocks to
    the CSV writer process, which derives them on the other core and returns the sums and
    figure rows at :meth:`close`; otherwise they are derived here.

    Parameters
    ----------
    scenario : Scenario
        The run's scenario (step, geometry, metric parameters, number of steps).
    out_dir : path or None
        Where ``timeseries.csv`` goes; None: nothing is written.
    realtime : bool
        Record the real-time columns too (``REALTIME_COLUMNS``).
    keep_series : bool, default False
        Keep every row in memory (``series``; 8 bytes per column and step, about 7 MB for a
        20 s run at 1 kHz, 180 MB for 10 minutes).
    block_rows : int, optional
        Steps per block (a run killed mid-block loses at most these rows): 1,000 in lockstep,
        where fewer, larger blocks cost least; 100 in real time, where handing a block on must
        fit in the slack of one period without making the next step late.
    """

    def __init__(self, scenario: Scenario, out_dir: Path | None, *, realtime: bool, keep_series: bool = False,
                 block_rows: int | None = None) -> None:
        import numpy as np

        parameters = DeriveParameters(h=scenario.step, geometry=asdict(scenario.geometry),
                                      rho=scenario.data["metrics"]["rho"], l2=scenario.controller_kind == "hc",
                                      n_steps=scenario.n_steps, realtime=realtime)
        self.deriver = BlockDeriver(parameters)
        self.timing = TimingStats()
        self.columns = parameters.columns
        # derived in the writer process when nothing here needs the rows as the run goes, and
        # the run is long enough to pay for the writer's slower start (numpy, ~0.15 s)
        self._derive_here = (out_dir is None or keep_series
                             or not (realtime or scenario.n_steps >= WRITER_DERIVES_FROM_STEPS))
        # out_dir None: metrics only (campaigns), nothing written
        self.csv = TimeseriesCsv(out_dir / "timeseries.csv", self.columns, metrics_path=out_dir / "metrics.json",
                                 derive=None if self._derive_here else parameters) \
            if out_dir is not None else _NoCsv()
        self.series = np.empty((scenario.n_steps, len(self.columns))) if keep_series else None
        self.steps = 0          # steps handed on so far; record() adds to the pending block
        self._width = parameters.raw_width
        self._raw = struct.Struct(f"<{self._width}d")
        self._raw_size = self._raw.size
        self._pack = self._raw.pack_into
        self._block_rows = block_rows = block_rows or (REALTIME_BLOCK_ROWS if realtime else LOCKSTEP_BLOCK_ROWS)
        self._block = bytearray(self._raw_size * block_rows)
        self._pending = 0

    @property
    def tracking(self):
        """The tracking metric sums (complete after :meth:`close`)."""
        return self.deriver.tracking

    @property
    def l2(self):
        """The L2 metric sums of an HC run, else None (complete after :meth:`close`)."""
        return self.deriver.l2

    @property
    def figures(self) -> FigureBuffer:
        """The figure rows (complete after :meth:`close`)."""
        return self.deriver.figures

    def record(self, k: int, q, qm, ref, v1: float, v2: float, d, diag, rtt_ns: int | None,
               realtime: tuple = ()) -> None:
        """Record step k (steps come in order from 0); ``rtt_ns``: the lockstep round trip (None in real time)."""
        i = self._pending
        self._pack(self._block, i * self._raw_size, *q, *qm, *ref, v1, v2, *d, *diag,
                   math.nan if rtt_ns is None else rtt_ns * 1e-3, *realtime)
        self._pending = i + 1
        if i + 1 == self._block_rows:
            self.flush()

    def flush(self) -> None:
        """Hand the pending block on: derive it here, or send it to the writer that derives it."""
        import numpy as np

        n = self._pending
        if n == 0:
            return
        block = memoryview(self._block)[:n * self._raw_size]
        if not self._derive_here:
            block = bytes(block)   # a copy for the writer: _block is reused
        raw = np.frombuffer(block).reshape(n, self._width)
        rtt = raw[:, RAW_RTT]
        if not np.isnan(rtt).all():
            self.timing.rtt_us.frombytes(np.ascontiguousarray(rtt).tobytes())
        self._pending = 0
        k0, self.steps = self.steps, self.steps + n
        if not self._derive_here:
            self.csv.write_raw(block)
            return
        rows = self.deriver.derive(raw)
        if self.series is not None:
            self.series[k0:k0 + n] = rows
        self.csv.write_block(rows)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            result = self.csv.close()
            if result is not None:
                self.deriver.adopt(result)


class _NoCsv:
    def write_block(self, rows) -> None:
        pass

    def close(self) -> None:
        return None


def lockstep_steps(n_steps: int, h: float, plant, reference, noise, d_step, recorder: Recorder,
                   progress: Callable[[int], None] | None = None):
    """Lockstep as a generator: yields each step's measurement ``(k, q̂, r)`` to the caller, is
    sent the controller's answer ``(v1, v2, diagnostics, rtt_ns)``, and steps the plant with it.

    Whoever drives it owns the link: :func:`lockstep_loop` for one run, :func:`run_lockstep_together`
    for several runs interleaved on one thread.
    """
    out = plant.outputs()
    isfinite = math.isfinite
    apply_noise, record, plant_step = noise.apply, recorder.record, plant.step
    d_ext = d_step.d_ext if d_step is not None else None
    progress_every = max(1, n_steps // 100)
    # the reference is open loop: drawn a block ahead (array math), indexed per step
    for k0 in range(0, n_steps, LOCKSTEP_BLOCK_ROWS):
        for k, ref in enumerate(reference.sample_steps(k0, min(LOCKSTEP_BLOCK_ROWS, n_steps - k0), h), k0):
            q, d = out[:4], out[4:8]
            if not (isfinite(q[0]) and isfinite(q[1])):
                raise RunStopped("diverged", f"plant state is not finite at step {k}: {q}")
            qm = apply_noise(k, q)
            v1, v2, diag, rtt = yield k, qm, ref
            if (v1 - v1) != 0.0 or (v2 - v2) != 0.0:     # NaN or ±inf: the law has blown up
                raise RunStopped("diverged", f"the controller's command is not finite at step {k}: v = ({v1}, {v2})")
            record(k, q, qm, ref, v1, v2, d, diag, rtt)
            out = plant_step(v1, v2, d_ext(k) if d_ext is not None else None)
            if progress is not None and k % progress_every == 0:
                progress(k)


def lockstep_loop(n_steps: int, h: float, plant, link, reference, noise, d_step, recorder: Recorder,
                  progress: Callable[[int], None] | None = None) -> None:
    """Lockstep: one measurement, one command, one plant step — as fast as the link answers."""
    steps = lockstep_steps(n_steps, h, plant, reference, noise, d_step, recorder, progress)
    perf, link_step, answer = time.perf_counter_ns, link.step, steps.send
    try:
        k, qm, ref = next(steps)
        while True:
            t0 = perf()
            v1, v2, diag = link_step(k, qm, ref)
            k, qm, ref = answer((v1, v2, diag, perf() - t0))
    except StopIteration:
        pass


def realtime_loop(n_steps: int, h: float, plant, link, reference, noise, d_step, recorder: Recorder, *,
                  watchdog_s: float, on_stale: str, startup_grace_s: float, spin_ns: int | None = None,
                  progress: Callable[[int], None] | None = None) -> None:
    """Real time: the plant paced to the wall clock on absolute deadlines t0 + k·h.

    Each step publishes the measurement and applies the freshest command held over the step.
    A command older than ``watchdog_s`` is stale: with ``on_stale == "stop"`` the plant gets
    v = 0 (safe stop) and the run ends with status ``controller_stale``; with ``"hold"`` the
    last command is held and the step is counted. Before the first command the plant holds
    v = 0 for at most ``startup_grace_s``. Each wait sleeps until ``spin_ns`` before the
    deadline and spins the rest (default: ``controller_service.pacing.spin_margin_ns`` at SCHED_FIFO).
    """
    period_ns = int(round(h * 1e9))
    watchdog_ns = int(watchdog_s * 1e9)
    grace_ns = int(startup_grace_s * 1e9)
    timing = recorder.timing
    d_ext = d_step.d_ext if d_step is not None else (lambda k: None)
    nan_diag = (math.nan,) * 10
    progress_every = max(1, n_steps // 100)
    out = plant.outputs()
    t_start = time.perf_counter_ns() + 2 * period_ns
    last_seq = None
    if spin_ns is None:
        spin_ns = spin_margin_ns(period_ns, fifo=True)
    for k in range(n_steps):
        deadline = t_start + k * period_ns
        now = sleep_until_ns(deadline, spin_ns)
        lateness = now - deadline
        if lateness > period_ns:
            timing.deadline_misses += 1
        q, d = out[:4], out[4:8]
        ref = reference.sample(k * h)
        qm = noise.apply(k, q)
        link.publish(k, qm, ref)
        latest = link.latest()
        stale = 0
        if latest is None:
            if now - t_start > grace_ns:
                raise RunStopped("controller_stale", f"no command within {startup_grace_s:g} s of the start")
            v1 = v2 = 0.0
            diag, age_ns = nan_diag, 0
        else:
            command, received_ns = latest
            # measured after latest(): a command can arrive between the wake-up and here
            age_ns = time.perf_counter_ns() - received_ns
            if command.seq == last_seq:
                stale = 1
            last_seq = command.seq
            v1, v2 = command.v
            diag = command.diagnostics
            if (v1 - v1) != 0.0 or (v2 - v2) != 0.0:
                raise RunStopped("diverged", f"the controller's command is not finite at step {k}: v = ({v1}, {v2})")
            if age_ns > watchdog_ns:
                stale = 1
                timing.stale_commands += 1
                if on_stale == "stop":
                    plant.step(0.0, 0.0, d_ext(k))
                    raise RunStopped("controller_stale",
                                     f"command is {age_ns / 1e6:.1f} ms old at step {k} "
                                     f"(watchdog {watchdog_s * 1e3:g} ms): safe stop, v = 0")
        timing.lateness_us.append(lateness * 1e-3)
        timing.cmd_age_us.append(age_ns * 1e-3)
        recorder.record(k, q, qm, ref, v1, v2, d, diag, None, (lateness * 1e-3, age_ns * 1e-3, stale))
        out = plant.step(v1, v2, d_ext(k))
        if progress is not None and k % progress_every == 0:
            progress(k)


def _warm_recorder(scenario: Scenario, plant, reference) -> None:
    """Derive one throwaway block before the clock starts.

    The first block of a process pays lazy imports and dispatch (45 ms here); inside a
    real-time loop that would be 45 late steps.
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


def _disturbance_input(scenario: Scenario):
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
                 service: dict | None = None) -> RunResult:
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
    """
    return run_to_end(Run(scenario, out_dir, link, link_name=link_name, plant_factory=plant_factory,
                          progress=progress, on_crash=on_crash, keep_series=keep_series, service=service))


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
                 service: dict | None = None) -> None:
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
        # Real time: a block every 0.1 s (at least 100 rows). Deriving a block costs ~0.2 ms + ~2 µs
        # a row here, inside one step: 1000 rows made every 1000th step 1.7 ms late (up to 9 ms),
        # 100 rows fit in the slack of a 1 ms period.
        self.recorder = Recorder(scenario, out_dir, realtime=realtime, keep_series=keep_series,
                                 **({"block_rows": max(100, round(0.1 / scenario.step))} if realtime else {}))
        self.reference = scenario.reference()
        self.noise = make_noise(scenario.data["noise"], scenario.step, scenario.seed)
        self.d_step = _disturbance_input(scenario)
        self.faulty = None
        if faults_active(scenario.data["faults"]):
            link = self.faulty = FaultyLink(link, scenario.data["faults"], scenario.step, scenario.seed,
                                            on_crash=on_crash)
            self.noise = self.faulty.measurement_injector(self.noise)
        self.link = link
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
                          self.d_step, recorder, progress=self.progress)

    def lockstep_steps(self):
        """The lockstep loop as a generator (:func:`lockstep_steps`), for a caller that owns the link."""
        return lockstep_steps(self.scenario.n_steps, self.scenario.step, self.plant, self.reference, self.noise,
                              self.d_step, self.recorder, self.progress)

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
        if self.realtime:   # what the loop and the service actually got (docs/realtime.md)
            document["timing"]["realtime"] = self.privileges_report
            document["timing"]["service_realtime"] = getattr(getattr(link, "link", link), "service_realtime", None)
        if self.metrics_path is not None:
            write_json_atomic(self.metrics_path, document)
        series = recorder.series[:recorder.steps] if recorder.series is not None else None
        return RunResult(status=self.status, metrics=document, out_dir=self.out_dir,
                         figure_rows=recorder.figures.rows, columns=recorder.columns, series=series)


def _status_of(exc: BaseException) -> tuple[str, str]:
    """The status and message of metrics.json for what ended a run early."""
    from .links import ControllerLost, ControllerTimeout, LinkError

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
    Zenoh runs (docs/performance.md, "The reproduction, third round"). The links must overlap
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
