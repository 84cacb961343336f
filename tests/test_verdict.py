"""Verdict and events: exact events from hand-made records, the decision order and the
thresholds, and real-time runs with induced faults (a lone frozen slave must brake the
plant; the whole emulator frozen at once is a host stall that pauses emulated time).

No assertion on a wall-clock figure: the timeouts only keep a broken run from hanging."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.record import read_table, to_arrays
from harness import verdict
from conftest import PAPER, ROOT


# ----------------------------------------------------------------------- pure functions

def test_record_events_rising_and_falling_edges_with_ages():
    n = 10
    a = {"tick": np.arange(n), "plant_safe_state": np.zeros(n), "age_joint_command_ticks": np.zeros(n),
         "master_feedback_lost": np.zeros(n), "age_slave_feedback_ticks": np.zeros(n)}
    a["plant_safe_state"][6:] = 1.0
    a["age_joint_command_ticks"][6] = 20.0
    a["master_feedback_lost"][2:4] = 1.0
    a["age_slave_feedback_ticks"][2] = 100.0
    ev = sorted(verdict.record_events(a, 0.001), key=lambda e: e["tick"])
    assert [(e["tick"], e["process"], e["kind"]) for e in ev] == [
        (2, "master", "feedback_lost"), (4, "master", "feedback_lost_end"), (6, "plant", "brake")]
    assert ev[2]["cause"].startswith("no joint command for 20 ticks")
    assert ev[2]["input_age_ticks"]["joint_command"] == 20.0
    assert ev[0]["t_s"] == pytest.approx(0.002)
    # a flag already set on the first row is an event on that row
    b = {"tick": np.arange(3) + 5, "slave_hold": np.ones(3)}
    assert [(e["tick"], e["kind"]) for e in verdict.record_events(b, 0.001)] == [(5, "hold")]


@pytest.mark.parametrize("kind, want", [("paper", "slave_feedback"), ("tdpa", "scheme_feedback")])
def test_event_ages_carry_the_run_schemes_link_names(tmp_path, kind, want):
    """A scheme run's links are scheme_command/scheme_feedback: its events' input ages say so
    (the record's age columns keep the paper's names); the cause still finds the age."""
    (tmp_path / "scenario.json").write_text(json.dumps({"scheme": {"kind": kind}}))
    n = 6
    a = {"tick": np.arange(n), "master_feedback_lost": np.zeros(n), "age_slave_feedback_ticks": np.zeros(n)}
    a["master_feedback_lost"][3:] = 1.0
    a["age_slave_feedback_ticks"][3] = 50.0
    (ev,) = verdict.record_events(a, 0.001, verdict.scheme_links(tmp_path))
    assert ev["input_age_ticks"] == {want: 50.0}
    assert ev["cause"].startswith("no slave feedback for 50 ticks")
    assert verdict.scheme_links(tmp_path / "missing") == {}


def _meta(err=None, fresh=1.0, overruns=0, missed=0, ticks=10_000):
    return {"error": err, "ticks": ticks,
            "timing": {"overruns": overruns, "missed_cycles": missed,
                       "inputs": {"x": {"fresh_input_rate": fresh}}}}


def test_decide_order_and_thresholds():
    ok = {p: _meta() for p in ("plant", "slave", "master")}
    d = verdict.decide
    assert d(events=[], metas=ok, mode="realtime", partial=False) == ("ok", [])
    # thresholds: exactly at the limit is fine, one beyond is degraded
    at = {**ok, "slave": _meta(fresh=verdict.FRESH_MIN, overruns=10, missed=10)}
    assert d(events=[], metas=at, mode="realtime", partial=False)[0] == "ok"
    for bad in (_meta(fresh=0.9899), _meta(overruns=11), _meta(missed=11)):
        v, why = d(events=[], metas={**ok, "slave": bad}, mode="realtime", partial=False)
        assert v == "degraded" and why and why[0].startswith("slave:")
    # timing thresholds apply to real time only
    assert d(events=[], metas={**ok, "slave": _meta(fresh=0.5)}, mode="lockstep", partial=False)[0] == "ok"
    brake = [{"tick": 5, "process": "plant", "kind": "brake", "cause": "c"}]
    ended = [{"tick": 5, "process": "plant", "kind": "hold_end", "cause": "c"}]
    assert d(events=brake, metas={**ok, "slave": _meta(fresh=0.5)}, mode="realtime",
             partial=False)[0] == "safety_stop"
    assert d(events=ended, metas=ok, mode="realtime", partial=False)[0] == "ok"
    fault = {**ok, "slave": _meta(err="peer(s) ['plant'] gone")}
    assert d(events=brake, metas=fault, mode="realtime", partial=False)[0] == "fault"
    # a host stall under --host-stall fail is the cause: the partial record and the peers'
    # losses that follow from it are not reported as a fault
    stall = {**fault, "plant": _meta(err="host stall of 14.0 ms at tick 5 (...)")}
    assert d(events=brake, metas=stall, mode="realtime", partial=True)[0] == "host_stall"
    assert d(events=[], metas=ok, mode="realtime", partial=True, partial_reason="x")[0] == "fault"
    assert d(events=[], metas={"plant": _meta()}, mode="lockstep", partial=False,
             expected_processes=("plant", "slave"))[0] == "fault"
    intr = {**stall, "master": _meta(err="interrupted (SIGINT/SIGTERM)")}
    assert d(events=brake, metas=intr, mode="realtime", partial=False)[0] == "interrupted"
    assert d(events=[], metas={}, mode="reference", partial=False, faults={"slave": "non-finite"})[0] == "fault"
    # a brake inside a stall the plant decided on (a stall of part of the host) is the
    # host's doing; one outside it is a safety stop
    hs = {"tick": 1065, "t_s": 1.065, "process": "plant", "kind": "host_stall", "stall_ms": 100.0,
          "cause": "host stall of 100.0 ms (hypervisor steal 100 ms): emulated time paused"}
    inside = [{"tick": 983, "t_s": 0.983, "process": "plant", "kind": "brake", "cause": "c"}, hs]
    v, why = d(events=inside, metas=ok, mode="realtime", partial=False)
    assert v == "host_stall" and "during a host stall of 100 ms" in why[0]
    outside = [{"tick": 900, "t_s": 0.900, "process": "plant", "kind": "brake", "cause": "c"}, hs]
    assert d(events=outside, metas=ok, mode="realtime", partial=False)[0] == "safety_stop"
    lossy = {**ok, "plant": {**_meta(), "recording": {"record": {"dropped": 3, "error": None}}}}
    v, why = d(events=[], metas=lossy, mode="realtime", partial=False)
    assert v == "fault" and "3 record rows dropped" in why[0]
    assert set(verdict.EXIT) == set(verdict.ORDER) and verdict.EXIT["ok"] == 0
    assert len(set(verdict.EXIT.values())) == len(verdict.EXIT)


def test_reference_run_of_a_lossy_link_is_a_safety_stop_with_its_events(tmp_path):
    """`teleop sim` of a scenario whose joint commands are lost for 100 ticks: exit 4, the
    brake (latched) and the slave's freeze are events at their exact ticks."""
    text = PAPER.read_text() + ('\n[channel.slave_to_plant.loss]\nkind = "window"\n'
                                'from_tick = 1000\nto_tick = 1100\n')
    p = tmp_path / "lossy.toml"
    p.write_text(text)
    out = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "sim", "--scenario", str(p), "--out", str(out),
                        "--ticks", "1500", "--quiet", "--no-figures"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == verdict.EXIT["safety_stop"], r.stdout + r.stderr
    assert "VERDICT: safety_stop" in r.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert list(m)[0] == "verdict" and m["verdict"] == "safety_stop" and m["exit_status"] == 4
    kinds = {(e["process"], e["kind"]): e["tick"] for e in m["events"]}
    assert kinds[("plant", "brake")] == 1019 and kinds[("slave", "freeze")] == 1020


def test_report_of_a_run_that_ended_before_its_first_row(tmp_path):
    """A host stall at tick 1 under ``--host-stall fail`` ends a run before any record row
    (seen in a fresh clone on 2026-12-17: start exited 1, "the record holds no ticks", and
    no metrics.json). The report still gives the verdict, its reasons and exit status."""
    from common import config
    from common.record import Recorder
    from harness import report
    sc = config.load(PAPER)
    (tmp_path / "scenario.json").write_text(json.dumps(config.to_dict(sc)))
    (tmp_path / "run.json").write_text(json.dumps({"mode": "realtime",
                                                   "started": ["plant", "slave", "master"]}))
    for n in ("plant", "slave", "master"):
        Recorder(tmp_path / f"record_{n}.arrows", [f"{n}_x"]).close()       # no rows
        (tmp_path / f"meta_{n}.json").write_text(json.dumps(
            {"error": "host stall of 31.0 ms at tick 1 (policy fail)", "events": []}))
    m = report.report(tmp_path)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["verdict"] == m["verdict"] == "host_stall"
    assert on_disk["exit_status"] == verdict.EXIT["host_stall"]
    assert m["ticks"] == 0 and m["partial"] and "0 of 10000 ticks" in m["partial_reason"]
    assert "pos_err_rms_mm" not in m and not (tmp_path / "figures").exists()


# ----------------------------------------------------------------------- real-time runs

# 2 s: the freeze comes 1.5 s after the run's start message (tick ~1200), leaving ~800 ticks
# after it (more than the longest watchdog, 100 ticks, and the 0.2 s window looked at)
RT_TICKS = 2000

def _start(tmp_path, tag, ticks, *extra):
    out = tmp_path / tag
    cmd = [sys.executable, "-m", "harness.cli", "start", "--ticks", str(ticks), "--out", str(out),
           "--run-id", f"tmp{tag}{uuid.uuid4().hex[:8]}", "--no-figures", "--no-rerun", *extra]
    log = open(tmp_path / f"{tag}.console", "w")
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return p, out, log


def _pids(out: Path, deadline: float) -> dict[str, int]:
    """PIDs of the three processes, from their logs ("<name>: pid N, ...")."""
    pids = {}
    while len(pids) < 3:
        assert time.monotonic() < deadline, "the processes did not start"
        for n in ("plant", "slave", "master"):
            f = out / f"{n}.log"
            if n not in pids and f.exists():
                for line in f.read_text().splitlines():
                    if line.startswith(f"{n}: pid "):
                        pids[n] = int(line.split()[2].rstrip(","))
        time.sleep(0.05)
    return pids


def _wait_running(console: Path, after_s: float, deadline: float):
    """Until ``after_s`` after the start (the console's "running" line; the records are
    written by low-priority processes, which a busy machine may hold back)."""
    while "all three processes ready; running" not in console.read_text():
        assert time.monotonic() < deadline, "the run did not get going"
        time.sleep(0.02)
    time.sleep(after_s + 0.3)            # the common epoch is 0.3 s after the start message


def _finish(p, log, timeout=240):
    try:
        rc = p.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
        pytest.fail("teleop start did not finish")
    finally:
        log.close()
    return rc


def _stop_all(pids, sig):
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def _freeze(pids, s=0.06):
    """SIGSTOP these processes (ours) for ``s`` seconds, at once."""
    _stop_all(pids, signal.SIGSTOP)
    time.sleep(s)
    _stop_all(pids, signal.SIGCONT)


@pytest.mark.parametrize("who", ["slave", "all"])
def test_frozen_process_in_real_time(tmp_path, who):
    """A 60 ms SIGSTOP.  The slave alone: a lost link, the plant's watchdog brakes (an event
    naming the cause), non-zero exit, verdict safety_stop, finite records.  All three at
    once (what a host stall is): emulated time pauses, no watchdog trips, a host_stall event
    in every process."""
    p, out, log = _start(tmp_path, f"frz{who}", RT_TICKS)
    try:
        deadline = time.monotonic() + 120
        pids = _pids(out, deadline)
        _wait_running(tmp_path / f"frz{who}.console", 1.2, deadline)
        _freeze([pids["slave"]] if who == "slave" else [pids[n] for n in ("plant", "slave", "master")])
        rc = _finish(p, log)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    console = (tmp_path / f"frz{who}.console").read_text()
    m = json.loads((out / "metrics.json").read_text())
    assert rc == verdict.EXIT[m["verdict"]], console
    events = m["events"]
    safety = [e for e in events if e["kind"] in verdict.SAFETY_KINDS]
    brakes = [e for e in events if (e["process"], e["kind"]) == ("plant", "brake")]
    if who == "slave":
        # a lone freeze is a lost link: the plant's watchdog brakes (were it taken for a host
        # stall, nothing would brake).  The verdict is safety_stop - or host_stall when this
        # shared host happened to stall on its own during the run (it ranks first)
        assert rc != 0 and m["verdict"] in ("safety_stop", "host_stall"), console
        assert brakes and brakes[0]["cause"].startswith("no joint command for 20 ticks"), events
    else:
        # ours: >= 40 ms, seen by every process, one stall (a shared machine may add short
        # real ones: counted apart)
        stalls = [e for e in events if e["kind"] == "host_stall" and e["stall_ms"] >= 40]
        assert {e["process"] for e in stalls} == {"plant", "slave", "master"}, events
        ids = {e["stall"] for e in stalls}
        ours = [e for e in stalls if e["process"] == "plant"]
        assert all(e["paused_ms"] >= e["stall_ms"] for e in stalls)
        assert m["host_stalls"]["count"] == len({e["stall"] for e in events if e["kind"] == "host_stall"})
        # paused, not braked: no safety function acted because of it - from the stall's start
        # (nothing ticks while all three are stopped) until every watchdog could have fired
        # after the resume (the longest watchdog is 100 ticks).  The host's own hiccups
        # elsewhere in the run are not this test's business
        t0 = min(e["t_s"] for e in ours) if ours else None
        near = [e for e in safety if t0 is not None and t0 - 0.01 <= e["t_s"] <= t0 + 0.2]
        latched = [e for e in near if e["kind"] in ("brake", "protective_stop")]
        assert ids and not latched, (near, console)
        if near:
            # the three resume one by one on a loaded host: a transient watchdog (the slave's
            # freeze or state lost, the master's feedback lost) may act before the plant's
            # shift is applied - documented (docs/realtime.md, "the brake waits to know"),
            # and the verdict must then put it on the host
            assert {e["kind"] for e in near} <= {"hold", "freeze", "state_lost", "feedback_lost"}, near
            assert m["verdict"] == "host_stall", (near, m["verdict_reasons"])
        assert m["verdict"] in ("ok", "degraded", "host_stall"), m["verdict_reasons"]
    for n in ("plant", "slave", "master"):
        a = to_arrays(read_table(out / f"record_{n}.arrows")[0])
        for c, v in a.items():
            assert np.all(np.isfinite(v)), (n, c)


def test_host_stall_fail_policy_ends_the_run(tmp_path):
    p, out, log = _start(tmp_path, "stallfail", RT_TICKS, "--host-stall", "fail")
    try:
        deadline = time.monotonic() + 120
        pids = _pids(out, deadline)
        _wait_running(tmp_path / "stallfail.console", 1.2, deadline)
        _freeze([pids[n] for n in ("plant", "slave", "master")])
        rc = _finish(p, log)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"] == "host_stall" and rc == verdict.EXIT["host_stall"], m["verdict_reasons"]
    assert any("host stall of" in r for r in m["verdict_reasons"])


def test_an_overloaded_process_is_named_first_under_any_verdict():
    """A process whose median tick (input wait + compute) is above half the period cannot keep up: a
    `degraded` reason of its own, and listed first when another verdict (here the host stall
    that its own lateness looks like) wins; at the threshold it is not flagged."""
    d = verdict.decide
    ok = {p: _meta() for p in ("plant", "slave", "master")}
    slow = {**ok, "plant": {**_meta(), "timing": {**_meta()["timing"], "compute_us": {"p50": 700.0},
                                                  "input_wait_us": {"p50": 39.0}}}}
    v, why = d(events=[], metas=slow, mode="realtime", partial=False, period_s=0.001)
    assert v == "degraded" and why[0].startswith("plant: overloaded: its median tick takes 739 us")
    at = {**ok, "plant": {**_meta(), "timing": {**_meta()["timing"], "compute_us": {"p50": 450.0},
                                                "input_wait_us": {"p50": 50.0}}}}
    assert d(events=[], metas=at, mode="realtime", partial=False, period_s=0.001)[0] == "ok"
    # the same compute time is fine at a 2 ms period
    assert d(events=[], metas=slow, mode="realtime", partial=False, period_s=0.002)[0] == "ok"
    hs = {"tick": 1065, "t_s": 1.065, "process": "plant", "kind": "host_stall", "stall_ms": 100.0,
          "cause": "host stall of 100.0 ms (every process late): emulated time paused"}
    brake = [{"tick": 983, "t_s": 0.983, "process": "plant", "kind": "brake", "cause": "c"}, hs]
    v, why = d(events=brake, metas=slow, mode="realtime", partial=False, period_s=0.001)
    assert v == "host_stall" and "overloaded" in why[0] and "during a host stall" in why[1]
    # lock-step runs as fast as it can: no overload there
    assert d(events=[], metas=slow, mode="lockstep", partial=False)[0] == "ok"


def test_a_degraded_overrun_count_names_its_causes():
    ok = {p: _meta() for p in ("plant", "slave", "master")}
    m = _meta(overruns=40)
    m["timing"]["tick_account_us"] = {"overruns_host": 25, "overruns_queued": 9, "overruns_carried": 4,
                                      "overruns_own": 2}
    v, why = verdict.decide(events=[], metas={**ok, "master": m}, mode="realtime", partial=False)
    assert v == "degraded"
    assert why == ["master: 40 overruns in 10000 ticks (> 10 per 10 000); by cause: 25 host, 9 queued, "
                   "4 carried, 2 own (docs/realtime.md, Tick account)"]
