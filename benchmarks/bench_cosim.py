"""Whole co-simulation figures: in-process and lockstep throughput, real-time pacing of the
plant, the reproduction's wall time, and memory (peak RSS, growth over a long run).

Memory and the reproduction run in subprocesses so that each figure is that of a fresh
``wmr-cosim`` process, not of this benchmark process. A figure measured in rounds (the
in-process run, the step loop, the co-simulation over Zenoh, the reproduction) is the median
of its rounds, each round's value under ``KEY_rounds`` (``benchmarks.rounds``).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))   # bench_laws, bench_zenoh as modules of their own
if str(ROOT) not in sys.path:                   # run as a script: this tree, not an installed one
    sys.path.insert(0, str(ROOT))

from benchmarks.rounds import put, rounds_for

C1 = ROOT / "scenarios" / "paper_c1.toml"
C2 = ROOT / "scenarios" / "paper_c2.toml"


def _run(scenario: Path, link_factory, overrides: dict, out_dir: Path | None) -> dict:
    from orchestration.run import run_scenario
    from orchestration.scenario import load_scenario

    s = load_scenario(scenario, overrides)
    t0 = time.perf_counter()
    result = run_scenario(s, out_dir, link_factory(), link_name="bench")
    wall = time.perf_counter() - t0
    m = result.metrics
    m["bench_wall_s"] = wall
    return m


def inproc_steps_per_s(duration: float) -> float:
    """Steps/s of the in-process co-simulation: FMU via fmpy + HC + C2 noise and disturbance +
    metrics + streamed CSV, wall time of the whole run (FMU load included)."""
    from orchestration.links import InprocLink

    with tempfile.TemporaryDirectory() as tmp:
        m = _run(C2, InprocLink, {"simulation.duration": duration}, Path(tmp))
    return m["steps"] / m["bench_wall_s"]


def _fmu_step_us(n: int) -> float:
    """FmuPlant.step per step (C2's disturbance, constant commands), the plant part of a step."""
    from orchestration.plant import FmuPlant

    s = load_scenario_c2()
    with FmuPlant(fmi=2, step=s.step, parameters=s.fmu_parameters()) as plant:
        step = plant.step
        t0 = time.perf_counter_ns()
        for _ in range(n):
            step(1.0, 0.1)
        return (time.perf_counter_ns() - t0) / n / 1000.0


def load_scenario_c2(overrides: dict | None = None):
    from orchestration.scenario import load_scenario

    return load_scenario(C2, overrides or {})


def step_loop_vs_parts(rounds: int, duration: float, n_parts: int) -> dict:
    """The in-process step loop against its parts (FMU step + HC step), interleaved in rounds.

    Each round measures the FMU step (``FmuPlant.step``), the HC step (``bench_laws``, replaying
    a closed loop) and a whole in-process C2 run of ``duration`` s with its CSV, whose loop
    time is ``metrics.json``'s ``timing.wall_s`` (after the FMU is loaded and the link open,
    until the last step). Round 0 only warms every path up. ``step_loop_vs_parts`` is the
    per-round ratio loop / parts; every figure is a median with its ``_rounds``.
    """
    from bench_laws import step_us

    from orchestration.links import InprocLink
    from orchestration.run import run_scenario

    scenario = load_scenario_c2({"simulation.duration": duration})
    loops, parts = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(rounds + 1):
            fmu = _fmu_step_us(n_parts)
            law = step_us("hc", n_parts, 1)
            m = run_scenario(scenario, Path(tmp) / str(index), InprocLink(), keep_series=False).metrics
            if index:
                loops.append(m["timing"]["wall_s"] / m["steps"] * 1e6)
                parts.append(fmu + law)
    results: dict = {}
    put(results, "step_loop_us", loops)
    put(results, "step_parts_us", parts)
    put(results, "step_loop_vs_parts", [a / b for a, b in zip(loops, parts)])
    return results


@contextlib.contextmanager
def live_client(url: str):
    """A Foxglove client process subscribed to every channel of ``url`` for the block
    (``benchmarks.live_client``): a viewer on the other core, as a user would have one."""
    client = subprocess.Popen([sys.executable, "-m", "benchmarks.live_client", url], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        if client.stdout.readline().strip() != "subscribed":
            raise RuntimeError(f"the live client of {url} did not subscribe")
        yield client
    finally:
        client.wait(timeout=60)   # it ends when the server closes


def live_lockstep_vs_bare(rounds: int, duration: float, repeats: int = 5) -> dict:
    """An in-process lockstep C2 run with ``--live``, with no client and with one subscribed client,
    against the same run without, interleaved in rounds (round 0 warms up).

    Speed is the loop's (steps / ``timing.wall_s``, as :func:`step_loop_vs_parts`). A loop in C
    takes about a second for the benchmark's 300 s (a third of one for 100 s, whose rounds
    spread twice as wide), within which another process's wake-up (the CSV writer, the
    server, the client) is a large share: each round runs the three ``repeats`` times, one
    right after the other in an order that turns each time; a round's steps/s is the median
    of its repeats (robust to the one run in five or so that such a wake-up slows by 20 %) and
    its ratio the ratio of those medians. Each run's output is deleted as soon as it is timed,
    before the kernel writes it back under the next runs. ``live_lockstep_stream_s`` is what
    the stream adds around the loop per run (starting the server process, its last messages
    and its stop), the median of whole-run wall-time differences;
    ``live_lockstep_noclient_server_cpu_share`` the server process's CPU time while serving a
    run with no client, over that run's loop time (the median of the runs).
    """
    from orchestration.links import InprocLink
    from orchestration.live import LiveStream
    from orchestration.run import run_scenario

    scenario = load_scenario_c2({"simulation.duration": duration})
    names = ("bare", "noclient", "client")
    speeds: dict[str, list[float]] = {name: [] for name in names}
    extra: list[float] = []
    server_cpu_share: list[float] = []   # no client: the server's CPU time / the loop's wall time

    def timed(name: str, tmp: Path) -> tuple[float, float, dict]:
        """(loop steps/s, the run's wall time with the stream's start, metrics) of one run."""
        t0 = time.perf_counter()
        stream = LiveStream("127.0.0.1", 0, scenario=scenario) if name != "bare" else None
        with live_client(stream.url) if name == "client" else contextlib.nullcontext():
            t1 = time.perf_counter()   # the client's start is not the stream's cost
            m = run_scenario(scenario, tmp, InprocLink(), live=stream).metrics
        wall = time.perf_counter() - t1 + (t1 - t0 if stream is not None else 0.0)
        return m["steps"] / m["timing"]["wall_s"], wall, m

    with tempfile.TemporaryDirectory() as tmp:
        for index in range(rounds + 1):
            runs: dict[str, list[float]] = {name: [] for name in names}
            walls: dict[str, list[float]] = {"bare": [], "client": []}
            for repeat in range(repeats):
                turn = repeat % len(names)
                for name in names[turn:] + names[:turn]:
                    out = Path(tmp) / f"{name}{index}-{repeat}"
                    speed, wall, m = timed(name, out)
                    # gone before the kernel writes it back: no disk traffic under the next runs
                    shutil.rmtree(out)
                    runs[name].append(speed)
                    if name == "client":
                        published = m["live"]["states_published"]
                    elif name == "noclient":
                        server_cpu_share.append(m["live"]["cpu_s"] / m["timing"]["wall_s"])
                    if name in walls:
                        walls[name].append(wall)
            if index:
                for name, values in runs.items():
                    speeds[name].append(statistics.median(values))
                extra.append(statistics.median(walls["client"]) - statistics.median(walls["bare"]))
    results: dict = {"live_lockstep_states_published": published, "live_lockstep_duration_s": duration}
    put(results, "live_lockstep_bare_steps_per_s", speeds["bare"])
    put(results, "live_lockstep_stream_s", extra)
    results["live_lockstep_noclient_server_cpu_share"] = statistics.median(server_cpu_share)
    for name, key in (("client", "live_lockstep"), ("noclient", "live_lockstep_noclient")):
        put(results, f"{key}_steps_per_s", speeds[name])
        put(results, f"{key}_vs_bare", [v / b for v, b in zip(speeds[name], speeds["bare"])])
    return results


def cosim_vs_lockstep(rounds: int, duration: float) -> dict:
    """A whole co-simulation over Zenoh against the protocol's own lockstep rate, interleaved.

    One embedded service and one Zenoh session; each round times ``duration`` · 1 kHz bare
    lockstep steps (``ZenohLink.step`` with fixed inputs, HC on the service, as
    ``bench_zenoh``) and a whole C2 run of ``duration`` s over the same service (FMU, noise,
    disturbance, recorder, CSV; loop time as :func:`step_loop_vs_parts`). ``ratio`` is the
    per-round ratio of the two rates; every figure is a median with its ``_rounds``.
    """
    from bench_zenoh import _Q, _REF

    from controller_service.robot import RobotGeometry
    from controller_service.zenoh_config import make_config
    from orchestration.links import EmbeddedService, ZenohLink, open_zenoh_session
    from orchestration.run import run_scenario

    scenario = load_scenario_c2({"simulation.duration": duration})
    n = scenario.n_steps
    lockstep, cosim = [], []
    with EmbeddedService() as service, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint])) as session, \
            tempfile.TemporaryDirectory() as tmp:
        for index in range(rounds + 1):
            with ZenohLink(session, service.service_id) as link:
                link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
                step = link.step
                t0 = time.perf_counter_ns()
                for k in range(n):
                    step(k, _Q, _REF)
                bare = n / ((time.perf_counter_ns() - t0) * 1e-9)
            m = run_scenario(scenario, Path(tmp) / str(index), ZenohLink(session, service.service_id),
                             keep_series=False).metrics
            whole = m["steps"] / m["timing"]["wall_s"]
            if index:
                lockstep.append(bare)
                cosim.append(whole)
    results: dict = {}
    put(results, "cosim_zenoh_steps_per_s", cosim)
    put(results, "cosim_lockstep_bare_steps_per_s", lockstep)
    put(results, "cosim_vs_lockstep", [a / b for a, b in zip(cosim, lockstep)])
    return results


def zenoh_runs(duration: float, rt_duration: float) -> dict:
    """Lockstep co-simulation over an embedded service, and a real-time run of ``rt_duration``."""
    from controller_service.zenoh_config import make_config
    from orchestration.links import EmbeddedService, ZenohLink, open_zenoh_session

    out: dict = {}
    with EmbeddedService() as service, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint])) as session, \
            tempfile.TemporaryDirectory() as tmp:
        factory = lambda: ZenohLink(session, service.service_id)   # noqa: E731
        m = _run(C2, factory, {"simulation.duration": duration}, Path(tmp) / "lockstep")
        out["cosim_lockstep_steps_per_s"] = m["steps"] / m["bench_wall_s"]
        m = _run(C1, factory, {"simulation.duration": rt_duration, "simulation.mode": "realtime",
                               "realtime.watchdog": 0.5}, Path(tmp) / "realtime")
        timing = m["timing"]
        out["realtime_status"] = m["status"]
        out["realtime_miss_rate"] = timing["deadline_misses"] / max(1, m["steps"])
        out["realtime_p99_lateness_us"] = timing["lateness_us"]["p99"]
        out["realtime_p99_cmd_age_us"] = timing["cmd_age_us"]["p99"]
        out["realtime_stale_commands"] = timing["stale_commands"]
    return out


def reproduce_wall_s(duration: float | None) -> float:
    """Wall time of ``wmr-cosim reproduce`` in a fresh process (the FMU already built).

    Raises
    ------
    RuntimeError
        If the reproduction exits non-zero; the message ends with its stderr.
    """
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "wmr_cosim", "reproduce", "--out", tmp, "--quiet"]
        if duration is not None:
            command += ["--set", f"simulation.duration={duration}"]
        t0 = time.perf_counter()
        proc = subprocess.run(command, check=False, capture_output=True, text=True, timeout=600, cwd=ROOT)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:   # --quiet says nothing: the runs' metrics say what ended them
            ended = []
            for path in sorted(Path(tmp).glob("runs/*/metrics.json")):
                m = json.loads(path.read_text(encoding="utf-8"))
                if m.get("status") != "ok":
                    ended.append(f"{path.parent.name}: {m.get('status')} {m.get('message', '')}")
            raise RuntimeError(f"wmr-cosim reproduce exited {proc.returncode}: "
                               f"{'; '.join(ended) or proc.stderr.strip()[-400:]}")
    return wall


def reproduce_vs_floor(rounds: int, duration: float | None, attempts: int = 3) -> dict:
    """The reproduction against its messaging floor, interleaved in rounds.

    Each round times :func:`reproduce_wall_s` (a fresh process; ``duration`` None: the paper's
    20 s runs) and then :func:`reproduce_messaging_floor_s` for as many steps; no warm-up round,
    since every reproduction is a fresh process and the floor opens a fresh service.
    ``reproduce_vs_floor`` is the per-round ratio; every figure is a median with its ``_rounds``.
    A reproduction that fails (as shipped, a lockstep step whose command takes longer than
    ``link.step_timeout`` ends its run, exit 3) is run again, up to ``attempts`` times a round;
    a round none of whose attempts succeeds counts as an infinite wall time, a miss.
    ``reproduce_failures`` lists what each failed attempt said, ``reproduce_attempts`` counts
    them all and ``reproduce_failed_attempts`` the failed ones.
    """
    floor_duration = 20.0 if duration is None else duration
    walls, floors, failures, tried = [], [], [], 0
    for _ in range(rounds):
        wall = math.inf
        for _attempt in range(attempts):
            tried += 1
            try:
                wall = reproduce_wall_s(duration)
                break
            except RuntimeError as exc:
                failures.append(str(exc))
        walls.append(wall)
        floors.append(reproduce_messaging_floor_s(floor_duration))
    results: dict = {"reproduce_duration_s": floor_duration, "reproduce_failures": failures,
                     "reproduce_attempts": tried, "reproduce_failed_attempts": len(failures)}
    put(results, "reproduce_wall_s", walls)
    put(results, "reproduce_messaging_floor_s", floors)
    put(results, "reproduce_vs_floor", [a / b for a, b in zip(walls, floors)])
    return results


def reproduce_messaging_floor_s(duration: float, *, group: bool = True) -> float:
    """The reproduction's messages alone: its six sessions' lockstep round trips, nothing else.

    The six paper runs' laws on one embedded service, driven as ``reproduce`` drives them (one
    thread, ``send`` / ``receive`` round robin, one client Zenoh session, the six links in one
    lockstep group unless ``group`` is false), for as many steps as the runs have, with one
    fixed measurement per session instead of a plant, reference, noise and recorder: the wall
    time a reproduction would take if the orchestrator's own work cost nothing. Service
    start-up and figures are not in it. The transport is the one ``reproduce``'s embedded
    service gets (``connection.embedded_low_latency``).
    """
    from controller_service.zenoh_config import make_config
    from orchestration.links import EmbeddedService, ZenohLink, open_zenoh_session
    from orchestration.links.connection import ControllerOptions, embedded_low_latency
    from orchestration.links.zenoh import ZenohLockstepGroup
    from orchestration.reproduce import paper_scenarios

    scenarios = paper_scenarios({"simulation.duration": duration})
    low_latency = embedded_low_latency(ControllerOptions(link="zenoh"), lockstep=True)
    with EmbeddedService(extra_args=["--zenoh-low-latency"] if low_latency else ()) as service, \
            open_zenoh_session(make_config(mode="peer", connect=[service.endpoint],
                                           low_latency=low_latency)) as session, \
            contextlib.ExitStack() as stack:
        if group:
            lockstep_group = stack.enter_context(ZenohLockstepGroup(session, service.service_id))
            new_link = lockstep_group.link
        else:
            new_link = lambda: ZenohLink(session, service.service_id)   # noqa: E731
        links, records = [], []
        for (kind, _), scenario in scenarios.items():
            link = new_link()
            link.open(kind=kind, gains=scenario.gains, geometry=scenario.geometry, h=scenario.step)
            links.append(link)
            records.append((scenario.initial_state(), scenario.reference().sample(0.0)))
        n_steps = next(iter(scenarios.values())).n_steps
        t0 = time.perf_counter()
        for link, (q, ref) in zip(links, records):
            link.send(0, q, ref)
        for k in range(1, n_steps + 1):
            for link, (q, ref) in zip(links, records):
                link.receive()
                if k < n_steps:
                    link.send(k, q, ref)
        wall = time.perf_counter() - t0
        for link in links:
            link.close()
    return wall


_MEMORY_PROBE = r"""
import json, resource, sys, tempfile
from orchestration.links import InprocLink
from orchestration.run import run_scenario
from orchestration.scenario import load_scenario

def rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0

duration = float(sys.argv[2])
s = load_scenario(sys.argv[1], {"simulation.duration": duration})
samples = []
with tempfile.TemporaryDirectory() as tmp:
    run_scenario(s, tmp, InprocLink(), progress=lambda k: samples.append((k, rss_mb())))
print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "samples": samples, "end_mb": rss_mb()}))
"""


def memory(duration: float) -> dict:
    """RSS of a fresh process running one in-process run of ``duration`` simulated seconds."""
    proc = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, str(C2), str(duration)], check=True,
                          capture_output=True, text=True, timeout=3600)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    """Every whole-co-simulation figure (see the module docstring); rounds as ``benchmarks.rounds``."""
    long_s = 30.0 if quick else 600.0
    rounds = rounds_for(quick)
    results: dict = {}
    # the first run in a process is cold (page cache, lazy imports): reported on its own, and
    # not one of the rounds
    duration = 5.0 if quick else 20.0
    results["inproc_steps_per_s_cold"] = inproc_steps_per_s(duration)
    put(results, "inproc_steps_per_s", [inproc_steps_per_s(duration) for _ in range(rounds)])
    results["inproc_duration_s"] = duration
    results["inproc_steps_per_s_by_duration"] = {
        str(d): inproc_steps_per_s(d) for d in ((2.0, 10.0) if quick else (5.0, 20.0, 80.0))}
    results.update(step_loop_vs_parts(rounds, 2.0 if quick else 20.0, 3000 if quick else 20000))
    results.update(cosim_vs_lockstep(rounds, 1.0 if quick else 3.0))
    results.update(live_lockstep_vs_bare(rounds, 2.0 if quick else 300.0, 1 if quick else 5))
    results.update(zenoh_runs(2.0 if quick else 20.0, 2.0 if quick else 30.0))
    results.update(reproduce_vs_floor(rounds, 2.0 if quick else None))
    # the group against one record per session and step: informational, one measurement
    results["reproduce_messaging_no_group_s"] = reproduce_messaging_floor_s(results["reproduce_duration_s"],
                                                                           group=False)
    short = memory(20.0)
    results["rss_mb_20s"] = short["peak_mb"]
    long = memory(long_s)
    samples = long["samples"]
    # growth after the first tenth, when imports, FMU and buffers are in place
    start = samples[len(samples) // 10][1]
    results["rss_growth_mb_long"] = max(mb for _, mb in samples) - start
    results["rss_long_duration_s"] = long_s
    return results


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
