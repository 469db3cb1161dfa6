"""Real-time privileges of a process, for both sides: the orchestrator's loop and the service.

What a real-time loop asks of the operating system, after ros2_control's controller manager
(``thread_priority``, 50 when enabled; ``lock_memory``; ``cpu_affinity``):

* **SCHED_FIFO at priority N** for the loop thread *and* the threads that carry its messages.
  Those are Zenoh's runtime threads (``rx-*``, ``tx-*``, ``net-*``, ``acc-*``, ``app-*``) and
  zenoh-python's handler threads, which a Python program cannot name one by one; so the
  policy goes to every thread of the process when :meth:`RealtimePrivileges.apply` runs
  (after the Zenoh session is open), and threads created later inherit it from their creator
  (Linux copies the policy on ``clone``). A Python thread left at normal priority would be a
  priority inversion anyway: it can hold the GIL the loop waits for.
* **Locked memory**: ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``, so no page of the
  loop is ever paged out or read back from disk during the run. ``MCL_ONFAULT`` pins the pages
  the process has touched (everything the start-up and the first steps used) and each new one
  as it is first touched, not every page of the address space: without it the kernel commits
  and pins what libraries only reserve (OpenBLAS's 64 MB buffer and its thread's 8 MB stack
  under numpy, every thread's whole stack), several times what the run uses.
* **The garbage collector out of the loop**: ``gc.collect()`` and ``gc.freeze()`` before,
  ``gc.disable()`` during, ``gc.enable()``, ``gc.unfreeze()`` and ``gc.collect()`` after
  (:class:`GcHold`, shared by every loop of a process). Not a privilege: real-time loops get
  it at any priority.
* **CPU affinity** (optional): every thread of the process on the listed CPUs.

Without the privilege (``EPERM``: not root, no ``CAP_SYS_NICE``, ``rtprio`` limit too low) the
process says so **once** — what it wanted, what it got, how to grant it — and runs at normal
priority. :func:`observe` reads back what the threads actually have, from the kernel; that is
what ``metrics.json`` and the service's replies report.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import resource
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

__all__ = ["DEFAULT_PRIORITY", "MAX_PRIORITY", "RealtimeError", "RealtimeSettings", "RealtimePrivileges",
           "GcHold", "GC_HOLD", "start_thread", "THREAD_STACK", "fifo_allowed", "observe", "realtime_request_line",
           "parse_cpu_list", "format_cpu_list", "add_realtime_arguments", "settings_from_args", "service_arguments"]

log = logging.getLogger("controller_service.realtime")

#: ros2_control's default ``thread_priority`` when real time is enabled.
DEFAULT_PRIORITY = 50
#: The highest SCHED_FIFO priority Linux allows.
MAX_PRIORITY = 99

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_POLICY_NAMES = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR",
                 getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH", getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE"}

_HOW_TO_GRANT = ("run as root, give the interpreter CAP_SYS_NICE "
                 "(setcap cap_sys_nice,cap_ipc_lock+ep on the python binary) or raise the "
                 "limits in /etc/security/limits.conf (e.g. '@realtime - rtprio 99' and "
                 "'@realtime - memlock unlimited' for a group you are in) and log in again")


class RealtimeError(ValueError):
    """Real-time settings that cannot be used; the message names the setting."""


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """Parse a CPU list like ``taskset -c``: ``"1"``, ``"0,2"``, ``"0-3"``, ``"0-1,3"``.

    Raises
    ------
    RealtimeError
        If ``text`` is not such a list.
    """
    cpus: set[int] = set()
    for part in str(text).split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low = int(first)
            high = int(last) if dash else low
        except ValueError:
            raise RealtimeError(f"got {text!r}, expected a CPU list like 0,2-3") from None
        if low < 0 or high < low:
            raise RealtimeError(f"got {text!r}, expected a CPU list like 0,2-3")
        cpus.update(range(low, high + 1))
    return tuple(sorted(cpus))


def format_cpu_list(cpus: Iterable[int]) -> str:
    """The inverse of :func:`parse_cpu_list` (``(0, 1, 3)`` → ``"0,1,3"``)."""
    return ",".join(str(c) for c in sorted(cpus))


@dataclass(frozen=True)
class RealtimeSettings:
    """What a real-time loop asks for.

    Parameters
    ----------
    priority : int, default 0
        SCHED_FIFO priority 1–99 for the loop and its message threads; 0 leaves the normal
        scheduler (nothing privileged is attempted). A scenario's ``realtime.priority``
        defaults to :data:`DEFAULT_PRIORITY` instead.
    cpus : tuple of int, default ()
        CPUs every thread of the process may run on; empty leaves the affinity alone.
    lock_memory : bool, default True
        ``mlockall`` while the loop runs, when ``priority`` > 0.
    """

    priority: int = 0
    cpus: tuple[int, ...] = ()
    lock_memory: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.priority, bool) or not isinstance(self.priority, int) \
                or not 0 <= self.priority <= MAX_PRIORITY:
            raise RealtimeError(f"priority: got {self.priority!r}, expected an integer in 0..{MAX_PRIORITY}")
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in self.cpus):
            raise RealtimeError(f"cpus: got {self.cpus!r}, expected CPU numbers >= 0")
        object.__setattr__(self, "cpus", tuple(sorted(set(self.cpus))))

    @property
    def enabled(self) -> bool:
        """True when a real-time priority is asked for."""
        return self.priority > 0

    def as_dict(self) -> dict:
        return {"priority": self.priority, "cpus": list(self.cpus) or None, "lock_memory": self.lock_memory}

    def describe(self) -> str:
        """What is asked for, in a line: ``SCHED_FIFO priority 50 …, locked memory`` or the normal scheduler."""
        parts = [f"SCHED_FIFO priority {self.priority} for the loop and its message threads"] if self.enabled \
            else ["the normal scheduler"]
        if self.enabled and self.lock_memory:
            parts.append("locked memory")
        if self.cpus:
            parts.append(f"CPUs {format_cpu_list(self.cpus)}")
        return ", ".join(parts)


class GcHold:
    """The garbage collector kept out of real-time loops, shared by every loop of a process.

    The first :meth:`acquire` collects, freezes what survives (later collections never scan
    it) and disables the collector; the last :meth:`release` re-enables it, unfreezes and
    collects, so cycles made during the loops are freed between runs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        self._was_enabled = True

    @property
    def held(self) -> bool:
        return self._holders > 0

    def acquire(self, *, collect: bool = True) -> None:
        """Hold the collector off; ``collect``: collect first if this is the first hold (milliseconds)."""
        with self._lock:
            if self._holders == 0:
                self._was_enabled = gc.isenabled()
                if collect:
                    gc.collect()
                gc.freeze()
                gc.disable()
            self._holders += 1

    def release(self) -> None:
        with self._lock:
            if self._holders == 0:
                return
            self._holders -= 1
            if self._holders == 0:
                if self._was_enabled:
                    gc.enable()
                gc.unfreeze()
                gc.collect()


#: The process's one hold (the collector is process-wide).
GC_HOLD = GcHold()

def fifo_allowed() -> bool:
    """True if this process may run a thread under SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit).

    Tried on the calling thread at priority 1 and put back at once.
    """
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (PermissionError, AttributeError, OSError):   # no privilege, or no sched_setscheduler here
        return False
    os.sched_setscheduler(0, before[0], before[1])
    return True


#: Stack size (bytes) of a thread started by :func:`start_thread`.
THREAD_STACK = 1 << 20
_STACK_LOCK = threading.Lock()


def start_thread(thread: threading.Thread, stack: int = THREAD_STACK) -> None:
    """Start ``thread`` with a stack of ``stack`` bytes instead of the default (8 MB on Linux).

    Under ``mlockall`` every page of a new thread's stack is faulted in and locked at its
    start: about 5 ms for 8 MB, on the path of whatever waits for the thread (a session moved
    to this instance, whose plant waits for its next command). The loops run shallow Python
    and the laws' C; a megabyte is plenty.
    """
    with _STACK_LOCK:
        previous = threading.stack_size(stack)
        try:
            thread.start()
        finally:
            threading.stack_size(previous)

_libc = None


def _c_library():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    return _libc


def _thread_ids() -> list[int]:
    try:
        return sorted(int(name) for name in os.listdir("/proc/self/task"))
    except OSError:   # not Linux, or no /proc: the calling thread only
        return [threading.get_native_id()]


def _scheduling(tid: int) -> tuple[str, int] | None:
    try:
        return _POLICY_NAMES.get(os.sched_getscheduler(tid), "other"), os.sched_getparam(tid).sched_priority
    except OSError:   # the thread ended meanwhile
        return None


def _status_kb(path: str, key: str) -> int | None:
    try:
        with open(path, encoding="ascii") as status:
            for line in status:
                if line.startswith(key):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _locked_kb() -> int:
    """The pages pinned in memory (``Locked`` of smaps_rollup), else the locked address space."""
    pinned = _status_kb("/proc/self/smaps_rollup", "Locked:")
    return pinned if pinned is not None else (_status_kb("/proc/self/status", "VmLck:") or 0)


def observe(loop_thread: int | None = None) -> dict:
    """What this process actually has, read back from the kernel.

    Parameters
    ----------
    loop_thread : int, optional
        Native id of the loop thread (default: the calling thread).

    Returns
    -------
    dict
        ``policy``, ``priority`` and ``cpus`` of the loop thread; ``threads``: how many of the
        process's threads run under each ``"POLICY PRIORITY"``; ``memory_locked_kb``: the
        pages pinned in memory (what locking costs the machine); ``locked_address_space_kb``
        (``VmLck``: every mapping marked locked, reserved or not); ``gc_enabled``.
    """
    tid = threading.get_native_id() if loop_thread is None else loop_thread
    policy, priority = _scheduling(tid) or ("unknown", 0)
    counts: dict[str, int] = {}
    for other in _thread_ids():
        got = _scheduling(other)
        if got is not None:
            key = f"{got[0]} {got[1]}"
            counts[key] = counts.get(key, 0) + 1
    try:
        cpus = sorted(os.sched_getaffinity(tid))
    except OSError:
        cpus = []
    return {"policy": policy, "priority": priority, "cpus": cpus, "threads": counts,
            "memory_locked_kb": _locked_kb(), "locked_address_space_kb": _status_kb("/proc/self/status", "VmLck:") or 0,
            "gc_enabled": gc.isenabled()}


_warned = False
_warn_lock = threading.Lock()


def _warn_once(who: str, wanted: str, got: str, reasons: Sequence[str]) -> bool:
    """Log the missing privilege once per process; True if this call logged it."""
    global _warned
    with _warn_lock:
        if _warned:
            return False
        _warned = True
    log.warning("%s: real-time privileges not granted: wanted %s, got %s (%s); running without them. "
                "To have them, %s.", who, wanted, got, "; ".join(reasons), _HOW_TO_GRANT)
    return True


class _SavedScheduling:
    """Each thread's scheduling and affinity before the first holder changed them, process-wide.

    Holders overlap (two real-time runs in threads of one process, a run beside an in-process
    service): each one's "before" would be another's "during", and the last to give back would
    leave the threads at SCHED_FIFO. So the first change of a thread is saved here, and the
    threads get it back when the last holder gives back.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        self.policies: dict[int, tuple[int, int]] = {}
        self.affinities: dict[int, set[int]] = {}
        self.locked = False

    def enter(self) -> None:
        with self._lock:
            self._holders += 1

    def save_policy(self, tid: int) -> None:
        with self._lock:
            if tid not in self.policies:
                self.policies[tid] = os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority

    def save_affinity(self, tid: int) -> None:
        with self._lock:
            if tid not in self.affinities:
                self.affinities[tid] = os.sched_getaffinity(tid)

    def leave(self) -> None:
        """One holder fewer; the last one puts every saved thread back and unlocks memory."""
        with self._lock:
            self._holders -= 1
            if self._holders > 0:
                return
            for tid, (policy, priority) in self.policies.items():
                try:
                    os.sched_setscheduler(tid, policy, os.sched_param(priority))
                except OSError:
                    pass   # the thread ended
            for tid, cpus in self.affinities.items():
                try:
                    os.sched_setaffinity(tid, cpus)
                except OSError:
                    pass
            self.policies.clear()
            self.affinities.clear()
            if self.locked:
                _c_library().munlockall()
                self.locked = False


_SAVED = _SavedScheduling()


@dataclass
class RealtimePrivileges:
    """Apply :class:`RealtimeSettings` to this process for the duration of a loop.

    Use as a context manager around the loop, *after* the Zenoh session and the link are open
    (their threads exist then): ``with RealtimePrivileges(settings, who="wmr-cosim") as rt:``.
    On exit the threads it changed get their old policy back, memory is unlocked and the
    garbage collector is released.

    Parameters
    ----------
    settings : RealtimeSettings
        What to ask for.
    who : str, default "wmr-cosim"
        Program name at the start of the warning.
    hold_gc : bool, default True
        Keep the garbage collector out of the loop (:data:`GC_HOLD`).
    restore : bool, default True
        Give the threads their old scheduling back on exit, once no other holder in the
        process holds its privileges (False: keep them until the process ends).
    helper_pids : sequence of int, default ()
        Processes the loop depends on (the CSV writer): SCHED_FIFO one level below the loop,
        so normal load cannot starve them and they never preempt the loop.

    Attributes
    ----------
    problems : list of str
        What could not be had, each with its reason (empty when everything was granted).
    """

    settings: RealtimeSettings
    who: str = "wmr-cosim"
    hold_gc: bool = True
    restore: bool = True
    helper_pids: Sequence[int] = ()
    problems: list[str] = field(default_factory=list)
    warned: bool = False
    _previous: set[int] = field(default_factory=set, repr=False)            # threads given SCHED_FIFO here
    _previous_affinity: set[int] = field(default_factory=set, repr=False)   # threads pinned here
    _entered: bool = False
    _locked: bool = False
    _gc_held: bool = False
    _loop_thread: int = 0

    def __enter__(self) -> "RealtimePrivileges":
        self.apply()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()

    def apply(self) -> "RealtimePrivileges":
        """Apply the settings to every thread of the process now (again: to the new ones)."""
        settings = self.settings
        self._loop_thread = self._loop_thread or threading.get_native_id()
        if not self._entered:
            _SAVED.enter()
            self._entered = True
        if self.hold_gc and not self._gc_held:
            GC_HOLD.acquire()
            self._gc_held = True
        tids = _thread_ids()
        if settings.cpus:
            self._set_affinity(tids, settings.cpus)
        if settings.enabled:
            self._set_fifo(tids, settings.priority)
            if self.helper_pids and not self.problems:
                self._set_fifo(self.helper_pids, max(1, settings.priority - 1))
            if settings.lock_memory and not self._locked:
                self._lock_memory()
        if self.problems and not self.warned:
            got = observe(self._loop_thread)
            memory = ", memory not locked" if settings.enabled and settings.lock_memory and not self._locked else ""
            self.warned = _warn_once(self.who, self._wanted(), f"{got['policy']} priority {got['priority']}{memory}",
                                     self.problems)
        return self

    def _wanted(self) -> str:
        s = self.settings
        parts = [f"SCHED_FIFO priority {s.priority} for the loop and its message threads"] if s.enabled else []
        if s.lock_memory and s.enabled:
            parts.append("locked memory (mlockall)")
        if s.cpus:
            parts.append(f"CPUs {format_cpu_list(s.cpus)}")
        return ", ".join(parts)

    def _set_fifo(self, tids: Sequence[int], priority: int) -> None:
        param = os.sched_param(priority)
        for tid in tids:
            if tid in self._previous:
                continue
            try:
                _SAVED.save_policy(tid)
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except PermissionError as exc:
                limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
                self._problem(f"SCHED_FIFO {priority}: {exc.strerror} (rtprio limit "
                              f"{'unlimited' if limit == resource.RLIM_INFINITY else limit}, no CAP_SYS_NICE)")
                return   # the same answer for every other thread
            except ProcessLookupError:
                continue   # the thread ended meanwhile
            self._previous.add(tid)

    def _set_affinity(self, tids: Sequence[int], cpus: tuple[int, ...]) -> None:
        for tid in tids:
            if tid in self._previous_affinity:
                continue
            try:
                _SAVED.save_affinity(tid)
                os.sched_setaffinity(tid, cpus)
            except ProcessLookupError:
                continue
            except OSError as exc:   # EINVAL: none of the CPUs is usable here
                self._problem(f"CPUs {format_cpu_list(cpus)}: {exc.strerror} (this process may use "
                              f"{format_cpu_list(os.sched_getaffinity(0))})")
                return
            self._previous_affinity.add(tid)

    def _lock_memory(self) -> None:
        libc = _c_library()
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
            self._locked = _SAVED.locked = True
            return
        errno = ctypes.get_errno()
        if errno == 22 and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:   # EINVAL: a kernel before 4.4
            self._locked = _SAVED.locked = True
            return
        errno = ctypes.get_errno()
        limit = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
        shown = "unlimited" if limit == resource.RLIM_INFINITY else f"{limit // 1024} KiB"
        self._problem(f"mlockall: {os.strerror(errno)} (memlock limit {shown}, no CAP_IPC_LOCK)")

    def _problem(self, text: str) -> None:
        if text not in self.problems:
            self.problems.append(text)

    def report(self) -> dict:
        """What was asked for, what the kernel says this process has, and what was refused."""
        helpers = {str(pid): "{} {}".format(*(_scheduling(pid) or ("gone", 0))) for pid in self.helper_pids}
        return {"requested": self.settings.as_dict(), **observe(self._loop_thread or None),
                "memory_locked": self._locked, "helpers": helpers, "problems": list(self.problems)}

    @property
    def memory_locked(self) -> bool:
        """True while this object holds ``mlockall``."""
        return self._locked

    def release(self) -> None:
        """Undo :meth:`apply`: old scheduling and affinity, memory unlocked, the collector back.

        While another holder in this process still holds its privileges, the threads keep them
        until that one gives back too (:class:`_SavedScheduling`).
        """
        if self.restore and self._entered:
            self._entered = False
            self._previous.clear()
            self._previous_affinity.clear()
            self._locked = False
            _SAVED.leave()
        if self._gc_held:
            GC_HOLD.release()
            self._gc_held = False


def realtime_request_line(settings: RealtimeSettings) -> str:
    """What a real-time run asks for and how to change it, for the first line it prints."""
    if settings.enabled:
        return (f"asking for {settings.describe()} (realtime.priority {settings.priority}, default "
                f"{DEFAULT_PRIORITY}; --rt-priority 0 for the normal scheduler)")
    return f"{settings.describe()} (realtime.priority 0; --rt-priority N for SCHED_FIFO)"


def add_realtime_arguments(parser, *, lock_memory_option: bool = True,
                           default_help: str = "0: normal priority, the default") -> None:
    """Add ``--rt-priority [N]`` (bare: 50), ``--cpu LIST`` and, optionally, ``--no-lock-memory``.

    The defaults are None (not given), so a caller can tell them from a scenario's values;
    ``default_help`` says what not giving ``--rt-priority`` means for this command.
    """
    from .argtypes import cpu_list, int_in_range

    group = parser.add_argument_group("real-time privileges (docs/realtime.md)")
    group.add_argument("--rt-priority", type=int_in_range(0, MAX_PRIORITY), nargs="?", const=DEFAULT_PRIORITY, default=None,
                       metavar="N", help=f"SCHED_FIFO priority 1-{MAX_PRIORITY} for the real-time loop and the "
                                         f"threads carrying its messages (bare: {DEFAULT_PRIORITY}; {default_help}); "
                                         "needs root, CAP_SYS_NICE or an rtprio limit")
    group.add_argument("--cpu", type=cpu_list, default=None, metavar="LIST",
                       help="run every thread on these CPUs, e.g. 1 or 0-1 (taskset -c syntax)")
    if lock_memory_option:
        group.add_argument("--no-lock-memory", dest="lock_memory", action="store_false", default=None,
                           help="do not mlockall with --rt-priority")


def settings_from_args(args, *, default_priority: int = 0) -> RealtimeSettings:
    """Settings from :func:`add_realtime_arguments` options (unset ones take the defaults).

    ``default_priority`` is the priority when ``--rt-priority`` is not given (0: the normal scheduler).
    """
    lock = getattr(args, "lock_memory", None)
    priority = default_priority if args.rt_priority is None else args.rt_priority
    return RealtimeSettings(priority=priority, cpus=args.cpu or (), lock_memory=True if lock is None else lock)


def service_arguments(settings: RealtimeSettings) -> list[str]:
    """The ``wmr-controller`` options that give a service the same settings (for an embedded one)."""
    argv = ["--rt-priority", str(settings.priority)]   # 0 too: wmr-controller's own default is 50
    if settings.priority and not settings.lock_memory:
        argv.append("--no-lock-memory")
    if settings.cpus:
        argv += ["--cpu", format_cpu_list(settings.cpus)]
    return argv
