"""The --rt policy: SCHED_FIFO at the role's priority and mlockall where permitted; one
warning and the default policy where not (auto); a start-up failure (require).  Each case
runs in a child process (never make the test runner itself real-time); the unprivileged
cases run as the `nobody` user through setpriv (skipped without root or setpriv)."""
from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

CODE = ("import json, os, sys; from common import rtclock\n"
        "try:\n"
        "    r = rtclock.apply_rt(sys.argv[1], 'slave')\n"
        "    r['policy'] = rtclock.describe_scheduling()['policy']\n"
        "    r['perm'] = rtclock.rt_permission()[0]\n"
        "    print(json.dumps(r))\n"
        "except rtclock.RtError as e:\n"
        "    print(json.dumps({'error': str(e)}))\n")


# run a command as the nobody user, without capabilities
NOBODY = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all"]


def _run(mode, as_nobody=False):
    cmd = [sys.executable, "-c", CODE, mode]
    if as_nobody:
        cmd = NOBODY + cmd
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


root_only = pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"),
                               reason="needs root and setpriv to run a case with and without privileges")


@functools.lru_cache(maxsize=1)
def _nobody_probe() -> str | None:
    """Why the `nobody` user cannot run this checkout's Python (None when it can): a checkout
    under a directory private to root (e.g. one `mktemp -d` made) is out of its reach."""
    r = subprocess.run(NOBODY + [sys.executable, "-c", "import common.rtclock"], cwd="/", capture_output=True,
                       text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if r.returncode == 0:
        return None
    last = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
    return (f"the nobody user cannot run this checkout ({ROOT}) with {sys.executable}: {last} "
            f"(is a parent directory private to root?)")


@pytest.fixture
def nobody():
    why = _nobody_probe()
    if why:
        pytest.skip(why)


@root_only
def test_auto_as_root_is_fifo_at_the_role_priority_with_mlockall():
    r = _run("auto")
    assert r["perm"] and r["policy"] == "SCHED_FIFO" and r["sched_fifo"] == 51
    assert r["mlockall"] is True and r["warning"] is None


def test_off_leaves_the_default_policy():
    r = _run("off")
    assert r["policy"] == "SCHED_OTHER" and r["sched_fifo"] is None and r["warning"] is None


@root_only
def test_auto_without_privilege_warns_once_and_carries_on(nobody):
    r = _run("auto", as_nobody=True)
    assert r["perm"] is False and r["policy"] == "SCHED_OTHER" and r["sched_fifo"] is None
    assert "real-time scheduling unavailable" in r["warning"] and "RLIMIT_RTPRIO 0" in r["warning"]


@root_only
def test_require_without_privilege_fails_at_start_up(nobody):
    r = _run("require", as_nobody=True)
    assert "--rt require" in r["error"] and "not permitted" in r["error"]


@root_only
def test_process_cli_require_exits_2_naming_the_cause(nobody):
    import tempfile
    tmp = Path(tempfile.mkdtemp(prefix="teleop-rt-"))     # pytest's tmp is root-only
    os.chmod(tmp, 0o777)
    out = tmp / "run"
    try:
        _require_in(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _require_in(tmp_path, out):
    r = subprocess.run(NOBODY + [sys.executable, "-m", "slave_proc", "--run-id", "rtreq", "--out", str(out),
                        "--mode", "realtime", "--rt", "require", "--join-timeout", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT), "HOME": str(tmp_path)})
    assert r.returncode == 2, r.stderr
    assert "slave: error: slave: --rt require" in r.stderr
