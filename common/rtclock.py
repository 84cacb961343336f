"""Real-time helpers for the 1 kHz loops: absolute sleeps, timer slack, scheduling.

Everything here is Linux-first and degrades gracefully elsewhere:

* :func:`sleep_until_ns` sleeps to an *absolute* ``CLOCK_MONOTONIC`` deadline with
  ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` called through ctypes (the GIL is
  released during the call), retrying on ``EINTR`` so a signal never shortens a sleep.
  Without libc's ``clock_nanosleep`` it falls back to ``time.sleep`` on the remaining time.
  Deadlines come from :func:`monotonic_ns` (``time.monotonic_ns`` is ``CLOCK_MONOTONIC`` on
  Linux), so the two clocks agree.
* :class:`PeriodicTimer` computes tick ``k``'s deadline as ``epoch + k * period`` - never
  from the previous wake-up - so lateness does not accumulate into drift.  It never spins.
* :func:`set_timer_slack_ns`, :func:`set_sched_fifo`, :func:`set_cpu_affinity` and
  :func:`describe_scheduling` never raise: they report what was applied, or why not, so a
  process can record it in its run metadata and carry on.

Linux scoping to keep in mind (see also the workplace notes on 1 kHz loops, PLATFORM.md):

* Timer slack, scheduling policy and affinity are **per thread**; threads inherit them when
  they are created.  Call these before opening a Zenoh session if its I/O threads should
  inherit the setting, or pass ``all_threads=True`` to apply to every existing thread of the
  process.
* ``PR_SET_TIMERSLACK`` with 0 restores the thread's default slack (kernel semantics); the
  smallest real slack is 1 ns.  Slack is ignored for SCHED_FIFO/SCHED_RR threads.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import threading
import time
from typing import Iterable

__all__ = [
    "monotonic_ns",
    "sleep_until_ns",
    "have_clock_nanosleep",
    "set_timer_slack_ns",
    "get_timer_slack_ns",
    "set_sched_fifo",
    "set_cpu_affinity",
    "describe_scheduling",
    "PeriodicTimer",
]

monotonic_ns = time.monotonic_ns

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_NS_PER_S = 1_000_000_000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_libc():
    names = [ctypes.util.find_library("c"), "libc.so.6", None]
    for name in names:
        try:
            return ctypes.CDLL(name, use_errno=True)
        except OSError:
            continue
    return None


_libc = _load_libc()

_clock_nanosleep = None
if _libc is not None and hasattr(_libc, "clock_nanosleep"):
    _clock_nanosleep = _libc.clock_nanosleep
    _clock_nanosleep.argtypes = [
        ctypes.c_int,
        ctypes.c_int,
        ctypes.POINTER(_Timespec),
        ctypes.POINTER(_Timespec),
    ]
    _clock_nanosleep.restype = ctypes.c_int
    # the same function without argtypes, for the 1 kHz sleep: the arguments are already C
    # ints and a byref, and ctypes' conversion through argtypes costs ~1.3 us a call here
    _clock_nanosleep_raw = _libc["clock_nanosleep"]
    _clock_nanosleep_raw.restype = ctypes.c_int

_prctl = None
if _libc is not None and hasattr(_libc, "prctl"):
    _prctl = _libc.prctl
    _prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    _prctl.restype = ctypes.c_int


def have_clock_nanosleep() -> bool:
    """True when :func:`sleep_until_ns` uses ``clock_nanosleep`` (not the fallback)."""
    return _clock_nanosleep is not None


def _sleep_until_fallback(deadline_ns: int) -> None:
    while True:
        remaining = deadline_ns - time.monotonic_ns()
        if remaining <= 0:
            return
        time.sleep(remaining / _NS_PER_S)


def sleep_until_ns(deadline_ns: int) -> None:
    """Sleep until ``CLOCK_MONOTONIC`` reaches ``deadline_ns`` (absolute, ns).

    Returns immediately if the deadline has passed.  ``EINTR`` is retried with the same
    absolute deadline, so signals neither shorten the sleep nor add drift (Python signal
    handlers still run between retries).  On return ``monotonic_ns() >= deadline_ns``.
    """
    deadline_ns = int(deadline_ns)
    if _clock_nanosleep is None:
        _sleep_until_fallback(deadline_ns)
        return
    if deadline_ns < 0:
        return
    ts = _Timespec(*divmod(deadline_ns, _NS_PER_S))
    ref = ctypes.byref(ts)
    while True:
        rc = _clock_nanosleep_raw(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ref, None)
        if rc == 0:
            return
        if rc == errno.EINTR:
            continue
        # EINVAL and friends: should not happen with a valid timespec; do not lose the sleep.
        _sleep_until_fallback(deadline_ns)
        return


# --------------------------------------------------------------------------- timer slack


def get_timer_slack_ns() -> int | None:
    """The calling thread's timer slack in ns, or None if it cannot be read."""
    if _prctl is None:
        return None
    try:
        v = _prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    except Exception:  # pragma: no cover - defensive
        return None
    return v if v >= 0 else None


def _task_ids() -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def set_timer_slack_ns(ns: int, *, all_threads: bool = False) -> bool:
    """Set the timer slack (``prctl(PR_SET_TIMERSLACK)``); True on success.

    The setting applies to the calling thread and to threads it creates afterwards.  With
    ``all_threads=True`` it is also written to ``/proc/<tid>/timerslack_ns`` for
    every existing thread (needs Linux >= 4.6 and permission; any failure returns False).
    ``ns == 0`` restores the default slack (kernel semantics).
    """
    if _prctl is None:
        return False
    try:
        ns = int(ns)
        if ns < 0:
            return False
        if _prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
            return False
    except Exception:
        return False
    if not all_threads:
        return True
    ok = True
    for tid in _task_ids():
        try:
            with open(f"/proc/{tid}/timerslack_ns", "w") as f:
                f.write(str(ns))
        except OSError:
            ok = False
    return ok


# --------------------------------------------------------------------------- scheduling


def set_sched_fifo(prio: int, *, all_threads: bool = False) -> int | str:
    """Switch to SCHED_FIFO at ``prio``; returns the priority applied, or an error string.

    Applies to the calling thread (and threads created afterwards inherit it); with
    ``all_threads=True`` to every existing thread of the process.  Never raises.  Note: a
    SCHED_FIFO thread that never sleeps starves everything below it on its CPU.
    """
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return "error: SCHED_FIFO not supported on this platform"
    try:
        prio = int(prio)
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        if not lo <= prio <= hi:
            return f"error: SCHED_FIFO priority {prio} outside [{lo}, {hi}]"
        param = os.sched_param(prio)
        for tid in (_task_ids() if all_threads else [0]):
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        return os.sched_getparam(0).sched_priority
    except Exception as exc:  # PermissionError, ProcessLookupError (thread gone), ...
        return f"error: {type(exc).__name__}: {exc}"


def set_cpu_affinity(cpus: Iterable[int], *, all_threads: bool = False) -> list[int] | str:
    """Pin to ``cpus``; returns the affinity read back (sorted), or an error string.

    Same thread scoping as :func:`set_sched_fifo`.  Never raises.
    """
    if not hasattr(os, "sched_setaffinity"):
        return "error: sched_setaffinity not supported on this platform"
    try:
        wanted = {int(c) for c in cpus}
        if not wanted:
            return "error: empty CPU set"
        for tid in (_task_ids() if all_threads else [0]):
            os.sched_setaffinity(tid, wanted)
        return sorted(os.sched_getaffinity(0))
    except Exception as exc:
        return f"error: {type(exc).__name__}: {exc}"


_POLICY_NAMES = {
    getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, n)
}


def thread_census() -> dict:
    """{"<policy> <priority>": number of this process's threads} (never raises): what every
    thread runs at, e.g. the tick thread and Zenoh's runtime threads."""
    out: dict = {}
    for tid in _task_ids():
        try:
            pol = os.sched_getscheduler(tid)
            key = f"{_POLICY_NAMES.get(pol, str(pol))} {os.sched_getparam(tid).sched_priority}"
        except Exception:
            continue                      # a thread that ended meanwhile
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))


def describe_scheduling() -> dict:
    """The calling thread's real-time settings, for run metadata (never raises).

    Keys: ``pid``, ``tid``, ``policy`` (name), ``priority``, ``affinity`` (list of CPUs),
    ``timer_slack_ns``, ``clock_nanosleep`` (bool), ``cpu_count``.
    """
    info: dict = {"pid": os.getpid(), "clock_nanosleep": have_clock_nanosleep(),
                  "cpu_count": os.cpu_count()}
    try:
        info["tid"] = threading.get_native_id()
    except Exception:
        info["tid"] = None
    try:
        pol = os.sched_getscheduler(0)
        info["policy"] = _POLICY_NAMES.get(pol, str(pol))
        info["priority"] = os.sched_getparam(0).sched_priority
    except Exception as exc:
        info["policy"] = f"error: {exc}"
        info["priority"] = None
    try:
        info["affinity"] = sorted(os.sched_getaffinity(0))
    except Exception as exc:
        info["affinity"] = f"error: {exc}"
    info["timer_slack_ns"] = get_timer_slack_ns()
    return info


# --------------------------------------------------------------------------- periodic timer


class PeriodicTimer:
    """Absolute-deadline periodic timer: tick ``k`` is due at ``epoch + k * period``.

    ``wait(k)`` sleeps (never spins) until that deadline and returns how late the wake-up
    was, in ns (>= 0).  If the deadline has already passed it returns at once with the
    lateness, so an overrun shows up as a large value rather than as drift; use
    :meth:`next_tick` to skip missed ticks.
    """

    __slots__ = ("period_ns", "epoch_ns")

    def __init__(self, period_ns: int, start_epoch_ns: int | None = None):
        period_ns = int(period_ns)
        if period_ns <= 0:
            raise ValueError(f"period_ns must be positive, got {period_ns}")
        self.period_ns = period_ns
        self.epoch_ns = int(monotonic_ns() if start_epoch_ns is None else start_epoch_ns)

    def deadline_ns(self, k: int) -> int:
        """Absolute ``CLOCK_MONOTONIC`` deadline of tick ``k``."""
        return self.epoch_ns + k * self.period_ns

    def wait(self, k: int) -> int:
        """Sleep until tick ``k``'s deadline; return the wake-up lateness in ns (>= 0)."""
        deadline = self.epoch_ns + k * self.period_ns
        sleep_until_ns(deadline)
        late = monotonic_ns() - deadline
        return late if late > 0 else 0

    def next_tick(self, now_ns: int | None = None) -> int:
        """Index of the first tick whose deadline is at or after ``now_ns`` (default: now)."""
        now = monotonic_ns() if now_ns is None else int(now_ns)
        if now <= self.epoch_ns:
            return 0
        return -(-(now - self.epoch_ns) // self.period_ns)

    def __repr__(self) -> str:
        return f"PeriodicTimer(period_ns={self.period_ns}, start_epoch_ns={self.epoch_ns})"


# --------------------------------------------------------------------------- real-time policy

#: SCHED_FIFO priority of each process under ``--rt auto|require`` (docs/realtime.md).  The
#: plant is the physics and must integrate every tick, so it preempts the others; all three
#: sit at the level ros2_control uses by default (50), far below the kernel's own threads.
RT_PRIORITY = {"plant": 52, "slave": 51, "master": 50,
               # the CAN stand-in's relay (harness.canserver) carries the plant <-> slave
               # frames: above the nodes, as a bus is never behind a node's computation
               "can_server": 53}

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_CAP_SYS_NICE = 23


def rt_permission() -> tuple[bool, str]:
    """Whether this process may use SCHED_FIFO, and why (never raises).

    Permitted when the effective capabilities include CAP_SYS_NICE (root has it) or
    RLIMIT_RTPRIO is above 0; otherwise the reason names what is missing."""
    if not hasattr(os, "SCHED_FIFO"):
        return False, "SCHED_FIFO does not exist on this platform"
    cap = False
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    cap = bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except OSError:
        cap = os.geteuid() == 0
    if cap:
        return True, "CAP_SYS_NICE"
    try:
        import resource
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (ImportError, AttributeError, OSError):
        soft = 0
    if soft and soft != 0:
        return True, f"RLIMIT_RTPRIO {soft}"
    return False, (f"not permitted (uid {os.geteuid()}, no CAP_SYS_NICE, RLIMIT_RTPRIO 0; "
                   "grant it with e.g. `ulimit -r 99` via limits.conf or setcap cap_sys_nice)")


def lock_memory() -> bool | str:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault on the tick path after set-up.
    True, or an error string (never raises)."""
    if _libc is None or not hasattr(_libc, "mlockall"):
        return "error: mlockall not available"
    try:
        if _libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            e = ctypes.get_errno()
            return f"error: mlockall: {os.strerror(e)}"
        return True
    except Exception as exc:  # pragma: no cover - defensive
        return f"error: {exc}"


class RtError(RuntimeError):
    """``--rt require`` and real-time scheduling is not available."""


def apply_rt(mode: str, role: str, prio: int | None = None) -> dict:
    """Apply the real-time policy of one process before its threads are created.

    ``mode``: ``auto`` (SCHED_FIFO at ``RT_PRIORITY[role]`` and mlockall where permitted,
    otherwise one clear warning and the default policy), ``require`` (as auto, but raise
    :class:`RtError` when it cannot), ``off`` (default policy).  Threads created afterwards
    (Zenoh's runtimes, the watchdog) inherit the policy.  Returns what was applied, for the
    run metadata: ``{"rt": mode, "sched_fifo": prio or None, "mlockall": ..., "warning": ...}``.
    """
    if mode not in ("auto", "require", "off"):
        raise ValueError(f"--rt must be auto, require or off, got {mode!r}")
    out: dict = {"rt": mode, "sched_fifo": None, "mlockall": None, "warning": None}
    if mode == "off":
        return out
    ok, why = rt_permission()
    p = int(prio if prio is not None else RT_PRIORITY.get(role, 50))
    if ok:
        r = set_sched_fifo(p)
        if isinstance(r, int):
            out["sched_fifo"] = r
        else:
            ok, why = False, r
    if ok:
        # TELEOP_MLOCK=0: no mlockall, for A/B measurements only
        out["mlockall"] = lock_memory() if os.environ.get("TELEOP_MLOCK", "1") != "0" else "off (TELEOP_MLOCK=0)"
        if out["mlockall"] is not True and mode == "require":
            raise RtError(f"{role}: --rt require: {out['mlockall']}")
        return out
    msg = f"{role}: real-time scheduling unavailable ({why}); running with the default policy: expect more jitter"
    if mode == "require":
        raise RtError(f"{role}: --rt require: SCHED_FIFO {why}")
    out["warning"] = msg
    return out


def drop_rt() -> bool:
    """Back to SCHED_OTHER for every thread of the process (never raises): after the loop,
    so that a process's wrap-up work (summary, recordings) cannot starve peers still ticking."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    ok = True
    for tid in _task_ids():
        try:
            if os.sched_getscheduler(tid) in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            ok = False
    return ok


_stat_fd = None
_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def read_steal_ns() -> int:
    """Steal time of the whole machine since boot [ns]: time the hypervisor ran something
    else while a vCPU of this guest wanted to run (``/proc/stat``, first line, 8th value;
    USER_HZ resolution, 10 ms here).  0 where unavailable.  ~3 us a call."""
    global _stat_fd
    try:
        if _stat_fd is None:
            _stat_fd = os.open("/proc/stat", os.O_RDONLY)
        b = os.pread(_stat_fd, 256, 0)
        f = b[:b.index(b"\n")].split()
        return int(f[8]) * (1_000_000_000 // _CLK_TCK) if len(f) > 8 else 0
    except (OSError, ValueError):
        return 0
