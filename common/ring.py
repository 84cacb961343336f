"""Per-tick records off the tick thread: a shared-memory ring drained by a writer process.

:class:`RingRecorder` is a drop-in for :class:`common.record.Recorder` (same constructor,
``append``, ``flush``, ``close``, ``columns``, ``rows_written``, context manager) whose
``append`` only copies the row into shared memory.  A separate, low-priority writer process
(``python -m common.ring --writer``, started with ``subprocess.Popen``: fork + exec, never a
bare fork of a process that holds Zenoh's Rust threads) drains the ring every
``drain_period_s`` and writes the same file as ``Recorder``: an Arrow IPC stream, ``tick``
int64 + float64 columns, the same schema metadata, read by ``record.read_table``.

Producer side (the tick thread)
    ``append(row)`` = one ``struct.pack_into`` into the ring slot + one 8-byte store of the
    head counter.  No syscall, no allocation besides the argument tuple and Python ints, no
    lock, never blocks.  When the ring is full the row is dropped and counted
    (``.dropped``, ``stats()``, and the last batch's metadata in the file) - never silent.
    The ring pages are touched at construction, so the loop takes no page faults on them.

Ring memory
    An anonymous ``memfd`` (Linux; elsewhere a file in /dev/shm or the temp dir, unlinked at
    once) mapped by both processes; its descriptor is handed to the writer with ``pass_fds``.
    It has no name in /dev/shm at any time, so nothing can leak whoever dies: the memory goes
    when the last mapping does.  No ``multiprocessing.shared_memory``, hence no
    resource_tracker (which in 3.11 unlinks or warns in the wrong process).

Layout: a 4096-byte header of native int64 slots, each counter alone on a 128-byte line
(``head`` written by the producer only, ``tail``/``written``/``state`` by the writer only,
``dropped`` by the producer), then ``capacity`` rows of ``len(columns)`` little-endian
float64 (the tick as a float64, exactly as ``Recorder`` packs it; exact below 2**53).
Row ``r`` lives in slot ``r % capacity``; head and tail count rows since the start and
never wrap.  The producer writes row ``head`` only if ``head - tail < capacity``.

Memory ordering (single producer, single consumer, CPython)
    * Each counter is an aligned 8-byte slot written and read through a ``memoryview`` cast
      to ``'q'``: CPython copies it with one 8-byte ``memcpy``, i.e. one aligned 64-bit
      store/load, single-copy atomic on x86-64 and aarch64 - a reader never sees a torn
      counter.  (``struct`` with ``'<q'`` packs byte by byte and could tear; not used for
      counters.)
    * Producer: data (``pack_into``) then head.  Consumer: head then data, and it advances
      ``tail`` only after the rows are in the file.  The stores and loads are made by
      separate C calls of the interpreter, which the C compiler cannot reorder across.
    * x86-64 (TSO): stores become visible in program order and loads are not reordered
      with older loads, so "data, then head" / "head, then data" is enough.
    * aarch64 may reorder store-store and load-load.  The writer therefore never reads rows
      above the head it saw on its *previous* poll (>= ``drain_period_s`` earlier): it went
      through the scheduler in between (a full barrier on its core), and the producer's
      data stores, issued before its head store, have drained long before (the store
      buffer drains in well under a microsecond, and the tick thread itself passes through
      the scheduler every tick when it sleeps).  Its tail store comes after the file
      write's syscalls (kernel locks: release/acquire), so the producer never reuses a
      slot the writer is still reading.  The lag is applied on every architecture (one code
      path, tested here); it costs one poll period of latency in the file.
    * The final drain (``close`` or the producer's death) reads up to the current head with
      no lag: the producer's ``close`` message goes through a pipe, and its death through
      process exit, both of which order all its earlier stores before what the writer
      reads next.

Writer process
    Reads its parameters as one JSON line on stdin, maps the ring, opens the file and
    answers ``ready`` on stdout (the constructor waits for it, so a bad path raises there,
    as with ``Recorder``; with ``wait_ready=False`` the answer is collected later and rows
    appended meanwhile wait in the ring).  Runs at SCHED_BATCH and nice 10 (``writer_policy``: ``batch``,
    ``idle`` or ``normal``; never real time - it leaves an inherited SCHED_FIFO as the first
    thing it does, after the interpreter's start-up, and refuses to run if it cannot), on all CPUs (not the producer's pinned one), timer slack 1 ms.
    Writes a batch when ``flush_ticks`` rows are waiting or the oldest has waited
    ``max_batch_age_s``, and flushes the file after each batch.
    It ends when:
      * the producer closes (``close\\n`` then EOF on stdin): everything is drained, the
        stream is closed (end-of-stream marker), exit 0;
      * the producer dies (EOF on stdin, or ``getppid()`` changes, e.g. after SIGKILL):
        the same full drain - nothing appended is lost - exit 1;
      * SIGTERM/SIGINT/SIGHUP do NOT stop it (start_all stops process groups with SIGTERM
        while the producer is still writing its last rows): it keeps draining until the
        producer closes or dies, at most ``term_grace_s`` (10 s) after the signal, then
        drains, closes the stream and exits 3.
    The last batch carries custom metadata ``ring_rows`` (rows that entered the ring),
    ``ring_dropped`` and ``ring_end`` (``closed``, ``producer_gone``, ``term_grace``); see
    :func:`read_ring_summary`.

If the writer dies, ``append`` goes on filling the ring and then counts drops; ``close``
reports the death (``.error``, one line through ``log``).  ``close`` waits for the writer
(``close_timeout_s``) and checks ``rows_written == appended - dropped``.

``on_flush`` (the live rerun stream): the callable lives in the producer, so it is called
from a daemon "live tap" thread of the producer (SCHED_BATCH, nice 10) that every
``live_period_s`` copies the newest rows out of the ring (under the GIL, so no torn row)
and passes ``{column: float64 ndarray}`` like ``Recorder`` does.  It never holds rows back:
if it falls more than a ring behind it skips (counted in ``stats()["live_skipped"]``); the
file is unaffected.  It runs Python in the producer process, so it competes with the tick
thread for the GIL (the hook's own cost, ~0.1-0.5 ms a call for rerun, is then a GIL hold
the tick thread may wait on); without ``on_flush`` there is no such thread.

Bench: ``python -m common.ring --bench`` prints microseconds per append of ``Recorder`` and
``RingRecorder`` (tight loop and paced at 1 kHz with per-call percentiles).
"""
from __future__ import annotations

import json
import mmap
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

MAGIC = b"TLRING01"
VERSION = 1
HEADER_BYTES = 4096
_LINE = 16                      # int64 slots per 128-byte line
# int64 indexes into the header
_I_VERSION, _I_NCOLS, _I_CAP, _I_ROWSIZE, _I_DATA = 1, 2, 3, 4, 5
_I_HEAD = 1 * _LINE             # producer: rows that entered the ring
_I_TAIL = 2 * _LINE             # writer: rows consumed (in the file)
_I_WRITTEN = 3 * _LINE          # writer: rows written and flushed
_I_DROPPED = 4 * _LINE          # producer: rows dropped, ring full
_I_STATE = 5 * _LINE            # writer state, below
_I_WPID = 6 * _LINE             # writer pid
_I_BATCHES = 7 * _LINE          # writer: batches written

STARTING, RUNNING, DRAINING, DONE, FAILED = 0, 1, 2, 3, -1
_STATE_NAMES = {STARTING: "starting", RUNNING: "running", DRAINING: "draining", DONE: "done",
                FAILED: "failed"}
# writer exit codes
EXIT_CLOSED, EXIT_PRODUCER_GONE, EXIT_ERROR, EXIT_TERM_GRACE = 0, 1, 2, 3
_EXIT_NAMES = {EXIT_CLOSED: "closed", EXIT_PRODUCER_GONE: "producer gone", EXIT_ERROR: "error",
               EXIT_TERM_GRACE: "gave up after SIGTERM grace"}

_MEMFD_NAME = "teleop-ring"


def _ring_fd(size: int) -> int:
    """A file descriptor of ``size`` bytes of shared memory with no name left anywhere."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create(_MEMFD_NAME, os.MFD_CLOEXEC)
    else:                                           # pragma: no cover (not Linux)
        import secrets
        import tempfile
        d = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) \
            else tempfile.gettempdir()
        name = os.path.join(d, f"{_MEMFD_NAME}-{os.getpid()}-{secrets.token_hex(6)}")
        fd = os.open(name, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.unlink(name)
    try:
        os.ftruncate(fd, size)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _map(fd: int, size: int) -> mmap.mmap:
    flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
    return mmap.mmap(fd, size, flags=flags, prot=mmap.PROT_READ | mmap.PROT_WRITE)


def _stderr_log(msg: str):
    print(msg, file=sys.stderr, flush=True)


def _read_line(fd: int, timeout_s: float, buf: bytearray) -> bytes | None:
    """One line from a pipe within ``timeout_s``; None on timeout or EOF (``buf`` keeps
    what came after the line)."""
    end = time.monotonic() + timeout_s
    while b"\n" not in buf:
        left = end - time.monotonic()
        if left <= 0:
            return None
        r, _, _ = select.select([fd], [], [], left)
        if not r:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            return None
        buf += chunk
    line, _, rest = bytes(buf).partition(b"\n")
    buf[:] = rest
    return line


def _lower_thread_priority(policy: str = "batch", nice: int = 10) -> dict:
    """Calling thread to a non-real-time policy and a nice value >= ``nice``.  Never raises;
    returns what was applied."""
    out = {}
    pol = {"batch": "SCHED_BATCH", "idle": "SCHED_IDLE", "normal": "SCHED_OTHER"}.get(policy)
    if pol is None:
        raise ValueError(f"writer policy {policy!r}: expected batch, idle or normal")
    if hasattr(os, "sched_setscheduler") and hasattr(os, pol):
        try:
            os.sched_setscheduler(0, getattr(os, pol), os.sched_param(0))
            out["policy"] = pol
        except OSError as e:
            out["policy_error"] = f"{pol}: {e}"
            try:                                    # at least leave real time
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                out["policy"] = "SCHED_OTHER"
            except OSError:
                pass
    try:
        tid = threading.get_native_id()             # Linux: the nice value is per thread
        cur = os.getpriority(os.PRIO_PROCESS, tid)
        if cur < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        out["nice"] = os.getpriority(os.PRIO_PROCESS, tid)
    except (OSError, AttributeError) as e:
        out["nice_error"] = str(e)
    return out


def _is_realtime() -> bool:
    try:
        return os.sched_getscheduler(0) in (getattr(os, "SCHED_FIFO", -9), getattr(os, "SCHED_RR", -9))
    except (OSError, AttributeError):
        return False


class _LiveTap(threading.Thread):
    """on_flush from the producer's ring, off the tick thread (see the module docstring)."""

    def __init__(self, rec: "RingRecorder", period_s: float, policy: str, nice: int):
        super().__init__(name="ring-live-tap", daemon=True)
        self.rec, self.period_s, self.policy, self.nice = rec, period_s, policy, nice
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.cursor = 0
        self.skipped = 0
        self.calls = 0
        self.failed = None

    def run(self):
        _lower_thread_priority(self.policy, self.nice)
        while not self.stop.wait(self.period_s):
            self.step()

    def step(self):
        with self.lock:
            if self.failed is not None or self.rec._ctr is None:
                return
            import numpy as np
            rec = self.rec
            ctr, cap, rs, mm = rec._ctr, rec._cap, rec._rs, rec._mm
            h = ctr[_I_HEAD]
            start = max(self.cursor, h - cap + 1)
            if start >= h:
                return
            # each slice copy is one C call under the GIL: no row is half written in it
            a, b = start % cap, (h - 1) % cap + 1
            if a < b:
                raw = mm[HEADER_BYTES + a * rs:HEADER_BYTES + b * rs]
            else:
                raw = mm[HEADER_BYTES + a * rs:HEADER_BYTES + cap * rs] + mm[HEADER_BYTES:HEADER_BYTES + b * rs]
            h2 = ctr[_I_HEAD]
            # rows written meanwhile (< h2) overwrote rows < h2 - cap; row h2 may be packed
            # but not yet counted, so keep rows >= h2 - cap + 1
            valid = max(start, h2 - cap + 1)
            self.skipped += valid - self.cursor
            self.cursor = h
            if valid >= h:
                return
            m = np.frombuffer(raw, dtype="<f8").reshape(h - start, len(rec.columns))[valid - start:]
            mt = np.ascontiguousarray(m.T)
            try:
                rec.on_flush({c: mt[i] for i, c in enumerate(rec.columns)})
                self.calls += 1
            except Exception as e:  # the hook must not take the recorder down
                self.failed = f"{type(e).__name__}: {e}"
                rec._log(f"ring recorder {rec.path.name}: on_flush failed, live stream stopped: {self.failed}")


class RingRecorder:
    """Drop-in for :class:`common.record.Recorder`; see the module docstring.

    Extra keyword-only parameters: ``capacity`` (rows in the ring, 8192 = 8 s at 1 kHz),
    ``drain_period_s`` (writer poll), ``max_batch_age_s`` (a batch is written when it has
    ``flush_ticks`` rows or its oldest row has waited this long), ``term_grace_s`` (how long
    the writer keeps draining after SIGTERM), ``close_timeout_s``, ``start_timeout_s``,
    ``writer_policy``/``writer_nice``/``writer_cpus`` (None: every CPU), ``live_period_s``
    (on_flush thread), ``log`` (one-line reports; default stderr), ``wait_ready`` (False:
    return at once - rows may be appended before the writer is up, the ring holds them - and
    let :meth:`wait_ready`, ``flush``, ``stats`` or ``close`` collect the answer, so that
    several recorders start their writers in parallel).
    """

    def __init__(self, path: str | Path, columns: list[str], flush_ticks: int = 100,
                 metadata: dict[str, str] | None = None, on_flush=None, *,
                 capacity: int = 8192, drain_period_s: float = 0.025, max_batch_age_s: float = 0.5,
                 term_grace_s: float = 10.0, close_timeout_s: float = 10.0,
                 start_timeout_s: float = 30.0, writer_policy: str = "batch", writer_nice: int = 10,
                 writer_cpus=None, live_period_s: float = 0.1, log=None, wait_ready: bool = True):
        from .record import check_columns
        check_columns(columns)
        if int(capacity) < 2:
            raise ValueError("ring capacity must be at least 2 rows")
        if writer_policy not in ("batch", "idle", "normal"):
            raise ValueError(f"writer_policy {writer_policy!r}: expected batch, idle or normal")
        self.columns = ["tick", "t_s"] + list(columns)
        self.metadata = dict(metadata or {})
        self.path = Path(path)
        self.flush_ticks = int(flush_ticks)
        self.on_flush = on_flush
        self.capacity = self._cap = int(capacity)
        self.close_timeout_s = float(close_timeout_s)
        self.error: str | None = None
        self._log = log or _stderr_log
        self._row = struct.Struct(f"<{len(self.columns)}d")
        self._rs = self._row.size
        self._pack = self._row.pack_into
        self._tail_seen = 0
        self._closed = False
        self._final: dict | None = None
        self._live = None
        self._proc = None
        self._schema = None

        size = HEADER_BYTES + self._cap * self._rs
        size = (size + mmap.PAGESIZE - 1) // mmap.PAGESIZE * mmap.PAGESIZE
        fd = _ring_fd(size)
        try:
            self._mm = _map(fd, size)
            for off in range(0, size, mmap.PAGESIZE):   # no page fault in the loop
                self._mm[off] = 0
            self._mm[0:8] = MAGIC
            self._ctr = memoryview(self._mm)[:HEADER_BYTES].cast("q")
            for i, v in ((_I_VERSION, VERSION), (_I_NCOLS, len(self.columns)), (_I_CAP, self._cap),
                         (_I_ROWSIZE, self._rs), (_I_DATA, HEADER_BYTES)):
                self._ctr[i] = v
            spec = {"path": os.path.abspath(self.path), "columns": self.columns,
                    "metadata": self.metadata, "flush_ticks": self.flush_ticks, "ppid": os.getpid(),
                    "size": size, "drain_period_s": drain_period_s, "max_batch_age_s": max_batch_age_s,
                    "term_grace_s": term_grace_s, "cpus": sorted(writer_cpus) if writer_cpus is not None else None}
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parents[1])
            env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            self._proc = subprocess.Popen(
                [sys.executable, "-m", f"{__package__ or 'common'}.ring", "--writer", "--fd", str(fd),
                 "--policy", writer_policy, "--nice", str(int(writer_nice))],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,), env=env, close_fds=True)
            self.writer_pid = self._proc.pid
            self._wfd = self._proc.stdin.fileno()
            self._rfd = self._proc.stdout.fileno()
            msg = memoryview((json.dumps(spec) + "\n").encode())
            while msg:
                msg = msg[os.write(self._wfd, msg):]
            os.set_blocking(self._wfd, False)          # flush()/close() never block on it
            self._rbuf = bytearray()
            self._ready: bool | str = False             # True, or why the writer did not start
            self.start_timeout_s = float(start_timeout_s)
            if wait_ready:
                self.wait_ready()
        except BaseException:
            if self._proc is not None and self._proc.poll() is None:
                self._abort()
            self._release()
            raise
        finally:
            os.close(fd)
        if on_flush is not None:
            self._live = _LiveTap(self, live_period_s, writer_policy, writer_nice)
            self._live.start()

    def wait_ready(self) -> None:
        """Wait until the writer has opened the file and written the schema (the constructor
        does unless ``wait_ready=False``); raises OSError if it could not."""
        if self._ready is True:
            return
        if self._ready is False:
            line = _read_line(self._rfd, self.start_timeout_s, self._rbuf)
            if line is not None and line.startswith(b"ready"):
                self._ready = True
                return
            self._ready = line.decode(errors="replace") if line else \
                f"no answer within {self.start_timeout_s:g} s" if self._proc.poll() is None else \
                f"writer exited with {self._proc.returncode}"
            self._abort()
        raise OSError(f"ring recorder {self.path}: writer did not start: {self._ready}")

    # ------------------------------------------------------------------ tick thread
    def append(self, row: tuple):
        """``row`` = (tick, t_s, *values) in column order.  Never blocks; a full ring drops
        the row and counts it."""
        ctr = self._ctr
        try:
            h = ctr[_I_HEAD]
        except TypeError:
            raise ValueError(f"ring recorder {self.path.name}: append after close") from None
        if h - self._tail_seen >= self._cap:
            self._tail_seen = ctr[_I_TAIL]
            if h - self._tail_seen >= self._cap:
                ctr[_I_DROPPED] += 1
                return
        try:
            self._pack(self._mm, HEADER_BYTES + (h % self._cap) * self._rs, *row)
        except struct.error:
            raise ValueError(f"record row has {len(row)} values, expected {len(self.columns)} "
                             f"numbers") from None
        ctr[_I_HEAD] = h + 1                        # publish: after the row's bytes

    # ------------------------------------------------------------------ the rest
    @property
    def dropped(self) -> int:
        return self._final["dropped"] if self._final else self._ctr[_I_DROPPED]

    @property
    def rows_written(self) -> int:
        """Rows the writer has written and flushed to the file."""
        return self._final["written"] if self._final else self._ctr[_I_WRITTEN]

    @property
    def schema(self):
        if self._schema is None:
            import pyarrow as pa
            self._schema = _schema(pa, self.columns, self.metadata)
        return self._schema

    def flush(self, wait: bool = False, timeout_s: float | None = None) -> bool:
        """Ask the writer to write every row appended so far now (one pipe write; not for the
        tick thread).  With ``wait``, wait until they are in the file; returns whether they
        are."""
        if self._closed:
            return self.rows_written == self._final["accepted"]
        self.wait_ready()
        target = self._ctr[_I_HEAD]
        try:                                        # (wait_ready: stdin still open)
            os.write(self._wfd, b"flush\n")
        except (BlockingIOError, BrokenPipeError, OSError):
            pass
        if not wait:
            return self._ctr[_I_WRITTEN] >= target
        end = time.monotonic() + (self.close_timeout_s if timeout_s is None else timeout_s)
        while self._ctr[_I_WRITTEN] < target:
            if time.monotonic() > end or self._proc.poll() is not None:
                return False
            time.sleep(0.002)
        return True

    def stats(self) -> dict:
        """Counters (not for the tick thread: polls the writer, one syscall)."""
        if self._final is not None:
            return dict(self._final)
        try:
            self.wait_ready()
        except OSError:
            pass                                    # reported in "error"/"writer_state"
        ctr = self._ctr
        head, dropped = ctr[_I_HEAD], ctr[_I_DROPPED]
        alive = self._proc.poll() is None
        return {"appended": head + dropped, "accepted": head, "written": ctr[_I_WRITTEN],
                "dropped": dropped, "in_ring": head - ctr[_I_TAIL], "capacity": self._cap,
                "batches": ctr[_I_BATCHES], "writer_pid": self.writer_pid, "writer_alive": alive,
                "writer_state": _STATE_NAMES.get(ctr[_I_STATE], str(ctr[_I_STATE])),
                "writer_exit": None if alive else self._proc.returncode,
                "live_skipped": self._live.skipped if self._live else 0,
                "error": self.error if self._ready is True else f"writer did not start: {self._ready}",
                "closed": False}

    def close(self) -> dict:
        """Signal the writer, wait for it (``close_timeout_s``), check that every accepted row is
        in the file; a problem is reported through ``log`` and kept in ``.error`` (never raised:
        close runs in ``finally`` blocks).  Returns ``stats()``."""
        if self._closed:
            return dict(self._final)
        try:
            self.wait_ready()
        except OSError:
            pass                                    # reported below
        self._closed = True
        if self._live is not None:
            self._live.stop.set()
            self._live.join(timeout=5.0)
            self._live.step()                        # the rows since its last pass
        ctr = self._ctr
        head = ctr[_I_HEAD]
        proc = self._proc
        if not proc.stdin.closed:                   # (closed, and its fd number maybe reused,
            try:                                    # after a failed start)
                os.write(self._wfd, b"close\n")
            except (BlockingIOError, BrokenPipeError, OSError):
                pass
            try:
                proc.stdin.close()
            except OSError:
                pass
        try:
            rc = proc.wait(self.close_timeout_s)
        except subprocess.TimeoutExpired:
            rc = None
        problems = [] if self._ready is True else [f"writer did not start: {self._ready}"]
        written, dropped, state = ctr[_I_WRITTEN], ctr[_I_DROPPED], ctr[_I_STATE]
        if rc is None:
            problems.append(f"writer pid {proc.pid} still running {self.close_timeout_s:g} s after "
                            f"close (left running; it finishes on its own)")
        elif rc != EXIT_CLOSED:
            how = f"killed by signal {-rc}" if rc < 0 else f"exited {rc} ({_EXIT_NAMES.get(rc, '?')})"
            problems.append(f"writer pid {proc.pid} {how} before close")
        if written != head:
            problems.append(f"{head - written} of {head} accepted rows are not in the file")
        if dropped:
            problems.append(f"{dropped} rows dropped (ring of {self._cap} full)")
        self.error = "; ".join(problems) or None
        self._final = {"appended": head + dropped, "accepted": head, "written": written,
                       "dropped": dropped, "in_ring": head - ctr[_I_TAIL], "capacity": self._cap,
                       "batches": ctr[_I_BATCHES], "writer_pid": proc.pid, "writer_alive": rc is None,
                       "writer_state": _STATE_NAMES.get(state, str(state)), "writer_exit": rc,
                       "live_skipped": self._live.skipped if self._live else 0,
                       "error": self.error, "closed": True}
        if not proc.stdout.closed:
            try:
                proc.stdout.close()
            except OSError:
                pass
        self._release()
        if self.error:
            self._log(f"ring recorder {self.path.name}: {self.error}")
        return dict(self._final)

    def _abort(self):
        """Start-up failed: stop the writer we started (by its pid)."""
        try:
            self._proc.kill()
            self._proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            pass
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def _release(self):
        if getattr(self, "_live", None) is not None:
            lock = self._live.lock
        else:
            lock = threading.Lock()
        with lock:
            ctr, self._ctr = getattr(self, "_ctr", None), None
            if ctr is not None:
                ctr.release()
            mm, self._mm = getattr(self, "_mm", None), None
            if mm is not None:
                mm.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _schema(pa, columns, metadata):
    fields = [pa.field("tick", pa.int64())] + [pa.field(c, pa.float64()) for c in columns[1:]]
    return pa.schema(fields, metadata=metadata or {})


def read_ring_summary(path: str | Path) -> dict | None:
    """The ring's end report kept in the last batch of a RingRecorder file:
    ``{"ring_rows", "ring_dropped", "ring_end"}`` (None if the stream did not end cleanly
    or was written by ``Recorder``)."""
    import pyarrow as pa
    import pyarrow.ipc as ipc
    last = None
    with pa.OSFile(str(path), "rb") as f:
        try:
            reader = ipc.open_stream(f)
            while True:
                _, md = reader.read_next_batch_with_custom_metadata()
                last = md
        except StopIteration:
            pass
        except (pa.ArrowInvalid, OSError):
            return None
    if not last or b"ring_end" not in last:
        return None
    d = {k.decode(): v.decode() for k, v in last.items()}
    return {"ring_rows": int(d["ring_rows"]), "ring_dropped": int(d["ring_dropped"]),
            "ring_end": d["ring_end"]}


# ====================================================================== writer process
_term_at: float | None = None


def _on_term(signum, frame):
    global _term_at
    if _term_at is None:
        _term_at = time.monotonic()
        print(f"ring writer pid {os.getpid()}: {signal.Signals(signum).name} received; draining until "
              f"the producer closes (at most the grace period)", file=sys.stderr, flush=True)


def _writer_main(fd: int, policy: str, nice: int) -> int:
    pri = _lower_thread_priority(policy, nice)      # first: it may have inherited SCHED_FIFO
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, _on_term)
    out = sys.stdout.buffer
    lines = bytearray()

    def say(msg: str):
        try:
            out.write(msg.encode() + b"\n")
            out.flush()
        except (BrokenPipeError, OSError):
            pass

    line = _read_line(0, 60.0, lines)
    if line is None:
        say("error no parameters on stdin")
        return EXIT_ERROR
    spec = json.loads(line)
    ppid = int(spec["ppid"])
    try:
        if _is_realtime():
            say(f"error cannot leave real-time scheduling: {pri}")
            return EXIT_ERROR
        try:
            cpus = spec["cpus"] if spec["cpus"] is not None else range(os.cpu_count() or 1)
            os.sched_setaffinity(0, set(cpus))
        except (OSError, AttributeError, ValueError):
            pass                                    # keep the inherited affinity
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(29, 1_000_000, 0, 0, 0)   # PR_SET_TIMERSLACK
        except Exception:
            pass
        mm = _map(fd, int(spec["size"]))
        os.close(fd)
        if mm[0:8] != MAGIC:
            say("error not a ring (bad magic)")
            return EXIT_ERROR
        ctr = memoryview(mm)[:HEADER_BYTES].cast("q")
        ncols, cap, rs, data = ctr[_I_NCOLS], ctr[_I_CAP], ctr[_I_ROWSIZE], ctr[_I_DATA]
        columns = spec["columns"]
        if ncols != len(columns) or rs != 8 * ncols:
            say("error ring header does not match the columns")
            return EXIT_ERROR
        import numpy as np
        import pyarrow as pa
        import pyarrow.ipc as ipc

        from .record import arrow_columns
        schema = _schema(pa, columns, spec["metadata"])
        sink = pa.OSFile(spec["path"], "wb")
        w = ipc.new_stream(sink, schema)
        sink.flush()
    except Exception as e:
        say(f"error {type(e).__name__}: {e}")
        return EXIT_ERROR
    ctr[_I_WPID] = os.getpid()
    ctr[_I_STATE] = RUNNING
    say(f"ready {os.getpid()}")

    def write(a: int, b: int, md: dict | None = None):
        n = b - a
        if n <= 0 and md is None:
            return
        m = np.empty((max(n, 0), ncols))
        done = 0
        while done < n:                             # one or two contiguous pieces
            slot = (a + done) % cap
            k = min(n - done, cap - slot)
            v = np.frombuffer(mm, dtype="<f8", count=k * ncols, offset=data + slot * rs)
            m[done:done + k] = v.reshape(k, ncols)
            del v
            done += k
        mt = np.ascontiguousarray(m.T)
        w.write_batch(pa.record_batch(arrow_columns(mt), schema=schema), custom_metadata=md)
        sink.flush()
        if n > 0:
            ctr[_I_TAIL] = b                        # after the write: slots may be reused
            ctr[_I_WRITTEN] += n
        ctr[_I_BATCHES] += 1

    period = float(spec["drain_period_s"])
    max_age = float(spec["max_batch_age_s"])
    grace = float(spec["term_grace_s"])
    flush_ticks = max(1, int(spec["flush_ticks"]))
    poller = select.poll()
    poller.register(0, select.POLLIN | select.POLLHUP | select.POLLERR)
    prev_head = ctr[_I_HEAD]
    waiting_since = None
    got_close = False
    end = None
    code = EXIT_CLOSED
    try:
        while end is None:
            flush_now = False
            eof = False
            for _ev in poller.poll(period * 1000.0):
                chunk = os.read(0, 4096)
                if not chunk:
                    eof = True
                lines += chunk
            while b"\n" in lines:                  # (also what came with the parameters)
                msg, _, rest = bytes(lines).partition(b"\n")
                lines[:] = rest
                if msg == b"close":
                    got_close = True
                elif msg == b"flush":
                    flush_now = True
            if eof:
                end = "closed" if got_close else "producer_gone"
            if end is None and os.getppid() != ppid:
                end = "producer_gone"
            if end is None and _term_at is not None and time.monotonic() - _term_at > grace:
                end = "term_grace"
            if end is not None:
                break
            h = ctr[_I_HEAD]
            # lag of one poll (aarch64 ordering, module docstring); a flush request came
            # through the pipe, after which the current head is safe
            limit = h if flush_now else prev_head
            prev_head = h
            tail = ctr[_I_TAIL]
            n = limit - tail
            if n > 0:
                now = time.monotonic()
                if waiting_since is None:
                    waiting_since = now
                if flush_now or n >= flush_ticks or now - waiting_since >= max_age:
                    write(tail, limit)
                    waiting_since = None if limit == h else now
        ctr[_I_STATE] = DRAINING
        h = ctr[_I_HEAD]
        md = {"ring_rows": str(h), "ring_dropped": str(ctr[_I_DROPPED]), "ring_end": end}
        write(ctr[_I_TAIL], h, md)
        w.close()
        sink.close()
        ctr[_I_STATE] = DONE
        if end == "producer_gone":
            code = EXIT_PRODUCER_GONE
            print(f"ring writer pid {os.getpid()}: producer {ppid} gone; {spec['path']} closed with "
                  f"{ctr[_I_WRITTEN]} rows ({ctr[_I_DROPPED]} dropped)", file=sys.stderr, flush=True)
        elif end == "term_grace":
            code = EXIT_TERM_GRACE
            print(f"ring writer pid {os.getpid()}: producer {ppid} still writing {grace:g} s after "
                  f"SIGTERM; {spec['path']} closed with {ctr[_I_WRITTEN]} rows", file=sys.stderr,
                  flush=True)
    except Exception as e:
        ctr[_I_STATE] = FAILED
        print(f"ring writer pid {os.getpid()}: {spec['path']}: {type(e).__name__}: {e}",
              file=sys.stderr, flush=True)
        return EXIT_ERROR
    return code


# ====================================================================== bench
def _bench(rows: int, cols: int, seconds: float, capacity: int) -> None:
    import gc
    import tempfile

    import numpy as np

    from .record import Recorder

    names = [f"c{i}" for i in range(cols)]
    rng = np.random.default_rng(1)
    data = [(k, k * 1e-3) + tuple(float(x) for x in rng.standard_normal(cols)) for k in range(rows)]
    pc = time.perf_counter_ns

    def tight(rec):
        app = rec.append
        gc.disable()
        t0 = pc()
        for r in data:
            app(r)
        t1 = pc()
        gc.enable()
        return (t1 - t0) / 1e3 / rows

    def paced(rec, n):
        app = rec.append
        per = np.empty(n)
        period = 1_000_000
        nxt = time.monotonic_ns()
        gc.disable()
        for i in range(n):
            nxt += period
            d = nxt - time.monotonic_ns()
            if d > 0:
                time.sleep(d / 1e9)
            r = data[i % rows]
            t0 = pc()
            app(r)
            per[i] = pc() - t0
        gc.enable()
        return per / 1e3

    n_paced = int(seconds * 1000)
    print(f"append of a row of {cols + 2} float64 (tick, t_s, {cols} values); flush_ticks 100; "
          f"ring capacity {capacity}")
    print("paced: per-call times at 1 kHz; '100th': mean of every 100th call (those on which "
          "Recorder writes its batch)")
    print(f"{'us per append':38s}{'mean':>9s}{'p50':>9s}{'p99':>9s}{'p99.9':>9s}{'max':>9s}"
          f"{'100th':>9s}")
    with tempfile.TemporaryDirectory() as d:
        for name, make in (
                ("record.Recorder", lambda p: Recorder(p, names, 100, {"bench": "1"})),
                ("ring.RingRecorder", lambda p: RingRecorder(p, names, 100, {"bench": "1"},
                                                             capacity=max(capacity, rows)))):
            rec = make(Path(d) / f"{name}.arrows")
            mean = tight(rec)
            rec.close()
            print(f"{name + ', tight loop, ' + str(rows) + ' rows':38s}{mean:9.3f}")
            rec = make(Path(d) / f"{name}_paced.arrows")
            per = paced(rec, n_paced)
            st = rec.close()
            extra = f"   dropped {st['dropped']}, written {st['written']}" if isinstance(st, dict) else ""
            print(f"{name + ', paced 1 kHz, ' + str(n_paced) + ' rows':38s}{per.mean():9.3f}"
                  f"{np.percentile(per, 50):9.3f}{np.percentile(per, 99):9.3f}"
                  f"{np.percentile(per, 99.9):9.3f}{per.max():9.1f}{per[99::100].mean():9.1f}{extra}")


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m common.ring", description=__doc__.split("\n\n")[0])
    ap.add_argument("--writer", action="store_true", help="(internal) run as the ring's writer process")
    ap.add_argument("--fd", type=int, help="(internal) the ring's file descriptor")
    ap.add_argument("--policy", default="batch", choices=("batch", "idle", "normal"),
                    help="(internal) the writer's scheduling policy")
    ap.add_argument("--nice", type=int, default=10, help="(internal) the writer's nice value")
    ap.add_argument("--bench", action="store_true", help="print us/append of Recorder and RingRecorder")
    ap.add_argument("--rows", type=int, default=20000, help="bench: rows of the tight loop")
    ap.add_argument("--cols", type=int, default=34, help="bench: value columns (34: the slave)")
    ap.add_argument("--seconds", type=float, default=3.0, help="bench: length of the 1 kHz paced part")
    ap.add_argument("--capacity", type=int, default=8192, help="bench: ring capacity")
    a = ap.parse_args(argv)
    if a.writer:
        if a.fd is None:
            ap.error("--writer needs --fd")
        return _writer_main(a.fd, a.policy, a.nice)
    if a.bench:
        _bench(a.rows, a.cols, a.seconds, a.capacity)
        return 0
    ap.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
