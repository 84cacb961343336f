"""harness.awake: the keep-awake spinners (their policy, their scheduling, that they end by
themselves) and ``teleop start --keep-awake`` (recorded in run.json, none left behind)."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness import awake
from conftest import ROOT


def test_decide_follows_the_mode_and_the_machine(monkeypatch):
    assert awake.decide("on")[0] is True
    assert awake.decide("off")[0] is False
    with pytest.raises(ValueError, match="keep_awake must be one of auto, on, off, got 'yes'"):
        awake.decide("yes")
    monkeypatch.setattr(awake, "on_hypervisor", lambda: True)
    monkeypatch.setattr(awake, "idle_driver", lambda: "none")
    on, why = awake.decide("auto")
    assert on and "cpuidle driver none" in why
    monkeypatch.setattr(awake, "idle_driver", lambda: "haltpoll")       # the guest polls itself
    assert awake.decide("auto")[0] is False
    monkeypatch.setattr(awake, "on_hypervisor", lambda: False)
    monkeypatch.setattr(awake, "idle_driver", lambda: "none")
    on, why = awake.decide("auto")
    assert not on and "bare metal" in why


def _sched(pid):
    return os.sched_getscheduler(pid), os.sched_getaffinity(pid)


def test_spinners_run_sched_idle_one_per_cpu_and_stop():
    ka = awake.KeepAwake(30.0)
    try:
        assert len(ka.procs) == len(awake.cpus()) and not ka.errors
        time.sleep(0.5)
        seen = sorted((_sched(p.pid)[0], tuple(_sched(p.pid)[1])) for p in ka.procs)
        assert seen == sorted((os.SCHED_IDLE, (c,)) for c in awake.cpus())
        assert all(p.poll() is None for p in ka.procs)
    finally:
        ka.stop()
    assert all(p.poll() is not None for p in ka.procs)


def test_a_spinner_ends_by_itself_after_its_time_and_when_its_parent_dies(tmp_path):
    t = subprocess.run([sys.executable, "-m", "harness.awake", "--cpu", str(awake.cpus()[0]),
                        "--seconds", "0.3"], cwd=ROOT, timeout=30)
    assert t.returncode == 0
    # a parent that starts a spinner for 60 s and is then killed: the spinner goes too
    code = ("import subprocess,sys,time;"
            f"p=subprocess.Popen([sys.executable,'-m','harness.awake','--cpu','{awake.cpus()[0]}','--seconds','60']);"
            "print(p.pid,flush=True);time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True, start_new_session=True)
    spinner = None
    try:
        spinner = int(parent.stdout.readline())
        time.sleep(0.5)
        assert Path(f"/proc/{spinner}").exists()
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        end = time.monotonic() + 20
        while time.monotonic() < end:
            try:
                state = Path(f"/proc/{spinner}/stat").read_text().split()[2]
            except OSError:
                break
            if state == "Z":          # reaped by init soon; it has ended
                break
            time.sleep(0.05)
        else:
            pytest.fail("the spinner outlived its parent by 20 s")
    finally:
        try:
            os.killpg(parent.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if spinner is not None:
            try:
                os.kill(spinner, signal.SIGKILL)
            except ProcessLookupError:
                pass
