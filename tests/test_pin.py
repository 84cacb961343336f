"""``teleop start --pin [LAYOUT]``: the layout parser and the per-process ``--cpu`` it gives."""
from __future__ import annotations

import os

import pytest

from harness import cli
from harness.startall import _cmd, parse_pin_layout


def _start_args(*extra):
    return cli.build_parser().parse_args(["start", *extra])


def test_layout_names_each_process_once():
    assert parse_pin_layout("plant=0,slave=0,master=1") == {"plant": 0, "slave": 0, "master": 1}
    assert parse_pin_layout(" master=1, plant=0 ,slave=1") == {"master": 1, "plant": 0, "slave": 1}


@pytest.mark.parametrize("text, words", [
    ("plant=0,slave=0", "no CPU for master"),
    ("plant=0,slave=0,master=1,plant=1", "plant named twice"),
    ("plant=0,slave=0,mastr=1", "'mastr=1' is not NAME=CPU"),
    ("plant=0,slave=x,master=1", "slave='x': the CPU must be an integer"),
    ("plant0,slave=0,master=1", "'plant0' is not NAME=CPU"),
])
def test_bad_layout_names_the_item(text, words):
    with pytest.raises(ValueError, match=words):
        parse_pin_layout(text)


def test_a_cpu_this_process_may_not_use_is_refused():
    bad = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(ValueError, match=f"master={bad}: CPU {bad} is not one of"):
        parse_pin_layout(f"plant=0,slave=0,master={bad}")


def test_each_process_gets_its_cpu_and_none_without_pin():
    a = _start_args("--pin", "plant=0,slave=1,master=1")
    cpus = {n: _cmd(n, a, "r", "out", 30, 60) for n in ("plant", "slave", "master")}
    for n, want in (("plant", "0"), ("slave", "1"), ("master", "1")):
        c = cpus[n]
        assert c[c.index("--cpu") + 1] == want
    bare = _start_args("--pin")                      # the default layout
    assert bare.pin == {"plant": 0, "slave": 0, "master": 1}
    assert "--cpu" not in _cmd("plant", _start_args(), "r", "out", 30, 60)


def test_thread_census_counts_every_thread_at_its_policy():
    """meta_<process>.json -> scheduling.threads: each thread's policy and priority."""
    import threading
    from common import rtclock
    stop = threading.Event()
    th = threading.Thread(target=stop.wait, daemon=True)
    th.start()
    try:
        if rtclock.rt_permission()[0]:
            # as the tick thread does: one thread at SCHED_FIFO, the others as they were
            tid = th.native_id
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(7))
            c = rtclock.thread_census()
            assert c.get("SCHED_FIFO 7") == 1
        c = rtclock.thread_census()
        assert sum(c.values()) == len(os.listdir("/proc/self/task"))
        me = f"{rtclock.describe_scheduling()['policy']} {os.sched_getparam(0).sched_priority}"
        assert c.get(me, 0) >= 1
    finally:
        stop.set()
        th.join()
