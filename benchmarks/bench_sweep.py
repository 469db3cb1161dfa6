"""Sweep throughput: runs per minute per worker of a 100-run C2 sweep, and where a run's time goes.

The sweep is ``paper_c2`` (HC, noise, disturbance) over 100 seeds, each run 2 s long (2,000
steps; ``--quick``: 10 runs of 1 s). Runs of 2 s rather than the paper's 20 s keep the five
rounds of both worker counts within a few minutes of the full benchmark; they weigh start-up
and writing more than long runs do, which the split below shows. Each sweep is ``run_sweep`` (as ``wmr-cosim
sweep`` calls it: no per-run files kept, runs.csv, summary.csv and the figures written) in a
fresh Python process, with 1 and then 2 local workers in each round.

For each worker count W (``sweep_<W>w_...``, medians with their ``_rounds``):

* ``runs_per_min_per_worker``: runs per minute of the whole sweep, from starting its process
  to the results written, divided by W; ``run_phase_runs_per_min``: runs per minute of the run
  phase alone (``SweepResult.timing["run_s"]``); ``steps_per_s``: simulated steps per second
  of the whole sweep;
* the cost of a run (ms of the sweep's wall time per run, adding up to 60,000 /
  (W · ``runs_per_min_per_worker``)): ``process_ms`` (the sweep process's start and imports,
  then resolving and validating the runs, during which the spawned workers start:
  ``timing["resolve_s"]``), ``setup_ms`` (in the workers, each run's scenario, recorder, FMU
  load and instantiation, link and tear-down: the run phase less the runs' own loop times,
  ``metrics`` ``timing.wall_s``, shared over W workers), ``steps_ms`` (the loops) and
  ``write_ms`` (runs.csv, summary.csv, figures: ``timing["write_s"]``); start-up is
  ``process_ms`` + ``setup_ms``.

The baseline is a stored file, ``benchmarks/baselines/sweep.json``: the same sweep measured on
the tree before this work (``python benchmarks/bench_sweep.py --make-baseline COMMIT``, which
measures that commit's tree, unpacked with ``git archive``, in rounds interleaved with this
tree's, and records how, when, on what machine and on what kind of day).
``sweep_<W>w_vs_baseline`` is each round's figure over the baseline's median.

    python benchmarks/bench_sweep.py [--quick] [--json FILE] [--make-baseline COMMIT]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, str(ROOT))

from benchmarks.rounds import put, rounds_for

WORKER_COUNTS = (1, 2)
#: (runs, seconds per run) of the full and the quick sweep
FULL, QUICK = (100, 2.0), (10, 1.0)
BASELINE = ROOT / "benchmarks" / "baselines" / "sweep.json"
#: per-run figures of a sweep, in ms
PARTS = ("process_ms", "setup_ms", "steps_ms", "write_ms")

__all__ = ["FULL", "PARTS", "QUICK", "load_baseline", "make_baseline", "run", "sweep_once", "sweep_rounds"]

# The sweep process: run in the tree being measured (its folder first on sys.path), with only the
# API both trees share (run_sweep, SweepResult.records and .timing), so it measures an older tree too.
_DRIVER = r"""
import time
started = time.monotonic()
import json, pathlib, sys
import orchestration
root = pathlib.Path.cwd().resolve()
if pathlib.Path(orchestration.__file__).resolve().parents[1] != root:
    sys.exit(f"imported {orchestration.__file__}, not the tree at {root}")
from orchestration.campaigns import run_sweep
out, workers, duration, runs = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
sweep = pathlib.Path(out) / "sweep.toml"
sweep.parent.mkdir(parents=True, exist_ok=True)
sweep.write_text(f'base = {json.dumps(str(root / "scenarios" / "paper_c2.toml"))}\n'
                 f'[set]\n"simulation.duration" = {duration!r}\n'
                 f'[[axis]]\nkey = "simulation.seed"\nstart = 1\nstop = {runs}\nnum = {runs}\n', encoding="utf-8")
imported = time.monotonic()
result = run_sweep(sweep, pathlib.Path(out) / "out", workers=workers, progress=False)
done = time.monotonic()
print(json.dumps({"started": started, "imported": imported, "done": done, "timing": result.timing,
                  "runs": len(result.records), "failed": result.failed,
                  "loop_s": sum(r["metrics"]["timing"]["wall_s"] for r in result.records if r["status"] == "ok"),
                  "steps": sum(r["metrics"]["steps"] for r in result.records if r["status"] == "ok")}))
"""


def sweep_once(tree: pathlib.Path, workers: int, runs: int, duration: float) -> dict:
    """One sweep of ``runs`` C2 runs of ``duration`` s on ``workers`` workers, in a fresh process.

    Parameters
    ----------
    tree : Path
        The source tree to measure (this one, or an older commit's).
    workers : int
        Local worker processes.
    runs, duration : int, float
        The sweep's size.

    Returns
    -------
    dict
        ``runs_per_min_per_worker``, ``run_phase_runs_per_min``, ``steps_per_s`` and the
        per-run parts of :data:`PARTS` (see the module docstring), and ``wall_s``.

    Raises
    ------
    RuntimeError
        If the process fails or a run does not end ``ok``.
    """
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        spawned = time.monotonic()   # CLOCK_MONOTONIC: the same clock in the child
        proc = subprocess.run([sys.executable, "-c", _DRIVER, tmp, str(workers), repr(duration), str(runs)],
                              cwd=tree, capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"the sweep in {tree} failed: {proc.stderr.strip()[-500:]}")
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    if found["failed"] or found["runs"] != runs:
        raise RuntimeError(f"{found['failed']} of the {runs} benchmark runs failed with {workers} workers in {tree}")
    timing = found["timing"]
    wall = found["done"] - spawned
    process = found["imported"] - spawned + timing["resolve_s"]
    steps = found["loop_s"] / workers                    # the loops' share of the run phase's wall time
    return {"wall_s": wall, "runs_per_min_per_worker": runs / wall * 60.0 / workers,
            "run_phase_runs_per_min": runs / timing["run_s"] * 60.0, "steps_per_s": found["steps"] / wall,
            "process_ms": process / runs * 1e3, "setup_ms": (timing["run_s"] - steps) / runs * 1e3,
            "steps_ms": steps / runs * 1e3, "write_ms": timing["write_s"] / runs * 1e3}


def sweep_rounds(trees: dict[str, pathlib.Path], rounds: int, runs: int, duration: float) -> dict[str, dict]:
    """:func:`sweep_once` of each tree at each worker count, interleaved in ``rounds`` rounds.

    A two-run sweep of each tree first (not counted) builds and extracts its FMU. Returns, per
    tree name, ``{"<W>w_<figure>": [one value per round]}``.
    """
    for tree in trees.values():
        sweep_once(tree, 1, 2, duration)
    found: dict[str, dict] = {name: {} for name in trees}
    for _ in range(rounds):
        for workers in WORKER_COUNTS:
            for name, tree in trees.items():
                for key, value in sweep_once(tree, workers, runs, duration).items():
                    found[name].setdefault(f"{workers}w_{key}", []).append(value)
    return found


def load_baseline(path: pathlib.Path = BASELINE) -> dict | None:
    """The stored baseline (see :func:`make_baseline`), or None if there is none."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None


def run(quick: bool = False, baseline_path: pathlib.Path = BASELINE) -> dict:
    """The sweep figures of this tree with 1 and 2 workers, against the stored baseline.

    Parameters
    ----------
    quick : bool
        10 runs of 1 s and fewer rounds (for smoke tests): no baseline is of that sweep, so
        its ratios are not reported.
    baseline_path : Path
        The stored baseline.

    Returns
    -------
    dict
        ``sweep_<W>w_<figure>`` for W in 1, 2 (medians with their ``_rounds``; see the module
        docstring), ``sweep_runs``, ``sweep_run_duration_s``; where the baseline is of the
        same sweep, its medians as ``sweep_baseline_<W>w_<figure>``, ``sweep_<W>w_vs_baseline``
        (each round over the baseline), ``sweep_<W>w_vs_baseline_then`` (the tree of the
        baseline's day over the baseline, in that session), ``sweep_baseline_commit``,
        ``sweep_baseline_date_utc`` and ``sweep_baseline_then_commit`` (the tree of that day).
    """
    runs, duration = QUICK if quick else FULL
    found = sweep_rounds({"this": ROOT}, rounds_for(quick), runs, duration)["this"]
    results: dict = {"sweep_runs": runs, "sweep_run_duration_s": duration}
    for key, values in found.items():
        put(results, f"sweep_{key}", values)
    baseline = load_baseline(baseline_path)
    if baseline is not None and (baseline["runs"], baseline["run_duration_s"]) == (runs, duration):
        results["sweep_baseline_commit"] = baseline["commit"]
        results["sweep_baseline_date_utc"] = baseline["date_utc"]
        results["sweep_baseline_then_commit"] = baseline["this_tree"]["commit"]
        for key, value in baseline["figures"].items():
            results[f"sweep_baseline_{key}"] = value
        for workers in WORKER_COUNTS:
            key = f"{workers}w_runs_per_min_per_worker"
            base = baseline["figures"][key]
            put(results, f"sweep_{workers}w_vs_baseline", [v / base for v in found[key]])
            # the same ratio as it was in the baseline's own session, where no day came between
            results[f"sweep_{workers}w_vs_baseline_then"] = baseline["this_tree"]["figures"][key] / base
    return results


def make_baseline(commit: str, path: pathlib.Path = BASELINE, rounds: int | None = None) -> dict:
    """Measure the sweep on ``commit``'s tree, interleaved with this tree's, and store it in ``path``.

    Parameters
    ----------
    commit : str
        A commit of this repository; its tree is unpacked with ``git archive`` into a
        temporary folder (no worktree is registered) and run with this Python.
    path : Path
        The baseline file written.
    rounds : int, optional
        Rounds (default that of a full run).

    Returns
    -------
    dict
        What was written: ``commit``, ``runs``, ``run_duration_s``, ``rounds``, ``figures``
        (the baseline's medians), ``this_tree`` (this tree's commit and medians of the same
        session, for the same-session ratio), ``date_utc``, ``machine``, ``day`` (the
        indicators of ``benchmarks.day``) and ``how``.
    """
    from benchmarks import day
    from benchmarks.__main__ import git_commit, machine

    rounds = rounds or rounds_for(False)
    runs, duration = FULL
    full = subprocess.run(["git", "rev-parse", commit], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    day_start = day.measure(quick=False)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_baseline_") as tmp:
        old = pathlib.Path(tmp)
        archive = subprocess.run(["git", "archive", "--format=tar", full], cwd=ROOT, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
        found = sweep_rounds({"baseline": old, "this": ROOT}, rounds, runs, duration)
    medians = {name: {key: statistics.median(values) for key, values in figures.items()}
               for name, figures in found.items()}
    document = {
        "what": f"bench_sweep's sweep ({runs} runs of paper_c2, {duration:g} s each, 1 and 2 workers) on the tree "
                f"of commit {full[:7]}",
        "how": f"python benchmarks/bench_sweep.py --make-baseline {commit}: that tree unpacked with git archive and "
               f"run with {sys.executable} from inside it, {rounds} rounds, each the baseline's and then this "
               f"tree's sweep at 1 and then 2 workers, every sweep a fresh process; figures are medians",
        "commit": full[:7], "runs": runs, "run_duration_s": duration, "rounds": rounds,
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine(),
        "day": {**day_start, "loadavg_end": os.getloadavg()[0]},
        "figures": medians["baseline"], "rounds_of": found["baseline"],
        "this_tree": {"commit": git_commit(), "figures": medians["this"], "rounds_of": found["this"]},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    return document


def main(argv: list[str] | None = None) -> int:
    """Print the figures of :func:`run` as JSON, or make the baseline (``--make-baseline``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 runs of 1 s, fewer rounds")
    parser.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    parser.add_argument("--make-baseline", metavar="COMMIT",
                        help=f"measure COMMIT's tree beside this one and write {BASELINE.relative_to(ROOT)}")
    arguments = parser.parse_args(argv)
    found = make_baseline(arguments.make_baseline) if arguments.make_baseline else run(quick=arguments.quick)
    text = json.dumps(found, indent=2)
    print(text)
    if arguments.json:
        pathlib.Path(arguments.json).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
