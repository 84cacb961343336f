"""``teleop bench [--quick] [--out DIR]``: the emulator's timing next to this machine's floors.

Everything is measured in the same run, on loopback only, with bounded counts and times:

* **floors** - wake-up lateness of a bare 1 kHz loop using the runtime's own sleep
  (:class:`common.rtclock.PeriodicTimer`, absolute ``clock_nanosleep``, timer slack 1 ns),
  one process alone and three processes at once (on the emulator's phases 0, 0.5, 0);
  ``cyclictest`` when it is installed (its absence is recorded otherwise); a plain AF_UNIX
  datagram round trip between two Python processes; the Zenoh round trip over each
  transport the runtime supports (unixsock, tcp/127.0.0.1) with the runtime's settings
  (:meth:`common.transport.Bus.mesh`, express publishers, congestion BLOCK, FIFO
  subscribers, blocking ``recv``).  Pings are paced at 1 kHz like the emulator's traffic
  and carry the size of the largest link message.
* **emulator** - ``teleop start`` on the scenario (quick: 3000 ticks, full: the whole run)
  in real time, idle and under a bounded background CPU load (busy child processes that
  end by themselves and are killed by PID afterwards), plus one lock-step run for its speed.
  Read back from each run directory: per process lateness, input wait, compute time and
  overruns (``timing_<name>.arrows``); per link one-way latency (``meta_<name>.json``
  summary: p50, p99, max) and fresh-input rate; a *derived* plant -> slave -> plant loop
  latency.
* **ratios** of each emulator figure to its floor.

Outputs in ``--out`` (default ``runs/bench-<timestamp>``): ``bench.json`` (top-level keys
``machine``, ``floors``, ``emulator``, ``ratios``; every latency an object ``{p50_us, p90_us,
p99_us, p999_us, max_us, n}`` from an HDR histogram), ``bench.md`` (tables), PNG
histograms (log-scale counts), ``floors_raw.npz`` and the emulator run directories.
docs/bench.md explains every figure.  Nothing here asserts a timing: on a shared machine
the harness reports, it does not judge.

The same module is the child process of the floor measurements
(``python -m harness.bench --child loop|unix-echo|zenoh-echo|burn ...``); every child ends
by itself (bounded ticks, idle timeout, parent watchdog) and is also stopped by PID.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common import rtclock
from common.config import DEFAULT_SCENARIO
from common.nodes import NAMES

ROOT = Path(__file__).resolve().parents[1]

PERIOD_NS = 1_000_000                 # 1 kHz, like the emulator
HDR_LOWEST_NS = 1
HDR_HIGHEST_NS = 60_000_000_000       # 60 s, values are recorded in ns
HDR_DIGITS = 3
PERCENTILES = (("p50_us", 50.0), ("p90_us", 90.0), ("p99_us", 99.0), ("p999_us", 99.9))
LATENCY_KEYS = ("p50_us", "p90_us", "p99_us", "p999_us", "max_us", "n")
PACKAGES = ("eclipse-zenoh", "numpy", "rerun-sdk", "python-can", "hdrhistogram", "matplotlib",
            "pyarrow")
LOOP3_PHASES = (0.0, 0.5, 0.0)        # plant, slave, master phases of the emulator


@dataclass
class BenchConfig:
    """Counts and durations of one bench run (all bounded)."""
    quick: bool = False
    loop_ticks: int = 10_000          # bare loop alone
    loop3_ticks: int = 10_000         # each of the three loops
    cyclictest_loops: int = 10_000
    unix_pings: int = 5_000
    zenoh_pings: int = 5_000
    warmup: int = 50
    transports: tuple = ("unixsock", "tcp")
    emulator_ticks: int | None = None  # None: the scenario's whole run
    lockstep_ticks: int | None = None
    load_procs: int = 1
    scenario: str = str(DEFAULT_SCENARIO)
    run_emulator: bool = True
    keep_rrd: bool = False            # keep the emulator runs' rerun recordings (*.rrd)
    soak_runs: int = 3                # harness.soak section: real-time runs beside load_procs burners
    soak_floor_s: float = 2.0         # its bare-loop floor, per condition

    @classmethod
    def for_mode(cls, quick: bool, scenario: str | None = None) -> "BenchConfig":
        cpus = os.cpu_count() or 1
        c = cls(quick=quick, scenario=str(scenario or DEFAULT_SCENARIO),
                load_procs=1 if cpus <= 2 else 2)
        if quick:
            c.loop_ticks = c.loop3_ticks = c.cyclictest_loops = 3_000
            c.unix_pings = c.zenoh_pings = 1_000
            c.emulator_ticks = 3_000
            c.lockstep_ticks = 2_000
            c.soak_runs = 0               # the soak section is not part of --quick (teleop soak)
        return c


# =========================================================================== percentiles


def new_histogram():
    from hdrh.histogram import HdrHistogram
    return HdrHistogram(HDR_LOWEST_NS, HDR_HIGHEST_NS, HDR_DIGITS)


def empty_latency() -> dict:
    return {**{k: None for k in LATENCY_KEYS[:-1]}, "n": 0}


def histogram_from_us(values_us) -> tuple[object, int]:
    """An HDR histogram (ns units) of ``values_us``; returns (histogram, n recorded).
    Non-finite values are skipped; negatives count as 0, values above 60 s as 60 s."""
    v = np.asarray(values_us, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    h = new_histogram()
    if not len(v):
        return h, 0
    ns = np.clip(np.rint(v * 1000.0), 0, HDR_HIGHEST_NS).astype(np.int64)
    vals, counts = np.unique(ns, return_counts=True)
    for x, c in zip(vals.tolist(), counts.tolist()):
        h.record_value(x, c)
    return h, int(len(v))


def summary_from_histogram(h) -> dict:
    """``{p50_us, p90_us, p99_us, p999_us, max_us, n}`` of an HDR histogram in ns.  HDR
    semantics: the value at percentile p is the highest value equivalent (within 3
    significant digits) to the smallest recorded value with at least p % of the samples at
    or below it."""
    n = int(h.get_total_count())
    if n == 0:
        return empty_latency()
    ps = h.get_percentile_to_value_dict([p for _, p in PERCENTILES])
    out = {k: round(ps[p] / 1000.0, 3) for k, p in PERCENTILES}
    out["max_us"] = round(h.get_max_value() / 1000.0, 3)
    out["n"] = n
    return out


def latency_summary(values_us) -> dict:
    """The latency object of ``values_us`` (microseconds), computed from an HDR histogram."""
    h, n = histogram_from_us(values_us)
    return summary_from_histogram(h) if n else empty_latency()


def summary_from_meta(lat: dict | None, n: int | None, note: str) -> dict:
    """A latency object from a runtime summary that only has p50, p99 and max: the
    percentiles it lacks are None and ``source`` says so."""
    lat = lat or {}
    f = lambda k: (float(lat[k]) if lat.get(k) is not None else None)  # noqa: E731
    return {"p50_us": f("p50"), "p90_us": None, "p99_us": f("p99"), "p999_us": None,
            "max_us": f("max"), "n": int(n or 0), "source": note}


def is_latency(obj) -> bool:
    return isinstance(obj, dict) and all(k in obj for k in LATENCY_KEYS)


def ratio(num, den) -> float | None:
    """``num / den`` or None when either is missing, non-finite, or ``den <= 0``."""
    try:
        a, b = float(num), float(den)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return None
    return a / b


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


# =========================================================================== progress


class Progress:
    def __init__(self, stream=None, quiet=False):
        self.t0 = time.monotonic()
        self.stream = stream or sys.stdout
        self.quiet = quiet

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def say(self, msg: str):
        if not self.quiet:
            print(f"[{self.elapsed():6.1f} s] {msg}", file=self.stream, flush=True)

    def note(self, msg: str):
        if not self.quiet:
            print(f"{'':11s}{msg}", file=self.stream, flush=True)


def _fmt_lat(obj, keys=("p50_us", "p99_us", "max_us")) -> str:
    if not is_latency(obj) or not obj["n"]:
        return "no samples"
    parts = []
    for k in keys:
        v = obj.get(k)
        parts.append(f"{k[:-3]} {v:.0f}" if v is not None else f"{k[:-3]} -")
    return " ".join(parts) + f" us (n={obj['n']})"


# =========================================================================== children


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Children:
    """Child processes of this bench run; each in its own session, stopped by PID group."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, argv, *, stdout=subprocess.DEVNULL, stderr=None) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=str(ROOT), env=_child_env(), stdout=stdout,
                             stderr=stderr if stderr is not None else subprocess.DEVNULL,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def bench_child(self, kind: str, *args, **kw) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "harness.bench", "--child", kind, *map(str, args)], **kw)

    @staticmethod
    def stop(p: subprocess.Popen, sig=signal.SIGTERM, grace_s: float = 3.0):
        from common.procutil import stop_groups
        stop_groups([p], sig, grace_s)

    def stop_all(self):
        for p in self.procs:
            self.stop(p)
        self.procs = [p for p in self.procs if p.poll() is None]


def _parent_watchdog(idle_s: float | None = None, last=None):
    """In a child: exit when the parent is gone, or when idle longer than ``idle_s``."""
    parent = os.getppid()

    def run():
        while True:
            time.sleep(0.25)
            if os.getppid() != parent:
                os._exit(2)
            if idle_s is not None and last is not None and time.monotonic() - last[0] > idle_s:
                os._exit(4)

    threading.Thread(target=run, daemon=True, name="bench-watchdog").start()


def _child_loop(a) -> int:
    """A bare 1 kHz loop: PeriodicTimer.wait only, timer slack 1 ns; lateness in ns."""
    _parent_watchdog()
    slack = rtclock.set_timer_slack_ns(1)
    ticks = int(a.ticks)
    epoch = int(a.epoch_ns) if a.epoch_ns else rtclock.monotonic_ns() + 20_000_000
    timer = rtclock.PeriodicTimer(PERIOD_NS, epoch + int(float(a.phase) * PERIOD_NS))
    first = timer.next_tick()           # if this process started after the common epoch
    late = [0] * ticks
    wait = timer.wait
    for i in range(ticks):
        late[i] = wait(first + i)
    Path(a.result).write_text(json.dumps({"lateness_ns": late, "skipped_ticks": first,
                                          "timer_slack_1ns": slack,
                                          "scheduling": rtclock.describe_scheduling()}))
    return 0


def _child_unix_echo(a) -> int:
    last = [time.monotonic()]
    _parent_watchdog(idle_s=15.0, last=last)
    rtclock.set_timer_slack_ns(1)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(a.sock)
    s.settimeout(1.0)
    try:
        s.sendto(b"ready", a.peer)
        while True:
            try:
                msg = s.recv(65536)
            except socket.timeout:
                continue
            last[0] = time.monotonic()
            if msg == b"quit":
                return 0
            s.sendto(msg, a.peer)
    finally:
        s.close()
        try:
            os.unlink(a.sock)
        except OSError:
            pass


def _child_zenoh_echo(a) -> int:
    last = [time.monotonic()]
    _parent_watchdog(idle_s=15.0, last=last)
    rtclock.set_timer_slack_ns(1)          # before zenoh.open: its threads inherit it
    from common.transport import Bus
    eps = json.loads(a.endpoints)
    with Bus.mesh(a.run_id, "echo", ["bench", "echo"], endpoints=eps) as bus:
        pong = bus.publisher("pong", congestion="block")
        ping = bus.subscriber("ping", mode="fifo", depth=4096)
        if not bus.wait_matching("pong", 15.0):
            return 3
        while True:
            msg = ping.recv(None)
            if msg is None:
                return 0
            last[0] = time.monotonic()
            if msg == b"quit":
                return 0
            pong(msg)


def _child_burn(a) -> int:
    """Background CPU load: a pure-Python arithmetic loop for at most ``seconds``."""
    _parent_watchdog()
    end = time.monotonic() + float(a.seconds)
    x = 0
    while time.monotonic() < end:
        for i in range(200_000):
            x = (x + i) & 0xFFFF
    return 0


def _child_main(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m harness.bench --child")
    p.add_argument("--child", required=True, choices=["loop", "unix-echo", "zenoh-echo", "burn"])
    p.add_argument("--ticks", type=int, default=1000)
    p.add_argument("--epoch-ns", type=int, default=0)
    p.add_argument("--phase", type=float, default=0.0)
    p.add_argument("--result")
    p.add_argument("--sock")
    p.add_argument("--peer")
    p.add_argument("--run-id")
    p.add_argument("--endpoints")
    p.add_argument("--seconds", type=float, default=10.0)
    a = p.parse_args(argv)
    return {"loop": _child_loop, "unix-echo": _child_unix_echo, "zenoh-echo": _child_zenoh_echo,
            "burn": _child_burn}[a.child](a)


# =========================================================================== floors


def message_size() -> int:
    """Bytes of the largest message on an emulator link (header + float64 fields)."""
    try:
        from common import schema
        return schema.HEADER_SIZE + 8 * max(len(t.fields) for t in (
            schema.JOINT_STATE, schema.JOINT_COMMAND, schema.MASTER_COMMAND, schema.SLAVE_FEEDBACK))
    except Exception:
        return 128


def measure_loops(children: Children, ticks: int, phases, tmpdir: str) -> list[dict]:
    """Run ``len(phases)`` bare-loop processes at once on a common epoch; their results."""
    epoch = rtclock.monotonic_ns() + 800_000_000          # time for the interpreters to start
    procs, files = [], []
    for i, ph in enumerate(phases):
        f = os.path.join(tmpdir, f"loop-{uuid.uuid4().hex[:8]}-{i}.json")
        files.append(f)
        procs.append(children.bench_child("loop", "--ticks", ticks, "--epoch-ns", epoch,
                                          "--phase", ph, "--result", f, stderr=subprocess.PIPE))
    limit = time.monotonic() + 0.8 + ticks * PERIOD_NS / 1e9 * 3 + 30
    out = []
    for p, f in zip(procs, files):
        try:
            _, err = p.communicate(timeout=max(1.0, limit - time.monotonic()))
        except subprocess.TimeoutExpired:
            children.stop(p)
            raise RuntimeError("a bare-loop process did not finish in time (killed)")
        if p.returncode != 0 or not os.path.exists(f):
            raise RuntimeError(f"bare-loop process failed (exit {p.returncode}): "
                               f"{(err or b'').decode(errors='replace').strip()[-300:]}")
        out.append(json.loads(Path(f).read_text()))
    return out


def _ping_loop(send, recv_matching, n: int, warmup: int, size: int, watchdog=None):
    """Paced ping-pong: ping i leaves at tick i of a 1 kHz PeriodicTimer (missed ticks
    skipped, never a burst); returns (rtts in us, lost)."""
    payload = bytearray(max(8, size))
    timer = rtclock.PeriodicTimer(PERIOD_NS)
    rtts, lost = [], 0
    k = 0
    pc = time.perf_counter_ns
    for i in range(warmup + n):
        if watchdog is not None and watchdog.aborted.is_set():
            break
        timer.wait(k)
        payload[:8] = i.to_bytes(8, "little")
        t0 = pc()
        send(bytes(payload))
        ok = recv_matching(i)
        t1 = pc()
        if watchdog is not None:
            watchdog.progress = time.monotonic()
        if not ok:
            lost += 1
        elif i >= warmup:
            rtts.append((t1 - t0) / 1000.0)
        k = max(k + 1, timer.next_tick())
    return rtts, lost


def measure_af_unix_rtt(children: Children, n: int, warmup: int, size: int, tmpdir: str) -> dict:
    d = tempfile.mkdtemp(prefix="bu-", dir=tmpdir)
    a, b = os.path.join(d, "a"), os.path.join(d, "b")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(a)
    child = None
    try:
        child = children.bench_child("unix-echo", "--sock", b, "--peer", a)
        s.settimeout(15.0)
        if s.recv(64) != b"ready":
            raise RuntimeError("AF_UNIX echo process did not start")
        s.settimeout(1.0)

        def recv_matching(i):
            while True:
                try:
                    m = s.recv(65536)
                except socket.timeout:
                    return False
                if int.from_bytes(m[:8], "little") == i:
                    return True

        rtts, lost = _ping_loop(lambda p: s.sendto(p, b), recv_matching, n, warmup, size)
        s.sendto(b"quit", b)
        try:
            child.wait(5)
        except subprocess.TimeoutExpired:
            pass
    finally:
        if child is not None:
            children.stop(child)
        s.close()
        shutil.rmtree(d, ignore_errors=True)
    return {"rtt_us": rtts, "lost": lost, "size_bytes": max(8, size)}


class _RecvWatchdog:
    """Closes the Bus when no reply came for ``limit_s``: that unblocks ``recv(None)``."""

    def __init__(self, bus, limit_s=2.0):
        self.bus, self.limit_s = bus, limit_s
        self.progress = time.monotonic()
        self.aborted = threading.Event()
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True, name="bench-recv-watchdog")
        self.t.start()

    def _run(self):
        while not self.stop.wait(0.1):
            if time.monotonic() - self.progress > self.limit_s:
                self.aborted.set()
                self.bus.close()
                return

    def close(self):
        self.stop.set()
        self.t.join()


def measure_zenoh_rtt(children: Children, transport: str, n: int, warmup: int, size: int,
                      tmpdir: str) -> dict:
    from common.transport import Bus, free_tcp_port, mesh_endpoints, tcp_endpoint
    run_id = f"bench{uuid.uuid4().hex[:8]}"
    names = ["bench", "echo"]
    if transport == "tcp":
        eps = {nm: tcp_endpoint(free_tcp_port()) for nm in names}
    else:
        eps = mesh_endpoints(tmpdir, run_id, names, transport="unixsock")
    child = None
    aborted = False
    with Bus.mesh(run_id, "bench", names, endpoints=eps) as bus:
        pongs = bus.subscriber("pong", mode="fifo", depth=4096)
        ping = bus.publisher("ping", congestion="block")
        try:
            child = children.bench_child("zenoh-echo", "--run-id", run_id,
                                         "--endpoints", json.dumps(eps))
            if not bus.wait_matching("ping", 20.0):
                raise RuntimeError(f"Zenoh echo process never subscribed ({transport})")
            wd = _RecvWatchdog(bus)

            def recv_matching(i):
                while True:
                    m = pongs.recv(None)
                    if m is None:
                        return False
                    if int.from_bytes(m[:8], "little") == i:
                        return True

            try:
                rtts, lost = _ping_loop(ping, recv_matching, n, warmup, size, watchdog=wd)
            finally:
                wd.close()
            aborted = wd.aborted.is_set()
            if not aborted:
                ping(b"quit")
                try:
                    child.wait(5)
                except subprocess.TimeoutExpired:
                    pass
        finally:
            if child is not None:
                children.stop(child)
    return {"rtt_us": rtts, "lost": lost, "size_bytes": max(8, size), "endpoints": eps,
            "aborted": aborted}


def parse_cyclictest(text: str) -> dict:
    """Parse ``cyclictest -q -h N`` output: the histogram (one line per microsecond bucket,
    ``bucket count [count...]``) and the ``# Min/Avg/Max Latencies`` and ``# Histogram
    Overflows`` trailer.  Returns the latency object (HDR, overflows recorded at the max)
    and the summary numbers."""
    h = new_histogram()
    trailer = {}
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = re.match(r"#\s*([A-Za-z ]+):\s*(.*)$", line)
            if m:
                trailer[m.group(1).strip().lower()] = m.group(2).split()
            continue
        m = re.match(r"^(\d+)((?:\s+\d+)+)\s*$", line)
        if m:
            us = int(m.group(1))
            c = sum(int(x) for x in m.group(2).split())
            if c:
                h.record_value(min(us * 1000, HDR_HIGHEST_NS), c)

    def first_int(key):
        vals = trailer.get(key) or []
        try:
            return max(int(v) for v in vals) if vals else None
        except ValueError:
            return None

    mx = first_int("max latencies")
    over = sum(int(v) for v in (trailer.get("histogram overflows") or []) if v.isdigit())
    if over and mx is not None:
        h.record_value(min(mx * 1000, HDR_HIGHEST_NS), over)
    lat = summary_from_histogram(h)
    if mx is not None and lat["n"]:
        lat["max_us"] = float(mx)           # cyclictest's own exact maximum
    return {"latency": lat, "min_us": first_int("min latencies"),
            "avg_us": first_int("avg latencies"), "max_us": mx, "histogram_overflows": over}


def measure_cyclictest(children: Children, loops: int) -> dict:
    exe = shutil.which("cyclictest")
    if not exe:
        return {"available": False,
                "reason": "cyclictest not found on PATH (Debian/Ubuntu package rt-tests is not installed)"}
    hist_us = 20_000
    cmd = [exe, "-t", "1", "-i", "1000", "-l", str(int(loops)), "-q", "-h", str(hist_us)]
    p = children.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        out, err = p.communicate(timeout=loops * 1e-3 * 3 + 30)
    except subprocess.TimeoutExpired:
        children.stop(p)
        return {"available": True, "cmd": cmd, "error": "timed out (killed)"}
    text = out.decode(errors="replace")
    if p.returncode != 0:
        return {"available": True, "cmd": cmd, "error": f"exit {p.returncode}: "
                + err.decode(errors="replace").strip()[-300:]}
    try:
        res = parse_cyclictest(text)
    except Exception as e:
        return {"available": True, "cmd": cmd, "error": f"unparsed output: {e}", "output": text[-2000:]}
    return {"available": True, "cmd": cmd, "policy": "SCHED_OTHER (no -p, no -m)",
            "histogram_limit_us": hist_us, **res}


def summarize_floors(raw: dict) -> dict:
    """The ``floors`` section from measured arrays.

    ``raw``: ``loop_1`` / ``loop_3`` (lists of child results with ``lateness_ns``),
    ``cyclictest`` (dict as from :func:`measure_cyclictest`), ``af_unix`` and
    ``zenoh[<transport>]`` (dicts with ``rtt_us`` and ``lost``); missing parts are skipped,
    ``{"error": ...}`` entries are passed through.
    """
    period_us = PERIOD_NS / 1e3
    floors: dict = {}

    def loop_entry(results, description, phases=None):
        if isinstance(results, dict) and "error" in results:
            return results
        lates = [np.asarray(r["lateness_ns"], dtype=np.float64) / 1e3 for r in results]
        allv = np.concatenate(lates) if lates else np.array([])
        e = {"description": description, "processes": len(lates), "period_us": period_us,
             "ticks_per_process": int(len(lates[0])) if lates else 0,
             "lateness": latency_summary(allv),
             "overruns": int(np.count_nonzero(allv > period_us)),
             "overrun_rate": float(np.mean(allv > period_us)) if len(allv) else None,
             "skipped_ticks": [int(r.get("skipped_ticks", 0)) for r in results],
             "scheduling": results[0].get("scheduling") if results else None}
        if phases is not None:
            e["phases"] = list(phases)
            e["per_process"] = [latency_summary(v) for v in lates]
        return e

    if "loop_1" in raw:
        floors["loop_1"] = loop_entry(raw["loop_1"], "bare 1 kHz loop, PeriodicTimer.wait "
                                      "(absolute clock_nanosleep), timer slack 1 ns, one process")
    if "loop_3" in raw:
        floors["loop_3"] = loop_entry(raw["loop_3"], "three bare 1 kHz loops at once (three "
                                      "processes, the emulator's phases), lateness pooled",
                                      phases=LOOP3_PHASES)
    if "cyclictest" in raw:
        floors["cyclictest"] = raw["cyclictest"]

    def rtt_entry(r, description):
        if "error" in r:
            return {"error": r["error"], "description": description}
        rtt = np.asarray(r["rtt_us"], dtype=np.float64)
        e = {"description": description, "rtt": latency_summary(rtt),
             "one_way_est": latency_summary(rtt / 2.0), "lost": int(r.get("lost", 0)),
             "size_bytes": r.get("size_bytes"), "paced_hz": 1000}
        for k in ("endpoints", "aborted"):
            if k in r:
                e[k] = r[k]
        return e

    if "af_unix" in raw:
        floors["af_unix_rtt"] = rtt_entry(raw["af_unix"], "AF_UNIX SOCK_DGRAM round trip "
                                          "between two Python processes, blocking recv")
    if "zenoh" in raw:
        floors["zenoh_rtt"] = {t: rtt_entry(r, f"Zenoh pub/sub round trip over {t}, Bus.mesh "
                                            "(lowlatency, express, congestion block), blocking recv")
                               for t, r in raw["zenoh"].items()}
    return floors


def measure_floors(cfg: BenchConfig, children: Children, progress: Progress, tmpdir: str):
    """Measure every floor; returns (raw, errors).  A failing part records its error."""
    raw: dict = {}
    errors: list[str] = []
    size = message_size()

    def step(name, fn, fmt):
        t = time.monotonic()
        progress.say(name)
        try:
            r = fn()
        except Exception as e:  # a failing floor must not end the bench
            errors.append(f"{name}: {type(e).__name__}: {e}")
            progress.note(f"FAILED: {type(e).__name__}: {e}")
            return {"error": f"{type(e).__name__}: {e}"}
        progress.note(f"{fmt(r)}  ({time.monotonic() - t:.1f} s)")
        return r

    def lat_of_loops(rs):
        v = np.concatenate([np.asarray(r["lateness_ns"]) / 1e3 for r in rs])
        return "lateness " + _fmt_lat(latency_summary(v))

    raw["loop_1"] = step(f"floor: bare 1 kHz loop, 1 process, {cfg.loop_ticks} ticks",
                         lambda: measure_loops(children, cfg.loop_ticks, (0.0,), tmpdir), lat_of_loops)
    raw["loop_3"] = step(f"floor: three bare 1 kHz loops at once, {cfg.loop3_ticks} ticks each",
                         lambda: measure_loops(children, cfg.loop3_ticks, LOOP3_PHASES, tmpdir),
                         lat_of_loops)
    raw["cyclictest"] = step(f"floor: cyclictest -i 1000 -l {cfg.cyclictest_loops}",
                             lambda: measure_cyclictest(children, cfg.cyclictest_loops),
                             lambda r: (_fmt_lat(r["latency"]) if "latency" in r
                                        else r.get("reason") or r.get("error")))
    rtt_fmt = lambda r: f"rtt {_fmt_lat(latency_summary(r['rtt_us']))}, lost {r['lost']}"  # noqa: E731
    raw["af_unix"] = step(f"floor: AF_UNIX datagram round trip, {cfg.unix_pings} pings of {size} B",
                          lambda: measure_af_unix_rtt(children, cfg.unix_pings, cfg.warmup, size, tmpdir),
                          rtt_fmt)
    raw["zenoh"] = {}
    for t in cfg.transports:
        raw["zenoh"][t] = step(f"floor: Zenoh round trip over {t}, {cfg.zenoh_pings} pings of {size} B",
                               lambda t=t: measure_zenoh_rtt(children, t, cfg.zenoh_pings, cfg.warmup,
                                                             size, tmpdir), rtt_fmt)
    return raw, errors


# =========================================================================== emulator


def _read_timing(run_dir: Path, name: str) -> dict[str, np.ndarray] | None:
    f = run_dir / f"timing_{name}.arrows"
    if not f.exists():
        return None
    from common.record import read_table, to_arrays
    t, _ = read_table(f)
    return to_arrays(t)


def summarize_process(timing: dict[str, np.ndarray], period_us: float, realtime: bool) -> dict:
    """Per-process figures from its timing record columns (lateness_us, wait_us,
    compute_us, age_ticks_<link>)."""
    late = np.asarray(timing.get("lateness_us", []), dtype=np.float64)
    comp = np.asarray(timing.get("compute_us", []), dtype=np.float64)
    wait = np.asarray(timing.get("wait_us", []), dtype=np.float64)
    n = len(late)
    over = int(np.count_nonzero(late + comp > period_us)) if realtime and n else 0
    return {"ticks": int(n), "lateness": latency_summary(late), "input_wait": latency_summary(wait),
            "compute": latency_summary(comp), "overruns": over,
            "overrun_rate": (over / n) if n and realtime else (0.0 if n else None)}


def summarize_run(run_dir: Path, timings: dict | None = None, metas: dict | None = None,
                  mode: str = "realtime") -> dict:
    """Figures of one ``teleop start`` run directory (or of given timing arrays and meta
    dicts: ``timings[name]`` = {column: array}, ``metas[name]`` = meta_<name>.json dict)."""
    run_dir = Path(run_dir) if run_dir is not None else None
    if metas is None:
        metas = {}
        for f in sorted(run_dir.glob("meta_*.json")):
            metas[f.stem[5:]] = json.loads(f.read_text())
    if timings is None:
        timings = {nm: t for nm in metas if (t := _read_timing(run_dir, nm)) is not None}
    realtime = mode == "realtime"
    period_us = PERIOD_NS / 1e3
    procs, links = {}, {}
    for nm in sorted(set(metas) | set(timings)):
        tim = timings.get(nm, {})
        procs[nm] = summarize_process(tim, period_us, realtime)
        meta = metas.get(nm, {})
        procs[nm]["wall_time_s"] = meta.get("wall_time_s")
        procs[nm]["error"] = meta.get("error")
        inputs = _get(meta, "timing", "inputs") or {}
        in_links = set(inputs) | {c[len("age_ticks_"):] for c in tim if c.startswith("age_ticks_")}
        for link in sorted(in_links):
            info = inputs.get(link, {})
            ages = np.asarray(tim.get(f"age_ticks_{link}", []), dtype=np.float64)
            ages = ages[ages >= 0]
            links[link] = {
                "receiver": nm,
                "latency": summary_from_meta(info.get("latency_us"), info.get("received"),
                                             "meta_<receiver>.json inputs.<link>.latency_us "
                                             "(receive - send, same monotonic clock): the runtime "
                                             "keeps p50/p99/max only"),
                "fresh_input_rate": (float(np.mean(ages == 0)) if len(ages)
                                     else info.get("fresh_input_rate")),
                "age_ticks": ({"p50": float(np.percentile(ages, 50)), "p99": float(np.percentile(ages, 99)),
                               "max": float(ages.max())} if len(ages) else info.get("age_ticks")),
                "received": info.get("received"),
                "rejected": info.get("rejected", {}),
            }
    res = {"mode": mode, "processes": procs, "links": links,
           "errors": {nm: m["error"] for nm, m in metas.items() if m.get("error")},
           "scheduling": {nm: m.get("scheduling") for nm, m in metas.items()}}
    ticks = [m.get("ticks") for m in metas.values() if m.get("ticks")]
    walls = [m.get("wall_time_s") for m in metas.values() if m.get("wall_time_s")]
    if ticks and walls:
        sim_s = min(ticks) * PERIOD_NS / 1e9
        res["sim_time_s"] = sim_s
        res["wall_time_s"] = max(walls)
        res["speed_x_realtime"] = sim_s / max(walls)
        res["wall_per_tick_us"] = max(walls) / min(ticks) * 1e6
    res["loop_latency"] = derive_loop_latency(procs, links)
    return res


def derive_loop_latency(procs: dict, links: dict) -> dict:
    """plant -> slave -> plant: joint_state one-way + slave compute + joint_command one-way,
    percentile by percentile (a sum of percentiles, not the percentile of a sum: an
    estimate that leans high in the tails); the plant's fresh joint_command rate is the
    direct measure (age 0: tau computed from q[k] arrived before plant tick k+1)."""
    js = _get(links, "joint_state", "latency")
    jc = _get(links, "joint_command", "latency")
    sc = _get(procs, "slave", "compute")
    est = empty_latency()
    if js and jc and sc:
        for k in LATENCY_KEYS[:-1]:
            parts = [js.get(k), sc.get(k), jc.get(k)]
            est[k] = round(sum(parts), 3) if all(p is not None for p in parts) else None
        est["n"] = int(min(js.get("n") or 0, jc.get("n") or 0, sc.get("n") or 0))
    est["source"] = "derived: joint_state one-way + slave compute + joint_command one-way, per percentile"
    return {"derived": True, "estimate": est,
            "plant_fresh_joint_command_rate": _get(links, "joint_command", "fresh_input_rate"),
            "method": "sum of the per-percentile figures of the three stages; the runtime does "
                      "not timestamp the loop end to end"}


def _run_pids(run_dir: Path) -> list[int]:
    pids = []
    for f in run_dir.glob("*.log"):
        try:
            for m in re.finditer(r":\s*pid (\d+),", f.read_text(errors="replace")):
                pids.append(int(m.group(1)))
        except OSError:
            pass
    return pids


def _is_our_process(pid: int, run_dir: Path) -> bool:
    """True if ``pid`` is alive and its command line names ``run_dir`` (so a recycled PID
    belonging to something else is never signalled)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return str(run_dir) in cmd


def run_teleop_start(children: Children, run_dir: Path, mode: str, ticks: int | None,
                     scenario: str, progress: Progress, expect_s: float, extra=()) -> dict:
    """``python -m harness.cli start --mode MODE [--ticks N] --no-figures --out DIR``, bounded:
    after ``expect_s + 90`` s it is interrupted (SIGINT, then SIGKILL), and the three
    processes it started are stopped by the PIDs they logged."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "harness.cli", "start", "--mode", mode, "--no-figures",
           "--out", str(run_dir), "--scenario", str(scenario)]
    if ticks:
        cmd += ["--ticks", str(int(ticks))]
    cmd += list(extra)
    log = open(run_dir / "start.log", "w")
    t0 = time.monotonic()
    p = children.start(cmd, stdout=log, stderr=subprocess.STDOUT)
    limit = t0 + expect_s + 90.0
    next_note = t0 + 5.0
    timed_out = False
    try:
        while p.poll() is None:
            now = time.monotonic()
            if now > limit:
                timed_out = True
                break
            if now > next_note:
                progress.note(f"... {now - t0:4.0f} s")
                next_note = now + 5.0
            time.sleep(0.2)
    finally:
        if p.poll() is None:
            Children.stop(p, sig=signal.SIGINT, grace_s=10.0)
            for pid in _run_pids(run_dir):       # grandchildren this run started
                if _is_our_process(pid, run_dir):
                    try:
                        os.killpg(pid, signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
        log.close()
    return {"cmd": cmd, "rc": p.returncode, "timed_out": timed_out,
            "command_wall_s": time.monotonic() - t0, "dir": str(run_dir)}


def measure_emulator(cfg: BenchConfig, children: Children, progress: Progress, out: Path):
    """The three emulator runs; returns (emulator section, errors)."""
    from common import config
    sc = config.load(cfg.scenario)
    full_ticks = int(sc.run.ticks)
    rt_ticks = cfg.emulator_ticks or full_ticks
    ls_ticks = cfg.lockstep_ticks or full_ticks
    em: dict = {"scenario": str(cfg.scenario), "transport": "unixsock", "period_us": PERIOD_NS / 1e3,
                "realtime_ticks": rt_ticks, "lockstep_ticks": ls_ticks}
    errors: list[str] = []
    base = out / "emulator"

    def one(key, mode, ticks, title, extra=()):
        progress.say(f"emulator: {title}")
        t = time.monotonic()
        try:
            info = run_teleop_start(children, base / key, mode, ticks if ticks != full_ticks else None,
                                    cfg.scenario, progress, ticks * PERIOD_NS / 1e9 * (1 if mode == "realtime" else 4),
                                    extra)
            res = summarize_run(base / key, mode=mode)
            res["run"] = info
            if not cfg.keep_rrd:       # rerun recordings (~30 MB a run): not timing data
                for f in (base / key).glob("*.rrd"):
                    f.unlink()
            if info["rc"] != 0 or info["timed_out"]:
                errors.append(f"{key}: teleop start exit {info['rc']}"
                              + (" (timed out)" if info["timed_out"] else "") + f", see {base / key}/start.log")
        except Exception as e:
            errors.append(f"{key}: {type(e).__name__}: {e}")
            progress.note(f"FAILED: {type(e).__name__}: {e}")
            return {"error": f"{type(e).__name__}: {e}"}
        procs = res.get("processes", {})
        if mode == "realtime":
            worst = max((p["lateness"]["p99_us"] or 0 for p in procs.values()), default=0)
            lp = _get(res, "loop_latency", "estimate", "p50_us")
            progress.note(f"lateness p99 (worst process) {worst:.0f} us, loop latency p50 (derived) "
                          + (f"{lp:.0f} us" if lp is not None else "-")
                          + f"  ({time.monotonic() - t:.1f} s)")
        else:
            progress.note(f"{res.get('speed_x_realtime', float('nan')):.2f}x real time  "
                          f"({time.monotonic() - t:.1f} s)")
        return res

    em["realtime_idle"] = one("realtime_idle", "realtime", rt_ticks, f"teleop start, real time, idle, {rt_ticks} ticks")
    burn_s = rt_ticks * PERIOD_NS / 1e9 + 60.0
    burners = []
    res: dict = {"error": "not run"}
    try:
        for _ in range(cfg.load_procs):
            burners.append(children.bench_child("burn", "--seconds", burn_s))
        time.sleep(0.3)
        res = one("realtime_load", "realtime", rt_ticks,
                  f"teleop start, real time, {cfg.load_procs} CPU-burning process(es) in the background, "
                  f"{rt_ticks} ticks")
    finally:
        for b in burners:
            Children.stop(b, sig=signal.SIGKILL, grace_s=2.0)
    if isinstance(res, dict):
        res["load"] = {"processes": cfg.load_procs, "kind": "pure-Python arithmetic loop, nice 0, "
                       "started before and killed (by PID) after the run", "cpu_count": os.cpu_count()}
    em["realtime_load"] = res
    em["lockstep"] = one("lockstep", "lockstep", ls_ticks, f"teleop start, lock-step, {ls_ticks} ticks")
    # the slave<->plant joint I/O as CAN frames (SocketCAN where it exists, else the
    # python-can-remote stand-in): its link latency next to Zenoh's
    can_ticks = min(rt_ticks, 3000)
    em["realtime_can"] = one("realtime_can", "realtime", can_ticks,
                             f"teleop start, real time, joint I/O over CAN, {can_ticks} ticks",
                             ("--joint-io", "can"))
    return em, errors


# =========================================================================== ratios


def compute_ratios(floors: dict, emulator: dict) -> dict:
    """Each emulator figure divided by its floor (None where either is missing)."""
    loop1 = _get(floors, "loop_1", "lateness") or {}
    loop3 = _get(floors, "loop_3", "lateness") or {}
    zu = _get(floors, "zenoh_rtt", "unixsock") or {}
    z_rtt, z_ow = zu.get("rtt") or {}, zu.get("one_way_est") or {}
    out: dict = {}
    for cond in ("realtime_idle", "realtime_load", "lockstep", "realtime_can"):
        run = emulator.get(cond)
        if not isinstance(run, dict) or "processes" not in run:
            continue
        r: dict = {}
        if cond != "lockstep":
            r["lateness"] = {}
            for nm, p in run["processes"].items():
                lat = p.get("lateness") or {}
                r["lateness"][nm] = {
                    "p50_vs_bare_loop_p50": ratio(lat.get("p50_us"), loop1.get("p50_us")),
                    "p99_vs_bare_loop_p99": ratio(lat.get("p99_us"), loop1.get("p99_us")),
                    "p99_vs_three_loops_p99": ratio(lat.get("p99_us"), loop3.get("p99_us")),
                    "max_vs_three_loops_max": ratio(lat.get("max_us"), loop3.get("max_us")),
                }
        r["link_latency"] = {}
        for link, l in run.get("links", {}).items():
            lat = l.get("latency") or {}
            r["link_latency"][link] = {
                "p50_vs_zenoh_one_way_p50": ratio(lat.get("p50_us"), z_ow.get("p50_us")),
                "p99_vs_zenoh_one_way_p99": ratio(lat.get("p99_us"), z_ow.get("p99_us")),
            }
        est = _get(run, "loop_latency", "estimate") or {}
        r["loop_latency"] = {
            "p50_vs_zenoh_rtt_p50": ratio(est.get("p50_us"), z_rtt.get("p50_us")),
            "p99_vs_zenoh_rtt_p99": ratio(est.get("p99_us"), z_rtt.get("p99_us")),
        }
        if cond == "lockstep":
            r["wall_per_tick_vs_zenoh_rtt_p50"] = ratio(run.get("wall_per_tick_us"), z_rtt.get("p50_us"))
        out[cond] = r
    zt = _get(floors, "zenoh_rtt", "tcp", "rtt") or {}
    au = _get(floors, "af_unix_rtt", "rtt") or {}
    ct = _get(floors, "cyclictest", "latency") or {}
    out["floors"] = {
        "three_loops_p99_vs_one_loop_p99": ratio(loop3.get("p99_us"), loop1.get("p99_us")),
        "zenoh_unixsock_rtt_p50_vs_af_unix_rtt_p50": ratio(z_rtt.get("p50_us"), au.get("p50_us")),
        "zenoh_tcp_rtt_p50_vs_unixsock_rtt_p50": ratio(zt.get("p50_us"), z_rtt.get("p50_us")),
        "bare_loop_p99_vs_cyclictest_p99": ratio(loop1.get("p99_us"), ct.get("p99_us")),
    }
    return out


# =========================================================================== machine


def _version(pkg):
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(pkg)
    except PackageNotFoundError:
        return None


def machine_info() -> dict:
    u = platform.uname()
    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        aff = sorted(os.sched_getaffinity(0))
    except Exception:
        aff = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu_count": os.cpu_count(), "affinity": aff, "cpu_model": model,
            "uname": {"system": u.system, "node": u.node, "release": u.release,
                      "version": u.version, "machine": u.machine},
            "python": {"version": platform.python_version(),
                       "implementation": platform.python_implementation(),
                       "executable": sys.executable},
            "packages": {p: _version(p) for p in PACKAGES},
            "loadavg_start": load,
            "scheduling": {"bench_process": rtclock.describe_scheduling(),
                           "floors": "SCHED_OTHER, timer slack 1 ns (prctl), absolute clock_nanosleep, "
                                     "no affinity, no SCHED_FIFO"}}


def build_bench(machine: dict, floors: dict, emulator: dict) -> dict:
    return {"machine": machine, "floors": floors, "emulator": emulator,
            "ratios": compute_ratios(floors, emulator)}


def iter_latencies(obj, path=()):
    """(path, object) of every latency object in a nested structure."""
    if is_latency(obj):
        yield path, obj
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from iter_latencies(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from iter_latencies(v, path + (i,))


# =========================================================================== output


def _f(v, fmt="{:.0f}"):
    return "-" if v is None else fmt.format(v)


def _lat_row(name, o):
    if not is_latency(o):
        return f"| {name} | - | - | - | - | - | - |"
    return (f"| {name} | {o['n']} | {_f(o['p50_us'])} | {_f(o['p90_us'])} | {_f(o['p99_us'])} | "
            f"{_f(o['p999_us'])} | {_f(o['max_us'])} |")


LAT_HEAD = "| | n | p50 µs | p90 µs | p99 µs | p99.9 µs | max µs |\n|---|---:|---:|---:|---:|---:|---:|"


def render_markdown(bench: dict, images: list[str]) -> str:
    m, fl, em, ra = bench["machine"], bench["floors"], bench["emulator"], bench["ratios"]
    run = m.get("run", {})
    L = [f"# teleop bench{' (quick)' if run.get('quick') else ''}", ""]
    L.append(f"{run.get('started', '')}; {run.get('runtime_s', 0):.0f} s; {m['cpu_count']} CPUs "
             f"({m.get('cpu_model') or '?'}), Linux {m['uname']['release']}, Python "
             f"{m['python']['version']}; " + ", ".join(f"{k} {v}" for k, v in m["packages"].items() if v))
    L.append(f"load average at start {m.get('loadavg_start')}, at end {run.get('loadavg_end')}. "
             "What each figure means: docs/bench.md. Figures from a shared machine: compare them "
             "with the floors of the same run, not with other runs.")
    L += ["", "## Floors", "", LAT_HEAD]
    for key, name in (("loop_1", "bare 1 kHz loop, lateness"), ("loop_3", "three loops at once, lateness")):
        L.append(_lat_row(name, _get(fl, key, "lateness")))
    ct = fl.get("cyclictest", {})
    if ct.get("latency"):
        L.append(_lat_row("cyclictest, latency", ct["latency"]))
    L.append(_lat_row("AF_UNIX round trip", _get(fl, "af_unix_rtt", "rtt")))
    for t, z in (fl.get("zenoh_rtt") or {}).items():
        L.append(_lat_row(f"Zenoh {t} round trip", z.get("rtt")))
        L.append(_lat_row(f"Zenoh {t} one way (RTT/2)", z.get("one_way_est")))
    L.append("")
    if not ct.get("available", True):
        L.append(f"cyclictest: not available ({ct.get('reason')}).")
    elif ct.get("error"):
        L.append(f"cyclictest: {ct['error']}")
    for key in ("loop_1", "loop_3"):
        e = fl.get(key) or {}
        if "overruns" in e:
            L.append(f"{key}: {e['overruns']} ticks later than a period ({100 * (e['overrun_rate'] or 0):.2f} %).")
    for key, e in [("af_unix_rtt", fl.get("af_unix_rtt"))] + list((fl.get("zenoh_rtt") or {}).items()):
        if isinstance(e, dict) and e.get("error"):
            L.append(f"{key}: error {e['error']}")
        elif isinstance(e, dict):
            L.append(f"{key}: {e.get('lost', 0)} lost pings, {e.get('size_bytes')} B, paced at 1 kHz.")
    for cond in ("realtime_idle", "realtime_load", "lockstep", "realtime_can"):
        r = em.get(cond)
        if not isinstance(r, dict):
            continue
        rt = cond != "lockstep"
        title = {"realtime_idle": "real time, idle", "lockstep": "lock-step",
                 "realtime_load": "real time, under load",
                 "realtime_can": "real time, joint I/O over CAN"}[cond]
        L += ["", f"## Emulator, {title}"
              + (f" ({r['load']['processes']} CPU-burning process(es))" if r.get("load") else ""), ""]
        if r.get("error"):
            L.append(f"error: {r['error']}")
            continue
        if r.get("errors"):
            L.append(f"errors: {r['errors']}")
        if not rt:
            L += [f"{_f(r.get('sim_time_s'), '{:.1f}')} s of simulated time in "
                  f"{_f(r.get('wall_time_s'), '{:.2f}')} s: **{_f(r.get('speed_x_realtime'), '{:.2f}')}× real "
                  f"time**, {_f(r.get('wall_per_tick_us'))} µs per tick.", ""]
        L += ["| process | ticks | lateness p50 | p99 | p99.9 | max | wait p50 | p99 | compute p50 | p99 | max | overruns |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for nm, p in r["processes"].items():
            la, co, wa = (p["lateness"] if rt else empty_latency()), p["compute"], p["input_wait"]
            L.append(f"| {nm} | {p['ticks']} | {_f(la['p50_us'])} | {_f(la['p99_us'])} | {_f(la['p999_us'])} | "
                     f"{_f(la['max_us'])} | {_f(wa['p50_us'])} | {_f(wa['p99_us'])} | {_f(co['p50_us'])} | "
                     f"{_f(co['p99_us'])} | {_f(co['max_us'])} | "
                     + (f"{p['overruns']} ({100 * (p['overrun_rate'] or 0):.1f} %) |" if rt else "- |"))
        L += ["", "(µs" + ("" if rt else "; lock-step has no wake-ups, so no lateness and no overruns") + ")",
              "", "| link (receiver) | received | latency p50 µs | p99 µs | max µs | fresh-input rate | age p99 (ticks) |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        for link, l in r["links"].items():
            la = l["latency"]
            L.append(f"| {link} ({l['receiver']}) | {l.get('received')} | {_f(la['p50_us'])} | {_f(la['p99_us'])} | "
                     f"{_f(la['max_us'])} | {_f(l.get('fresh_input_rate'), '{:.3f}')} | "
                     f"{_f(_get(l, 'age_ticks', 'p99'))} |")
        ll = r.get("loop_latency") or {}
        est = ll.get("estimate") or {}
        L += ["", f"plant → slave → plant loop latency (derived: joint_state + slave compute + "
              f"joint_command, per percentile): p50 {_f(est.get('p50_us'))} µs, p99 {_f(est.get('p99_us'))} µs, "
              f"max {_f(est.get('max_us'))} µs."]
        if rt:
            L[-1] += (f" The plant had a fresh torque (computed from the previous tick's state) on "
                      f"{_f(ll.get('plant_fresh_joint_command_rate'), '{:.1%}')} of its ticks.")
    L += ["", "## Ratios (emulator / floor)", ""] + render_ratios(ra)
    if images:
        L += ["", "## Histograms", ""] + [f"![{i}]({i})" for i in images]
    notes = run.get("notes") or []
    if notes:
        L += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(L) + "\n"


def render_ratios(ra: dict) -> list[str]:
    """The ratios as small tables (columns: the emulator runs)."""
    r2 = lambda v: _f(v, "{:.2f}")  # noqa: E731
    conds = [c for c in ("realtime_idle", "realtime_load", "lockstep", "realtime_can") if c in ra]
    short = {"realtime_idle": "idle", "realtime_load": "load", "lockstep": "lock-step", "realtime_can": "CAN"}
    L = []
    rt = [c for c in conds if "lateness" in ra[c]]
    if rt:
        keys = ("p50_vs_bare_loop_p50", "p99_vs_bare_loop_p99", "p99_vs_three_loops_p99",
                "max_vs_three_loops_max")
        L += ["Wake-up lateness / bare-loop floor:", "",
              "| process | " + " | ".join(f"{short[c]}: {k.replace('_vs_', ' / ').replace('_', ' ')}"
                                         for c in rt for k in keys) + " |",
              "|---|" + "---:|" * (len(rt) * len(keys))]
        procs = sorted({p for c in rt for p in ra[c]["lateness"]})
        for p in procs:
            L.append(f"| {p} | " + " | ".join(r2(_get(ra, c, "lateness", p, k)) for c in rt for k in keys) + " |")
        L.append("")
    keys = ("p50_vs_zenoh_one_way_p50", "p99_vs_zenoh_one_way_p99")
    links = sorted({lk for c in conds for lk in ra[c].get("link_latency", {})})
    if links:
        L += ["Link latency / Zenoh unixsock one way (RTT/2):", "",
              "| link | " + " | ".join(f"{short[c]} {k[:3]}" for c in conds for k in keys) + " |",
              "|---|" + "---:|" * (len(conds) * len(keys))]
        for lk in links:
            L.append(f"| {lk} | " + " | ".join(r2(_get(ra, c, "link_latency", lk, k)) for c in conds for k in keys) + " |")
        L.append("")
    L += ["Loop latency (derived) / Zenoh unixsock round trip:", "",
          "| | " + " | ".join(short[c] for c in conds) + " |", "|---|" + "---:|" * len(conds)]
    for k in ("p50_vs_zenoh_rtt_p50", "p99_vs_zenoh_rtt_p99"):
        L.append(f"| {k.replace('_vs_', ' / ').replace('_', ' ')} | "
                 + " | ".join(r2(_get(ra, c, "loop_latency", k)) for c in conds) + " |")
    L.append("")
    extra = {"lock-step wall time per tick / Zenoh unixsock RTT p50":
             _get(ra, "lockstep", "wall_per_tick_vs_zenoh_rtt_p50")}
    extra.update({k.replace("_vs_", " / ").replace("_", " "): v for k, v in (ra.get("floors") or {}).items()})
    L += ["Other ratios:", "", "| | ratio |", "|---|---:|"] + [f"| {k} | {r2(v)} |" for k, v in extra.items()]
    return L


def _flatten(d, path=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, path + (str(k),))
        else:
            yield path + (str(k),), v


def _log_bins(arrays, n=70):
    """Log-spaced bin edges (µs) covering every array; the first edge is >= 1 µs."""
    vals = [np.asarray(a, dtype=np.float64).ravel() for a in arrays if len(a)]
    vals = np.concatenate(vals) if vals else np.array([1.0])
    vals = vals[np.isfinite(vals)]
    hi = max(float(vals.max()) * 1.05 if len(vals) else 10.0, 10.0)
    pos = vals[vals > 0]
    lo = max(1.0, float(pos.min()) / 1.2 if len(pos) else 1.0)
    if lo >= hi / 2:
        lo = hi / 10
    return np.geomspace(lo, hi, n), lo


def plot_histograms(out: Path, series: dict, titles: dict[str, str]) -> list[str]:
    """One PNG per group; a group is {panel: {label: values in µs}} drawn as one subplot
    per panel with overlaid step histograms (log-spaced bins, log-scale counts)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = []
    for group, panels in series.items():
        panels = {pn: {k: np.asarray(v, dtype=np.float64) for k, v in named.items()
                       if v is not None and len(v)} for pn, named in panels.items()}
        panels = {pn: named for pn, named in panels.items() if named}
        if not panels:
            continue
        bins, lo = _log_bins([v for named in panels.values() for v in named.values()])
        fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.2 + 2.3 * len(panels)), sharex=True,
                                 squeeze=False)
        for ax, (pn, named) in zip(axes[:, 0], panels.items()):
            for label, v in named.items():
                counts, _ = np.histogram(np.clip(v, lo, None), bins=bins)
                ax.stairs(np.where(counts > 0, counts, 0.5), bins, linewidth=1.2, baseline=0.5,
                          label=f"{label} (n={len(v)}, p50 {np.median(v):.0f}, "
                                f"p99 {np.percentile(v, 99):.0f}, max {v.max():.0f} µs)")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_ylim(bottom=0.5)
            ax.set_ylabel("count (log)")
            if pn:
                ax.set_title(pn, fontsize=9, loc="left")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("µs (log; values below the first bin are counted in it)")
        fig.suptitle(titles.get(group, group), fontsize=10)
        fig.subplots_adjust(left=0.09, right=0.98, bottom=0.5 / (2.2 + 2.3 * len(panels)) + 0.05,
                            top=1 - 0.45 / (2.2 + 2.3 * len(panels)) - 0.02, hspace=0.35)
        name = f"{group}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files.append(name)
    return files


def histogram_series(raw_floors: dict, out: Path) -> tuple[dict, dict]:
    """The histogram groups from the raw floor arrays and the emulator run directories."""
    series: dict = {}
    titles: dict = {}

    def loopv(key):
        r = raw_floors.get(key)
        if isinstance(r, list) and r:
            return np.concatenate([np.asarray(x["lateness_ns"]) / 1e3 for x in r])
        return None

    series["floors_loop_lateness"] = {"": {"bare loop alone": loopv("loop_1"),
                                           "three loops at once (pooled)": loopv("loop_3")}}
    titles["floors_loop_lateness"] = "Floor: wake-up lateness of bare 1 kHz loops (PeriodicTimer, slack 1 ns)"
    rt = {}
    if isinstance(raw_floors.get("af_unix"), dict) and "rtt_us" in raw_floors["af_unix"]:
        rt["AF_UNIX datagram"] = raw_floors["af_unix"]["rtt_us"]
    for t, r in (raw_floors.get("zenoh") or {}).items():
        if isinstance(r, dict) and "rtt_us" in r:
            rt[f"Zenoh {t}"] = r["rtt_us"]
    series["floors_round_trip"] = {"": rt}
    titles["floors_round_trip"] = "Floor: round trip between two Python processes, pings paced at 1 kHz"
    timings = {}
    for cond in ("realtime_idle", "realtime_load"):
        d = out / "emulator" / cond
        for nm in NAMES:
            t = _read_timing(d, nm) if d.exists() else None
            if t is not None:
                timings[(cond, nm)] = t
    for col, title in (("lateness_us", "wake-up lateness"), ("compute_us", "compute time"),
                       ("wait_us", "input wait (drain) time")):
        g = f"emulator_{col[:-3]}"
        panels = {}
        for nm in NAMES:
            named = {f"{cond[9:]}": timings[(cond, nm)][col] for cond in ("realtime_idle", "realtime_load")
                     if (cond, nm) in timings and col in timings[(cond, nm)]}
            if named and col == "lateness_us" and loopv("loop_3") is not None:
                named["floor: three bare loops"] = loopv("loop_3")
            if named:
                panels[nm] = named
        series[g] = panels
        titles[g] = f"Emulator, real time: per-process {title}, idle and under load"
    return series, titles


def print_summary(bench: dict, stream=None):
    """The short stdout table: floors, per-process lateness, loop latency, one line each for
    links, compute, overruns and the lock-step speed."""
    stream = stream or sys.stdout
    fl, em = bench["floors"], bench["emulator"]
    pr = lambda *a: print(*a, file=stream)  # noqa: E731
    rows = [("floors", None), ("  bare 1 kHz loop, lateness", _get(fl, "loop_1", "lateness")),
            ("  three loops at once, lateness", _get(fl, "loop_3", "lateness")),
            ("  cyclictest", _get(fl, "cyclictest", "latency")),
            ("  AF_UNIX round trip", _get(fl, "af_unix_rtt", "rtt"))]
    for t, z in (fl.get("zenoh_rtt") or {}).items():
        rows.append((f"  Zenoh {t} round trip", z.get("rtt") if isinstance(z, dict) else None))
    names = {"realtime_idle": "real time, idle", "realtime_load": "real time, under load",
             "lockstep": "lock-step", "realtime_can": "real time, CAN joint I/O"}
    for cond in ("realtime_idle", "realtime_load", "lockstep", "realtime_can"):
        r = em.get(cond) or {}
        if not r.get("processes"):
            continue
        rows.append((f"emulator, {names[cond]}", None))
        if cond != "lockstep":
            for nm, p in r["processes"].items():
                rows.append((f"  {nm} lateness", p["lateness"]))
        rows.append(("  loop latency (derived)", _get(r, "loop_latency", "estimate")))
    pr(f"{'':34s} {'n':>6s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>7s}  (µs)")
    for name, o in rows:
        if o is None and not name.startswith(" "):
            pr(name)
        elif not is_latency(o) or not o["n"]:
            reason = _get(fl, "cyclictest", "reason") if "cyclictest" in name else None
            pr(f"{name:34s} {'-':>6s}" + (f"  ({reason})" if reason else ""))
        else:
            pr(f"{name:34s} {o['n']:6d} " + " ".join(f"{_f(o[k]):>7s}" for k in LATENCY_KEYS[:-1]))
    for cond in ("realtime_idle", "realtime_load", "lockstep", "realtime_can"):
        r = em.get(cond) or {}
        if not r.get("processes"):
            continue
        lk = ", ".join(f"{k} {_f(_get(l, 'latency', 'p50_us'))}/{_f(_get(l, 'latency', 'p99_us'))}"
                       + (f" fresh {_f(l.get('fresh_input_rate'), '{:.2f}')}" if cond != "lockstep" else "")
                       for k, l in r["links"].items())
        pr(f"{names[cond]}: links p50/p99 µs: {lk}")
        co = ", ".join(f"{nm} {_f(p['compute']['p50_us'])}/{_f(p['compute']['p99_us'])}"
                       for nm, p in r["processes"].items())
        ov = ", ".join(f"{nm} {p['overruns']}" for nm, p in r["processes"].items())
        pr(f"{'':{len(names[cond]) + 2}s}compute p50/p99 µs: {co}"
           + (f"; overruns: {ov} of ~{max(p['ticks'] for p in r['processes'].values())} ticks"
              if cond != "lockstep" else ""))
    ls = em.get("lockstep") or {}
    if ls.get("speed_x_realtime"):
        pr(f"lock-step speed: {ls['speed_x_realtime']:.2f}x real time ({ls['wall_per_tick_us']:.0f} µs per tick)")


# =========================================================================== main


def run_bench(cfg: BenchConfig, out: Path, progress: Progress | None = None,
              soak_section=None) -> tuple[dict, int]:
    """Measure everything, write the outputs into ``out``; returns (bench dict, exit code).
    ``soak_section``: the provider of the soak section (:mod:`harness.soak`, passed in by the
    CLI so that this module does not import the one that builds on it): its
    ``bench_section(cfg, children, progress, out)`` and ``bench_markdown(section)``."""
    progress = progress or Progress()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%d %H:%M:%S %z")
    rtclock.set_timer_slack_ns(1)      # this process pings: same setting as the runtime
    machine = machine_info()
    children = Children()
    errors: list[str] = []
    em: dict = {}
    raw: dict = {}
    floors: dict = {}
    soak_sec = None
    try:
        with tempfile.TemporaryDirectory(prefix="bench-", dir="/tmp") as tmp:
            raw, e1 = measure_floors(cfg, children, progress, tmp)
            errors += e1
            floors = summarize_floors(raw)
            floors["config"] = {k: v for k, v in asdict(cfg).items()
                                if k in ("loop_ticks", "loop3_ticks", "cyclictest_loops", "unix_pings",
                                         "zenoh_pings", "warmup", "transports")}
            if cfg.run_emulator:
                em, e2 = measure_emulator(cfg, children, progress, out)
                errors += e2
            if cfg.run_emulator and cfg.soak_runs and soak_section is not None:
                soak_sec, e3 = measure_soak(cfg, children, progress, out, soak_section)
                errors += e3
    finally:
        children.stop_all()
    notes = ["Per-link one-way latencies come from the runtime's summary in meta_<name>.json, "
             "which keeps p50, p99 and max only: their p90/p99.9 are null and they have no histogram.",
             "In real time the runtime stamps a message's arrival when the receiver drains its "
             "queue at its own tick, so a real-time link latency includes the wait for the "
             "receiver's schedule (half a period with the runtime's phases and zero configured "
             "delay); in lock-step the receiver is usually blocked waiting, so its link latencies "
             "are close to the transport's.",
             "The plant -> slave -> plant loop latency is derived (sum of stage percentiles), "
             "not measured end to end."] + [f"error: {e}" for e in errors]
    try:
        load_end = list(os.getloadavg())
    except OSError:
        load_end = None
    machine["run"] = {"quick": cfg.quick, "started": started, "runtime_s": progress.elapsed(),
                      "out": str(out), "loadavg_end": load_end, "notes": notes, "errors": errors}
    bench = build_bench(machine, floors, em)
    if soak_sec is not None:
        bench["soak"] = soak_sec
    progress.say("writing bench.json, bench.md, histograms")
    images = []
    try:
        series, titles = histogram_series(raw, out)
        images = plot_histograms(out, series, titles)
    except Exception as e:  # figures are a convenience
        notes.append(f"histograms failed: {type(e).__name__}: {e}")
    try:
        arrays = {}
        for key in ("loop_1", "loop_3"):
            if isinstance(raw.get(key), list):
                for i, r in enumerate(raw[key]):
                    arrays[f"{key}_lateness_ns_{i}"] = np.asarray(r["lateness_ns"], dtype=np.int64)
        if isinstance(raw.get("af_unix"), dict) and "rtt_us" in raw["af_unix"]:
            arrays["af_unix_rtt_us"] = np.asarray(raw["af_unix"]["rtt_us"])
        for t, r in (raw.get("zenoh") or {}).items():
            if isinstance(r, dict) and "rtt_us" in r:
                arrays[f"zenoh_{t}_rtt_us"] = np.asarray(r["rtt_us"])
        np.savez_compressed(out / "floors_raw.npz", **arrays)
    except Exception as e:
        notes.append(f"floors_raw.npz not written: {e}")
    machine["run"]["runtime_s"] = progress.elapsed()
    (out / "bench.json").write_text(json.dumps(bench, indent=1, default=_json_default))
    (out / "bench.md").write_text(render_markdown(bench, images) + (
        soak_section.bench_markdown(bench.get("soak")) if soak_section is not None else ""))
    return bench, (1 if errors else 0)


def measure_soak(cfg: BenchConfig, children: Children, progress: Progress, out: Path, soak):
    """The soak section (``soak``: :mod:`harness.soak`, into ``out/soak``); returns (section,
    errors).  Runs that are not ``ok`` are results, not harness errors."""
    try:
        return soak.bench_section(cfg, children, progress, out / "soak"), []
    except KeyboardInterrupt:
        raise
    except Exception as e:
        progress.note(f"soak FAILED: {type(e).__name__}: {e}")
        return {"error": f"{type(e).__name__}: {e}"}, [f"soak: {type(e).__name__}: {e}"]


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    return str(o)


def main(args, soak_section=None) -> int:
    """``teleop bench [--quick] [--out DIR]``: ``args`` has ``quick`` (bool), ``out`` (str or
    None) and ``scenario`` (path; default scenarios/paper.toml); ``soak_section``: see
    :func:`run_bench` (the CLI passes :mod:`harness.soak`)."""
    quick = bool(getattr(args, "quick", False))
    cfg = BenchConfig.for_mode(quick, getattr(args, "scenario", None))
    out = Path(getattr(args, "out", None) or f"runs/bench-{time.strftime('%Y%m%d-%H%M%S')}")
    progress = Progress()
    from common.procutil import sigterm_as_interrupt
    with sigterm_as_interrupt():                  # SIGTERM cleans up like Ctrl-C
        return _main(cfg, out, quick, progress, soak_section)


def _main(cfg: BenchConfig, out: Path, quick: bool, progress: Progress, soak_section=None) -> int:
    progress.say(f"teleop bench{' --quick' if quick else ''} -> {out}  "
                 f"({os.cpu_count()} CPUs, scenario {Path(cfg.scenario).name})")
    try:
        bench, rc = run_bench(cfg, out, progress, soak_section)
    except KeyboardInterrupt:
        print("\nbench: interrupted; child processes stopped", file=sys.stderr)
        return 130
    print()
    print_summary(bench)
    print(f"\nwrote {out / 'bench.json'}, {out / 'bench.md'} and histograms in {progress.elapsed():.0f} s")
    for e in bench["machine"]["run"]["errors"]:
        print(f"bench: {e}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    if "--child" in sys.argv[1:]:
        sys.exit(_child_main(sys.argv[1:]))
    ap = argparse.ArgumentParser(prog="python -m harness.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out")
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    sys.exit(main(ap.parse_args()))
