"""Tests of common.rtclock.  No assertion on speed or latency: only on ordering facts
(never wake before an absolute deadline) and on the helpers' contracts."""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from common import rtclock
from common.rtclock import PeriodicTimer, monotonic_ns, sleep_until_ns
from conftest import ROOT

PERIOD = 1_000_000  # 1 ms


def test_monotonic_is_time_monotonic():
    import time

    a = monotonic_ns()
    b = time.monotonic_ns()
    c = monotonic_ns()
    assert a <= b <= c


def test_sleep_until_is_absolute_and_never_early():
    for _ in range(20):
        deadline = monotonic_ns() + 300_000
        sleep_until_ns(deadline)
        assert monotonic_ns() >= deadline


def test_sleep_until_past_deadline_returns():
    deadline = monotonic_ns() - 5_000_000
    sleep_until_ns(deadline)  # must simply return
    sleep_until_ns(0)
    assert monotonic_ns() >= deadline


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs setitimer")
def test_sleep_until_survives_signals():
    """A 1 kHz SIGALRM interrupts clock_nanosleep with EINTR; the sleep must not end early."""
    hits = []
    old = signal.signal(signal.SIGALRM, lambda *_: hits.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.001, 0.001)
        deadline = monotonic_ns() + 60_000_000
        sleep_until_ns(deadline)
        assert monotonic_ns() >= deadline
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)
    assert hits, "the timer signal never fired"


def test_fallback_without_clock_nanosleep(monkeypatch):
    monkeypatch.setattr(rtclock, "_clock_nanosleep", None)
    assert not rtclock.have_clock_nanosleep()
    for _ in range(5):
        deadline = monotonic_ns() + 500_000
        sleep_until_ns(deadline)
        assert monotonic_ns() >= deadline


def test_clock_nanosleep_available_on_linux():
    if sys.platform.startswith("linux"):
        assert rtclock.have_clock_nanosleep()


def test_periodic_timer_lateness_non_negative_int():
    t = PeriodicTimer(PERIOD)
    for k in range(1, 51):
        late = t.wait(k)
        assert isinstance(late, int)
        assert late >= 0


def test_periodic_timer_no_drift_over_200_ticks():
    """The k-th wake is never before epoch + k*period, whatever the earlier lateness."""
    epoch = monotonic_ns() + 2 * PERIOD
    t = PeriodicTimer(PERIOD, epoch)
    for k in range(200):
        late = t.wait(k)
        now = monotonic_ns()
        assert now >= epoch + k * PERIOD
        assert late >= 0
        assert t.deadline_ns(k) == epoch + k * PERIOD
    # absolute deadlines: 200 ticks span at least 199 periods from the epoch
    assert monotonic_ns() - epoch >= 199 * PERIOD


def test_periodic_timer_overrun_reports_lateness_without_sleeping_back():
    t = PeriodicTimer(PERIOD, monotonic_ns() - 10 * PERIOD)
    late = t.wait(0)  # ten periods in the past
    assert late >= 10 * PERIOD
    now = monotonic_ns()
    k = t.next_tick(now)
    assert t.deadline_ns(k) >= now > t.deadline_ns(k - 1)
    assert k >= 10


def test_periodic_timer_next_tick():
    t = PeriodicTimer(10, 100)
    assert t.next_tick(50) == 0
    assert t.next_tick(100) == 0
    assert t.next_tick(101) == 1
    assert t.next_tick(110) == 1
    assert t.next_tick(111) == 2


def test_periodic_timer_rejects_bad_period():
    with pytest.raises(ValueError):
        PeriodicTimer(0)
    with pytest.raises(ValueError):
        PeriodicTimer(-5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux-only")
def test_timer_slack_set_and_restore():
    before = rtclock.get_timer_slack_ns()
    assert isinstance(before, int) and before > 0
    try:
        assert rtclock.set_timer_slack_ns(1) is True
        assert rtclock.get_timer_slack_ns() == 1
        assert rtclock.set_timer_slack_ns(-1) is False
    finally:
        rtclock.set_timer_slack_ns(before)
    assert rtclock.get_timer_slack_ns() == before


def test_set_sched_fifo_bad_priority_returns_error_string():
    out = rtclock.set_sched_fifo(10_000)
    assert isinstance(out, str) and out.startswith("error")
    out = rtclock.set_sched_fifo("not a number")  # type: ignore[arg-type]
    assert isinstance(out, str)


def test_set_sched_fifo_in_child_process():
    """Real SCHED_FIFO only in a short-lived child, never in the test process itself."""
    code = (
        "import sys; sys.path.insert(0, %r)\n"
        "from common import rtclock\n"
        "r = rtclock.set_sched_fifo(1)\n"
        "d = rtclock.describe_scheduling()\n"
        "print(repr(r)); print(d['policy'], d['priority'])\n"
    ) % str(ROOT)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=20)
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.strip().splitlines()
    result = eval(first)  # int or str, never an exception
    if isinstance(result, int):
        assert result == 1
        assert second == "SCHED_FIFO 1"
    else:
        assert result.startswith("error")


def test_set_cpu_affinity_roundtrip():
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no sched_getaffinity")
    before = sorted(os.sched_getaffinity(0))
    try:
        out = rtclock.set_cpu_affinity(before[:1])
        assert out == before[:1]
        bad = rtclock.set_cpu_affinity([100_000])
        assert isinstance(bad, str) and bad.startswith("error")
        assert rtclock.set_cpu_affinity([]).startswith("error")
    finally:
        os.sched_setaffinity(0, before)


def test_describe_scheduling_keys():
    d = rtclock.describe_scheduling()
    for key in ("pid", "tid", "policy", "priority", "affinity", "timer_slack_ns",
                "clock_nanosleep", "cpu_count"):
        assert key in d
    assert d["pid"] == os.getpid()
    if sys.platform.startswith("linux"):
        assert d["policy"] in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH",
                               "SCHED_IDLE")
        assert isinstance(d["affinity"], list) and d["affinity"]
