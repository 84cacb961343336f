"""Keeping the virtual CPUs awake during a real-time run (``--keep-awake``).

On a virtual machine whose kernel has no polling idle driver (``cpuidle`` driver ``none``:
an idle vCPU executes HLT and leaves the physical CPU to the hypervisor), a 1 kHz process
that sleeps between ticks finds its vCPU halted at every wake-up: the timer interrupt must
first get the vCPU scheduled again, and on a shared host that is where the long and the
frequent lateness comes from (docs/bench.md, *Keeping the vCPUs awake*).  The usual cure on
bare metal (``/dev/cpu_dma_latency``, ``idle=poll``) does nothing here or needs a reboot.

What this module does instead: one *idle spinner* process per CPU, pinned to it, running
under ``SCHED_IDLE`` (the kernel runs it only when nothing else on that CPU wants to run,
and every other thread preempts it at once), so the vCPU never halts while the run lasts.
The price is plain: every CPU is 100 % busy for the run's duration (the hypervisor bills
it), the spinners give way instantly to anything else.  Each spinner ends by itself: when
its parent dies (``PR_SET_PDEATHSIG``, checked again every 0.1 s) and after ``seconds``.

``python -m harness.awake --cpu N --seconds S`` is the spinner; :class:`KeepAwake` starts
and stops them (by process group).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

MODES = ("auto", "on", "off")


def idle_driver() -> str:
    """The kernel's cpuidle driver (``none`` when there is none), or ``?``."""
    try:
        return Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip() or "none"
    except OSError:
        return "none" if not Path("/sys/devices/system/cpu/cpuidle").exists() else "?"


def on_hypervisor() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " hypervisor" in line
    except OSError:
        pass
    return False


def decide(mode: str) -> tuple[bool, str]:
    """Whether to keep the CPUs awake for ``mode`` (auto|on|off), and why (one line)."""
    if mode not in MODES:
        raise ValueError(f"keep_awake must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "off":
        return False, "off (--keep-awake off)"
    if mode == "on":
        return True, "on (--keep-awake on)"
    drv = idle_driver()
    if on_hypervisor() and drv in ("none", "?"):
        return True, (f"on: a virtual machine whose idle CPUs halt (cpuidle driver {drv}); "
                      "--keep-awake off to leave them idle")
    return False, (f"off: {'a virtual machine' if on_hypervisor() else 'bare metal'}, cpuidle driver "
                   f"{drv}; --keep-awake on to force it")


def cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


class KeepAwake:
    """One idle spinner per CPU of this process's affinity, for at most ``seconds``."""

    def __init__(self, seconds: float, cpu_list=None):
        self.procs: list[subprocess.Popen] = []
        self.errors: list[str] = []
        root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        for c in (cpus() if cpu_list is None else cpu_list):
            try:
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "harness.awake", "--cpu", str(c), "--seconds", f"{seconds:.1f}"],
                    cwd=root, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE, start_new_session=True))
            except OSError as e:
                self.errors.append(f"cpu {c}: {e}")

    @property
    def pids(self):
        return [p.pid for p in self.procs]

    def stop(self):
        from common.procutil import stop_groups
        stop_groups(self.procs, signal.SIGKILL, 5.0)
        for p in self.procs:
            if p.stderr is not None:
                err = p.stderr.read().decode(errors="replace").strip()
                p.stderr.close()
                if err:
                    self.errors.append(err[-300:])

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def _die_with_parent():
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)        # PR_SET_PDEATHSIG
    except Exception:
        pass                                               # the getppid check below remains


def spin(cpu: int, seconds: float) -> int:
    parent = os.getppid()
    _die_with_parent()
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        print(f"keep-awake: cannot pin to CPU {cpu}: {e}", file=sys.stderr)
        return 2
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError) as e:
        # without SCHED_IDLE a spinner would compete with the run: refuse to spin
        print(f"keep-awake: SCHED_IDLE refused on CPU {cpu}: {e}", file=sys.stderr)
        return 2
    end = time.monotonic() + seconds
    now = time.monotonic
    while True:
        for _ in range(20000):            # ~1 ms of work between the checks
            pass
        t = now()
        if t >= end or os.getppid() != parent:
            return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m harness.awake",
                                description="one SCHED_IDLE spinner pinned to one CPU (see module doc)")
    p.add_argument("--cpu", type=int, required=True)
    p.add_argument("--seconds", type=float, required=True)
    a = p.parse_args(argv)
    return spin(a.cpu, a.seconds)


if __name__ == "__main__":
    raise SystemExit(main())
