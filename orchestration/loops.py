"""The time algorithms of the master: lockstep and real time, a dozen lines each over the roles.

The loops read like the data flow of one step k (docs/architecture.md):

    plant outputs q_k, d_k → reference r_k → noise q̂_k → controller link (q̂_k, r_k) → v_k
    → recorder (everything) → plant.step(v_k) over [t_k, t_k+1)

Everything else is a role the loops call: the plant adapter, the controller link, the
injectors, and the recorder (metrics, CSV, figure buffer). Time is the integer step k;
t_k = k·h is computed, never accumulated.
"""

from __future__ import annotations

import math
import time
from typing import Callable

from controller_service.pacing import AwakeTime, grid_ns, sleep_until_ns, spin_margin_ns

from .recorders.recorder import LOCKSTEP_BLOCK_ROWS, Recorder
from .scenario.model import COUPLINGS

__all__ = ["RunStopped", "lockstep_steps", "lockstep_loop", "realtime_loop"]


class RunStopped(RuntimeError):
    """The run ended before its last step; ``status`` says why (written to metrics.json)."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


def lockstep_steps(n_steps: int, h: float, plant, reference, noise, d_step, recorder: Recorder,
                   progress: Callable[[int], None] | None = None, *, coupling: str = "feedthrough"):
    """Lockstep as a generator: yields each step's measurement ``(k, q̂, r)`` to the caller, is
    sent the controller's answer ``(v1, v2, diagnostics, rtt_ns)``, and steps the plant with it.

    Whoever drives it owns the link: :func:`lockstep_loop` for one run, :func:`run_lockstep_together`
    for several runs interleaved on one thread.

    With ``coupling = "jacobi"`` (:data:`COUPLINGS`) the controller's step k is given the
    measurement of step k − 1 (the sensor's output one step old; step 0 the measurement of
    step 0, as a master's initialization passes it on) and the plant holds over [t_k, t_k+1)
    the command of step k − 1 (0 over the first step). Each row records what the controller
    was given and what the plant held.
    """
    out = plant.outputs()
    isfinite = math.isfinite
    apply_noise, record, plant_step = noise.apply, recorder.record, plant.step
    d_ext = d_step.d_ext if d_step is not None else None
    progress_every = max(1, n_steps // 100)
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling: got {coupling!r}, expected one of {', '.join(COUPLINGS)}")
    jacobi = coupling == "jacobi"
    sensed, held = None, (0.0, 0.0)   # jacobi: the sensor's and the controller's outputs of the step before
    # the reference is open loop: drawn a block ahead (array math), indexed per step
    for k0 in range(0, n_steps, LOCKSTEP_BLOCK_ROWS):
        for k, ref in enumerate(reference.sample_steps(k0, min(LOCKSTEP_BLOCK_ROWS, n_steps - k0), h), k0):
            q, d = out[:4], out[4:8]
            if not (isfinite(q[0]) and isfinite(q[1])):
                raise RunStopped("diverged", f"plant state is not finite at step {k}: {q}")
            qm = apply_noise(k, q)
            if jacobi:
                qm, sensed = (qm if sensed is None else sensed), qm
            v1, v2, diag, rtt = yield k, qm, ref
            if (v1 - v1) != 0.0 or (v2 - v2) != 0.0:     # NaN or ±inf: the law has blown up
                raise RunStopped("diverged", f"the controller's command is not finite at step {k}: v = ({v1}, {v2})")
            if jacobi:
                (v1, v2), held = held, (v1, v2)
            record(k, q, qm, ref, v1, v2, d, diag, rtt)
            out = plant_step(v1, v2, d_ext(k) if d_ext is not None else None)
            if progress is not None and k % progress_every == 0:
                progress(k)


def lockstep_loop(n_steps: int, h: float, plant, link, reference, noise, d_step, recorder: Recorder,
                  progress: Callable[[int], None] | None = None, *, coupling: str = "feedthrough") -> None:
    """Lockstep: one measurement, one command, one plant step — as fast as the link answers.

    A run the step kernel can take (``orchestration.kernel.eligible``: a built-in law in process,
    a plant FMU) steps in C, with the same numbers.
    """
    from .kernel import eligible, kernel_loop

    if eligible(plant, link, noise, d_step, reference, recorder):
        kernel_loop(n_steps, h, plant, link, reference, noise, d_step, recorder, progress, coupling=coupling)
        return
    steps = lockstep_steps(n_steps, h, plant, reference, noise, d_step, recorder, progress, coupling=coupling)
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
    v = 0 (safe stop, the step recorded) and the run ends with status ``controller_stale``;
    with ``"hold"`` the last command is held and the step is counted. The watchdog judges the
    controller only over time this loop was running: a wake-up counts for at most two periods
    of the controller's age, however late it came (this process, or the machine, stalled, and
    its link could receive nothing meanwhile), so a stall is forgiven and a dead controller is
    still found on a machine that stalls again and again (``loop_stalls`` counts the stalls
    longer than the watchdog); the recorded ``cmd_age_us`` is the command's true age. The clock starts
    after the link's warm-up (``link.warm_up``: a networked link exchanges measurements for a
    few periods first, then restarts the law at k = 0). Before the first
    command the plant holds v = 0 for at most ``startup_grace_s``. Each wait sleeps until
    ``spin_ns`` before the deadline and spins the rest (default:
    ``controller_service.pacing.spin_margin_ns`` at SCHED_FIFO).
    """
    period_ns = int(round(h * 1e9))
    watchdog_ns = int(watchdog_s * 1e9)
    grace_ns = int(startup_grace_s * 1e9)
    timing = recorder.timing
    d_ext = d_step.d_ext if d_step is not None else (lambda k: None)
    nan_diag = (math.nan,) * 10
    progress_every = max(1, n_steps // 100)
    out = plant.outputs()
    if spin_ns is None:
        spin_ns = spin_margin_ns(period_ns, fifo=True)
    # whole periods of the clock, after the link's warm-up (it restarts the law at k = 0)
    t_start = grid_ns(period_ns, after_ns=time.perf_counter_ns() + (link.warmup_periods + 2) * period_ns)
    link.warm_up(out[:4], reference.sample(0.0), t_start, period_ns, spin_ns)
    last_seq = None
    # The command's age over the time this loop ran: since the poll that took it fresh, each
    # wake-up adds the time since the one before, at most two periods.
    running = AwakeTime(2 * period_ns)
    stalling = False
    for k in range(n_steps):
        deadline = t_start + k * period_ns
        now = sleep_until_ns(deadline, spin_ns)
        lateness = now - deadline
        running_ns = running.tick(now)
        if lateness > period_ns:
            timing.deadline_misses += 1
        if lateness > watchdog_ns:
            timing.loop_stalls += not stalling   # one stall, however many steps catch up after it
        stalling = lateness > watchdog_ns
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
            else:
                running.reset()
                running_ns = 0
            last_seq = command.seq
            v1, v2 = command.v
            diag = command.diagnostics
            if (v1 - v1) != 0.0 or (v2 - v2) != 0.0:
                raise RunStopped("diverged", f"the controller's command is not finite at step {k}: v = ({v1}, {v2})")
            if age_ns > watchdog_ns and running_ns > watchdog_ns:
                stale = 1
                timing.stale_commands += 1
                if on_stale == "stop":
                    timing.lateness_us.append(lateness * 1e-3)
                    timing.cmd_age_us.append(age_ns * 1e-3)
                    recorder.record(k, q, qm, ref, 0.0, 0.0, d, diag, None, (lateness * 1e-3, age_ns * 1e-3, stale))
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
