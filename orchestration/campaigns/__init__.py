"""Campaigns: many runs of one base scenario over axes of dotted scenario keys, in parallel.

A sweep file (TOML) names a base scenario and the axes to vary::

    name = "noise_robustness"           # optional; default: the file's stem
    description = "..."                 # optional
    base = "../paper_c2.toml"           # required; relative to this file
    combine = "grid"                    # "grid" (default): every combination; "zip": i-th with i-th
    divergence_threshold = 1.0          # optional, m (default DEFAULT_DIVERGENCE_THRESHOLD)

    [set]                               # optional: overrides applied to every run, like --set
    "simulation.duration" = 2.0

    [[axis]]                            # one table per axis; the key is any dotted scenario key
    key = "noise.power"
    start = 1e-8                        # a range: start, stop, num (linear) ...
    stop = 1e-4
    num = 5
    log = true                          # ... log-spaced (start, stop > 0); figures use log-x

    [[axis]]
    key = "controller.kind"
    values = ["hc", "fc", "ftc"]        # a list (``log = true`` allowed: log-x figures)

    [[axis]]
    key = "robot.delta"
    random = {distribution = "uniform", low = 0.2, high = 0.4, n = 10, seed = 7}
    # distributions: "uniform" (low, high), "loguniform" (0 < low < high), "normal" (mean, std)

Each axis has exactly one of ``values``, ``start``/``stop``/``num`` or ``random``. A linear range
whose ``start`` and ``stop`` are integers with a whole spacing gives integers (seeds:
``start = 1, stop = 20, num = 20``). Runs are numbered in grid order (the last axis varies
fastest) or zip order; that index orders every output.

Everything is validated before anything runs: the sweep file (unknown keys, wrong types,
ranges), then every run's scenario is resolved with ``load_scenario(base, {**set, **values})``
— the same call as ``wmr-cosim run BASE --set key=value ...`` — so a bad value fails with the
scenario's own message, prefixed with the run and its axis values. Errors raise
:class:`SweepError` (``FILE: key: got X, expected Y``).

Outputs in ``DIR``: ``sweep.toml`` (the sweep as resolved: absolute base, every axis as a
``values`` list; it runs again as a sweep file), ``results.jsonl`` (the progress file: one JSON
line per finished run, appended and flushed as runs finish), ``runs.csv``, ``summary.csv``,
``figures/`` and, with ``keep_runs``, ``runs/<run id>/`` (``run_scenario``'s files). A run is
identified by the SHA-256 of its resolved scenario data (:func:`run_id`); started again into
the same directory a sweep skips the runs already in ``results.jsonl``.

The package: :mod:`.spec` (the sweep file, :func:`load_sweep`), :mod:`.runs` (resolving runs,
one run in a worker), :mod:`.execution` (:func:`run_sweep`: local processes or Dask, resume),
:mod:`.results` (``results.jsonl``, ``runs.csv``, ``summary.csv``) and :mod:`.figures`.
"""

from .execution import SweepResult, run_sweep
from .results import flatten_metrics
from .runs import SweepRun, resolve_runs, run_id, run_task
from .spec import (
                   CONTROLLER_KEY,
                   DEFAULT_DIVERGENCE_THRESHOLD,
                   HEADLINE_METRICS,
                   RETRIED_STATUSES,
                   SEED_KEY,
                   Axis,
                   SweepError,
                   SweepSpec,
                   load_sweep,
)

__all__ = [
    "SweepError", "Axis", "SweepSpec", "SweepRun", "SweepResult", "load_sweep", "resolve_runs", "run_sweep",
    "run_task", "run_id", "flatten_metrics", "HEADLINE_METRICS", "DEFAULT_DIVERGENCE_THRESHOLD",
    "SEED_KEY", "CONTROLLER_KEY", "RETRIED_STATUSES",
]
