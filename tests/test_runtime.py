"""The process shell's input side (common.runtime._Input), without Zenoh: a fake
subscription delivers messages at chosen times."""
import os
import time

import pytest
from types import SimpleNamespace

from common import schema
from common.nodes import InputSpec
from common import runtime
from common.rtclock import monotonic_ns
from common.runtime import _Input

LAST_WORDS_S = getattr(runtime, "LAST_WORDS_S", 0.5)

RUN = "test-run"


class _FakeSub:
    """Delivers (release time [ns], payload) pairs once their time has come."""

    def __init__(self, items):
        self.items = sorted(items)
        self.recv_calls = 0

    def _due(self):
        now = monotonic_ns()
        out = [p for t, p in self.items if t <= now]
        self.items = [(t, p) for t, p in self.items if t > now]
        return out

    def drain(self):
        return self._due()

    def recv(self, timeout_s):
        self.recv_calls += 1
        end = None if timeout_s is None else monotonic_ns() + int(timeout_s * 1e9)
        while True:
            due = self._due()
            if due:
                self.items = [(0, p) for p in due[1:]] + self.items
                return due[0]
            if end is not None and monotonic_ns() >= end:
                return None
            time.sleep(0.001)


class _Watch:
    def __init__(self, dead=()):
        self.dead = frozenset(dead)
        self.reason = ""

    def begin_wait(self, *a):
        pass

    def end_wait(self):
        pass


def _input(sub):
    spec = InputSpec("joint_command", 0, (0.0, 0.0), 1)
    return _Input(spec, schema.Codec(schema.JOINT_COMMAND, RUN), sub, None, max_lead=10)


def _cmd(tick, tau):
    return schema.Codec(schema.JOINT_COMMAND, RUN).encode(tick, tick, monotonic_ns(), tau)


def _fields():
    return len(schema.JOINT_COMMAND.fields)


def test_a_departed_peers_last_message_still_counts_in_lockstep():
    """The slave finished its run and dropped its liveliness token before its last joint
    command (on another transport, e.g. CAN) arrived: the plant's lock-step wait must use
    that command (age 0), not fall back to the previous one (the CI failure of 2026-12-15:
    the last tick of a CAN run differed from the reference by one tick of command age)."""
    n = _fields()
    now = monotonic_ns()
    sub = _FakeSub([(now, _cmd(0, (1.0,) * n)), (now + 100_000_000, _cmd(1, (2.0,) * n))])
    inp = _input(sub)
    watch = _Watch()
    vals, age = inp.wait_for(1, 0, watch)
    assert age == 0 and vals[0] == 1.0
    watch.dead = frozenset({"slave"})        # token gone, the command of tick 1 in flight
    vals, age = inp.wait_for(2, 1, watch)
    assert age == 0 and vals[0] == 2.0


def test_a_peer_that_died_costs_one_bounded_wait_then_its_last_values_hold():
    """A producer that really died: the first wait after its loss lasts LAST_WORDS_S at
    most, the following ones return at once with the last values (ageing)."""
    n = _fields()
    sub = _FakeSub([(monotonic_ns(), _cmd(0, (1.0,) * n))])
    inp = _input(sub)
    watch = _Watch()
    assert inp.wait_for(1, 0, watch) == ((1.0,) * n, 0)
    watch.dead = frozenset({"slave"})
    t0 = time.monotonic()
    vals, age = inp.wait_for(2, 1, watch)
    first = time.monotonic() - t0
    assert vals[0] == 1.0 and age == 1
    calls = sub.recv_calls
    vals, age = inp.wait_for(3, 2, watch)
    assert vals[0] == 1.0 and age == 2
    # the first wait after the loss is the bounded one (a sleep is never shorter than
    # asked); the next one does not wait at all (no receive call)
    assert first >= LAST_WORDS_S * 0.9
    assert sub.recv_calls == calls


def test_cpu_use_counts_the_loop_thread_within_the_process_and_per_tick():
    """The summary's ``cpu`` figure: the tick thread's CPU time is part of the process's,
    and the per-tick values are the totals over the ticks run (first..last inclusive)."""
    import resource
    start = (time.thread_time_ns(), resource.getrusage(resource.RUSAGE_SELF), 10)
    x = 0
    t_end = time.thread_time() + 0.05          # 50 ms of this thread's own CPU
    while time.thread_time() < t_end:
        x += 1
    c = runtime._cpu_use(start, 109)
    assert c["ticks"] == 100
    assert c["tick_thread_s"] >= 0.05
    assert c["process_s"] >= c["tick_thread_s"] - 0.005      # rusage ticks are coarser
    assert c["tick_thread_us_per_tick"] == pytest.approx(c["tick_thread_s"] * 1e6 / 100, rel=1e-12)
    assert c["process_us_per_tick"] == pytest.approx(c["process_s"] * 1e6 / 100, rel=1e-12)


class _FakeNode:
    """The plant: its one input (joint_command) is produced by the slave."""
    name = "plant"

    def __init__(self):
        self.inputs = [SimpleNamespace(link="joint_command")]
        self.fault = ""
        self.safe = False

    def in_safe_state(self):
        return self.safe


class _FakeRunner:
    def __init__(self):
        self.node = _FakeNode()
        self.events = []
        self.peer_gone = None
        self.log = lambda msg: None

    def _event(self, kind, k, **kw):
        self.events.append((kind, k))


def _run_until_stop(dm, ticks, dead_at=None, safe_from=None, fault_at=None):
    """Tick ``dm`` over ``ticks``; returns (tick of the RunError, its message)."""
    node = dm.r.node
    for k in ticks:
        node.safe = safe_from is not None and k >= safe_from
        if fault_at is not None and k >= fault_at:
            node.fault = "non-finite state"
        dead = frozenset(p for t, p in (dead_at or {}).items() if k >= t)
        try:
            dm.step(k, dead)
        except runtime.RunError as e:
            return k, str(e)
    return None, ""


def test_degraded_mode_stops_at_the_end_of_the_grace_and_restarts_it_per_lost_producer():
    dm = runtime._DegradedMode(_FakeRunner(), grace=7)
    k, msg = _run_until_stop(dm, range(100), dead_at={10: "slave"})
    assert k == 17 and "not reached in 7 ticks" in msg and dm.r.peer_gone["tick"] == 10
    # a further loss restarts the grace only when the peer feeds one of the node's inputs:
    # the master feeds none of the plant's, so its loss at 12 is an event and no restart
    dm = runtime._DegradedMode(_FakeRunner(), grace=7)
    k, _ = _run_until_stop(dm, range(100), dead_at={10: "slave", 12: "master"})
    assert k == 17
    assert [e for e in dm.r.events if e[0] == "peer_gone"] == [("peer_gone", 10), ("peer_gone", 12)]


def test_degraded_mode_ticks_on_while_its_producers_live():
    """The CI failure of 2026-12-17: the master was killed, and the plant's grace (counted
    from the master's loss) ran out one tick before the slave stopped, so the plant ended
    with its commands still fresh and never braked. The plant's grace now starts when its
    own producer (the slave) goes, whenever that is."""
    dm = runtime._DegradedMode(_FakeRunner(), grace=7)
    k, _ = _run_until_stop(dm, range(1000), dead_at={10: "master"})
    assert k is None and dm.r.peer_gone["tick"] == 10          # never stopped by the master
    dm = runtime._DegradedMode(_FakeRunner(), grace=20)
    k, msg = _run_until_stop(dm, range(1000), dead_at={10: "master", 300: "slave"}, safe_from=303)
    assert k == 303 + runtime.SAFE_HOLD_TICKS and msg.endswith("stopped in its safe state")
    assert "tick 10" in msg                                      # the first loss is named


def test_degraded_mode_stops_safe_hold_ticks_after_the_safe_state():
    dm = runtime._DegradedMode(_FakeRunner(), grace=100)
    k, msg = _run_until_stop(dm, range(200), dead_at={10: "slave"}, safe_from=12)
    # safe at ticks 12, 13, ...: the stop comes on the (SAFE_HOLD_TICKS + 1)-th safe tick
    assert k == 12 + runtime.SAFE_HOLD_TICKS and msg.endswith("stopped in its safe state")


def test_degraded_mode_after_a_fault_names_it():
    dm = runtime._DegradedMode(_FakeRunner(), grace=7)
    k, msg = _run_until_stop(dm, range(100), fault_at=30)
    assert k == 37 and msg == "non-finite state" and dm.r.events == [("fault", 30)]


def test_grace_is_five_ticks_beyond_the_longest_watchdog():
    """The paper scenario: the master's 100-tick feedback watchdog is the longest."""
    from common import config
    from conftest import PAPER
    sc = config.load(PAPER)
    assert sc.safety.master_feedback_timeout_ticks == 100
    assert runtime.grace_ticks(sc) == 105


@pytest.mark.parametrize("name", ["plant", "slave", "master"])
def test_warm_up_leaves_the_node_and_its_links_untouched(name):
    """The warm-up ticks a copy: the node's next ticks equal those of a node that was not
    warmed up, bit for bit, and its links' receivers are unchanged (a warm-up on the node
    itself would shift its state by 200 ticks)."""
    import importlib
    from conftest import PAPER
    from common import config
    from common.channel import ChannelModel
    from common.nodes import LINKS
    sc = config.with_ticks(config.load(PAPER), 400)
    cls = {"plant": "plant_proc.node:PlantNode", "slave": "slave_proc.node:SlaveNode",
           "master": "master_proc.node:MasterNode"}[name]
    mod, _, attr = cls.partition(":")
    make = getattr(importlib.import_module(mod), attr)

    def runner(node):
        r = SimpleNamespace(node=node, log=lambda m: None, inputs={}, pubs={})
        for spec in node.inputs:
            key, mt, ch = LINKS[spec.link]
            model = ChannelModel(getattr(sc.channel, ch), spec.link, sc.run.period_s)
            r.inputs[spec.link] = _Input(spec, schema.Codec(mt, RUN), _FakeSub([]), model, 10)
        for link in node.outputs:
            r.pubs[link] = (None, schema.Codec(LINKS[link][1], RUN))
        return r

    warm, cold = make(sc), make(sc)
    rw = runner(warm)
    runtime.ProcessRunner._warm_up(rw)
    assert rw.warm_up["ticks"] == runtime.WARM_UP_TICKS
    assert all(i.rx.last_stamp == runner(cold).inputs[l].rx.last_stamp for l, i in rw.inputs.items())
    inputs = {s.link: s.initial for s in warm.inputs}
    ages = {s.link: 0 for s in warm.inputs}
    for k in range(warm.first, warm.first + 20):
        assert warm.tick(k, inputs, ages) == cold.tick(k, inputs, ages)



def test_a_stamp_too_far_ahead_is_rejected_against_the_later_of_loop_and_wall_clock():
    """A message stamped beyond the loop's tick + max_lead is "future" unless the wall
    clock's tick (real time, ``clock_tick``) is far enough on to allow it; the wall clock is
    consulted only for such a stamp, and within the lead nothing is rejected."""
    n = _fields()
    inp = _input(_FakeSub([]))
    calls = []
    inp.k_now = 5
    inp.clock_tick = lambda: calls.append(1) or 20
    inp._accept(_cmd(15, (1.0,) * n), monotonic_ns())        # 5 + 10: within the loop's lead
    assert inp.received == 1 and not calls
    inp._accept(_cmd(30, (1.0,) * n), monotonic_ns())        # 20 + 10: the wall clock allows it
    assert inp.received == 2 and calls and inp.rejected["future"] == 0
    inp._accept(_cmd(31, (1.0,) * n), monotonic_ns())        # beyond both
    assert inp.received == 2 and inp.rejected["future"] == 1
    inp.clock_tick = lambda: 0                               # a clock behind the loop: the loop's tick counts
    inp._accept(_cmd(16, (1.0,) * n), monotonic_ns())
    assert inp.rejected["future"] == 2
    inp.clock_tick = None                                    # lock-step: the loop's tick alone
    inp._accept(_cmd(29, (1.0,) * n), monotonic_ns())
    assert inp.rejected["future"] == 3


def test_a_latched_watchdog_is_due_once_per_trip_and_only_with_its_producer_silent():
    """``_watchdogs_due``: an input is due when its age reaches the timeout, its watchdog is
    armed (the age was below the timeout on the tick before) and its producer has sent
    nothing for half the timeout; the watchdog re-arms once the age is below it again."""
    per = 1_000_000
    inp = SimpleNamespace(last_arrival_ns=monotonic_ns() - 100 * per)     # silent for 100 ticks
    r = SimpleNamespace(_armed={}, inputs={"joint_command": inp}, period_ns=per)
    due = lambda ages, wd={"joint_command": 20}: runtime.ProcessRunner._watchdogs_due(r, wd, ages)
    assert due({"joint_command": 19}) == [] and r._armed == {"joint_command": True}
    assert due({"joint_command": 20}) == ["joint_command"]
    assert due({"joint_command": 21}) == []                  # tripped: not again
    assert due({"joint_command": 0}) == [] and r._armed["joint_command"]
    assert due({}) == [] and due({"joint_command": 50}, {"joint_command": 0}) == []
    inp.last_arrival_ns = monotonic_ns()                     # sending (messages lost): acts on time
    assert due({"joint_command": 20}) == []
    assert not r._armed["joint_command"]


def test_input_latency_is_taken_after_the_drain():
    """A CAN subscription reads its frames from the socket inside ``drain()``: a frame sent
    while the drain runs must not get a receive time before its send time (the CAN runs had
    joint_state latencies down to -94 ms when a drain was stretched by a host stall)."""
    codec = schema.Codec(schema.JOINT_STATE, "lat")

    class ReadsInDrain:
        def drain(self):
            time.sleep(0.002)                 # the socket reads; the frame is sent meanwhile
            return [codec.encode(0, 0, monotonic_ns(), (0.1, 0.2, 0.0))]

    for call in ("freshest", "drain"):
        inp = _Input(InputSpec("joint_state", 0, (0.0, 0.0, 0.0), 0), codec, ReadsInDrain(), None, 10)
        if call == "freshest":
            inp.freshest(0, 0)
        else:
            inp.drain()
            inp._select(0, 0)
        assert inp.used_latency_us >= 0, (call, inp.used_latency_us)


# --------------------------------------------------------------------------- tick account
def test_overruns_are_split_by_the_first_cause_that_explains_them():
    """Hand-made ticks (period 1000 us): each overrun goes to the first of host (unaccounted),
    queued, carried (own CPU fits), own (CPU alone over the period); on-time ticks to none."""
    import numpy as np
    #          late  wait  comp   cpu   queued unacc   expected
    rows = [(   30,   10,   200,   190,     0,    20),  # on time
            (  900,   10,   300,   200,    10,   900),  # host: 1210 - 900 = 310
            (  100,   10,  1000,   300,   800,    10),  # queued: 1110 - 10 - 800 = 300
            (  600,   10,   500,   400,    50,    10),  # carried: 1110 - 60 = 1050 > 1000, cpu 400
            (   20,   10,  1500,  1400,    50,    30),  # own: cpu 1400 > 1000
            (  500,   10,   499,   400,    50,    59)]  # late + comp = 999: on time
    a = {c: np.array([r[i] for r in rows], dtype=float)
         for i, c in enumerate(("lateness_us", "wait_us", "compute_us", "cpu_us", "queued_us",
                                "unaccounted_us"))}
    out = runtime._account(a, a["lateness_us"], a["wait_us"], a["compute_us"], 1000.0, True)
    assert (out["overruns_host"], out["overruns_queued"], out["overruns_carried"],
            out["overruns_own"]) == (1, 1, 1, 1)
    assert out["cpu"]["max"] == 1400 and out["unaccounted"]["sum_ms"] == pytest.approx(1.029)
    # lock-step: percentiles only; a record without the columns (older runs): no account
    assert "overruns_host" not in runtime._account(a, a["lateness_us"], a["wait_us"], a["compute_us"],
                                                   1000.0, False)
    assert runtime._account({}, a["lateness_us"], a["wait_us"], a["compute_us"], 1000.0, True) is None


CHILD_QUEUED = r"""
import os, sys, time, threading, json
sys.path.insert(0, sys.argv[1])
from common import runtime
os.sched_setaffinity(0, {0})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
go, done = threading.Event(), {}
def hog():                       # higher priority on the same CPU: runs 30 ms of CPU at once
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))   # this thread only
    go.wait()
    t = time.thread_time_ns()
    while time.thread_time_ns() - t < 30_000_000:
        pass
    done["cpu_ns"] = time.thread_time_ns() - t
h = threading.Thread(target=hog)
h.start()
time.sleep(0.05)
acct = runtime._TickAccount()
start = time.monotonic_ns()
go.set()                         # the hog is woken, preempts this thread at once
t = time.thread_time_ns()
while time.thread_time_ns() - t < 5_000_000:  # 5 ms of this thread's own CPU
    pass
h.join()
cpu, q, u = acct.take(start, time.monotonic_ns())
print(json.dumps({"cpu_us": cpu, "queued_us": q, "unacc_us": u, "hog_us": done["cpu_ns"] / 1e3}))
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="needs SCHED_FIFO (root) to make a thread wait deterministically")
def test_time_a_higher_priority_thread_holds_the_cpu_is_counted_as_queued():
    """One CPU, SCHED_FIFO: while a higher-priority thread burns 30 ms of CPU, the measured
    thread is runnable and cannot run, so its run delay (queued) covers that time; its own
    CPU time covers its own 5 ms of work. A child process: the test runner stays ordinary."""
    import json
    import subprocess
    import sys
    from conftest import ROOT
    r = subprocess.run([sys.executable, "-c", CHILD_QUEUED, str(ROOT)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    v = json.loads(r.stdout)
    assert v["cpu_us"] >= 5000 and v["cpu_us"] < v["hog_us"], v
    assert v["queued_us"] >= 0.9 * v["hog_us"], v


def test_a_tick_account_that_is_off_gives_nan_and_no_summary():
    import math
    import numpy as np
    a = runtime._TickAccount(enabled=False)
    assert all(math.isnan(v) for v in a.take(0, 10))
    a.close()
    nan = np.full(3, np.nan)
    cols = {"cpu_us": nan, "queued_us": nan, "unaccounted_us": nan}
    assert runtime._account(cols, np.zeros(3), np.zeros(3), np.zeros(3), 1000.0, True) is None
