"""Tests of common.ring: the shared-memory ring recorder and its writer process.

Every writer is a child of the process that made it; a test stops or signals only the pid
it created (``rec.writer_pid``, or the pid its own producer subprocess printed), and waits
for it.  No test asserts a wall-clock figure: waits are bounded, and only their outcome is
checked.
"""
from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pyarrow as pa
import pytest

from common.record import Recorder, read_table, to_arrays
from common.ring import RingRecorder, read_ring_summary
from conftest import ROOT

COLS = ["a_m", "b_n", "c"]
SPECIAL = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1.7976931348623157e308, -1e-300]


def rows(n: int, start: int = 0):
    """Ticks far above 2**31 (int64 through the float64 slot: exact below 2**53) and values
    that a lossy path would change: NaN, infinities, -0.0, a subnormal, the largest double."""
    for k in range(start, start + n):
        yield (2**40 + k, k * 1e-3, np.sin(0.1 * k) * 1e-7, SPECIAL[k % len(SPECIAL)], float(k) ** 0.5)


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


def proc_state(pid: int) -> str | None:
    """State letter of /proc/<pid>/stat, None if the pid is gone."""
    try:
        s = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return s.rsplit(")", 1)[1].split()[0]


def wait_state(pid: int, ok, timeout_s: float = 20.0) -> str | None:
    end = time.monotonic() + timeout_s
    while True:
        st = proc_state(pid)
        if ok(st) or time.monotonic() > end:
            return st
        time.sleep(0.005)


def wait_gone(pid: int, timeout_s: float = 20.0) -> bool:
    """An orphaned writer is reaped by whoever is pid 1 here; a zombie counts as gone."""
    return wait_state(pid, lambda st: st in (None, "Z", "X"), timeout_s) in (None, "Z", "X")


def ring_mappings(pid: int | str = "self") -> list[str]:
    try:
        maps = pathlib.Path(f"/proc/{pid}/maps").read_text().splitlines()
    except FileNotFoundError:
        return []
    return [m for m in maps if "teleop-ring" in m]


def ring_fds(pid: int | str = "self") -> list[str]:
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if "teleop-ring" in target:
            out.append(target)
    return out


def shm_entries() -> set[str]:
    return {n for n in os.listdir("/dev/shm") if "teleop-ring" in n} if os.path.isdir("/dev/shm") else set()


@pytest.fixture
def stopped_pids():
    """Pids a test SIGSTOPped: continued whatever happens."""
    pids = []
    yield pids
    for pid in pids:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


# --------------------------------------------------------------------------- round trip
def test_round_trip_bit_identical_to_recorder(tmp_path):
    n = 1234
    meta = {"mode": "test", "process": "slave", "run": "r1"}
    with Recorder(tmp_path / "ref.arrows", COLS, 100, meta) as ref:
        for r in rows(n):
            ref.append(r)
    with RingRecorder(tmp_path / "ring.arrows", COLS, 100, meta) as rec:
        assert rec.columns == ref.columns
        for r in rows(n):
            rec.append(r)
        st = rec.close()
    assert st["error"] is None and st["writer_exit"] == 0
    assert (rec.rows_written, rec.dropped, st["appended"], st["written"]) == (n, 0, n, n)
    t_ref, c_ref = read_table(tmp_path / "ref.arrows")
    t, c = read_table(tmp_path / "ring.arrows")
    assert c and c_ref
    assert t.schema.equals(t_ref.schema, check_metadata=True)
    assert t.schema.field("tick").type == pa.int64()
    assert t.num_rows == n
    a, b = to_arrays(t), to_arrays(t_ref)
    assert np.array_equal(a["tick"], 2**40 + np.arange(n))
    for col in t.column_names:
        assert np.array_equal(bits(a[col]), bits(b[col])), col
    assert read_ring_summary(tmp_path / "ring.arrows") == {"ring_rows": n, "ring_dropped": 0,
                                                          "ring_end": "closed"}
    assert read_ring_summary(tmp_path / "ref.arrows") is None


def test_rejects_like_recorder(tmp_path):
    for bad in (["tick", "x"], ["t_s"], ["x", "x"]):
        with pytest.raises(ValueError):
            RingRecorder(tmp_path / "bad.arrows", bad)
    with pytest.raises(OSError):                    # the writer cannot open the file
        RingRecorder(tmp_path / "no" / "such" / "dir.arrows", COLS)
    rec = RingRecorder(tmp_path / "r.arrows", COLS)
    with pytest.raises(ValueError):
        rec.append((0, 0.0, 1.0))                   # too short
    rec.append((0, 0.0, 1.0, 2.0, 3.0))
    st = rec.close()
    assert st["written"] == 1 and st["error"] is None
    with pytest.raises(ValueError):
        rec.append((1, 1e-3, 1.0, 2.0, 3.0))        # after close
    assert rec.close() == st                        # idempotent


def test_writers_start_in_parallel_without_waiting(tmp_path):
    """wait_ready=False: rows appended before the writer is up wait in the ring; a writer
    that cannot start is reported by close (never raised there)."""
    recs = [RingRecorder(tmp_path / f"r{i}.arrows", COLS, 100, wait_ready=False) for i in range(2)]
    for rec in recs:
        for r in rows(150):
            rec.append(r)
    for rec in recs:
        st = rec.close()
        assert st["error"] is None and st["written"] == 150
    assert all(read_table(tmp_path / f"r{i}.arrows")[0].num_rows == 150 for i in range(2))
    msgs = []
    bad = RingRecorder(tmp_path / "no" / "dir.arrows", COLS, wait_ready=False, log=msgs.append)
    bad.append((0, 0.0, 1.0, 2.0, 3.0))
    with pytest.raises(OSError):
        bad.wait_ready()
    st = bad.close()
    assert "writer did not start" in st["error"] and st["written"] == 0
    assert msgs and "writer did not start" in msgs[0]


def test_flush_wait_makes_rows_readable_mid_run(tmp_path):
    p = tmp_path / "r.arrows"
    with RingRecorder(p, COLS, 100) as rec:
        for r in rows(250):
            rec.append(r)
        assert rec.flush(wait=True)
        assert rec.rows_written == 250
        t, complete = read_table(p)                 # still being written: no end marker yet
        assert t.num_rows == 250 and not complete
        for r in rows(50, 250):
            rec.append(r)
    t, complete = read_table(p)
    assert complete and t.num_rows == 300


def test_on_flush_live_tap_delivers_every_row(tmp_path):
    got = []
    with RingRecorder(tmp_path / "r.arrows", COLS, 100, on_flush=got.append,
                      live_period_s=0.01) as rec:
        for i, r in enumerate(rows(600)):
            rec.append(r)
            if i % 50 == 0:
                time.sleep(0.003)
        st = rec.close()
    assert st["live_skipped"] == 0 and st["error"] is None
    assert got and all(set(g) == set(rec.columns) for g in got)
    live = {c: np.concatenate([g[c] for g in got]) for c in rec.columns}
    file = to_arrays(read_table(tmp_path / "r.arrows")[0])
    assert np.array_equal(live["tick"].astype(np.int64), file["tick"])
    for c in rec.columns[1:]:
        assert np.array_equal(bits(live[c]), bits(file[c])), c


# --------------------------------------------------------------------------- drops
def test_ring_full_drops_are_counted_exactly_with_a_stalled_writer(tmp_path, stopped_pids):
    cap, extra = 64, 10
    p = tmp_path / "r.arrows"
    rec = RingRecorder(p, COLS, 100, capacity=cap, log=lambda m: None)
    pid = rec.writer_pid
    os.kill(pid, signal.SIGSTOP)
    stopped_pids.append(pid)
    assert wait_state(pid, lambda st: st in ("T", "t")) in ("T", "t")
    for r in rows(cap + extra):                     # never blocks on the stopped writer
        rec.append(r)
    assert rec.dropped == extra
    st = rec.stats()
    assert (st["appended"], st["accepted"], st["dropped"], st["in_ring"]) == (cap + extra, cap, extra, cap)
    os.kill(pid, signal.SIGCONT)
    st = rec.close()
    assert st["written"] == cap == st["appended"] - st["dropped"]
    assert st["writer_exit"] == 0
    assert f"{extra} rows dropped" in st["error"]   # reported, not silent
    t, complete = read_table(p)
    assert complete
    assert np.array_equal(to_arrays(t)["tick"], 2**40 + np.arange(cap))   # the first rows kept
    assert read_ring_summary(p) == {"ring_rows": cap, "ring_dropped": extra, "ring_end": "closed"}


def test_dead_writer_append_keeps_working_and_close_reports(tmp_path):
    cap = 16
    p = tmp_path / "r.arrows"
    msgs = []
    rec = RingRecorder(p, COLS, 100, capacity=cap, log=msgs.append)
    for r in rows(5):
        rec.append(r)
    assert rec.flush(wait=True)
    os.kill(rec.writer_pid, signal.SIGKILL)
    rec._proc.wait(20)
    for r in rows(cap + 3, 5):                      # ring fills, then drops; never raises
        rec.append(r)
    st = rec.close()
    assert (st["dropped"], st["written"], st["accepted"]) == (3, 5, 5 + cap)
    assert "killed by signal 9" in st["error"] and f"{cap} of {5 + cap} accepted rows" in st["error"]
    assert msgs and "killed by signal 9" in msgs[0]
    t, complete = read_table(p)                     # the batch written before the kill
    assert t.num_rows == 5 and not complete


# --------------------------------------------------------------------------- signals
def test_writer_keeps_draining_after_sigterm_until_close(tmp_path):
    p = tmp_path / "r.arrows"
    n1, n2 = 300, 400
    with RingRecorder(p, COLS, 100) as rec:
        for r in rows(n1):
            rec.append(r)
        os.kill(rec.writer_pid, signal.SIGTERM)
        for i, r in enumerate(rows(n2, n1)):        # the producer still writes its last rows
            rec.append(r)
            if i % 20 == 0:
                time.sleep(0.002)
        assert rec._proc.poll() is None             # still there
        st = rec.close()
    assert st["error"] is None and st["writer_exit"] == 0
    assert st["written"] == n1 + n2
    t, complete = read_table(p)
    assert complete
    assert np.array_equal(to_arrays(t)["tick"], 2**40 + np.arange(n1 + n2))


def test_writer_sigterm_grace_is_bounded(tmp_path):
    cap = 32
    p = tmp_path / "r.arrows"
    rec = RingRecorder(p, COLS, 100, capacity=cap, term_grace_s=0.3, log=lambda m: None)
    for r in rows(20):
        rec.append(r)
    os.kill(rec.writer_pid, signal.SIGTERM)
    assert rec._proc.wait(20) == 3                  # drained, closed the stream, gave up
    assert rec.rows_written == 20
    for r in rows(cap + 5, 20):
        rec.append(r)
    st = rec.close()
    assert (st["dropped"], st["written"]) == (5, 20)
    assert "exited 3" in st["error"]
    t, complete = read_table(p)
    assert complete and t.num_rows == 20
    assert read_ring_summary(p)["ring_end"] == "term_grace"


PRODUCER = textwrap.dedent("""
    import os, signal, sys, time
    from common.ring import RingRecorder
    path, n = sys.argv[1], int(sys.argv[2])
    rec = RingRecorder(path, ["a_m", "b_n", "c"], 100)
    print(rec.writer_pid, flush=True)
    for k in range(n):
        rec.append((2**40 + k, k * 1e-3, float(k), -float(k), k * 0.5))
        if k == n // 2:
            time.sleep(0.3)       # the writer writes some batches; the rest stays in the ring
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_producer_sigkill_loses_nothing_and_leaks_nothing(tmp_path):
    p = tmp_path / "r.arrows"
    n = 5000
    shm_before = shm_entries()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    prod = subprocess.Popen([sys.executable, "-c", PRODUCER, str(p), str(n)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=ROOT, env=env)
    try:
        out, err = prod.communicate(timeout=60)     # stderr stays open until the writer exits
    finally:
        if prod.poll() is None:
            prod.kill()
            prod.wait()
    assert prod.returncode == -signal.SIGKILL, err.decode()
    wpid = int(out.split()[0])
    assert wait_gone(wpid), f"writer {wpid} still running"
    assert b"producer" in err and b"gone" in err    # the writer said what happened
    t, complete = read_table(p)
    assert complete
    a = to_arrays(t)
    k = np.arange(n)
    assert np.array_equal(a["tick"], 2**40 + k)
    assert np.array_equal(a["a_m"], k.astype(float)) and np.array_equal(a["c"], k * 0.5)
    assert read_ring_summary(p) == {"ring_rows": n, "ring_dropped": 0, "ring_end": "producer_gone"}
    assert shm_entries() == shm_before


# --------------------------------------------------------------------------- resources
def test_no_shared_memory_leak(tmp_path):
    shm_before = shm_entries()
    assert not ring_mappings() and not ring_fds()
    rec = RingRecorder(tmp_path / "r.arrows", COLS)
    pid = rec.writer_pid
    # mapped by both, but with no name anywhere (a memfd): nothing can be left behind
    assert ring_mappings() and ring_mappings(pid)
    assert all("(deleted)" in m or "memfd:" in m for m in ring_mappings() + ring_mappings(pid))
    assert shm_entries() == shm_before
    for r in rows(10):
        rec.append(r)
    rec.close()
    assert proc_state(pid) is None                  # waited for: no zombie
    assert not ring_mappings() and not ring_fds()
    assert shm_entries() == shm_before


def test_writer_is_never_real_time(tmp_path):
    """Even when made by a SCHED_FIFO thread (whose policy a child inherits), the writer runs
    SCHED_BATCH at nice >= 10."""
    box = {}

    def make():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))   # this thread only
            box["fifo"] = True
        except (PermissionError, OSError):
            box["fifo"] = False
        box["rec"] = RingRecorder(tmp_path / "r.arrows", COLS)

    th = threading.Thread(target=make)
    th.start()
    th.join(60)
    rec = box["rec"]
    try:
        pid = rec.writer_pid
        assert os.sched_getscheduler(pid) == os.SCHED_BATCH
        assert os.getpriority(os.PRIO_PROCESS, pid) >= 10
    finally:
        rec.close()
