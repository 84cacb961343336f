"""Three emulator processes (plant, slave, master) over Zenoh on loopback.

* lock-step runs equal the in-process reference run bit for bit (also with link delays);
* two runs with different run ids at the same time do not hear each other;
* a killed process ends its peers' runs with an error naming it, records stay readable;
* a process started later joins the run;
* a real-time run writes its timing summary.

No assertion on wall-clock time: timeouts only keep a broken run from hanging the suite.
Every process is started in its own session and killed by process group in a finally.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from common import config
from common.nodes import NAMES
from common.record import read_table, to_arrays
from common.transport import mesh_endpoints
from harness.compare import diff_runs
from harness.report import load_run
from harness.sim import run_reference
from harness.system import build
from conftest import PAPER, ROOT

# shortened paper scenario for the bit-exact comparisons (every tick of every signal); one
# length for them, so that one cached reference run of the paper serves the tests that
# compare with it, and one three-process paper run (the two_runs fixture's run A) serves
# the plain and the run-id isolation tests (a lock-step tick of three processes costs ms
# on two cores)
TICKS = 1000
SHORT = TICKS         # where six processes share two cores
LATE = 300            # the late joiner's run: the join is checked, not the run's length
RUN_TIMEOUT_S = 120   # generous: only there so that a broken run cannot hang the suite
INPUTS = {"plant": ["joint_command"], "slave": ["joint_state", "master_command"],
          "master": ["slave_feedback"]}


# --------------------------------------------------------------------------- helpers

def _run_id(tag: str) -> str:
    return f"tmp{tag}{uuid.uuid4().hex[:8]}"


class Procs:
    """The processes a test started; all killed (by process group) at teardown."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []
        self.files = []
        self.run_ids: set[str] = set()

    def start(self, name, scenario, run_id, out: Path, mode="lockstep", ticks=TICKS,
              peer_timeout=60.0, join_timeout=90.0):
        out.mkdir(parents=True, exist_ok=True)
        self.run_ids.add(run_id)
        err = open(out / f"{name}.stderr", "wb")
        so = open(out / f"{name}.stdout", "wb")
        self.files += [err, so]
        cmd = [sys.executable, "-m", f"{name}_proc", "--scenario", str(scenario), "--run-id", run_id,
               "--out", str(out), "--mode", mode, "--ticks", str(ticks),
               "--peer-timeout", str(peer_timeout), "--join-timeout", str(join_timeout),
               "--no-rerun"]        # the recording is tests/test_viz.py's and test_arms.py's
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=so, stderr=err, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        p.name, p.out = name, out
        self.procs.append(p)
        return p

    def start_all(self, scenario, run_id, out, **kw):
        return {n: self.start(n, scenario, run_id, out, **kw) for n in NAMES}

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                pass
        for f in self.files:
            f.close()
        # unix socket (and Zenoh's .lock) files a killed process could not remove
        # (ours: unique run ids)
        for rid in self.run_ids:
            for ep in mesh_endpoints(None, rid, NAMES).values():
                path = ep.split("/", 1)[1]
                for f in (path, path + ".lock"):
                    try:
                        os.unlink(f)
                    except OSError:
                        pass


@pytest.fixture
def procs():
    ps = Procs()
    try:
        yield ps
    finally:
        ps.close()


def _stderr(p) -> str:
    return (p.out / f"{p.name}.stderr").read_text(errors="replace")


def _wait_ok(ps: dict):
    """Wait for every process; assert each exited 0 (the failure shows its stderr)."""
    for n, p in ps.items():
        try:
            rc = p.wait(RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{n} still running after {RUN_TIMEOUT_S} s; stderr:\n{_stderr(p)}")
        assert rc == 0, f"{n} exited {rc}; stderr:\n{_stderr(p)}"


_REFS: dict = {}


def _reference(scenario, ticks, tmp_path_factory) -> Path:
    """The in-process reference run of ``scenario`` shortened to ``ticks`` (cached)."""
    key = (str(scenario), Path(scenario).read_text(), ticks)
    if key not in _REFS:
        out = tmp_path_factory.mktemp("ref")
        run_reference(config.with_ticks(config.load(scenario), ticks), out, progress=False, ticks=ticks)
        _REFS[key] = out
    return _REFS[key]


def _assert_identical(ref: Path, run: Path, scenario, ticks, inputs=INPUTS):
    r = subprocess.run([sys.executable, "-m", "harness.cli", "compare", str(ref), str(run), "--atol", "0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert r.returncode == 0, f"teleop compare exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    diffs, n, only = diff_runs(ref, run)
    assert n == ticks
    assert only == [], f"signals in only one run: {only}"
    nonzero = {c: d for c, d in diffs.items() if d != 0.0}
    assert nonzero == {}, f"signals that differ from the reference: {nonzero}"
    s = build(config.with_ticks(config.load(scenario), ticks))
    a, complete, _ = load_run(run)
    assert complete
    expected = set(s.plant_columns()) | set(s.slave.diag_columns()) | set(s.master.diag_columns())
    missing = expected - set(a)
    assert not missing, f"columns missing from the multi-process record: {sorted(missing)}"
    assert set(diffs) >= expected
    assert list(a["tick"]) == list(range(ticks))
    for name in NAMES:
        meta = json.loads((run / f"meta_{name}.json").read_text())
        assert meta["error"] is None and meta["mode"] == "lockstep"
        for link in inputs[name]:
            assert meta["timing"]["inputs"][link]["rejected"] == {}


def _scenario_variant(tmp_path: Path, name: str, replacements: dict[str, str]) -> Path:
    text = PAPER.read_text()
    for old, new in replacements.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    config.load(p)     # a broken variant must fail here, not inside a process
    return p


# --------------------------------------------------------------------------- lock-step == reference

@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two lock-step runs at the same time under different run ids: the paper scenario (A)
    and a variant with another force (B).  A is also the plain paper run compared with the
    reference below: one three-process paper run serves both tests."""
    tmp = tmp_path_factory.mktemp("two-runs")
    scen_b = _scenario_variant(tmp, "force25", {"base_n = 20.0": "base_n = 25.0"})
    run_a, run_b = tmp / "a", tmp / "b"
    ps = Procs()
    try:
        pa = ps.start_all(PAPER, _run_id("ia"), run_a, ticks=SHORT)
        pb = ps.start_all(scen_b, _run_id("ib"), run_b, ticks=SHORT)
        _wait_ok(pa)
        _wait_ok(pb)
    finally:
        ps.close()
    return run_a, run_b, scen_b


def test_lockstep_paper_equals_reference_bit_for_bit(two_runs, tmp_path_factory):
    run_a, _, _ = two_runs
    _assert_identical(_reference(PAPER, TICKS, tmp_path_factory), run_a, PAPER, TICKS)


def test_lockstep_with_link_delays_equals_reference(procs, tmp_path, tmp_path_factory):
    scen = _scenario_variant(tmp_path, "delays", {
        "plant_to_slave = 0": "plant_to_slave = 1",
        "slave_to_plant = 0": "slave_to_plant = 1",
        "master_to_slave = 0": "master_to_slave = 2",
        "slave_to_master = 0": "slave_to_master = 3"})
    sc = config.load(scen)
    assert (sc.links.plant_to_slave, sc.links.slave_to_plant, sc.links.master_to_slave,
            sc.links.slave_to_master) == (1, 1, 2, 3)
    ref = _reference(scen, TICKS, tmp_path_factory)
    # the delays change the run: otherwise this test would prove nothing about them
    diffs, _, _ = diff_runs(ref, _reference(PAPER, TICKS, tmp_path_factory))
    assert max(diffs.values()) > 0.0
    run = tmp_path / "mp"
    _wait_ok(procs.start_all(scen, _run_id("dl"), run, ticks=TICKS))
    _assert_identical(ref, run, scen, TICKS)


def test_lockstep_scheme_equals_reference(procs, tmp_path, tmp_path_factory):
    """A non-paper scheme (docs/schemes.md) through the same nodes: TDPA with the force
    sensor link, delays and a lossy, jittery channel on the master links."""
    scen = _scenario_variant(tmp_path, "tdpa", {
        "master_to_slave = 0": "master_to_slave = 3",
        "slave_to_master = 0": "slave_to_master = 2\n\n[scheme]\nkind = \"tdpa\"\nforce = \"measured\"\n"
                               "\n[channel.slave_to_master]\nloss = { kind = \"bernoulli\", p = 0.1 }\n"
                               "jitter = { kind = \"uniform\", max_s = 0.003 }"})
    ticks = 300           # the suite's budget: the scheme's nodes, not its long-run behaviour
    ref = _reference(scen, ticks, tmp_path_factory)
    run = tmp_path / "mp"
    _wait_ok(procs.start_all(scen, _run_id("sch"), run, ticks=ticks))
    _assert_identical(ref, run, scen, ticks, inputs={
        "plant": ["joint_command"], "slave": ["joint_state", "scheme_command", "force_sensor"],
        "master": ["scheme_feedback"]})


# --------------------------------------------------------------------------- run-id isolation

def test_two_runs_with_different_run_ids_do_not_hear_each_other(two_runs, tmp_path_factory):
    run_a, run_b, scen_b = two_runs
    assert config.load(scen_b).human.force.base_n == 25.0
    ref_a = _reference(PAPER, SHORT, tmp_path_factory)
    ref_b = _reference(scen_b, SHORT, tmp_path_factory)
    diffs, _, _ = diff_runs(ref_a, ref_b)
    assert max(diffs.values()) > 0.0          # the two scenarios give different records
    _assert_identical(ref_a, run_a, PAPER, SHORT)
    _assert_identical(ref_b, run_b, scen_b, SHORT)


# --------------------------------------------------------------------------- a killed process

def _rows(path):
    try:
        return read_table(path)[0].num_rows
    except (OSError, ValueError):
        return 0


def test_killed_slave_ends_the_run_with_an_error_naming_it(procs, tmp_path):
    run = tmp_path / "mp"
    long = 100_000                      # far longer than the test: it is killed mid-run
    ps = procs.start_all(PAPER, _run_id("kill"), run, ticks=long, peer_timeout=60.0)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while _rows(run / "record_plant.arrows") < 500:
        for n, p in ps.items():
            assert p.poll() is None, f"{n} exited {p.returncode} early:\n{_stderr(p)}"
        assert time.monotonic() < deadline, "the run did not start"
        time.sleep(0.1)
    assert ps["slave"].poll() is None
    os.kill(ps["slave"].pid, signal.SIGKILL)
    assert ps["slave"].wait(30) == -signal.SIGKILL
    for n in ("plant", "master"):
        try:
            rc = ps[n].wait(RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{n} did not stop after the slave was killed:\n{_stderr(ps[n])}")
        err = _stderr(ps[n])
        assert rc == 3, f"{n} exited {rc}:\n{err}"
        last = [l for l in err.splitlines() if "error" in l]
        assert last and "slave" in last[-1], err
        meta = json.loads((run / f"meta_{n}.json").read_text())
        assert meta["error"] and "slave" in meta["error"]
        assert meta["last_tick"] < long
    sc = config.load(PAPER)
    for n in NAMES:
        table, complete = read_table(run / f"record_{n}.arrows")
        a = to_arrays(table)
        assert table.num_rows > 0
        assert list(a["tick"]) == list(range(table.num_rows))
        # killed or not, the record's writer process (common.ring) drained every row the
        # process appended and closed the stream
        assert complete, n
    # the records of the survivors are usable: merged, they give the ticks all three kept
    a, _, _ = load_run(run)
    assert len(a["tick"]) == min(_rows(run / f"record_{n}.arrows") for n in NAMES)


def test_frozen_slave_ends_a_lockstep_run_at_the_peer_timeout(procs, tmp_path):
    """A SIGSTOPped slave keeps its Zenoh session (lease 10 s) but sends nothing: its peers
    must give up after --peer-timeout with an error naming it, not wait for the lease or
    forever (the waiting clock used to restart at every 50 ms watchdog wake-up)."""
    run = tmp_path / "mp"
    ps = procs.start_all(PAPER, _run_id("frz"), run, ticks=100_000, peer_timeout=2.0)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while _rows(run / "record_plant.arrows") < 300:
        for n, p in ps.items():
            assert p.poll() is None, f"{n} exited {p.returncode} early:\n{_stderr(p)}"
        assert time.monotonic() < deadline, "the run did not start"
        time.sleep(0.1)
    os.kill(ps["slave"].pid, signal.SIGSTOP)
    try:
        for n in ("plant", "master"):
            try:
                rc = ps[n].wait(RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{n} still waiting for the frozen slave:\n{_stderr(ps[n])}")
            meta = json.loads((run / f"meta_{n}.json").read_text())
            assert rc == 3, (n, rc, _stderr(ps[n]))
            # the timeout fired (not Zenoh's lease: "gone (Zenoh session closed)")
            assert "peer slave silent" in meta["error"] and "peer timeout (2 s)" in meta["error"], meta["error"]
            assert "last ticks seen" in meta["error"]
    finally:
        os.kill(ps["slave"].pid, signal.SIGCONT)


# --------------------------------------------------------------------------- a process started later

def test_process_started_later_joins_the_run(procs, tmp_path, tmp_path_factory):
    ref = _reference(PAPER, LATE, tmp_path_factory)
    run = tmp_path / "mp"
    rid = _run_id("late")
    ps = {n: procs.start(n, PAPER, rid, run, ticks=LATE) for n in ("plant", "master")}
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not all("listening on" in _stderr(p) for p in ps.values()):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    time.sleep(2.0)
    for n, p in ps.items():
        assert p.poll() is None, f"{n} did not wait for the slave:\n{_stderr(p)}"
    assert "start received" not in _stderr(ps["master"])
    ps["slave"] = procs.start("slave", PAPER, rid, run, ticks=LATE)
    _wait_ok(ps)
    _assert_identical(ref, run, PAPER, LATE)


# --------------------------------------------------------------------------- real time

def _num(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def test_realtime_run_writes_timing(procs, tmp_path):
    run = tmp_path / "rt"
    ticks = 1000
    _wait_ok(procs.start_all(PAPER, _run_id("rt"), run, mode="realtime", ticks=ticks,
                             peer_timeout=60.0))
    for n in NAMES:
        meta = json.loads((run / f"meta_{n}.json").read_text())
        assert meta["mode"] == "realtime" and meta["error"] is None and meta["process"] == n
        t = meta["timing"]
        for k in ("p50", "p99", "max"):
            assert _num(t["lateness_us"][k]), (n, k, t["lateness_us"])
            assert _num(t["compute_us"][k]), (n, k, t["compute_us"])
        assert isinstance(t["overruns"], int)
        assert set(t["inputs"]) == set(INPUTS[n])
        for link, inp in t["inputs"].items():
            r = inp["fresh_input_rate"]
            assert _num(r) and 0.0 <= r <= 1.0, (n, link, r)
            assert set(inp["age_ticks"]) >= {"p50", "p99", "max"}
            assert all(_num(v) for v in inp["age_ticks"].values()), inp["age_ticks"]
            assert isinstance(inp["received"], int) and isinstance(inp["rejected"], dict)
        tim, complete = read_table(run / f"timing_{n}.arrows")
        # one timing row per record row, on the same ticks
        rec = to_arrays(read_table(run / f"record_{n}.arrows")[0])
        assert complete and tim.num_rows == ticks and list(tim.column("tick").to_numpy()) == list(rec["tick"])
        cols = set(tim.column_names)
        assert {"lateness_us", "compute_us"} <= cols
        assert {f"age_ticks_{l}" for l in INPUTS[n]} <= cols
    a, complete, _ = load_run(run)
    assert complete and list(a["tick"]) == list(range(ticks))
