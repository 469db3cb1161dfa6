"""The runs of a sweep: resolved and validated before anything runs, and one run in a worker."""

from __future__ import annotations

import copy
import hashlib
import json
import multiprocessing
import os
import signal
from collections.abc import Mapping
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..scenario import ScenarioError, load_scenario
from .spec import SweepError, SweepSpec

__all__ = ["SweepRun", "run_id", "resolve_runs", "run_task", "failed_record", "local_executor"]


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its index, id, axis values and resolved scenario data."""

    index: int
    run_id: str
    values: dict
    data: dict = field(repr=False)


def run_id(data: Mapping[str, Any]) -> str:
    """A run's identity: the first 16 hex digits of SHA-256 of its resolved scenario data."""
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _describe(index: int, values: Mapping[str, Any]) -> str:
    return f"run {index} (" + ", ".join(f"{k} = {v!r}" for k, v in values.items()) + ")"


def _resolve_chunk(base: str, fixed: dict, chunk: list[tuple[int, dict]]) -> list[tuple[int, dict | None, str]]:
    """Resolve some runs' scenarios: ``(index, data, "")`` or ``(index, None, message)``."""
    out = []
    for index, values in chunk:
        try:
            out.append((index, load_scenario(base, {**fixed, **values}).data, ""))
        except ScenarioError as exc:
            out.append((index, None, str(exc)))
    return out


def resolve_runs(spec: SweepSpec, executor: Executor | None = None) -> list[SweepRun]:
    """Resolve and validate every run's scenario, before anything runs.

    Each run is ``load_scenario(spec.base, {**spec.fixed, **values})``, the call of ``wmr-cosim
    run BASE --set ...``. Validation checks the reference at every step, ~0.1 s a 20 s run,
    so with an ``executor`` it is spread over its processes.

    Raises
    ------
    SweepError
        At the first run (in run order) whose scenario does not validate, with the scenario's
        message; or when two runs resolve to the same scenario.
    """
    combos = spec.combinations()
    indexed = list(enumerate(combos))
    base = str(spec.base)
    if executor is None or len(indexed) < 8:
        resolved = _resolve_chunk(base, spec.fixed, indexed)
    else:
        size = max(1, len(indexed) // (4 * (os.cpu_count() or 1)))
        chunks = [indexed[i:i + size] for i in range(0, len(indexed), size)]
        resolved = [r for part in executor.map(_resolve_chunk, [base] * len(chunks), [spec.fixed] * len(chunks),
                                                chunks) for r in part]
    runs: list[SweepRun] = []
    first_of: dict[str, int] = {}
    for index, data, message in sorted(resolved, key=lambda r: r[0]):
        if data is None:
            raise SweepError.for_run(spec.source, _describe(index, combos[index]), message)
        rid = run_id(data)
        if rid in first_of:
            raise SweepError(spec.source, _describe(index, combos[index]), "the same scenario as run "
                             f"{first_of[rid]}", "axes whose values give distinct runs")
        first_of[rid] = index
        runs.append(SweepRun(index=index, run_id=rid, values=combos[index], data=data))
    return runs


def run_task(task: Mapping[str, Any]) -> dict:
    """Run one sweep run (in a worker process or a Dask worker); never raises.

    Parameters
    ----------
    task : mapping
        ``index``, ``run_id``, ``values``, ``data`` (the resolved, validated scenario table),
        ``source``, ``base_dir`` and ``out_dir`` (None: keep no files).

    Returns
    -------
    dict
        The record of ``results.jsonl``: ``index``, ``run_id``, ``values``, ``status`` and
        ``metrics`` (the metrics.json document; ``{"status", "message"}`` alone if the run
        could not start). An exception is recorded as status ``error`` with its message.
    """
    from ..links.inproc import InprocLink
    from ..run import run_scenario
    from ..scenario import Scenario

    record = {"index": task["index"], "run_id": task["run_id"], "values": task["values"]}
    try:
        # The data was validated when the sweep was resolved; validating again would redo the
        # reference check (~0.1 s) for nothing.
        scenario = Scenario(data=copy.deepcopy(task["data"]), source=task["source"], base_dir=Path(task["base_dir"]))
        result = run_scenario(scenario, task["out_dir"], InprocLink(), link_name="inproc")
        metrics = result.metrics
        if task.get("record") == "mcap" and task["out_dir"] is not None:
            from ..recorders.mcap import write_run_mcap

            write_run_mcap(task["out_dir"], **({"columns": result.columns, "rows": result.series}
                                               if result.series is not None else {}))
    except Exception as exc:  # a worker must report a failure, not lose the run
        metrics = {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
    return {**record, "status": metrics["status"], "metrics": metrics}


def failed_record(task: Mapping[str, Any], status: str, message: str) -> dict:
    return {"index": task["index"], "run_id": task["run_id"], "values": task["values"], "status": status,
            "metrics": {"status": status, "message": message}}


def _ignore_sigint() -> None:
    # Ctrl-C is the parent's to handle: it stops submitting and leaves results.jsonl whole.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def local_executor(workers: int) -> ProcessPoolExecutor:
    # spawn: fork after fmpy/zenoh threads exist can deadlock a child
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_ignore_sigint)
