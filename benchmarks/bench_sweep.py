"""Sweep throughput: runs per minute against the number of local worker processes.

The same small sweep (case C2, HC and FC, four seeds: 8 runs of 5 s; ``--quick``: 4 runs of
1 s) runs with 1 and then 2 worker processes, each into a fresh directory, in this one
invocation. ``sweep_runs_per_min`` counts the run phase (``SweepResult.timing["run_s"]``: from
the first run submitted to the last recorded, workers already started by the validation);
``sweep_end_to_end_runs_per_min`` is ``run_sweep`` as a user sees it, which adds resolving and
validating the runs (~0.1 s a run, spread over the workers), starting the spawned workers
(~1.5 s of imports each) and writing runs.csv, summary.csv and the figures (~1 s).

Run ``python benchmarks/bench_sweep.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time

if __package__ in (None, ""):
    # Run as a script: make the repository importable without installing it.
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from orchestration.campaigns import run_sweep

BASE = pathlib.Path(__file__).resolve().parents[1] / "scenarios" / "paper_c2.toml"
WORKER_COUNTS = (1, 2)


def _sweep_file(directory: pathlib.Path, duration: float, seeds: int) -> pathlib.Path:
    path = directory / "bench_sweep.toml"
    path.write_text(
        f'base = {json.dumps(str(BASE))}\n'
        f'[set]\n"simulation.duration" = {duration!r}\n'
        f'[[axis]]\nkey = "simulation.seed"\nstart = 1\nstop = {seeds}\nnum = {seeds}\n'
        f'[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc"]\n', encoding="utf-8")
    return path


def run(quick: bool = False) -> dict:
    """Measure sweep throughput with 1 and 2 local workers.

    Parameters
    ----------
    quick : bool
        4 runs of 1 s instead of 8 runs of 5 s (for smoke tests); the figures are dominated by
        the worker start-up then.

    Returns
    -------
    dict
        ``sweep_runs_per_min``: runs per minute of the run phase per worker count (``"1"``,
        ``"2"``); ``sweep_end_to_end_runs_per_min``: the same over all of ``run_sweep``;
        ``sweep_wall_s``: the wall time of each sweep; ``runs``, ``run_duration_s``: the sweep.
    """
    duration, seeds = (1.0, 2) if quick else (5.0, 4)
    runs_per_min, end_to_end, wall = {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        directory = pathlib.Path(tmp)
        path = _sweep_file(directory, duration, seeds)
        for workers in WORKER_COUNTS:
            start = time.perf_counter()
            result = run_sweep(path, directory / f"out_{workers}", workers=workers, progress=False)
            elapsed = time.perf_counter() - start
            if result.failed:
                raise RuntimeError(f"{result.failed} benchmark runs failed with {workers} workers")
            wall[str(workers)] = elapsed
            runs_per_min[str(workers)] = len(result.records) / result.timing["run_s"] * 60.0
            end_to_end[str(workers)] = len(result.records) / elapsed * 60.0
    return {"sweep_runs_per_min": runs_per_min, "sweep_end_to_end_runs_per_min": end_to_end,
            "sweep_wall_s": wall, "runs": 2 * seeds, "run_duration_s": duration}


def main(argv: list[str] | None = None) -> int:
    """Print the figures of :func:`run` as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 runs of 1 s")
    arguments = parser.parse_args(argv)
    print(json.dumps(run(quick=arguments.quick), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
