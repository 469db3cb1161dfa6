"""The bench against the FMI masters: case C2 stepped by Ecos and by libcosim from its SSP.

``paper_c2`` with ``simulation.coupling = "jacobi"`` is exported once as an SSP
(``orchestration.export.export_ssp``, FMI 2: the plant, the sensor table, the controller FMU);
then each round, in fresh processes one after the other:

* **bench**: ``wmr_cosim.run(scenario, link="inproc", out=DIR, figures=False,
  keep_series=False)``, the scenario the SSP was exported from, its ``timeseries.csv``
  written as a run writes it: ``peers_bench_step_s`` is the run's own loop time
  (``metrics.json`` ``timing.wall_s``: from the FMU loaded and the link open to the last
  step), ``peers_bench_run_s`` the whole call;
* **Ecos** (ecospy): ``peers_ecos_step_s`` is ``init(parameter_set="scenario")`` and
  ``step(n)``, ``peers_ecos_run_s`` adds loading the SSP (``EcosSimulation``) and
  ``terminate``;
* **libcosim** (libcosimpy): ``peers_libcosim_step_s`` is ``step(step_count=n)`` with a
  last-value observer attached (the only way to read a result), ``peers_libcosim_run_s`` adds
  ``CosimExecution.from_ssp_file`` and ``stop``.

``peers_vs_ecos`` and ``peers_vs_libcosim`` are the per-round ratios of the bench's stepping to
each master's (``peers_run_vs_*`` the same for the whole runs), medians with their rounds
(``benchmarks.rounds``). Round 0 is not timed: it checks that the comparison is like for like,
each master's plant pose at every step against the bench's CSV (max |Δ| ≤ 1e-9, else the
benchmark fails), and every timed round's last pose against round 0's.

    python -m benchmarks.bench_peers [--quick] [--json FILE]

Needs ecospy (whose library links Debian's ``libtbb12``) and libcosimpy, the test
dependencies; without them the figures are reported missing (``peers_missing``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, str(ROOT))

from benchmarks.rounds import put, rounds_for

C2 = ROOT / "scenarios" / "paper_c2.toml"
STATE = ("x", "y", "theta", "phi")
#: the largest difference of a plant pose between the bench and a master that counts as the same run
AGREE = 1e-9
MASTERS = ("ecos", "libcosim")

__all__ = ["AGREE", "MASTERS", "ecos_scratch", "run", "scenario_overrides"]


def scenario_overrides(duration: float) -> dict:
    """The overrides of ``paper_c2`` that every side runs: Jacobi coupling, ``duration`` s."""
    return {"simulation.coupling": "jacobi", "simulation.duration": duration}


def _bench_child(out: Path, duration: float) -> dict:
    import wmr_cosim
    from orchestration.recorders.timeseries import read_timeseries
    from orchestration.scenario import load_scenario

    scenario = load_scenario(C2, scenario_overrides(duration))
    t0 = time.perf_counter()
    result = wmr_cosim.run(scenario, link="inproc", out=out, figures=False, keep_series=False)
    run_s = time.perf_counter() - t0
    if result.status != "ok":
        raise RuntimeError(f"the bench's run ended {result.status}: {result.metrics.get('message')}")
    columns = read_timeseries(out / "timeseries.csv")
    poses = np.stack([columns[v] for v in STATE], axis=1)       # t_0 … t_{n-1}
    return {"step_s": result.metrics["timing"]["wall_s"], "run_s": run_s, "poses": poses}


@contextlib.contextmanager
def ecos_scratch():
    """A private TMPDIR while Ecos runs, removed after: Ecos unpacks each SSP it loads into
    ``$TMPDIR/ecos_ssp_<uuid>`` and never removes it (737 of them in this machine's /tmp after
    a day of test runs and benchmarks)."""
    before = os.environ.get("TMPDIR")
    with tempfile.TemporaryDirectory(prefix="wmr-ecos-") as scratch:
        os.environ["TMPDIR"] = scratch
        try:
            yield Path(scratch)
        finally:
            if before is None:
                del os.environ["TMPDIR"]
            else:
                os.environ["TMPDIR"] = before


def _ecos_child(ssp: Path, n: int, h: float, every_step: bool) -> dict:
    from ecospy import EcosSimulation

    with ecos_scratch():
        t0 = time.perf_counter()
        with EcosSimulation(ssp_path=str(ssp), step_size=h) as sim:
            t1 = time.perf_counter()
            sim.init(start_time=0.0, parameter_set="scenario")
            if every_step:
                rows = [[sim.get_real(f"plant::{v}") for v in STATE]]
                for _ in range(n):
                    sim.step()
                    rows.append([sim.get_real(f"plant::{v}") for v in STATE])
            else:
                sim.step(n)
                rows = [[sim.get_real(f"plant::{v}") for v in STATE]]
            step_s = time.perf_counter() - t1
            sim.terminate()
        run_s = time.perf_counter() - t0
    return {"step_s": step_s, "run_s": run_s, "poses": np.array(rows)}   # t_0 … t_n or t_n


def _libcosim_child(ssp: Path, n: int, h: float, every_step: bool) -> dict:
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)
    t0 = time.perf_counter()
    execution = CosimExecution.from_ssp_file(ssp_path=str(ssp), step_size=round(h * 1e9))
    plant = execution.slave_index_from_instance_name("plant")
    references = {v.name.decode(): v.reference for v in execution.slave_variables(plant)}
    refs = [references[v] for v in STATE]
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    t1 = time.perf_counter()
    if every_step:
        rows = []
        for _ in range(n):
            execution.step(step_count=1)
            rows.append(observer.last_real_values(slave_index=plant, variable_references=refs))
    else:
        execution.step(step_count=n)
        rows = [observer.last_real_values(slave_index=plant, variable_references=refs)]
    step_s = time.perf_counter() - t1
    execution.stop()
    return {"step_s": step_s, "run_s": time.perf_counter() - t0, "poses": np.array(rows)}   # t_1 … t_n or t_n


def child_main(side: str, target: str, duration: float, poses_file: str, every_step: bool) -> int:
    """One side of one round, in a fresh process: prints its times as JSON, saves its poses.

    Parameters
    ----------
    side : {"bench", "ecos", "libcosim"}
        Who steps.
    target : str
        The bench's output directory, or the SSP a master steps.
    duration : float
        Simulated seconds (1 ms steps).
    poses_file : str
        Where the plant poses go (``numpy.save``).
    every_step : bool
        A master reads the pose after every step (the check round) rather than once at the end.
    """
    h = 1e-3
    n = round(duration / h)
    if side == "bench":
        found = _bench_child(Path(target), duration)
    elif side == "ecos":
        found = _ecos_child(Path(target), n, h, every_step)
    else:
        found = _libcosim_child(Path(target), n, h, every_step)
    np.save(poses_file, found.pop("poses"))
    print(json.dumps(found), flush=True)
    return 0


def _side(side: str, target: Path, duration: float, work: Path, every_step: bool = False) -> dict:
    """Run one side in a fresh process; its times and poses."""
    poses_file = work / f"{side}.npy"
    command = [sys.executable, "-m", "benchmarks.bench_peers", "--child", side, str(target), repr(duration),
               str(poses_file), *(["--every-step"] if every_step else [])]
    proc = subprocess.run(command, check=False, cwd=ROOT, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"bench_peers {side}: exit {proc.returncode}: {proc.stderr.strip()[-500:]}")
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    found["poses"] = np.load(poses_file)
    return found


def missing() -> str | None:
    """Why the masters cannot run here (a module not installed), or None."""
    absent = [name for name in ("ecospy", "libcosimpy") if importlib.util.find_spec(name) is None]
    return f"not installed: {', '.join(absent)}" if absent else None


def check_round(ssp: Path, duration: float, work: Path) -> dict:
    """Round 0: every side once, the masters reading every step; their largest difference from the bench.

    Returns ``peers_<master>_max_abs_diff`` and the masters' last poses (t_n), the reference of
    the timed rounds. Raises RuntimeError if a master's trajectory differs by more than ``AGREE``.
    """
    bench = _side("bench", work / "bench-check", duration, work)["poses"]              # t_0 … t_{n-1}
    ecos = _side("ecos", ssp, duration, work, every_step=True)["poses"]                # t_0 … t_n
    libcosim = _side("libcosim", ssp, duration, work, every_step=True)["poses"]        # t_1 … t_n
    n = len(bench)
    differences = {"ecos": float(np.max(np.abs(ecos[:n] - bench))),
                   "libcosim": float(np.max(np.abs(libcosim[:n - 1] - bench[1:])))}
    for master, difference in differences.items():
        if not difference <= AGREE:
            raise RuntimeError(f"{master} steps the SSP to a plant pose {difference:.3g} from the bench's "
                               f"(more than {AGREE:g}): not the same run")
    return {**{f"peers_{m}_max_abs_diff": d for m, d in differences.items()},
            "last": {"ecos": ecos[-1], "libcosim": libcosim[-1]}}


def run(quick: bool = False) -> dict:
    """The bench against Ecos and libcosim on C2 (see the module docstring).

    Parameters
    ----------
    quick : bool
        2 s runs and fewer rounds instead of 20 s (the SSP exported for 2 s).

    Returns
    -------
    dict
        ``peers_bench_step_s``, ``peers_bench_run_s``, ``peers_<master>_step_s``,
        ``peers_<master>_run_s``, ``peers_vs_<master>``, ``peers_run_vs_<master>`` (medians
        and ``_rounds``), ``peers_<master>_max_abs_diff``, ``peers_duration_s``,
        ``peers_export_s``; or ``peers_missing`` alone.
    """
    why = missing()
    if why:
        return {"peers_missing": why}
    from orchestration.export import export_ssp
    from orchestration.scenario import load_scenario

    duration = 2.0 if quick else 20.0
    results: dict = {"peers_duration_s": duration}
    with tempfile.TemporaryDirectory(prefix="bench_peers_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        ssp = export_ssp(load_scenario(C2, scenario_overrides(duration)), work / "paper_c2.ssp", fmi_version=2)
        results["peers_export_s"] = time.perf_counter() - t0
        check = check_round(Path(ssp), duration, work)
        last = check.pop("last")
        results.update(check)
        times: dict[str, dict[str, list[float]]] = {side: {"step_s": [], "run_s": []} for side in ("bench", *MASTERS)}
        for index in range(rounds_for(quick)):
            for side in ("bench", *MASTERS):
                found = _side(side, work / f"bench-{index}" if side == "bench" else Path(ssp), duration, work)
                if side != "bench" and not np.max(np.abs(found["poses"][-1] - last[side])) <= AGREE:
                    raise RuntimeError(f"{side}'s timed round {index} ends elsewhere than its checked round")
                for what in ("step_s", "run_s"):
                    times[side][what].append(found[what])
    for side, found in times.items():
        for what, values in found.items():
            put(results, f"peers_{side}_{what}", values)
    for master in MASTERS:
        put(results, f"peers_vs_{master}",
            [b / m for b, m in zip(times["bench"]["step_s"], times[master]["step_s"])])
        put(results, f"peers_run_vs_{master}",
            [b / m for b, m in zip(times["bench"]["run_s"], times[master]["run_s"])])
    return results


def main(argv: list[str] | None = None) -> int:
    """Print the figures of :func:`run` as JSON (or run one side of a round, ``--child``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 s runs, fewer rounds")
    parser.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    parser.add_argument("--child", nargs=4, metavar=("SIDE", "TARGET", "DURATION", "POSES"), help=argparse.SUPPRESS)
    parser.add_argument("--every-step", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        side, target, duration, poses = args.child
        return child_main(side, target, float(duration), poses, args.every_step)
    text = json.dumps(run(quick=args.quick), indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
