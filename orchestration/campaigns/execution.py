"""Running a sweep: local worker processes or a Dask cluster, resumable, with progress."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..live.channels import SWEEP_PROGRESS_TOPIC, SWEEP_RUN_TOPIC
from ..progress import ProgressLine
from .figures import write_figures
from .results import read_progress, write_runs_csv, write_summary_csv
from .runs import SweepRun, failed_record, local_executor, resolve_runs, run_task
from .spec import RETRIED_STATUSES, SweepError, SweepSpec, load_sweep

__all__ = ["SweepResult", "run_sweep"]


class _SweepProgress:
    """Runs done / total, runs per second, time left and failures (``ProgressLine``)."""

    def __init__(self, total: int, already_done: int = 0, stream: Any = None) -> None:
        self.line = ProgressLine(total, already_done, stream)
        self.total = total
        self.done = already_done
        self.skipped = already_done
        self.failed = 0
        if already_done:
            self.line.stream.write(f"sweep: {already_done} of {total} runs already done, resuming\n")
            self.line.stream.flush()

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        if self.line.due(self.done):
            self._draw()

    def _draw(self) -> None:
        elapsed = self.line.elapsed
        ran = self.done - self.skipped
        rate = ran / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        self.line.write(f"sweep {self.done}/{self.total} ({100 * self.done / max(1, self.total):5.1f}%)  "
                        f"{rate:5.2f} runs/s  {elapsed:6.1f}s elapsed  ~{left:5.0f}s left  {self.failed} failed")

    def close(self) -> None:
        self.line.close()



@dataclass
class SweepResult:
    """What a sweep produced: every run's record (run order) and the output directory."""

    out_dir: Path
    records: list
    ran: int          # runs executed by this invocation (the rest came from results.jsonl)
    timing: dict = field(default_factory=dict)   # resolve_s, run_s, write_s: wall time per phase

    @property
    def complete(self) -> bool:
        """Every run has a final record (none lost with its worker or interrupted)."""
        return all(r["status"] not in RETRIED_STATUSES for r in self.records)

    @property
    def failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)


def _prebuild_plants(runs: Sequence[SweepRun]) -> None:
    # Build and extract the FMU once here rather than racing to build it in every worker.
    import plant_fmu

    from ..plant import extract_fmu

    # A user FMU (plant.fmu, an absolute path) is only extracted; a built-in model is built too.
    plants = {(r.data["simulation"]["fmi"], r.data["plant"]["model"] or "wmr", r.data["plant"]["fmu"]) for r in runs}
    for fmi, model, fmu in sorted(plants, key=str):
        extract_fmu(fmu if fmu is not None else plant_fmu.fmu_path(fmi, model=model))


def run_sweep(spec: SweepSpec | str | Path, out_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, keep_runs: bool = False, progress: bool = True,
              stream: Any = None, max_runs: int | None = None, record: str | None = None,
              live: Any = None) -> SweepResult:
    """Run a sweep into ``out_dir`` (resuming from its ``results.jsonl``) and write the results.

    Parameters
    ----------
    spec : SweepSpec or path
        A loaded sweep or a sweep file.
    out_dir : path
        Output directory (created).
    workers : int, optional
        Local worker processes (default ``os.cpu_count()``); ignored with ``scheduler``.
    scheduler : str, optional
        A Dask distributed scheduler address (``tcp://HOST:PORT``): the runs go to its workers,
        which must import this package and see the base scenario's files at the same paths.
    keep_runs : bool
        Keep each run's directory ``runs/<run id>/`` (timeseries.csv, metrics.json, scenario.toml).
    progress : bool
        Show progress on ``stream`` (default stderr).
    max_runs : int, optional
        Execute at most this many of the pending runs, then write the results of those done so
        far (a partial sweep; the next call finishes it).
    record : {"mcap"}, optional
        With ``keep_runs``, also write each run's ``run.mcap`` (``orchestration.recorders.mcap``).
    live : LiveStream, optional
        A sweep's live stream (``orchestration.live``): the progress and each finished run's
        record are published on it as they come.

    Raises
    ------
    SweepError
        For a bad sweep file or a run whose scenario does not validate, before anything runs,
        or a scheduler that cannot be reached.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_sweep(spec)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError("--workers", "workers", workers, "an integer >= 1")
    out_dir = Path(out_dir)
    stream = stream if stream is not None else sys.stderr
    local = local_executor(workers if scheduler is None else (os.cpu_count() or 1))
    timing: dict[str, float] = {}
    start = time.perf_counter()
    try:
        runs = resolve_runs(spec, local)
        timing["resolve_s"] = time.perf_counter() - start
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "sweep.toml").write_text(spec.to_toml(), encoding="utf-8")
        progress_path = out_dir / "results.jsonl"
        done = read_progress(progress_path)
        by_id = {r.run_id: r for r in runs}
        pending = [r for r in runs if r.run_id not in done]
        if max_runs is not None:
            pending = pending[:max_runs]
        records: dict[str, dict] = {rid: rec for rid, rec in done.items() if rid in by_id}
        if pending:
            _prebuild_plants(pending)
        meter = _SweepProgress(len(runs), len(records), stream) if progress else None
        source, base_dir = str(spec.base), str(spec.base.parent)
        tasks = [{"index": r.index, "run_id": r.run_id, "values": r.values, "data": r.data, "source": source,
                  "base_dir": base_dir, "out_dir": str(out_dir / "runs" / r.run_id) if keep_runs else None,
                  "record": record}
                 for r in pending]
        with open(progress_path, "a", encoding="utf-8") as log:
            def finished(record: dict) -> None:
                records[record["run_id"]] = record
                if record["status"] not in RETRIED_STATUSES:
                    # one write of one whole line, flushed: a kill leaves at most a torn last line
                    log.write(json.dumps(record, default=str) + "\n")
                    log.flush()
                if meter is not None:
                    meter.update(record["status"] != "ok")
                if live is not None:
                    live.publish(SWEEP_RUN_TOPIC, record)
                    publish_progress()

            def publish_progress() -> None:
                done = len(records)
                failed = sum(r["status"] != "ok" for r in records.values())
                live.publish(SWEEP_PROGRESS_TOPIC, {"done": done, "failed": failed, "total": len(runs),
                                                    "progress": done / len(runs) if runs else 1.0})

            if live is not None:
                publish_progress()

            start = time.perf_counter()
            if scheduler is None:
                _run_local(local, tasks, finished)
            else:
                local.shutdown()
                _run_dask(scheduler, tasks, finished)
            timing["run_s"] = time.perf_counter() - start
        if meter is not None:
            meter.close()
    finally:
        local.shutdown(wait=True, cancel_futures=True)

    start = time.perf_counter()
    ordered = sorted(records.values(), key=lambda r: r["index"])
    base_controller = runs[0].data["controller"]["kind"] if runs else ""
    write_runs_csv(out_dir / "runs.csv", spec, ordered)
    write_summary_csv(out_dir / "summary.csv", spec, ordered, base_controller)
    if ordered:
        write_figures(out_dir / "figures", spec, ordered, base_controller)
    timing["write_s"] = time.perf_counter() - start
    return SweepResult(out_dir=out_dir, records=ordered, ran=len(pending), timing=timing)


def _run_local(executor: ProcessPoolExecutor, tasks: list[dict], finished: Callable[[dict], None]) -> None:
    futures = {executor.submit(run_task, task): task for task in tasks}
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                record = future.result()
            except BrokenProcessPool as exc:
                record = failed_record(task, "worker_lost", f"worker process died: {exc}")
            except Exception as exc:  # e.g. an unpicklable result: recorded, the sweep goes on
                record = failed_record(task, "error", f"{type(exc).__name__}: {exc}")
            finished(record)
    except KeyboardInterrupt:
        for future in futures:
            future.cancel()
        raise


def _run_dask(address: str, tasks: list[dict], finished: Callable[[dict], None]) -> None:
    from distributed import Client
    from distributed import as_completed as dask_as_completed

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepError("--scheduler", "scheduler", address,
                         f"a reachable Dask scheduler address tcp://HOST:PORT ({exc})") from None
    try:
        futures = client.map(run_task, tasks, key=[f"wmr-run-{t['run_id']}" for t in tasks], pure=False)
        task_of = {f.key: t for f, t in zip(futures, tasks)}
        for future in dask_as_completed(futures):
            task = task_of[future.key]
            try:
                record = future.result()
            except Exception as exc:  # KilledWorker, a lost connection: the run is retried on resume
                record = failed_record(task, "worker_lost", f"{type(exc).__name__}: {exc}")
            finished(record)
            future.release()
    finally:
        client.close()
