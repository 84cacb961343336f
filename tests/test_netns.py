"""The real-network run (harness/netns.py, scripts/netns_run.sh): master in one network
namespace, plant + slave in another, joined by a veth pair, Zenoh over TCP across it.

* a lock-step run across the namespaces equals the in-process reference bit for bit, and the
  traffic crossed the veth (its packet counters inside the namespaces went up);
* with a tbf bandwidth limit on the veth: lock-step still equals the reference, a real-time
  run completes;
* ``--netem`` works where the kernel has netem (skipped here, with the reason measured in a
  scratch namespace) and fails with that reason, leaving nothing behind, where it has not;
* SIGTERM to the runner mid-run removes the namespaces and stops its processes;
* the loopback-only check is relaxed only by ``--allow-remote``, for the veth addresses.

Skipped (with the reason) when not root or when ``ip netns add`` is not permitted.  Every
test removes the namespaces it created (finally), whatever happened.  No assertion on
wall-clock time: timeouts only keep a broken run from hanging the suite.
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

from common.nodes import NAMES
from harness import netns
from harness.compare import diff_runs
from conftest import PAPER, ROOT

TICKS = 500
RUN_TIMEOUT_S = 75      # only there so that a broken run cannot hang the suite

_WHY_NOT = netns.probe_netns()
needs_netns = pytest.mark.skipif(_WHY_NOT is not None, reason=f"network namespaces unavailable: {_WHY_NOT}")


@pytest.fixture
def run_id():
    """A unique run id; its namespaces (and anything in them) are removed at teardown."""
    rid = f"tnet{uuid.uuid4().hex[:8]}"
    try:
        yield rid
    finally:
        problems = netns.cleanup(rid)
        left = netns.list_netns() & set(netns.ns_names(rid))
        assert not left and not problems, (left, problems)


def _netns_run(run_id, out: Path, *extra, ticks=TICKS, mode="lockstep"):
    cmd = [sys.executable, "-m", "harness.netns", "--run-id", run_id, "--out", str(out),
           "--scenario", str(PAPER), "--mode", mode, "--ticks", str(ticks), "--no-report",
           "--timeout", str(RUN_TIMEOUT_S - 10), "--join-timeout", "30", "--peer-timeout", "30",
           "--no-rerun", *extra]          # no test here looks at a rerun recording
    try:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"netns run still going after {RUN_TIMEOUT_S} s:\n{e.stderr}")


def _ok(r, out):
    logs = "\n".join(f"--- {n}.log\n" + (out / f"{n}.log").read_text(errors="replace")
                     for n in NAMES if (out / f"{n}.log").exists())
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}\n{logs}"
    info = json.loads((out / "netns.json").read_text())
    assert info["teardown_problems"] == []
    return info


_REF: dict = {}


def _reference(tmp_path_factory) -> Path:
    if "ref" not in _REF:
        from common import config
        from harness import sim
        out = tmp_path_factory.mktemp("netns-ref")
        sim.run_reference(config.load(PAPER), out, progress=False, ticks=TICKS)
        _REF["ref"] = out
    return _REF["ref"]


def _assert_equals_reference(ref: Path, run: Path):
    r = subprocess.run([sys.executable, "-m", "harness.cli", "compare", str(ref), str(run), "--atol", "0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"teleop compare exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    diffs, n, only = diff_runs(ref, run)
    assert n == TICKS and only == []
    assert {c: d for c, d in diffs.items() if d != 0.0} == {}


def _assert_crossed_veth(info, ticks):
    """Both veth ends sent and received at least one packet per tick (lock-step with zero
    link delay alternates master -> slave -> master every tick, so this is a floor)."""
    before, after = info["veth_stats_before"], info["veth_stats_after"]
    assert set(after) == set(netns.veth_names(info["run_id"]))
    for dev in after:
        for k in ("tx_packets", "rx_packets"):
            assert after[dev][k] - before[dev][k] >= ticks, (dev, k, before[dev], after[dev])


def _no_leftovers(run_id):
    assert not (netns.list_netns() & set(netns.ns_names(run_id)))


# --------------------------------------------------------------------------- runs

@needs_netns
def test_lockstep_across_namespaces_equals_reference(run_id, tmp_path, tmp_path_factory):
    ref = _reference(tmp_path_factory)
    out = tmp_path / "run"
    info = _ok(_netns_run(run_id, out), out)
    _no_leftovers(run_id)
    pair = netns.VethPair(run_id)
    assert info["endpoints"] == {"master": "tcp/10.200.0.1:7447", "plant": "tcp/10.200.0.2:7448",
                                 "slave": "tcp/10.200.0.2:7449"}
    assert info["namespaces"] == {"master": pair.ns_m, "plant": pair.ns_s, "slave": pair.ns_s}
    _assert_crossed_veth(info, TICKS)
    _assert_equals_reference(ref, out)
    for name in NAMES:
        meta = json.loads((out / f"meta_{name}.json").read_text())
        assert meta["error"] is None and meta["mode"] == "lockstep"
    lat = info["link_latency"]
    assert {k for k, v in lat.items() if v["crosses_veth"]} == {"master_command", "slave_feedback"}
    for v in lat.values():
        assert v["received"] >= TICKS and v["latency_us"]["p50"] > 0


@needs_netns
def test_tbf_lockstep_equals_reference(run_id, tmp_path, tmp_path_factory):
    """A tight bandwidth limit (256 kbit/s, below the ~1.3 Mbit/s a 1 kHz real-time run
    needs) slows a lock-step run but cannot change it."""
    ref = _reference(tmp_path_factory)
    out = tmp_path / "run"
    info = _ok(_netns_run(run_id, out, "--rate", "256kbit", "--burst", "16kbit", "--tbf-latency", "200ms"), out)
    _no_leftovers(run_id)
    assert len(info["qdiscs"]) == 2 and all(" tbf rate 256kbit " in q for q in info["qdiscs"])
    for dev, text in info["qdisc_stats"].items():
        assert text.startswith("qdisc tbf 1: root") and "Sent 0 bytes" not in text, (dev, text)
    _assert_crossed_veth(info, TICKS)
    _assert_equals_reference(ref, out)


@needs_netns
def test_realtime_with_tbf_completes(run_id, tmp_path):
    out = tmp_path / "run"
    info = _ok(_netns_run(run_id, out, "--rate", "4mbit", mode="realtime"), out)
    _no_leftovers(run_id)
    assert all(q.split(" root ", 1)[1].startswith("handle 1: tbf rate 4mbit") for q in info["qdiscs"])
    run = json.loads((out / "run.json").read_text())
    assert run["mode"] == "realtime" and run["errors"] == {}
    for name in NAMES:
        meta = json.loads((out / f"meta_{name}.json").read_text())
        assert meta["error"] is None and meta["mode"] == "realtime"
    for dev, after in info["veth_stats_after"].items():
        assert after["tx_packets"] > info["veth_stats_before"][dev]["tx_packets"]


# --------------------------------------------------------------------------- netem

_NETEM_WHY = netns.probe_netem() if _WHY_NOT is None else None


@needs_netns
@pytest.mark.skipif(_NETEM_WHY is not None, reason=f"no netem in this kernel (probed in a scratch "
                    f"namespace): {_NETEM_WHY}")
def test_netem_run(run_id, tmp_path):
    out = tmp_path / "run"
    info = _ok(_netns_run(run_id, out, "--netem", "delay 2ms 1ms", ticks=200), out)
    _no_leftovers(run_id)
    assert all(" netem delay 2ms 1ms" in q for q in info["qdiscs"])
    for text in info["qdisc_stats"].values():
        assert text.startswith("qdisc netem 1: root")


@needs_netns
@pytest.mark.skipif(_WHY_NOT is None and _NETEM_WHY is None,
                    reason="this kernel has netem (test_netem_run covers it)")
def test_netem_missing_fails_clearly_and_leaves_nothing(run_id, tmp_path):
    out = tmp_path / "run"
    r = _netns_run(run_id, out, "--netem", "delay 10ms 2ms loss 1%")
    assert r.returncode == 2, r.stderr
    assert "no netem qdisc" in r.stderr and "Specified qdisc kind is unknown" in r.stderr, r.stderr
    assert not any((out / f"{n}.log").exists() for n in NAMES)     # no process was started
    _no_leftovers(run_id)
    assert json.loads((out / "netns.json").read_text())["teardown_problems"] == []


# --------------------------------------------------------------------------- teardown

@needs_netns
def test_sigterm_to_the_runner_removes_everything(run_id, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "harness.netns", "--run-id", run_id, "--out", str(out), "--mode", "realtime",
           "--ticks", "120000", "--no-report", "--timeout", "60"]
    err = open(tmp_path / "runner.stderr", "wb")
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    pids: set[int] = set()
    try:
        ns_m, ns_s = netns.ns_names(run_id)
        end = time.monotonic() + 45
        while time.monotonic() < end and p.poll() is None:     # all three running, in their namespaces
            pids = set(netns.netns_pids(ns_m)) | set(netns.netns_pids(ns_s))
            if len(pids) >= 3 and all((out / f"{n}.log").exists() and "listening" in (out / f"{n}.log").read_text()
                                      for n in NAMES):
                break
            time.sleep(0.2)
        assert p.poll() is None and len(pids) >= 3, (tmp_path / "runner.stderr").read_text()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(30)
        assert rc == 130, (tmp_path / "runner.stderr").read_text()
        _no_leftovers(run_id)
        for pid in pids:
            assert not netns._alive(pid), pid
        assert json.loads((out / "netns.json").read_text())["teardown_problems"] == []
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)      # the runner only; the fixture removes the rest
            p.wait(10)
        err.close()


# --------------------------------------------------------------------------- the one relaxation

def test_allow_remote_is_the_only_relaxation():
    from types import SimpleNamespace

    from common.transport import validate_endpoint
    pair = netns.VethPair("relax")
    eps = pair.endpoints()
    for ep in eps.values():
        with pytest.raises(ValueError, match="not loopback"):
            validate_endpoint(ep)                 # refused without --allow-remote ...
        assert validate_endpoint(ep, allow_remote=True) == ep
    args = SimpleNamespace(scenario=str(PAPER), mode="lockstep", peer_timeout=30.0, join_timeout=60.0,
                           ticks=10, sched_fifo=0, transport="tcp", viewer=False, pin=False)
    from harness.startall import _cmd as start_cmd      # what `teleop start` passes
    flags = lambda c: {x for x in c if x.startswith("--")}  # noqa: E731
    for name in NAMES:
        extra = flags(netns.process_cmd(name, args, "relax", Path("/tmp/x"), eps)) - flags(
            start_cmd(name, args, "relax", Path("/tmp/x"), 30.0, 60.0))
        assert extra == {"--allow-remote", "--endpoint"}
    for name in NAMES:
        cmd = netns.process_cmd(name, args, "relax", Path("/tmp/x"), eps)
        assert cmd.count("--allow-remote") == 1
        given = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--endpoint"]
        assert given == [f"{n}={eps[n]}" for n in NAMES]     # the same mapping for all three
        # the only non-loopback addresses are the veth addresses of the pair's own subnet
        assert {e.split("/")[1].rsplit(":", 1)[0] for e in eps.values()} == {pair.addr_m, pair.addr_s}
    with pytest.raises(ValueError, match="private IPv4"):
        netns.VethPair("relax", subnet="8.8.8.0/30")
