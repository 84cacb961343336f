"""``teleop start`` (what scripts/start_all.sh runs, minus the bootstrap).

Success, one process failing (killed), SIGINT, and ``--except`` (a process started by
hand).  Lock-step, shortened runs; only the success run makes the rerun recording (the
others pass ``--no-rerun``: they do not look at it); no assertion on wall-clock time.  ``teleop start`` is
started in its own session; every process it (or the test) started is killed by process
group in a finally, whatever happened.
"""
from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common import config
from common.nodes import NAMES
from common.record import read_table, to_arrays
from common.transport import mesh_endpoints
from harness import report
from harness.sim import run_reference
from conftest import PAPER, ROOT, sigint_default

TICKS = 400             # start's handling of its processes is checked, not the run's length
LONG = 100_000          # a run far longer than the test: it is stopped mid-run
TIMEOUT_S = 120         # generous: only there so that a broken run cannot hang the suite


def _run_id(tag):
    return f"tst{tag}{uuid.uuid4().hex[:8]}"


# --------------------------------------------------------------------------- /proc helpers

def _stat(pid):
    """(state, ppid) of a process, or None if it does not exist."""
    try:
        s = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    f = s[s.rfind(")") + 2:].split()
    return f[0], int(f[1])


def _cmdline(pid) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _children(pid) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(d)
            if st and st[1] == pid:
                out.append(int(d))
    return out


def _alive(pid, run_id) -> bool:
    """A live (non-zombie) process of this run (the run id is unique to the test, so a
    recycled pid cannot be mistaken for one of ours)."""
    st = _stat(pid)
    return bool(st) and st[0] != "Z" and run_id in _cmdline(pid)


def _run_processes(run_id) -> list[int]:
    """Every live process whose command line holds this test's (unique) run id."""
    return [int(d) for d in os.listdir("/proc") if d.isdigit() and _alive(int(d), run_id)]


def _killpg(pid):
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Start:
    """One ``teleop start`` process and everything it started."""

    def __init__(self, out: Path, run_id: str, *args):
        self.out, self.run_id = out, run_id
        out.mkdir(parents=True, exist_ok=True)
        self.stdout_f = open(out / "start.stdout", "wb")
        self.stderr_f = open(out / "start.stderr", "wb")
        self.seen: set[int] = set()
        self.extra: list[subprocess.Popen] = []
        cmd = [sys.executable, "-m", "harness.cli", "start", "--mode", "lockstep", "--run-id", run_id,
               "--out", str(out), "--no-figures", *args]
        self.p = subprocess.Popen(cmd, cwd=ROOT, stdout=self.stdout_f, stderr=self.stderr_f,
                                  stdin=subprocess.DEVNULL, start_new_session=True,
                                  preexec_fn=sigint_default)

    def children(self) -> dict[str, int]:
        """{name: pid} of the emulator processes the start process runs now."""
        out = {}
        for c in _children(self.p.pid):
            self.seen.add(c)
            cl = _cmdline(c)
            for n in NAMES:
                if f"-m {n}_proc" in cl:
                    out[n] = c
        return out

    def stdout(self) -> str:
        return (self.out / "start.stdout").read_text(errors="replace")

    def stderr(self) -> str:
        return (self.out / "start.stderr").read_text(errors="replace")

    def logs(self) -> str:
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')}" for f in sorted(self.out.glob("*.log")))

    def wait(self, timeout=TIMEOUT_S) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"teleop start still running after {timeout} s\nstdout:\n{self.stdout()}\n"
                        f"stderr:\n{self.stderr()}\n{self.logs()}")

    def wait_running(self, rows=500):
        """Wait until the run is under way (the plant has recorded ``rows`` ticks)."""
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            self.children()
            try:
                if read_table(self.out / "record_plant.arrows")[0].num_rows >= rows:
                    return
            except (OSError, ValueError):
                pass
            assert self.p.poll() is None, f"start exited {self.p.returncode}:\n{self.stderr()}\n{self.logs()}"
            assert time.monotonic() < deadline, f"the run did not start:\n{self.logs()}"
            time.sleep(0.1)

    def close(self):
        if self.p.poll() is None:
            self.children()
        _killpg(self.p.pid)
        for p in self.extra:
            _killpg(p.pid)
        for c in self.seen:
            _killpg(c)     # each child is its own session (and process group) leader
        for pid in _run_processes(self.run_id):   # orphans of a start that died first
            _killpg(pid)
        for p in [self.p, *self.extra]:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                pass
        self.stdout_f.close()
        self.stderr_f.close()
        for ep in mesh_endpoints(None, self.run_id, NAMES).values():
            path = ep.split("/", 1)[1]
            for f in (path, path + ".lock"):      # left by a killed process
                try:
                    os.unlink(f)
                except OSError:
                    pass


@pytest.fixture
def start(tmp_path):
    made = []

    def make(*args, run_id=None, out=None):
        s = Start(out or tmp_path / "run", run_id or _run_id("s"), *args)
        made.append(s)
        return s
    try:
        yield make
    finally:
        for s in made:
            s.close()


def _assert_no_children_left(s: Start, pids=()):
    pids = set(pids) | s.seen
    for n in NAMES:
        f = s.out / f"meta_{n}.json"
        if f.exists():
            pids.add(json.loads(f.read_text())["pid"])
    deadline = time.monotonic() + 30
    while any(_alive(p, s.run_id) for p in pids) or _run_processes(s.run_id):
        if time.monotonic() > deadline:
            left = sorted(p for p in pids | set(_run_processes(s.run_id)) if _alive(p, s.run_id))
            pytest.fail(f"processes left after teleop start exited: "
                        + "; ".join(f"{p}: {_cmdline(p)}" for p in left))
        time.sleep(0.1)


_REF: dict = {}


def _reference(tmp_path_factory, ticks=TICKS):
    if ticks not in _REF:
        sc = config.with_ticks(config.load(PAPER), ticks)
        out = tmp_path_factory.mktemp("ref")
        run_reference(sc, out, progress=False, ticks=ticks)
        _REF[ticks] = (out, report.report(out, figs=False))
    return _REF[ticks]


def _compare(a, b):
    return subprocess.run([sys.executable, "-m", "harness.cli", "compare", str(a), str(b), "--atol", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)


# --------------------------------------------------------------------------- tests

def test_start_lockstep_success(start, tmp_path_factory):
    ref, ref_metrics = _reference(tmp_path_factory)
    s = start("--ticks", str(TICKS), "--tick-account")
    rc = s.wait()
    assert rc == 0, f"start exited {rc}\nstdout:\n{s.stdout()}\nstderr:\n{s.stderr()}\n{s.logs()}"
    d = s.out
    for n in NAMES:
        assert (d / f"{n}.log").is_file()
        assert f"{n}: done" in (d / f"{n}.log").read_text()
        # --tick-account reaches every process: finite CPU figures, an account in the summary
        t = to_arrays(read_table(d / f"timing_{n}.arrows")[0])
        assert np.all(np.isfinite(t["cpu_us"])) and np.all(t["cpu_us"] >= 0), n
        acct = json.loads((d / f"meta_{n}.json").read_text())["timing"]["tick_account_us"]
        assert acct["cpu"]["p50"] > 0 and "overruns_host" not in acct      # lock-step: no overruns
    merged, complete = read_table(d / "record.arrows")
    assert complete and list(to_arrays(merged)["tick"]) == list(range(TICKS))
    m = json.loads((d / "metrics.json").read_text())
    assert m["mode"] == "lockstep"
    assert set(m["timing"]) == set(NAMES)
    for n in NAMES:
        assert {"lateness_us", "compute_us", "inputs"} <= set(m["timing"][n])
    missing = set(ref_metrics) - set(m)
    assert not missing, f"reference metrics keys missing from metrics.json: {sorted(missing)}"
    assert m["partial"] is False
    # the default (no --no-rerun): the processes' rerun files merged into one recording
    assert (d / "recording.rrd").stat().st_size > 0
    # started by `teleop start`, the lock-step run still equals the reference bit for bit
    r = _compare(ref, d)
    assert r.returncode == 0, r.stdout + r.stderr
    _assert_no_children_left(s)


def test_start_reports_the_killed_process_and_stops_the_others(start):
    s = start("--ticks", str(LONG), "--no-rerun")
    s.wait_running()
    kids = s.children()
    assert set(kids) == set(NAMES), kids
    os.kill(kids["slave"], signal.SIGKILL)
    rc = s.wait()
    err = s.stderr()
    assert rc != 0, f"start exited 0 although the slave was killed\n{err}"
    assert "process 'slave' failed" in err, err
    _assert_no_children_left(s, kids.values())
    # the others stopped on their own (they saw the slave go) or were stopped by start
    for n in ("plant", "master"):
        meta = json.loads((s.out / f"meta_{n}.json").read_text())
        assert meta["error"] and meta["last_tick"] < LONG
        assert read_table(s.out / f"record_{n}.arrows")[0].num_rows > 0


@pytest.fixture(scope="module")
def sigint_run(tmp_path_factory):
    """One ``teleop start`` interrupted with SIGINT mid-run (shared by two tests)."""
    out = tmp_path_factory.mktemp("sigint")
    s = Start(out / "run", _run_id("int"), "--ticks", str(LONG), "--no-rerun")
    try:
        s.wait_running()
        kids = s.children()
        assert set(kids) == set(NAMES), kids
        os.kill(s.p.pid, signal.SIGINT)
        rc = s.wait()
        yield s, rc, kids
    finally:
        s.close()


def test_start_sigint_stops_children_and_keeps_records(sigint_run):
    s, rc, kids = sigint_run
    assert rc != 0, s.stdout()
    assert "interrupted" in s.stdout()
    _assert_no_children_left(s, kids.values())
    for n in NAMES:
        table, complete = read_table(s.out / f"record_{n}.arrows")
        assert complete and table.num_rows > 0, n
        assert list(to_arrays(table)["tick"]) == list(range(table.num_rows))
        meta = json.loads((s.out / f"meta_{n}.json").read_text())
        assert meta["pid"] == kids[n]
        assert "interrupted" in meta["error"]
    merged, complete = read_table(s.out / "record.arrows")
    assert complete and merged.num_rows > 0
    m = json.loads((s.out / "metrics.json").read_text())
    assert m["partial"] is True


def test_start_sigint_exit_status_is_130(sigint_run):
    s, rc, _ = sigint_run
    assert rc == 130, f"exit {rc}\nstderr:\n{s.stderr()}"
    assert "failed" not in s.stderr()


def test_start_except_slave_prints_its_command(start, tmp_path_factory):
    ref, _ = _reference(tmp_path_factory)
    rid = _run_id("exc")
    s = start("--ticks", str(TICKS), "--except", "slave", "--no-rerun", run_id=rid)
    deadline = time.monotonic() + TIMEOUT_S
    cmd = None
    while cmd is None:
        lines = s.stdout().splitlines()
        for i, line in enumerate(lines[:-1]):
            if line.startswith("not starting slave"):
                cmd = lines[i + 1].strip()
        assert s.p.poll() is None, f"start exited {s.p.returncode}:\n{s.stderr()}"
        assert time.monotonic() < deadline, s.stdout()
        if cmd is None:
            time.sleep(0.1)
    argv = shlex.split(cmd)
    assert argv[:3] == [sys.executable, "-m", "slave_proc"], argv
    for flag, val in (("--run-id", rid), ("--out", str(s.out)), ("--mode", "lockstep"),
                      ("--ticks", str(TICKS))):
        assert argv[argv.index(flag) + 1] == val, (flag, argv)
    assert set(s.children()) == {"plant", "master"}
    with open(s.out / "slave.by-hand.log", "wb") as log:
        slave = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
        s.extra.append(slave)
        try:
            src = slave.wait(TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail("the slave started by hand did not finish:\n" + s.logs())
    assert src == 0, (s.out / "slave.by-hand.log").read_text()
    rc = s.wait()
    assert rc == 0, f"start exited {rc}\nstdout:\n{s.stdout()}\nstderr:\n{s.stderr()}\n{s.logs()}"
    assert (s.out / "metrics.json").is_file()
    r = _compare(ref, s.out)
    assert r.returncode == 0, r.stdout + r.stderr
    _assert_no_children_left(s, [slave.pid])
    # without --tick-account (the default): NaN columns and no account
    assert json.loads((s.out / "meta_plant.json").read_text())["timing"]["tick_account_us"] is None


# --------------------------------------------------------------------------- survivors' wait
class _Proc:
    def __init__(self, rc=None):
        self.rc = rc

    def poll(self):
        return self.rc


def test_survivors_that_stopped_ticking_get_the_wrapup_bound_not_the_grace_bound(tmp_path, monkeypatch):
    """A survivor whose loop is over (its ``stopped`` control message) but whose wrap-up
    (records, summary) is still running is not stopped at the end of the grace wait; one
    that never said so is.  Time is the test's: ``time.monotonic`` is replaced."""
    from harness import startall
    now = [1000.0]
    monkeypatch.setattr(startall.time, "monotonic", lambda: now[0])
    procs = {"slave": _Proc(-9), "plant": _Proc(), "master": _Proc()}
    s = startall._Survivors(tmp_path, 2.0, time.time())
    assert not s.expired(procs, ("slave", -9))
    now[0] += 2.5                       # past the grace wait, nobody said it stopped
    assert s.expired(procs, ("slave", -9))
    s = startall._Survivors(tmp_path, 2.0, time.time())
    assert not s.expired(procs, ("slave", -9))
    s.stopped |= {"plant", "master"}    # both loops over: a change, the wait restarts
    now[0] += 2.5
    assert not s.expired(procs, ("slave", -9))
    now[0] += 2.5 + startall.SURVIVOR_WRAPUP_S - 1.0
    assert not s.expired(procs, ("slave", -9))
    now[0] += 2.0
    assert s.expired(procs, ("slave", -9))


def test_survivors_that_still_advance_get_more_time(tmp_path, monkeypatch):
    """Lock-step on a loaded host: a survivor still ticking towards its safe state (its
    status shows a later tick) is given the wait again; one whose tick stands still, or
    that repeats a tick, is stopped when the wait is over."""
    from harness import startall
    now = [1000.0]
    monkeypatch.setattr(startall.time, "monotonic", lambda: now[0])
    procs = {"master": _Proc(-9), "plant": _Proc(), "slave": _Proc()}
    s = startall._Survivors(tmp_path, 2.0, time.time())
    s.progress("plant", 800)
    s.progress("slave", 800)
    assert not s.expired(procs, ("master", -9))
    for tick in (830, 860, 890):          # ~30 ticks per 1.5 s: slower than real time
        now[0] += 1.5
        s.progress("plant", tick)
        assert not s.expired(procs, ("master", -9))
    now[0] += 1.5
    s.progress("plant", 890)              # the same tick again: no progress
    s.progress("slave", 799)              # an older one: none either
    assert not s.expired(procs, ("master", -9))      # 1.5 s into the 2 s wait
    now[0] += 1.0
    assert s.expired(procs, ("master", -9))


def test_run_summary_survives_a_record_part_that_is_not_written_yet(tmp_path, capsys, monkeypatch):
    """A run stopped before a record writer wrote its stream header (SIGTERM at start-up):
    run.json is still written, no merged record is made, and the reason is printed - no
    traceback (seen in the netns SIGTERM test on a loaded machine)."""
    from harness import startall
    monkeypatch.setattr(startall.time, "sleep", lambda s: None)
    clock = iter(range(0, 10_000))
    monkeypatch.setattr(startall.time, "monotonic", lambda: float(next(clock)))
    for n in NAMES:
        (tmp_path / f"record_{n}.arrows").write_bytes(b"")
    startall.write_run_summary(tmp_path, "realtime", started=list(NAMES), interrupted=True)
    assert json.loads((tmp_path / "run.json").read_text())["interrupted"] is True
    assert not (tmp_path / "record.arrows").exists()
    assert "no merged record" in capsys.readouterr().err
