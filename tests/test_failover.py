"""A session outlives the instance that served it: pools of ``wmr-controller`` and failover (docs/reliability.md).

Each test starts its own pool: two ``wmr-controller --service-id POOL`` subprocesses on loopback
sharing a pool key file (the second connects to the first, so that their notices reach each
other), and runs ``wmr-cosim run --service-id POOL --connect A --connect B`` against it. The
instance serving the run (the one whose log says ``session opened``) is SIGKILLed or
SIGSTOPped mid-run:

* lockstep: the run ends ``ok`` and its timeseries.csv (every column but ``rtt_us``, which is
  wall-clock time) and metrics.json (all but the wall-clock ``timing``, the ``service`` block and
  the record of the move) are bit-identical to an unfaulted run of the same scenario;
* real time (a pool of four, ``realtime.on_stale = "hold"``): the session moves once from the
  fault on, off the signalled instance, and the run ends ``ok`` with the tracking within
  ``TRACKING_TOLERANCE`` (1 %) of an unfaulted run that started alike. How many steps the plant
  went without a fresh command is a time, measured and judged in ``benchmarks/bench_pool.py``
  (``failover_realtime_gap_steps``, at most 20 over five runs, as shipped: ``on_stale =
  "stop"``), not here; so the runs here hold the last command past the watchdog rather than
  end, and a stall of the machine does not end them either (on a VM in a stall phase one in
  two runs ended at the watchdog before the fault). A move before the fault is the machine's
  (an instance silent for 10 ms on a stalling VM), and the fault then hits the instance
  serving at 4.9 s; a run that tracked off while the machine stalled it away from the move,
  that ended before the fault, or whose stalls had taken every other instance before the
  fault, is set aside for another, up to ``FAULTED_RUNS`` runs in all, the last judged
  whatever it saw (needs SCHED_FIFO: root or CAP_SYS_NICE; the instances run
  ``--rt-priority 90``, with their memory locked, as docs/deployment.md §8 advises);
* the last instance dying ends the run ``controller_lost`` with its rows on disk; a checkpoint
  the pool did not issue, one of another session, a stale one, are refused ``bad_checkpoint``
  and change nothing; a user law without ``state()`` is served and says it cannot move; eight
  sessions spread over two instances and give the numbers of one instance.
"""

from __future__ import annotations

import base64
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller_service.checkpoints import decode_checkpoint_record, seal_proof
from controller_service.pacing import AwakeTime
from controller_service.protocol import PROTOCOL_VERSION, Command, SessionCipher, session_tag
from controller_service.realtime import fifo_allowed
from controller_service.robot import RobotGeometry
from controller_service.zenoh_config import make_config
from orchestration.links import EmbeddedPool, EmbeddedService, ZenohLink, open_zenoh_session
from orchestration.links.connection import ControllerOptions, open_controller
from orchestration.recorders.timeseries import COLUMNS
from orchestration.run import Run, run_lockstep_together
from orchestration.scenario import load_scenario

from _zenoh_helpers import START, reference, wait_until

ROOT = Path(__file__).resolve().parent.parent
PAPER_C1 = ROOT / "scenarios" / "paper_c1.toml"
PAPER_C2 = ROOT / "scenarios" / "paper_c2.toml"
LOOKAHEAD = ROOT / "examples" / "laws" / "lookahead.toml"
#: metrics.json members that say how and when a run ran, not what it computed
RUN_SPECIFIC = ("started", "finished", "timing", "service", "failovers")




@pytest.fixture(scope="module")
def pool_key(tmp_path_factory) -> Path:
    """A pool key file, mode 0600, shared by every instance of the module's pools."""
    path = tmp_path_factory.mktemp("pool") / "pool.key"
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "w") as f:
        f.write(os.urandom(32).hex() + "\n")
    return path


class Pool(EmbeddedPool):
    """Instances of one pool, started and stopped (SIGCONT first) by the test."""

    def serving(self) -> EmbeddedService:
        """The one instance whose log says it opened (or resumed) a session, once one has."""
        def found():
            hits = {instance for _, instance in self.sessions_taken()}
            return hits.pop() if len(hits) == 1 else None
        assert wait_until(lambda: found() is not None, timeout=10.0), self.log()
        return found()

    def serving_now(self) -> EmbeddedService:
        """The instance serving the run now, also after a stall of the machine moved it."""
        serving = super().serving_now()
        assert serving is not None, self.log()
        return serving


@pytest.fixture
def make_pool(pool_key, request):
    pools: list[Pool] = []

    def make(count: int = 2, extra: tuple[str, ...] = ()) -> Pool:
        pool = Pool(f"pool-{os.getpid()}-{len(pools)}-{request.node.name[:20]}".replace("[", "-").replace("]", ""),
                    pool_key, count, extra)
        pools.append(pool)
        return pool

    yield make
    for pool in pools:
        pool.stop()


def _run(out: Path, pool: Pool, scenario: Path = PAPER_C2, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wmr_cosim", "run", str(scenario), "--out", str(out), "--no-figures",
                             "--service-id", pool.service_id, *pool.connect_args(), *extra],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)


_ROWS_READ: dict[Path, tuple[int, int]] = {}   # timeseries.csv → (bytes read, newlines in them)


def _rows(out: Path) -> int:
    """Rows on disk, reading only what was appended since the last call (the test polls every 5 ms)."""
    path = out / "timeseries.csv"
    offset, lines = _ROWS_READ.get(path, (0, 0))
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            new = f.read()
    except FileNotFoundError:
        return 0
    _ROWS_READ[path] = (offset + len(new), lines + new.count(b"\n"))
    return max(0, lines + new.count(b"\n") - 1)


def _finish(proc: subprocess.Popen, timeout: float = 120.0) -> tuple[int, str]:
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, stderr = proc.communicate()
        pytest.fail(f"the run did not end within {timeout} s: {stderr}")
    return proc.returncode, stderr


def _fault_at(out: Path, proc: subprocess.Popen, pool: Pool, rows: int, sig: int, *,
              may_end_early: bool = False, serving_then: bool = False) -> EmbeddedService | None:
    """Signal the serving instance once ``rows`` rows are on disk; returns it (None: the run
    ended before, which fails the test unless ``may_end_early``).

    The serving instance is the one that opened the session, or with ``serving_then`` the one
    serving when ``rows`` are on disk (:meth:`Pool.serving_now`).
    """
    serving = None if serving_then else pool.serving()
    deadline = time.monotonic() + 120
    while _rows(out) < rows:
        if may_end_early and proc.poll() is not None:
            return None
        assert proc.poll() is None, f"the run ended early: {proc.communicate()}"
        assert time.monotonic() < deadline, f"fewer than {rows} rows after 120 s"
        time.sleep(0.005)
    if serving is None:
        serving = pool.serving_now()
    os.kill(serving.pid, sig)
    return serving


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text(encoding="utf-8"))


def _columns(out: Path) -> dict[str, list[str]]:
    with open(out / "timeseries.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return {name: [row[i] for row in rows[1:]] for i, name in enumerate(rows[0])}


def _computed(metrics: dict) -> dict:
    return {key: value for key, value in metrics.items() if key not in RUN_SPECIFIC}


def _max_stale_run(out: Path, since: int = 0) -> int:
    """The longest run of consecutive steps on a command that is not fresh, over the steps the loop
    made on time from step ``since`` on: a step woken more than a period late (the loop or the
    machine stalled, and the steps after it catch up back to back) could receive nothing,
    whatever the controller did."""
    columns = _columns(out)
    longest = run = 0
    for stale, lateness in zip(columns["stale"][since:], columns["lateness_us"][since:]):
        if float(lateness) > 1000.0:
            continue
        run = run + 1 if float(stale) else 0
        longest = max(longest, run)
    return longest


# -- lockstep --------------------------------------------------------------------------------------

#: The lockstep runs' length: the fault at step 5,000 of 20,000 (what issue #25 asks)
LOCKSTEP_STEPS = 20_000
LOCKSTEP_RUN = ("--set", f"simulation.duration={LOCKSTEP_STEPS / 1000:g}")


@pytest.fixture(scope="module")
def unfaulted(tmp_path_factory, pool_key):
    """paper_c2 for ``LOCKSTEP_STEPS`` steps over a pool of two with no fault: what a faulted run
    must reproduce."""
    out = tmp_path_factory.mktemp("unfaulted")
    pool = Pool(f"pool-{os.getpid()}-unfaulted", pool_key)
    try:
        rc, stderr = _finish(_run(out, pool, PAPER_C2, *LOCKSTEP_RUN))
    finally:
        pool.stop()
    assert rc == 0, stderr
    metrics = _metrics(out)
    assert metrics["failovers"] == [] and metrics["timing"]["failovers"] == 0
    assert metrics["service"]["instances"] == ["i0", "i1"] and len(metrics["service"]["served_by"]) == 1
    return out


@pytest.mark.parametrize("sig, reason", [(signal.SIGKILL, "lost"), (signal.SIGSTOP, "timeout")],
                         ids=["sigkill", "sigstop"])
def test_a_lockstep_run_whose_instance_dies_at_step_5000_ends_ok_bit_identical(make_pool, unfaulted, tmp_path,
                                                                                sig, reason):
    pool = make_pool()
    proc = _run(tmp_path, pool, PAPER_C2, *LOCKSTEP_RUN)
    try:
        victim = _fault_at(tmp_path, proc, pool, 5000, sig)
        rc, stderr = _finish(proc)
    finally:
        pool.continue_all()
    assert rc == 0, stderr
    metrics, expected = _metrics(tmp_path), _metrics(unfaulted)
    assert metrics["status"] == "ok" and metrics["steps"] == LOCKSTEP_STEPS
    (failover,) = metrics["failovers"]
    survivor = next(i for i in pool.instances if i is not victim)
    assert failover["from"] == victim.instance_id and failover["to"] == survivor.instance_id
    assert failover["reason"] == reason and 5000 <= failover["k"] < LOCKSTEP_STEPS
    assert 1 <= failover["replayed"] <= 51 and failover["wall_ms"] > 0 and failover["replay_matches"] is True
    assert metrics["timing"]["failovers"] == 1
    assert metrics["service"]["served_by"] == [victim.instance_id, survivor.instance_id]
    assert _computed(metrics) == _computed(expected)
    columns, reference_columns = _columns(tmp_path), _columns(unfaulted)
    assert list(columns) == list(COLUMNS)
    for name in COLUMNS:
        if name != "rtt_us":   # wall-clock time
            assert columns[name] == reference_columns[name], name
    if sig == signal.SIGSTOP:   # continued, the stopped instance lets go of the session that moved on
        # (its token gone, the resume's notice, or its idle clock: whichever it sees first)
        assert wait_until(lambda: re.search(r"session closed .*reason=(moved|client_gone|idle)", victim.output()),
                          timeout=15.0), victim.output()


def test_when_the_last_instance_dies_the_run_ends_controller_lost_with_its_rows_on_disk(make_pool, tmp_path):
    pool = make_pool()
    proc = _run(tmp_path, pool, PAPER_C2, "--set", "simulation.duration=60")
    first = _fault_at(tmp_path, proc, pool, 3000, signal.SIGKILL)
    second = next(i for i in pool.instances if i is not first)
    assert wait_until(lambda: "session resumed" in second.output(), timeout=20.0), pool.log()
    rows = _rows(tmp_path)
    assert wait_until(lambda: _rows(tmp_path) > rows + 1000, timeout=30.0)
    os.kill(second.pid, signal.SIGKILL)
    rc, stderr = _finish(proc)
    assert rc == 3, stderr
    metrics = _metrics(tmp_path)
    assert metrics["status"] == "controller_lost"
    assert "no instance of the pool took the session" in metrics["message"]
    assert len(metrics["failovers"]) == 1 and metrics["failovers"][0]["to"] == second.instance_id
    text = (tmp_path / "timeseries.csv").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert text.endswith("\n") and all(line.count(",") == len(COLUMNS) - 1 for line in lines)
    assert metrics["steps"] == len(lines) - 1 > 4000


# -- real time -------------------------------------------------------------------------------------

@pytest.fixture
def privileged():
    """Real time is measured at SCHED_FIFO on both sides (root or CAP_SYS_NICE; the CI runs as root)."""
    assert fifo_allowed(), "this test needs root or CAP_SYS_NICE: SCHED_FIFO is refused to this process"


#: SCHED_FIFO 90 on both sides: above the priorities other real-time work on a shared machine uses
#: (80 and below); the instances at the run's priority, as by default (docs/reliability.md says why)
RT = ("--mode", "realtime", "--rt-priority", "90", "--set", "simulation.duration=10")
RT_INSTANCE = ("--rt-priority", "90")
#: Instances of a real-time run's pool, faulted or not: one to serve, two that stalls may take
#: (a VM in a stall phase moved runs twice in their first 5 s), one for the fault.
FAULTED_POOL = 4
#: The faulted runs hold a command past the watchdog instead of ending (the gap is the benchmark's).
HOLD = ("--set", "realtime.on_stale=hold")


def _first_commanded_step(out: Path) -> int:
    """The first step that had a command: the plant holds v = 0 before it."""
    return next(k for k, age in enumerate(_columns(out)["cmd_age_us"]) if float(age) > 0.0)


class UnfaultedRealtime:
    """Unfaulted real-time runs, by the step that had the first command.

    A real-time run's first command comes at step 1 after the link's warm-up, or at 2 or 3 when
    the loop was late at its first steps, and each extra step at v = 0 changes the tracking by
    ~1-3 %; runs that started alike differ by far less than ``TRACKING_TOLERANCE`` unless a stall
    of the machine hits one in its transient. Runs are made as they are needed: two that started as the faulted run did, where
    ``MAX_RUNS`` give them.
    """

    MAX_RUNS = 4

    def __init__(self, tmp_path_factory, pool_key) -> None:
        self._tmp, self._key = tmp_path_factory, pool_key
        self.by_start: dict[int, list[dict]] = {}
        self.runs = 0

    def _one(self) -> None:
        out = self._tmp.mktemp(f"unfaulted-rt-{self.runs}")
        pool = Pool(f"pool-{os.getpid()}-unfaulted-rt-{self.runs}", self._key, FAULTED_POOL, RT_INSTANCE)
        self.runs += 1
        try:   # held through a stall of the machine, if one comes: references for the tracking only
            rc, stderr = _finish(_run(out, pool, PAPER_C1, *RT, *HOLD))
        finally:
            pool.stop()
        assert rc == 0, stderr
        metrics = _metrics(out)
        metrics["stalls"] = len(_stalls(out, metrics))
        self.by_start.setdefault(_first_commanded_step(out), []).append(metrics)

    def for_start(self, start: int) -> list[dict]:
        """Every unfaulted run made, after making runs until two started at ``start`` (or ``MAX_RUNS``)."""
        while len(self.by_start.get(start, ())) < 2 and self.runs < self.MAX_RUNS:
            self._one()
        return [run for runs in self.by_start.values() for run in runs]


@pytest.fixture(scope="module")
def unfaulted_realtime(tmp_path_factory, pool_key) -> UnfaultedRealtime:
    assert fifo_allowed(), "this test needs root or CAP_SYS_NICE: SCHED_FIFO is refused to this process"
    return UnfaultedRealtime(tmp_path_factory, pool_key)


#: How near a real-time run with a move must track an unfaulted run (the IAE, ISE and ISV of each
#: error): the bound docs/reliability.md states; the move's own share and the spread of unfaulted runs that started
#: alike are well within it when no stall of the machine hits a run (docs/reliability.md).
TRACKING_TOLERANCE = 0.01
#: A step woken this late (µs) outside the move is a stall of the loop or of the machine; a run with
#: ``STALLED_STEPS`` of them was moved by the machine (by percents, on a VM that halted for
#: milliseconds again and again in the transient), one or two late steps do not move it measurably.
STALL_US, STALLED_STEPS = 1000.0, 5
#: The steps after a move's detection in which a late step is the move's (a SIGSTOP's move can
#: leave the loop milliseconds late for a dozen steps: docs/reliability.md).
MOVE_STEPS = 40


def _tracking_off(metrics: dict, unfaulted: list[dict], stalled: bool) -> tuple[str, list[tuple]]:
    """``(criterion, figures off it)`` for the tracking figures of a faulted run.

    Strict when neither the faulted run nor every unfaulted one stalled (``STALLED_STEPS`` of
    :func:`_stalls`): each figure within ``TRACKING_TOLERANCE`` of an unfaulted run that did not.
    Otherwise a stall has moved a run by itself, and the fault may cost it no more than the
    machine moves unfaulted runs apart: each figure at most the unfaulted runs' highest, widened
    by ``TRACKING_TOLERANCE`` or by their range's own width, whichever is more. Only from above: a
    stall holds a command past its step and so raises the errors, and a faulted run that stalled
    less than the unfaulted ones tracks better than they did, which no move causes.
    """
    clean = [run for run in unfaulted if run["stalls"] < STALLED_STEPS]
    strict = bool(clean) and not stalled
    references = clean if strict else unfaulted
    figures = [(group, name, value, [run[group][name] for run in references])
               for group in ("iae", "ise") for name, value in metrics[group].items()]
    figures.append(("isv", "", metrics["isv"], [run["isv"] for run in references]))
    if strict:
        return "strict", [figure for figure in figures if not _near_an_unfaulted_run(figure[2], figure[3])]
    off = []
    for group, name, value, values in figures:
        low, high = min(values), max(values)
        margin = max(TRACKING_TOLERANCE * high, high - low)
        if value > high + margin:
            off.append((group, name, value, values))
    return "no worse than the stalled runs", off


def _stalls(out: Path, metrics: dict) -> list[int]:
    """The steps woken more than ``STALL_US`` late that no move accounts for."""
    moves = [move["k"] for move in metrics.get("failovers", ())]
    return [k for k, lateness in enumerate(_columns(out)["lateness_us"])
            if float(lateness) > STALL_US and not any(0 <= k - at < MOVE_STEPS for at in moves)]


def _near_an_unfaulted_run(value: float, values: list[float]) -> bool:
    return any(abs(value - reference) <= TRACKING_TOLERANCE * abs(reference) for reference in values)


def _moves_seen(out: Path, metrics: dict) -> str:
    """Each move and the loop's lateness and command ages over the 30 steps before it: what set it off."""
    columns = _columns(out)
    lines = []
    for move in metrics["failovers"]:
        k = move["k"]
        window = slice(max(0, k - 30), k + 1)
        lines.append(f"{move}: lateness_us {columns['lateness_us'][window]}, cmd_age_us {columns['cmd_age_us'][window]}")
    return "\n".join(lines) or "no move"


#: The rows on disk when the serving instance is signalled (they reach the file a block, 0.1 s,
#: behind the loop: the fault comes at about step 5,000).
FAULT_ROWS = 4900


def _moves_of_the_fault(metrics: dict) -> list[dict]:
    """The moves from the fault on. A move before it is the machine's: an instance that a stall
    of its vCPU held silent for 10 ms of the loop's running time is left as a dead one is (and
    never taken again), and the fault then hits the instance serving at that time; the faulted
    runs' pools have ``FAULTED_POOL`` instances, so that the fault still finds one to move to."""
    return [move for move in metrics["failovers"] if move["k"] >= FAULT_ROWS]


def _faulted_realtime_run(make_pool, out: Path, sig: int, *, may_end_early: bool = False) -> tuple[dict, str]:
    """paper_c1 in real time over a new pool of four, its serving instance signalled at 4.9 s:
    its metrics and the signalled instance's id.

    With ``may_end_early``, a run that stopped short (exit 3, its metrics' status not ok) is
    returned as it is, for :func:`_unfit` to say whether the machine stopped it.
    """
    pool = make_pool(FAULTED_POOL, extra=RT_INSTANCE)
    proc = _run(out, pool, PAPER_C1, *RT, *HOLD)
    try:
        faulted = _fault_at(out, proc, pool, FAULT_ROWS, sig, may_end_early=may_end_early, serving_then=True)
        rc, stderr = _finish(proc)
    finally:
        pool.continue_all()
    if may_end_early and rc == 3:
        return _metrics(out), faulted.instance_id if faulted is not None else ""
    assert faulted is not None and rc == 0, stderr
    metrics = _metrics(out)
    assert metrics["status"] == "ok" and metrics["steps"] == 10000
    return metrics, faulted.instance_id


#: Faulted real-time runs a test makes at most: runs that a stall of the machine made unfit to
#: judge (:func:`_unfit`) are set aside, and the last one made is judged whatever it saw.
FAULTED_RUNS = 3


def _unfit(out: Path, metrics: dict, unfaulted_realtime: UnfaultedRealtime) -> str | None:
    """Why a faulted real-time run cannot be judged, or None.

    The run's first command came at a step no unfaulted run had it (the loop late at its first
    steps, rare after the warm-up), which would decide the tracking comparison; or the machine
    stalled in this run away from the move and the run tracked off the unfaulted runs (a stall
    moves the trajectory by itself); or it ended before the fault; or stalls moved it before
    the fault to the pool's last instance, and the fault left it none to move to. None is what
    is tested; a run that ended otherwise is judged (and fails).
    """
    early = [move for move in metrics["failovers"] if move["k"] < FAULT_ROWS]
    stalls = _stalls(out, metrics)
    if metrics["status"] != "ok":
        ended = f"ended {metrics['status']} at step {metrics['steps']}: {metrics.get('message')}"
        if metrics["steps"] < FAULT_ROWS:
            return f"{ended}, before the fault"
        if len(early) >= FAULTED_POOL - 1:
            return f"{ended}, after moves before the fault {early}"
        return None
    start = _first_commanded_step(out)
    unfaulted = unfaulted_realtime.for_start(start)
    if start not in unfaulted_realtime.by_start:
        return f"first command at step {start}, where no unfaulted run had it"
    if len(stalls) >= STALLED_STEPS and _tracking_off(metrics, unfaulted, False)[1]:
        return f"stalls away from the move at steps {stalls[:10]}, tracking off the unfaulted runs"
    return None


@pytest.mark.serial
@pytest.mark.parametrize("sig, reasons", [(signal.SIGKILL, {"lost", "stale"}), (signal.SIGSTOP, {"stale"})],
                         ids=["sigkill", "sigstop"])
def test_a_realtime_run_whose_instance_dies_at_5_s_moves_once_and_ends_ok_tracking_as_an_unfaulted_run(
        privileged, make_pool, unfaulted_realtime, tmp_path, sig, reasons):
    for attempt in range(1, FAULTED_RUNS + 1):
        out = tmp_path / f"run-{attempt}"
        last = attempt == FAULTED_RUNS
        metrics, faulted = _faulted_realtime_run(make_pool, out, sig, may_end_early=not last)
        why = None if last else _unfit(out, metrics, unfaulted_realtime)
        if why is None:
            break
        print(f"faulted run {attempt} set aside: {why}")
    assert metrics["status"] == "ok" and metrics["steps"] == 10000, (metrics["status"], metrics.get("message"),
                                                                    _moves_seen(out, metrics))
    unfaulted = unfaulted_realtime.for_start(_first_commanded_step(out))
    assert metrics["timing"]["failovers"] == len(metrics["failovers"]) >= 1, _moves_seen(out, metrics)
    moves = _moves_of_the_fault(metrics)
    assert len(moves) == 1, metrics["failovers"]
    (failover,) = moves
    assert failover["reason"] in reasons and failover["k"] < 10000, _moves_seen(out, metrics)
    assert failover["from"] == faulted and failover["to"] not in (faulted, ""), (failover, faulted)
    # how long the plant went without a fresh command is bench_pool's figure; shown, not judged
    print(f"the move: {failover}; longest stale run from the fault on {_max_stale_run(out, FAULT_ROWS)} steps")
    # the tracking: IAE, ISE of each error and ISV, each near one of the unfaulted runs
    stalls = _stalls(out, metrics)
    criterion, off = _tracking_off(metrics, unfaulted, len(stalls) >= STALLED_STEPS)
    print(f"tracking compared {criterion}: stalls away from the move at {stalls[:10]}, "
          f"unfaulted runs' stalls {[run['stalls'] for run in unfaulted]}")
    assert not off, (criterion, off, stalls[:10])


class _SilentInstance(ZenohLink):
    """A real-time link whose instance sends nothing more, on a clock the test moves (no service)."""

    can_fail_over = True

    def __init__(self, clock: list[int]) -> None:
        super().__init__(None, "silent")
        self.moves: list[tuple[str, int]] = []
        self._clock = clock
        self._rt = type("Channels", (), {"commands": staticmethod(lambda: None)})()
        self._silence = AwakeTime(2_000_000)   # the open's: two periods at h = 1 ms
        self._latest = (Command(seq=7, k=0, v=(0.1, 0.0), diagnostics=(0.0,) * 10), clock[0])
        self._steady_since = clock[0] - 5_000_000_000   # armed long ago
        self._silence.tick(clock[0])   # it polled as the command came

    def _standby(self) -> list[str]:
        return ["i1"]

    def _start_realtime_failover(self, reason: str) -> None:
        self.moves.append((reason, self._clock[0]))
        self._failing = True


def _poll_every_ms(link: _SilentInstance, clock: list[int], ms: int) -> None:
    for _ in range(ms):
        clock[0] += 1_000_000
        link.latest()


@pytest.mark.parametrize("stall_ms", [0, 3, 30])
def test_a_real_time_link_blames_its_instance_only_for_silence_while_it_was_polling(monkeypatch, stall_ms):
    clock = [10**12]
    monkeypatch.setattr(time, "perf_counter_ns", lambda: clock[0])
    link = _SilentInstance(clock)
    commanded = clock[0]
    _poll_every_ms(link, clock, 1)
    clock[0] += stall_ms * 1_000_000   # this process (the loop) stalled: nothing could come in meanwhile
    resumed = clock[0]
    _poll_every_ms(link, clock, 12)
    (reason, at), = link.moves
    assert reason == "stale"
    # more than 10 ms of silence at the 1 ms polls; the poll that ended a stall counts two
    # periods of it (1 ms before the stall, 2 ms for it, then 1 ms a poll: 11 ms at resumed + 9 ms)
    assert at == (resumed + 9_000_000 if stall_ms else commanded + 11_000_000), (at - commanded, stall_ms)


def test_a_silent_instance_is_left_however_often_the_polling_loop_stalls(monkeypatch):
    """A loop held 3 ms before every third poll: the silence still adds up (a restart of the
    count after each gap of more than two periods never let it reach failover_after's 10 ms)."""
    clock = [10**12]
    monkeypatch.setattr(time, "perf_counter_ns", lambda: clock[0])
    link = _SilentInstance(clock)
    for poll in range(1, 60):
        clock[0] += 3_000_000 if poll % 3 == 0 else 1_000_000
        link.latest()
        if link.moves:
            break
    (reason, _), = link.moves
    # 1 + 1 + 2 ms every three polls: past 10 ms at the 9th poll (1, 2, 4, 5, 6, 8, 9, 10, 12 ms)
    assert (reason, poll) == ("stale", 9)


# -- what the pool refuses (docs/protocol.md §4.7) -------------------------------------------------

@pytest.fixture
def two_sessions(make_pool):
    """A pool of two, a Zenoh session reaching both, and two lockstep sessions on instance i0 that stepped."""
    pool = make_pool()
    with open_zenoh_session(make_config(mode="peer", connect=pool.endpoints)) as zsession:
        links = [ZenohLink(zsession, pool.service_id, checkpoint_every=5, instance="i0") for _ in range(2)]
        for link in links:
            link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
        yield pool, zsession, links
        for link in links:
            link.close()


def _step(link: ZenohLink, k0: int, n: int) -> list:
    return [link.step(k, START, reference(k * 1e-3)) for k in range(k0, k0 + n)]


def _step_past_checkpoint(link: ZenohLink, steps: int, after: int) -> list:
    """``steps`` steps from k = 0, the last ``after`` of them once the checkpoint before them has come in.

    A checkpoint record travels on its own key after its step's command; the link takes it at
    its next send.
    """
    done = _step(link, 0, steps - after)
    assert wait_until(lambda: link._ckpt_in is not None, timeout=5.0)
    return done + _step(link, steps - after, after)


def _resume(zsession, link: ZenohLink, instance: str, blob: bytes, proof: bytes) -> dict:
    return link.request({"op": "resume", "version": PROTOCOL_VERSION, "checkpoint": base64.b64encode(blob).decode(),
                         "proof": base64.b64encode(proof).decode()}, instance=instance)


def _other(pool: Pool, link: ZenohLink) -> str:
    return next(i.instance_id for i in pool.instances if i.instance_id != link.instance)


def _open_sessions(link: ZenohLink, instance: str) -> int:
    return link.request({"op": "health"}, instance=instance)["open_sessions"]


@pytest.mark.parametrize("how", ["forged", "foreign", "stale", "used", "no_session_key"])
def test_a_checkpoint_the_pool_did_not_issue_or_may_no_longer_accept_is_refused_and_changes_nothing(two_sessions,
                                                                                                  how):
    pool, zsession, (link, other_link) = two_sessions
    assert link.instance == other_link.instance == "i0"
    first_header, first_blob = link._journal.header, link._journal.blob
    assert first_header.number == 1 and not first_header.stepped   # the open reply's
    _step_past_checkpoint(link, 23, 3)
    _step_past_checkpoint(other_link, 8, 3)
    journal = link._journal
    assert journal.header.number == 5 and journal.header.k == 19   # every 5 steps: after k = 4, 9, 14, 19
    target = _other(pool, link)
    replay = [entry[1] for entry in journal.entries]
    assert len(replay) == 3
    # the instances tell each other the checkpoints they issued every 0.1 s: a few batches
    assert wait_until(lambda: link.request({"op": "health"}, instance=target)["notices"]["sessions_known"] >= 2,
                      timeout=5.0)
    time.sleep(0.5)
    if how == "forged":
        blob = bytearray(journal.blob)
        blob[40] ^= 1
        blob, proof, field = bytes(blob), None, "checkpoint"
    elif how == "foreign":   # the other session's checkpoint, with this session's proof
        blob, field = other_link._journal.blob, "proof"
        proof = seal_proof(link.sid, link.service_keys.instance(target).control, blob, [])
    elif how == "stale":   # the open's checkpoint: the pool has issued four more since
        blob, proof, field, replay = first_blob, None, "checkpoint", []
    elif how == "used":   # resumed once (on the other instance), then the same request again
        blob, field = journal.blob, "checkpoint"
        proof = seal_proof(link.sid, link.service_keys.instance(target).control, blob, replay)
        assert _resume(zsession, link, target, blob, proof)["ok"] is True
        target = link.instance   # ... and to the instance the session was on, which heard of the resume
        proof = seal_proof(link.sid, link.service_keys.instance(target).control, blob, replay)
        assert wait_until(lambda: _open_sessions(link, target) == 1, timeout=5.0)   # it let go of the session
    else:   # a client without the session id
        blob, field = journal.blob, "proof"
        proof = seal_proof(os.urandom(16).hex(), link.service_keys.instance(target).control, blob, replay)
    if proof is None:
        proof = seal_proof(link.sid, link.service_keys.instance(target).control, blob, replay)
    before = link.request({"op": "health"}, instance=target)
    reply = _resume(zsession, link, target, blob, proof)
    assert reply["ok"] is False, reply
    assert reply["error"]["code"] == "bad_checkpoint" and reply["error"]["field"] == field, reply
    assert link.sid not in json.dumps(reply)
    after = link.request({"op": "health"}, instance=target)
    assert after["open_sessions"] == before["open_sessions"]
    assert set(after["sessions"]) == set(before["sessions"])
    if how != "used":   # the session goes on where it was, as if nothing was sent
        assert _open_sessions(link, link.instance) == 2
        assert session_tag(other_link.sid) in link.request({"op": "health"})["sessions"]
        _step(other_link, 8, 5)


def test_a_checkpoint_and_its_proof_move_a_session_that_goes_on_bit_identically(two_sessions):
    """The mechanism under the tests above: resume on the other instance, replay, and the same commands."""
    pool, zsession, (link, reference_link) = two_sessions
    ahead = _step_past_checkpoint(link, 23, 3)
    assert _step(reference_link, 0, 23) == ahead
    journal = link._journal
    target = _other(pool, link)
    replay = [entry[1] for entry in journal.entries]   # k = 20, 21, 22: after the checkpoint at k = 19
    assert len(replay) == 3
    reply = _resume(zsession, link, target, journal.blob,
                    seal_proof(link.sid, link.service_keys.instance(target).control, journal.blob, replay))
    assert reply["ok"] is True and reply["instance"] == target and reply["replayed"] == 3 and reply["k"] == 22
    cipher = SessionCipher(link.sid, type(link.keys)(**reply["keys"]))
    header, _ = decode_checkpoint_record(cipher.opener("ckpt")(base64.b64decode(reply["checkpoint"])))
    assert header.number == journal.header.number + 1 and header.k == 22
    moved = ZenohLink(zsession, pool.service_id)
    moved.sid, moved.timing, moved._seq = link.sid, "lockstep", link._seq   # it goes on with its next seq
    moved._attach(target, reply)
    try:
        assert _step(moved, 23, 30) == _step(reference_link, 23, 30)
    finally:
        moved.close()


# -- what cannot move ------------------------------------------------------------------------------

def test_a_user_law_without_state_is_served_says_once_it_cannot_move_and_is_lost_with_its_instance(make_pool,
                                                                                                   tmp_path):
    pool = make_pool(extra=("--allow-law", "wmr_example_laws.lookahead:LookAheadTracker", "--law-path",
                            str(LOOKAHEAD.parent)))
    proc = _run(tmp_path, pool, LOOKAHEAD, "--set", "simulation.duration=60", "--log-level", "warning")
    _fault_at(tmp_path, proc, pool, 2000, signal.SIGKILL)
    rc, stderr = _finish(proc)
    assert rc == 3, stderr
    metrics = _metrics(tmp_path)
    assert metrics["status"] == "controller_lost" and metrics["failovers"] == []
    assert "has no state() and restore()" in metrics["service"]["no_failover"]
    assert stderr.count("cannot move to another instance") == 1, stderr


# -- a pool of two serving eight sessions ----------------------------------------------------------

def _eight_runs(options: ControllerOptions) -> tuple[list, list[str]]:
    scenarios = [load_scenario(PAPER_C2, {"simulation.duration": 1.0, "simulation.seed": seed}) for seed in range(1, 9)]
    with open_controller(options, step_timeout=5.0, lockstep=True, checkpoint_every=50) as controller:
        runs = [Run(scenario, None, controller.factory(), link_name=controller.link, keep_series=True,
                    service=controller.service) for scenario in scenarios]
        results = run_lockstep_together(runs)
        instances = [run.link.instance for run in runs]
    return results, instances


def test_eight_sessions_spread_over_two_instances_and_give_the_numbers_of_one(make_pool):
    pool = make_pool()
    results, instances = _eight_runs(ControllerOptions(connect=tuple(pool.endpoints), service_id=pool.service_id))
    counts = sorted(instances.count(i.instance_id) for i in pool.instances)
    assert counts in ([3, 5], [4, 4]), instances
    single = make_pool(count=1)
    alone, instances_alone = _eight_runs(ControllerOptions(connect=tuple(single.endpoints), service_id=single.service_id))
    assert set(instances_alone) == {"i0"}
    rtt = COLUMNS.index("rtt_us")
    for pooled, solo in zip(results, alone):
        assert pooled.status == solo.status == "ok"
        assert _computed(pooled.metrics) == _computed(solo.metrics)
        assert np.array_equal(np.delete(pooled.series, rtt, axis=1), np.delete(solo.series, rtt, axis=1),
                              equal_nan=True)


def test_wmr_health_shows_every_instance_of_the_pool_with_its_sessions(make_pool):
    pool = make_pool()
    with open_zenoh_session(make_config(mode="peer", connect=pool.endpoints)) as zsession:
        with ZenohLink(zsession, pool.service_id, checkpoint_every=10) as link:
            link.open(kind="fc", gains=None, geometry=RobotGeometry(), h=1e-3)
            _step(link, 0, 3)
            result = subprocess.run([sys.executable, "-m", "controller_service.health", "--service-id", pool.service_id,
                                     *pool.connect_args(), "--control-timeout", "5"],
                                    capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert document["service"] == pool.service_id and document["open_sessions"] == 1
    assert sorted(document["instances"]) == ["i0", "i1"] and len(document["pool_keys"]) == 1
    serving = document["instances"][link.instance]
    assert serving["open_sessions"] == 1 and serving["sessions"][session_tag(link.sid)]["kind"] == "fc"
    assert serving["sessions"][session_tag(link.sid)]["checkpoint_every"] == 10
