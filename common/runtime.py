"""The process shell: one node, one Zenoh session, one clock, lock-step or real time.

The shell owns everything the cores must not: transport, time, validation, recording.
Per tick it reads the inputs the node needs, validates them (``common.schema``; rejected
messages are counted per reason and never applied), steps the node, publishes its outputs
and appends the record row.

* **lock-step**: tick k is computed once every input stamped for it has arrived; the run
  is deterministic and as fast as the machine allows.  A silent peer is waited for up to
  ``peer_timeout_s`` (0: forever, for debugging); a peer whose Zenoh session disappears
  (liveliness token dropped, e.g. killed) ends the run at once with an error naming it.
* **real-time**: tick k starts at ``epoch + k period + phase`` (absolute
  ``clock_nanosleep``, no spinning); each input is the freshest message with a stamp not
  newer than the schedule asks for (so configured link delays apply on top of the real
  latency); a missing input reuses the last one.  Per tick the timing record keeps the
  wake-up lateness, the compute time and each input's age in ticks.

Start-up handshake (both modes): every process declares its subscribers, waits until its
publishers are matched and sends ``hello``; the plant (leader) waits for the others'
``hello`` and sends ``start`` with the common epoch (monotonic clock: same host).
"""
from __future__ import annotations

import collections
import copy
import gc
import resource
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from . import schema
from .channel import ChannelModel, LinkReceiver
from .nodes import LINKS, NAMES, PEERS, Node
from .ring import RingRecorder
from .rtclock import (PeriodicTimer, describe_scheduling, drop_rt, monotonic_ns, read_steal_ns,
                      sleep_until_ns, thread_census)

STATUS_EVERY_S = 0.5
STATUS_EVERY_NS = int(STATUS_EVERY_S * 1e9)
# real time: a wake-up this late is checked for a host stall (all three processes late over a
# common interval); far below the shortest watchdog (10 ticks), above the loop's usual jitter
HOST_STALL_MS = 3.0
STALL_WAIT_NS = 3_000_000      # how long a late process waits for its peers' stall reports
STEAL_LAG_NS = 30_000_000      # how long the plant re-checks a late report against steal time
DEFER_NS = 150_000_000         # how long a watchdog trip waits to learn whether it is a host stall
MAX_EVENTS = 1000
_NAN = float("nan")
RING_ROWS_MAX = 65536
SAFE_HOLD_TICKS = 5            # a survivor stops after this many ticks in its safe state
MAX_PAUSE_TICKS = 1000         # a longer host stall is not paused: the run ends (host_stall)
WARM_UP_TICKS = 200            # ticks of a copy of the node (and codecs, links) run before the
                               # epoch: the first real ticks find their code paths warm
LAST_WORDS_S = 0.5             # lock-step: how long the messages a departed peer sent may trail
                               # its liveliness token (another transport, e.g. CAN, is slower)


class RunError(RuntimeError):
    """The run cannot continue; the message names the cause (e.g. the missing peer)."""


def _cpu_use(start, k_end: int) -> dict:
    """CPU time of the loop (from ``start``: thread time [ns], rusage, first tick) to now:
    the tick thread's own, and the whole process's (Zenoh's threads included), in all and
    per tick - the emulator's own load, less noisy than any wall-clock figure."""
    th0, ru0, k0 = start
    th = time.thread_time_ns() - th0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    proc = (ru.ru_utime - ru0.ru_utime) + (ru.ru_stime - ru0.ru_stime)
    n = max(1, k_end - k0 + 1)
    return {"ticks": n, "tick_thread_s": th / 1e9, "process_s": proc,
            "tick_thread_us_per_tick": th / 1e3 / n, "process_us_per_tick": proc * 1e6 / n,
            "voluntary_switches": ru.ru_nvcsw - ru0.ru_nvcsw,
            "involuntary_switches": ru.ru_nivcsw - ru0.ru_nivcsw}


class _TickAccount:
    """Where the time of each tick went, from the kernel's own accounting of the tick thread:
    its CPU time (``CLOCK_THREAD_CPUTIME_ID``, which excludes the hypervisor's steal on a
    kernel with paravirtual time accounting) and its run delay (``/proc/thread-self/schedstat``:
    time runnable but waiting for a CPU, i.e. preempted or queued behind other threads of
    this machine).  The rest of a tick's span (from its deadline, or from the end of the
    previous tick when that was later, to the end of its record row) is *unaccounted*: the
    vCPU itself was not running (steal) or the timer fired late.  Two syscalls a tick.
    Without the schedstat file (not Linux, no CONFIG_SCHED_INFO), or off (``enabled``
    False), every figure is NaN and the summary has no account."""

    __slots__ = ("fd", "cpu", "delay", "end")

    def __init__(self, enabled: bool = True):
        try:
            if not enabled:             # off: --tick-account not given
                raise OSError("off")
            self.fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self.delay = int(os.pread(self.fd, 64, 0).split()[1])
        except (OSError, ValueError, IndexError):
            self.fd, self.delay = None, 0
        self.cpu = time.thread_time_ns()
        self.end = 0

    def take(self, deadline_ns: int, now_ns: int) -> tuple[float, float, float]:
        """(cpu_us, queued_us, unaccounted_us) of the tick ending now (monotonic ns)."""
        if self.fd is None:
            return _NAN, _NAN, _NAN
        cpu = time.thread_time_ns()
        try:
            delay = int(os.pread(self.fd, 64, 0).split()[1])
        except (OSError, ValueError, IndexError):
            delay = self.delay
        c, q = cpu - self.cpu, delay - self.delay
        start = deadline_ns if deadline_ns > self.end else self.end
        self.cpu, self.delay, self.end = cpu, delay, now_ns
        u = (now_ns - start) - c - q
        return c / 1e3, q / 1e3, (u if u > 0 else 0) / 1e3

    def close(self):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


#: the causes of an overrun, in the order ``_account`` tries them (its docstring)
OVERRUN_CAUSES = ("host", "queued", "carried", "own")


def _account(a: dict, late, wait, comp, period_us: float, realtime: bool) -> dict | None:
    """Percentiles of the ticks' own CPU, queued and unaccounted time (``_TickAccount``), and
    the overruns by cause, each the first of these that holds:

    * ``overruns_host``: on time without the tick's unaccounted time (the hypervisor's steal,
      a late timer: the host's, not the emulator's);
    * ``overruns_queued``: on time without its queued time as well (threads of higher or
      equal priority on this machine had the CPU: in real time, the other processes);
    * ``overruns_carried``: its own CPU time fits the period, the rest was the end of an
      earlier, late tick (a cascade: its cause is counted on that tick);
    * ``overruns_own``: its own CPU time alone exceeded the period."""
    cpu, q, u = (a.get(c) for c in ("cpu_us", "queued_us", "unaccounted_us"))
    if cpu is None or not len(cpu) or not np.isfinite(cpu).all():
        return None
    out = {}
    for name, v in (("cpu", cpu), ("queued", q), ("unaccounted", u)):
        out[name] = {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
                     "max": float(v.max()), "sum_ms": float(v.sum() / 1e3)}
    if realtime:
        over = late + comp > period_us          # the definition of an overrun (above)
        total = late + wait + comp              # from the deadline to the end of the row
        host = over & (total - u <= period_us)
        queued = over & ~host & (total - u - q <= period_us)
        carried = over & ~host & ~queued & (cpu <= period_us)
        out["overruns_host"] = int(np.count_nonzero(host))
        out["overruns_queued"] = int(np.count_nonzero(queued))
        out["overruns_carried"] = int(np.count_nonzero(carried))
        out["overruns_own"] = int(np.count_nonzero(over & ~host & ~queued & ~carried))
    return out


class _Input:
    """One input link: decoding, per-reason rejection counts, and the transport-free
    receiving end (``channel.LinkReceiver``: emulated channel, latest-value semantics)."""

    def __init__(self, spec, codec: schema.Codec, sub, model, max_lead: int):
        self.spec, self.codec, self.sub = spec, codec, sub   # sub: a transport.LinkSubscription
        self.rx = LinkReceiver(spec.offset, spec.delay, spec.initial, model)
        self.rejected = {r: 0 for r in schema.REASONS}
        self.received = 0
        self.last_arrival_ns = 0    # wall time of the last well-formed message (before the
                                    # emulated channel): is the producer sending at all?
        # receive time - send time [ns] of the messages not yet used (same host clock);
        # the one a tick uses goes into the timing record (bounded memory on long runs)
        self._lat: dict[int, int] = {}
        self.used_latency_us = float("nan")
        self.k_now = 0
        self.max_lead = max_lead
        self._drained_after_loss = False
        self._unpack, self._offer = codec.unpack, self.rx.offer     # bound once: per message

    @property
    def last_stamp(self):
        return self.rx.last_stamp

    clock_tick = None     # real time: () -> the tick the wall clock is in (set by the runner)

    def _accept(self, raw: bytes, now_ns: int):
        if not raw:               # the watchdog's wake-up sample
            return
        try:
            m = self._unpack(raw)         # the checked message, flat: m[4] tick, m[6] send time
        except schema.DecodeError as e:
            self.rejected[e.reason] += 1
            return
        self.last_arrival_ns = now_ns
        tick = m[4]
        # the wall clock's tick is read only for a stamp the loop's own tick would reject
        if tick > self.k_now + self.max_lead and (
                self.clock_tick is None or tick > max(self.k_now, self.clock_tick()) + self.max_lead):
            self.rejected["future"] += 1
            return
        why = self._offer(tick, m[7:])
        if why:
            self.rejected[why] += 1
            return
        self.received += 1
        self._lat[tick] = now_ns - m[6]

    def drain(self):
        raws = self.sub.drain()
        now = monotonic_ns()        # after the drain: a CAN subscription reads its frames in it
        for raw in raws:
            self._accept(raw, now)

    def wait_for(self, k: int, stamp: int, watch: "_Watchdog") -> tuple[tuple, int]:
        """Lock-step: block (inside Zenoh, no polling) until the message stamped ``stamp``
        has arrived, then select the input of tick k.  The watchdog thread unblocks the
        wait when the peer disappears or stays silent past the peer timeout."""
        self.k_now = k
        if self.rx.max_seen < stamp:
            # the waiting clock starts once per awaited message: neither the watchdog's
            # wake-ups nor messages that do not bring the awaited stamp (rejected, forged,
            # older ticks) restart it, so silence past the peer timeout always ends the run
            watch.begin_wait(self.spec.link, k, stamp)
        try:
            while self.rx.max_seen < stamp:
                if PEERS[self.spec.link] in watch.dead:      # its producer is gone: stop waiting
                    self._last_words(stamp)
                    return self.freshest(k, stamp)
                if watch.reason:
                    raise RunError(watch.reason)
                raw = self.sub.recv(None)
                if raw is None:
                    raise RunError(watch.reason or f"input {self.spec.link} closed")
                if raw:                                        # b"" is the watchdog's wake-up
                    self._accept(raw, monotonic_ns())
                    self.drain()
        finally:
            watch.end_wait()
        return self._select(k, stamp)

    def _last_words(self, stamp: int):
        """Once per departed producer: its last messages may still be on their way when its
        liveliness token is gone (the token travels on Zenoh, the link maybe on CAN, and a
        process that finished its run drops its token at once).  Wait for them, bounded by
        ``LAST_WORDS_S``, so that a complete run stays bit-identical to the reference."""
        if self._drained_after_loss:
            return
        self._drained_after_loss = True
        end = monotonic_ns() + int(LAST_WORDS_S * 1e9)
        while self.rx.max_seen < stamp and (left := end - monotonic_ns()) > 0:
            raw = self.sub.recv(left / 1e9)
            if raw is None and monotonic_ns() < end:      # subscription closed
                return
            if raw:
                self._accept(raw, monotonic_ns())
                self.drain()

    def freshest(self, k: int, stamp: int) -> tuple[tuple, int]:
        """Real time: the newest message usable by tick k, else the last one used."""
        self.k_now = k
        raws = self.sub.drain()                 # drain(), inlined: every real-time tick
        now = monotonic_ns()
        for raw in raws:
            self._accept(raw, now)
        return self._select(k, stamp)

    def _select(self, k, stamp):
        rx = self.rx
        before = rx.last_stamp
        out = rx.select(k, stamp)
        s = rx.last_stamp
        if s == before:
            self.used_latency_us = _NAN
            return out
        lat = self._lat
        v = lat.pop(s, None)
        self.used_latency_us = _NAN if v is None else v / 1e3
        if lat:
            for t in [t for t in lat if t < s]:
                del lat[t]
        return out


class _Watchdog(threading.Thread):
    """Watches the peers of a lock-step wait.  When a peer's Zenoh session disappears
    (liveliness token gone: killed, crashed) its links stop being waited for (``dead``);
    when the awaited peers stay silent past ``timeout_s`` (0: forever, e.g. a peer paused
    in a debugger) the run stops (``reason``).  Either way it wakes the blocked ``recv``
    with an empty session-local sample on the awaited keys."""

    def __init__(self, runner, timeout_s: float):
        super().__init__(daemon=True, name="teleop-watchdog")
        self.r, self.timeout_ns = runner, int(timeout_s * 1e9)
        self.waiting_since = 0
        self.waiting_for = None       # (link, tick, stamp) of the blocked lock-step wait
        self.reason = ""
        self.dead: frozenset = frozenset()
        self.stop = threading.Event()

    def begin_wait(self, link: str, k: int, stamp: int):
        self.waiting_for = (link, k, stamp)
        self.waiting_since = monotonic_ns()

    def end_wait(self):
        self.waiting_since = 0
        self.waiting_for = None

    def _wake(self):
        for inp in self.r.inputs.values():
            try:
                inp.sub.wake(b"")
            except Exception:
                pass

    def run(self):
        last_wake = 0
        while not self.stop.wait(0.005):
            r = self.r
            now = monotonic_ns()
            w = self.waiting_since
            # a blocked wait is woken every 50 ms so that signal handlers (SIGINT/SIGTERM:
            # close the records and stop) run even while a peer is silent
            if w and now - w > 50_000_000 and now - last_wake > 50_000_000:
                last_wake = now
                self._wake()
            gone = frozenset(r._dead & set(r.peers_needed))
            if gone != self.dead:
                self.dead = gone
                self._wake()
            if self.timeout_ns and w and not self.reason and now - w > self.timeout_ns:
                link, k, stamp = self.waiting_for or ("?", -1, -1)
                self.reason = (f"peer {PEERS.get(link, '?')} silent: no {link} message stamped "
                               f"{stamp} (needed by tick {k}) within the peer timeout "
                               f"({self.timeout_ns / 1e9:g} s); last ticks seen: "
                               + ", ".join(f"{l}={i.rx.max_seen}" for l, i in r.inputs.items()))
                self._wake()


class _Peers:
    """Real time's stand-in for ``_Watchdog``: no thread.  Nothing blocks in a real-time tick,
    so there is no wait to wake or to time out; the peers that are gone (liveliness tokens,
    updated by Zenoh's callback) are read where the loop needs them.  The watchdog thread
    waited in 5 ms steps at the process's real-time priority: 460-510 wake-ups a second per
    process (docs/realtime.md), for nothing in real time."""

    reason = ""

    def __init__(self, runner):
        self.r = runner
        self.needed = frozenset(runner.peers_needed)
        self.stop = threading.Event()

    @property
    def dead(self) -> frozenset:
        d = self.r._dead
        return frozenset(d & self.needed) if d else frozenset()

    def start(self):
        pass


def grace_ticks(sc) -> int:
    """Ticks a process keeps ticking on its last inputs after a fault or a lost peer: 5
    more than its longest watchdog, so that its watchdogs bring it to its safe state."""
    sf = sc.safety
    return 5 + max(sf.plant_command_timeout_ticks, sf.slave_master_timeout_ticks,
                   sf.slave_state_timeout_ticks, sf.master_feedback_timeout_ticks)


class _DegradedMode:
    """What a process does once its node reports a fault or a peer is gone, tick by tick:
    it keeps ticking for ``grace`` ticks once the fault or the loss of one of its inputs'
    producers (restarted when a further producer goes: the survivor of a chain of exits
    still gets its watchdogs' time), and stops (``RunError``) at the
    end of the grace or ``SAFE_HOLD_TICKS`` ticks after its node reached its safe state.
    Events and log lines go through ``runner`` (``_event``, ``log``, ``peer_gone``)."""

    def __init__(self, runner, grace: int):
        self.r, self.grace = runner, grace
        self.since = None                 # tick of the fault or of the last producer loss
        self.seen_dead: frozenset = frozenset()
        self.producers = frozenset(PEERS[i.link] for i in runner.node.inputs)
        self.safe_ticks = 0               # ticks spent in the safe state since then

    def step(self, k: int, dead: frozenset):
        node = self.r.node
        if self.since is None and dead <= self.seen_dead and not node.fault:
            return                          # the normal tick: nothing to do
        r, grace = self.r, self.grace
        if node.fault and self.since is None:
            self.since = k
            r._event("fault", k, cause=node.fault)
            r.log(f"{node.name}: {node.fault}; running {grace} more ticks (peers' "
                  f"watchdogs -> safe state), then stopping")
        if self.since is not None and node.fault and k - self.since >= grace:
            raise RunError(node.fault)
        if dead and not dead <= self.seen_dead:
            # every loss is an event; the grace (re)starts only when a producer of one of
            # this node's inputs is gone. A survivor fed by another survivor ticks on until
            # that one stops: its safe state follows from its own inputs' watchdogs (the
            # plant brakes when the slave's commands stop, not when the master dies)
            new = dead - self.seen_dead
            self.seen_dead = dead | self.seen_dead
            if r.peer_gone is None:
                r.peer_gone = {"peers": sorted(dead), "tick": k, "monotonic_ns": monotonic_ns()}
            r._event("peer_gone", k, cause=f"peer(s) {', '.join(sorted(new))} gone "
                                           f"(Zenoh session closed)")
            if new & self.producers:
                self.since = k
                r.log(f"{node.name}: peer(s) {sorted(new)} gone at tick {k}; running {grace} "
                      f"more ticks on the last inputs (watchdogs -> safe state)")
            else:
                r.log(f"{node.name}: peer(s) {sorted(new)} gone at tick {k}; ticking on while "
                      f"{', '.join(sorted(self.producers - dead))} (its inputs' producers) tick")
        if self.since is not None and node.in_safe_state():
            self.safe_ticks += 1
        if self.since is not None and (k - self.since >= grace or self.safe_ticks > SAFE_HOLD_TICKS):
            if node.fault:
                raise RunError(node.fault)
            raise RunError(f"peer(s) {sorted(dead)} gone (Zenoh session closed) at tick "
                           f"{r.peer_gone['tick'] if r.peer_gone else self.since}; "
                           f"{node.name} stopped in its safe state"
                           + ("" if node.in_safe_state() else f" (not reached in {grace} ticks)"))


class ProcessRunner:
    def __init__(self, node: Node, sc, run_id: str, run_dir: Path, mode: str, bus,
                 peer_timeout_s: float = 30.0, join_timeout_s: float = 60.0,
                 phase: float | None = None, log=print, sched: dict | None = None,
                 link_buses: dict | None = None, viewer: str | None = None, rerun: bool = True,
                 host_stall: str = "pause", host_stall_ms: float = HOST_STALL_MS,
                 tick_account: bool = False):
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
        self.node, self.sc, self.run_id, self.dir = node, sc, run_id, Path(run_dir)
        self.mode, self.bus, self.log = mode, bus, log
        self.tick_account = bool(tick_account)    # _TickAccount on (--tick-account)
        self.peer_timeout_s, self.join_timeout_s = peer_timeout_s, join_timeout_s
        self.period_ns = int(round(sc.run.period_s * 1e9))
        # the slave runs half a period after plant and master, so that in real time the
        # state of tick k and the master command of tick k have arrived when it computes
        self.phase = (0.5 if node.name == "slave" else 0.0) if phase is None else phase
        self.sched = sched or {}
        # links carried by another transport than Zenoh (e.g. CAN for the joint I/O): any
        # transport.LinkBus (publisher(name, congestion=...), subscriber(name, mode=, depth=)
        # whose subscriptions can recv, drain, wake and close)
        self.link_buses = link_buses or {}
        self.viewer = viewer
        self.rerun = rerun          # False: no <name>.rrd after the run
        if host_stall not in ("pause", "fail"):
            raise ValueError(f"host_stall must be pause or fail, got {host_stall!r}")
        self.host_stall, self.host_stall_ns = host_stall, int(host_stall_ms * 1e6)
        self.events: list[dict] = []       # runtime events (host stalls, missed cycles, ...)
        self.events_dropped = 0
        self._late_reports: dict[str, tuple] = {}   # peer -> (deadline, wake [ns], steal [ms], tick)
        self._lone: dict[str, int] = {}             # peer -> when its late report was judged alone
        self._decided: list[tuple[int, int]] = []   # late intervals of the stalls decided (plant)
        self._steal_hist: collections.deque = collections.deque(maxlen=256)
        self._armed: dict[str, bool] = {}           # watchdog input -> below its timeout last tick
        self._shifts_applied: set[int] = set()
        self._stall_error = ""
        self.peers_needed = sorted({PEERS[i.link] for i in node.inputs}
                                   | {n for n in NAMES if n != node.name})
        self._dead: set[str] = set()
        self.peer_gone = None
        self._seen_alive: set[str] = set()
        self._setup()

    # ------------------------------------------------------------------ set-up
    def _setup(self):
        bus, n = self.bus, self.node
        self.inputs = {}
        L = self.sc.links
        # stamps further ahead than this are rejected ("future"); a host stall of part of the
        # machine lets the other side run ahead by up to the longest pause
        max_lead = (5 + 2 * max(L.plant_to_slave, L.slave_to_plant, L.master_to_slave, L.slave_to_master)
                    + (MAX_PAUSE_TICKS if self.mode == "realtime" else 0))
        types = schema.scenario_types(self.sc)
        for spec in n.inputs:
            key, mt, attr = LINKS[spec.link]
            mt = types[mt.name]
            sub = self.link_buses.get(spec.link, bus).subscriber(key, mode="fifo", depth=4096)
            model = ChannelModel(getattr(self.sc.channel, attr), spec.link, self.sc.run.period_s)
            # every link bus's subscription can wake its own blocked recv (the watchdog's
            # wake-up: Zenoh's session-local put, CAN's flag)
            self.inputs[spec.link] = _Input(spec, schema.Codec(mt, self.run_id), sub, model, max_lead)
        self.pubs = {}
        for link in n.outputs:
            key, mt, _ = LINKS[link]
            mt = types[mt.name]
            self.pubs[link] = (self.link_buses.get(link, bus).publisher(key, congestion="block"),
                               schema.Codec(mt, self.run_id))
        self.ctl_sub = bus.subscriber("ctl/events", mode="fifo", depth=256)
        self.ctl_pub = bus.publisher("ctl/events", congestion="block")
        self._alive = bus.liveliness(n.name, self._on_alive)

    def _on_alive(self, name: str, alive: bool):
        if not alive:
            self._dead.add(name)
        else:
            self._seen_alive.add(name)
            self._dead.discard(name)

    def _ctl(self, kind, **kw):
        self.ctl_pub(schema.encode_control(kind, self.node.name, self.run_id, **kw))

    def _ctl_events(self, raws=None):
        """The control events received (``raws``: already drained), decoded."""
        out = []
        for raw in self.ctl_sub.drain() if raws is None else raws:
            try:
                out.append(schema.decode_control(raw, self.run_id))
            except schema.DecodeError:
                pass
        return out

    def handshake(self) -> int:
        """Wait for the peers; return the common start epoch [ns, monotonic]."""
        name = self.node.name
        deadline = None if self.join_timeout_s <= 0 else monotonic_ns() + int(self.join_timeout_s * 1e9)
        waiting_logged = 0.0
        hello_from: set[str] = set()
        last_hello = 0
        while True:
            now = monotonic_ns()
            matched = all(p.matching for p, _ in self.pubs.values()) and self.ctl_pub.matching
            for ev in self._ctl_events():
                if ev["kind"] == "hello":
                    hello_from.add(ev["from"])
                elif ev["kind"] == "start" and name != "plant":
                    self.log(f"{name}: start received, mode {ev['mode']}")
                    if ev["mode"] != self.mode:
                        raise RunError(f"the plant runs in {ev['mode']} mode, this process in {self.mode}")
                    return int(ev["epoch_ns"])
            if matched and now - last_hello > 50_000_000:
                self._ctl("hello", mode=self.mode)
                last_hello = now
            if name == "plant" and matched and hello_from >= set(self.peers_needed):
                epoch = monotonic_ns() + 300_000_000
                for _ in range(3):
                    self._ctl("start", epoch_ns=epoch, mode=self.mode)
                    sleep_until_ns(monotonic_ns() + 5_000_000)
                return epoch
            if deadline is not None and now > deadline:
                missing = sorted(set(self.peers_needed) - hello_from - self._seen_alive) or \
                    sorted(set(self.peers_needed) - hello_from)
                raise RunError(f"{name}: peers {missing} did not join within {self.join_timeout_s:g} s")
            if time.monotonic() - waiting_logged > 5.0:
                missing = sorted(set(self.peers_needed) - self._seen_alive)
                if missing:
                    self.log(f"{name}: waiting for {', '.join(missing)} to join run {self.run_id}")
                waiting_logged = time.monotonic()
            sleep_until_ns(monotonic_ns() + 2_000_000)

    # ------------------------------------------------------------------ events, stalls
    def _event(self, kind: str, k: int, **kw):
        if len(self.events) >= MAX_EVENTS:
            self.events_dropped += 1
            return
        self.events.append({"tick": k, "t_s": k * self.sc.run.period_s, "kind": kind, **kw})

    def _steal_sample(self):
        """Hypervisor steal time of the whole machine (/proc/stat, USER_HZ ticks), sampled
        every few ticks: the baseline a late wake-up is measured against."""
        self._steal_hist.append((monotonic_ns(), read_steal_ns()))

    def _steal_since_ms(self, t_ns: int) -> float:
        """Steal time since the last sample taken at or before ``t_ns`` [ms].  A stolen
        vCPU's steal is accounted when it runs again, so this grows for a few ms after the
        stalled processes wake: the plant re-checks undecided reports for STEAL_LAG_NS."""
        base = None
        for t, v in self._steal_hist:
            if t <= t_ns:
                base = v
            else:
                break
        if base is None:
            base = self._steal_hist[0][1] if self._steal_hist else read_steal_ns()
        return max(0.0, (read_steal_ns() - base) / 1e6)

    def _poll_ctl(self, k: int, timer: PeriodicTimer):
        """Read the control events of the run (every real-time tick, ~1 us when there are
        none): the peers' late reports (the plant decides on them) and the plant's decisions
        (every process applies each one once)."""
        raws = self.ctl_sub.drain()
        if raws:
            self._on_ctl(k, timer, raws)
        if self._late_reports and self.node.name == "plant":
            self._decide(k, timer, None)

    def _on_ctl(self, k: int, timer: PeriodicTimer, raws: list):
        for ev in self._ctl_events(raws):
            kind, frm = ev.get("kind"), ev.get("from")
            if frm not in NAMES or frm == self.node.name:
                continue
            try:
                if kind == "late":
                    self._late_reports[frm] = (int(ev["deadline_ns"]), int(ev["wake_ns"]),
                                               float(ev["steal_ms"]), int(ev["tick"]))
                elif kind == "shift" and frm == "plant":
                    self._apply_shift(k, timer, int(ev["stall"]), int(ev["shift_ns"]),
                                      float(ev["stall_ms"]), bool(ev["fail"]), ev.get("why", ""))
            except (KeyError, TypeError, ValueError):
                continue

    def _decide(self, k: int, timer: PeriodicTimer, own) -> bool:
        """The plant (the emulation's clock) decides whether the late reports it holds (and
        its own, ``own``) are a stall of the host: either every process was late over a
        common interval, or the machine's steal time covers the late interval (the hypervisor
        took the CPU away: a stall of part of the host freezes the processes on it).  A late
        process alone without steal (frozen, SIGSTOPped, starved) is not: no decision."""
        # a report whose late interval lies within a stall already decided belongs to it
        # (a process that woke after the decision): it must not pause the run a second time
        def covered(r):
            return any(min(r[1], hi0) - max(r[0], lo0) >= 0.5 * (r[1] - r[0])
                       for lo0, hi0 in self._decided[-4:])
        for n, r in list(self._late_reports.items()):
            if covered(r):
                del self._late_reports[n]
        if own and covered(own):
            own = None
        reps = {**self._late_reports, **({"plant": own} if own else {})}
        if not reps:
            return False
        lo, hi = max(r[0] for r in reps.values()), min(r[1] for r in reps.values())
        late_ms = (hi - lo) / 1e6
        everyone = len(reps) == len(NAMES)
        steal = max([r[2] for r in reps.values()]
                    + [self._steal_since_ms(min(r[0] for r in reps.values()) - 10_000_000)])
        if hi - lo < self.host_stall_ns // 2 or not (everyone or steal >= 0.5 * late_ms):
            if own is None:
                # no decision STEAL_LAG_NS after a report's wake-up: that process was late
                # alone (frozen, SIGSTOPped, starved); its peers' watchdogs act as they must
                now = monotonic_ns()
                for n in [n for n, r in self._late_reports.items() if now - r[1] > STEAL_LAG_NS]:
                    del self._late_reports[n]
                    self._lone[n] = now
            return False
        self._late_reports.clear()
        self._decided.append((lo, hi))
        P = self.period_ns
        shift = (int(hi - lo) // P + 1) * P
        why = ("every process late" if everyone else f"hypervisor steal {steal:.0f} ms")
        fail = self.host_stall == "fail" or shift // P > MAX_PAUSE_TICKS
        for _ in range(2):
            self._ctl("shift", stall=lo, shift_ns=shift, stall_ms=(hi - lo) / 1e6, fail=fail, why=why, tick=k)
        self._apply_shift(k, timer, lo, shift, (hi - lo) / 1e6, fail, why)
        return True

    def _apply_shift(self, k, timer, stall: int, shift: int, stall_ms: float, fail: bool, why: str):
        if stall in self._shifts_applied:
            return
        self._shifts_applied.add(stall)
        self._event("host_stall", k, stall=stall, stall_ms=stall_ms, paused_ms=0.0 if fail else shift / 1e6,
                    policy=self.host_stall,
                    cause=f"host stall of {stall_ms:.1f} ms ({why}): "
                          + ("run stopped" if fail else "emulated time paused"))
        if fail:
            self._stall_error = (f"host stall of {stall_ms:.1f} ms at tick {k} ({why}; "
                                 + ("--host-stall fail)" if self.host_stall == "fail" else
                                    f"longer than the {MAX_PAUSE_TICKS} ticks a pause may last)"))
            return
        timer.epoch_ns += shift
        self._epoch += shift

    def _watchdogs_due(self, wd: dict, ages: dict) -> list:
        """Real time, every tick of a node with latched watchdogs (``wd``: its
        ``watchdogs()``): the inputs whose age has just reached their watchdog's timeout while
        their producer is silent on the wire (not messages lost by the emulated channel,
        which must trip the watchdog on time); and each watchdog is re-armed while its input
        is below the timeout."""
        due = []
        armed = self._armed
        for l, tmo in wd.items():
            if tmo and l in ages:
                age = ages[l]
                if age >= tmo and armed.get(l, True) and (
                        monotonic_ns() - self.inputs[l].last_arrival_ns > (tmo // 2) * self.period_ns):
                    due.append(l)
                armed[l] = age < tmo
        return due

    def _defer_watchdogs(self, k, timer, watch, needed, inputs, ages, wd, due):
        """Real time: the inputs ``due`` (``_watchdogs_due``) are about to reach their
        watchdog's age.  Before the watchdog acts, find out whether its producer is frozen by
        a stall of part of the host (then emulated time pauses and the watchdog must not act)
        - wait, up to DEFER_NS, until the producer is back (its messages arrive again and the
        schedule has caught up), or it was judged late alone, or it is gone.  Updates
        ``inputs`` and ``ages``; records what was waited for."""
        t0 = monotonic_ns()
        n0 = len(self._shifts_applied)
        lone0 = {PEERS[l]: self._lone.get(PEERS[l]) for l in due}
        outcome = "timeout"
        while monotonic_ns() - t0 < DEFER_NS:
            sleep_until_ns(monotonic_ns() + 500_000)
            self._poll_ctl(k, timer)
            if self._stall_error:
                raise RunError(self._stall_error)
            for l in due:
                inputs[l], ages[l] = self.inputs[l].freshest(k, needed[l])
            back = all(self.inputs[l].last_arrival_ns > t0 for l in due)   # sending again
            paused = len(self._shifts_applied) > n0
            if back and (not paused or monotonic_ns() >= timer.deadline_ns(k)):
                # after a pause, not before this tick's (shifted) deadline: the producer
                # catches up meanwhile; without one the producer is alive: the watchdog
                # acts on the ages as they are
                outcome = "host stall: paused" if paused else "producer back"
                break
            if any(PEERS[l] in watch.dead for l in due):
                outcome = "producer gone"
                break
            if any(self._lone.get(PEERS[l]) != lone0[PEERS[l]] for l in due):
                outcome = "producer late alone"
                break
        for l, tmo in wd.items():
            if tmo and l in ages:
                self._armed[l] = ages[l] < tmo
        self._event("watchdog_deferred", k, waited_ms=(monotonic_ns() - t0) / 1e6, outcome=outcome,
                    inputs=due, cause=f"{', '.join(due)} at its watchdog: waited to tell a host stall "
                                      f"from a lost link ({outcome})")

    def _on_late_wake(self, k: int, late: int, timer: PeriodicTimer) -> int:
        """Tick k woke ``late`` ns after its deadline: report it (with the steal time since
        the last sample) and wait briefly for the plant's decision.  Under ``pause`` a host
        stall moves every process's schedule on by the same whole number of periods, so
        their phases stay as they were and the emulated robot never sees the stall; under
        ``fail`` the run ends.  Otherwise it was this process alone: nothing shifts, the
        peers' watchdogs see a lost link, as they must.  Returns the lateness now."""
        deadline = timer.deadline_ns(k)
        wake = deadline + late
        steal_ms = max(0.0, (read_steal_ns() - self._steal_hist[-1][1]) / 1e6)
        own = (deadline, wake, steal_ms, k)
        n0 = len(self._shifts_applied)
        if self.node.name != "plant":
            self._ctl("late", tick=k, deadline_ns=deadline, wake_ns=wake, steal_ms=steal_ms)
        end = monotonic_ns() + STALL_WAIT_NS
        while True:
            self._poll_ctl(k, timer)
            if self.node.name == "plant" and self._decide(k, timer, own):
                break
            if len(self._shifts_applied) > n0 or monotonic_ns() >= end:
                break
            sleep_until_ns(monotonic_ns() + 200_000)
        if self._stall_error:
            raise RunError(self._stall_error)
        if len(self._shifts_applied) == n0 and self.node.name == "plant":
            self._late_reports["plant"] = own        # re-checked against the steal time
        if len(self._shifts_applied) == n0:
            self._event("late_wake", k, late_ms=late / 1e6, steal_ms=steal_ms,
                        cause=f"{self.node.name} woke {late / 1e6:.1f} ms late, alone (not a host "
                              f"stall): its peers' watchdogs see a lost link")
            return late
        return max(0, monotonic_ns() - timer.deadline_ns(k))

    # ------------------------------------------------------------------ the loop
    def _warm_up(self, ticks: int = WARM_UP_TICKS):
        """Before the handshake: run ``ticks`` ticks of a *copy* of the node on its initial
        inputs, and encode, decode and select messages on copies of the links, so that the
        run's first ticks do not pay for cold code paths (CPython specialises bytecode on its
        first executions; first calls into numpy, struct and the codecs). Nothing is
        published or recorded and the node itself is untouched (same results, bit for bit).
        ``TELEOP_WARMUP=0`` (for A/B measurements only) skips it."""
        self.warm_up = {"ticks": 0, "ms": 0.0}
        if os.environ.get("TELEOP_WARMUP", "1") == "0" or ticks <= 0:
            return
        t0 = time.perf_counter()
        try:
            node = copy.deepcopy(self.node)
            rxs = {link: copy.deepcopy(inp.rx) for link, inp in self.inputs.items()}
        except Exception as e:                  # e.g. a node holding an OS resource
            self.log(f"{self.node.name}: no warm-up ({type(e).__name__}: {e})")
            return
        inputs = {s.link: s.initial for s in node.inputs}
        ages = {s.link: 0 for s in node.inputs}
        now = monotonic_ns()
        n = min(ticks, node.last - node.first + 1)
        for j in range(n):
            k = node.first + j
            outs, _ = node.tick(k, inputs, ages)
            for link, vals in outs.items():
                self.pubs[link][1].encode(k, j, now, vals)
            for link, stamp in node.needed(k).items():
                inp = self.inputs[link]
                d = inp.codec.decode(inp.codec.encode(k, j, now, inp.spec.initial))
                rxs[link].offer(d.tick, d.values)
                rxs[link].select(k, stamp)
        self.warm_up = {"ticks": n, "ms": (time.perf_counter() - t0) * 1e3}

    def run(self) -> dict:
        node, dt = self.node, self.sc.run.period_s
        live = None
        if self.viewer:
            from .viz import RerunLogger
            live = RerunLogger(node.name, self.run_id, self.sc, connect=self.viewer)
        hook = live.log_arrays if live else None
        # records leave the tick thread: rows go into a shared-memory ring that a low-priority
        # writer process turns into the Arrow file (common.ring); both writers start in parallel
        # the ring holds the whole run up to a minute (a starved writer never costs a row
        # there), 64 s of rows beyond
        cap = min(node.last - node.first + 2, RING_ROWS_MAX)
        # TELEOP_RECORDER=inline: the former in-loop recorder, for A/B measurements only
        Rec = RingRecorder
        kw = dict(log=self.log, wait_ready=False, capacity=cap)
        if os.environ.get("TELEOP_RECORDER") == "inline":
            from .record import Recorder as Rec
            kw = {}
        rec = Rec(self.dir / f"record_{node.name}.arrows", node.columns(), self.sc.run.flush_ticks,
                           {"mode": self.mode, "process": node.name, "run": self.run_id}, on_flush=hook,
                           **kw)
        in_links = list(self.inputs)
        tcols = (["lateness_us", "wait_us", "compute_us", "missed", "cpu_us", "queued_us", "unaccounted_us"]
                 + [f"age_ticks_{l}" for l in in_links]
                 + [f"latency_us_{l}" for l in in_links])
        trec = Rec(self.dir / f"timing_{node.name}.arrows", tcols, self.sc.run.flush_ticks,
                   on_flush=hook, **kw)
        for r in (rec, trec):
            if hasattr(r, "wait_ready"):
                r.wait_ready()
        self._recorders = {"record": rec, "timing": trec}
        self._sched_desc = describe_scheduling()     # as ticking (the wrap-up drops it)
        self._sched_desc["threads"] = thread_census()
        self._warm_up()
        # no garbage collection inside the loop: what set-up left is collected and frozen
        # (never scanned again) and the collector is off while ticking; it runs once after
        # (cyclic garbage of the loop, counted in the summary). Done before the handshake:
        # after the start message all three processes have only the 0.3 s to the epoch, at
        # real-time priority, and a collection there (tens of ms) made the others late
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            epoch = self.handshake()
        except BaseException:
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            raise
        self._epoch = epoch
        realtime = self.mode == "realtime"
        seq = 0
        watch = _Peers(self) if realtime else _Watchdog(self, self.peer_timeout_s)
        watch.start()
        degraded = _DegradedMode(self, grace_ticks(self.sc))
        timer = PeriodicTimer(self.period_ns, epoch + int(self.phase * self.period_ns))
        if realtime:
            per = self.period_ns
            for inp in self.inputs.values():
                inp.clock_tick = lambda: (monotonic_ns() - self._epoch) // per
        pc = time.perf_counter_ns
        status_ns = monotonic_ns()
        # what every tick uses, looked up once
        per, last = self.period_ns, node.last
        node_needed, node_tick, node_watchdogs = node.needed, node.tick, node.watchdogs
        in_by_link = self.inputs
        in_pairs = [(link, self.inputs[link]) for link in in_links]
        pubs = {link: (pub, codec.encode) for link, (pub, codec) in self.pubs.items()}
        rec_append, trec_append = rec.append, trec.append
        worst_late = 0
        t_start = time.perf_counter()
        error = None
        k = node.first
        missed = 0
        last_pub = 0
        behind = False
        stall_ns = self.host_stall_ns
        self._steal_sample()
        acct = _TickAccount(self.tick_account)   # on the tick thread: /proc/thread-self is this one
        acct_take = acct.take if self.tick_account else None    # off: no call on the tick path
        cpu0 = None
        try:
            if not realtime:
                sleep_until_ns(epoch)
            else:
                timer.wait(node.first)
            t_start = time.perf_counter()       # the run's wall time starts at the epoch
            cpu0 = (time.thread_time_ns(), resource.getrusage(resource.RUSAGE_SELF), k)
            for k in range(node.first, last + 1):
                if realtime:
                    late = timer.wait(k)
                    self._poll_ctl(k, timer)         # the plant's stall decisions (and reports)
                    if self._stall_error:
                        raise RunError(self._stall_error)
                    if k % 8 == 0:
                        self._steal_sample()
                else:
                    late = 0
                if late >= stall_ns and k > node.first:
                    # checked once per episode: while a process catches up after a lone
                    # late wake-up, its next ticks are late too, and are not stalls
                    if not behind:
                        late = self._on_late_wake(k, late, timer)
                        behind = late >= stall_ns
                elif behind:
                    behind = False
                degraded.step(k, watch.dead)        # a fault or a lost peer: grace, then stop
                t0 = pc()
                ages = {}
                inputs = {}
                needed = node_needed(k)
                if realtime:
                    for link, stamp in needed.items():
                        inputs[link], ages[link] = in_by_link[link].freshest(k, stamp)
                    if ages and (wd := node_watchdogs()) and (due := self._watchdogs_due(wd, ages)):
                        self._defer_watchdogs(k, timer, watch, needed, inputs, ages, wd, due)
                else:
                    for link, stamp in needed.items():
                        inputs[link], ages[link] = in_by_link[link].wait_for(k, stamp, watch)
                t1 = pc()
                outs, row = node_tick(k, inputs, ages)
                now = monotonic_ns()
                # overrun policy (real time): a tick computed after the next tick's deadline
                # is not published - its receivers have moved past it (latest-value links),
                # so a late process recovers by computing (every tick: the cores are
                # discrete-time systems of period dt, the plant is physics) without a burst
                # of stale messages.  Each such tick is a missed cycle.
                # ... but at most one period without any message: while it catches up, the
                # tick computed when a period has passed since the last publication goes out,
                # so its peers keep hearing from it (no burst: one message per period)
                skip = (realtime and k < last and now >= timer.epoch_ns + (k + 1) * per
                        and now - last_pub < per)
                if skip:
                    missed += 1
                    ev = self.events[-1] if self.events else None
                    if ev and ev["kind"] == "missed_cycles" and ev["tick"] + ev["count"] == k:
                        ev["count"] += 1
                    else:
                        self._event("missed_cycles", k, count=1,
                                    cause="computed after the next deadline: not published")
                else:
                    last_pub = now
                    for link, vals in outs.items():
                        pub, encode = pubs[link]
                        pub(encode(k, seq, now, vals))
                seq += 1
                if row is not None:
                    rec_append(row)
                    t2 = pc()           # CLOCK_MONOTONIC, as the timer's deadlines
                    # where the tick's span went (from its deadline; in lock-step from its
                    # inputs, as the wait for them is not the tick's): own CPU, queued, the rest
                    if acct_take is not None:
                        cpu_us, q_us, u_us = acct_take(timer.epoch_ns + k * per if realtime else t1, t2)
                    else:
                        cpu_us = q_us = u_us = _NAN
                    # one timing row per record row, on the record's tick (the plant's and the
                    # master's process tick k writes record row k-1; their tick 0 only publishes)
                    trow = [row[0], row[1], late / 1e3, (t1 - t0) / 1e3, (t2 - t1) / 1e3, float(skip),
                            cpu_us, q_us, u_us]
                    for link in in_links:
                        trow.append(float(ages[link]) if link in ages else -1.0)
                    for link, inp in in_pairs:
                        trow.append(inp.used_latency_us if link in ages else _NAN)
                    trec_append(trow)
                elif acct_take is not None:
                    acct_take(timer.epoch_ns + k * per if realtime else t1, pc())
                if late > worst_late:
                    worst_late = late
                if now - status_ns > STATUS_EVERY_NS:
                    status_ns = now
                    el = time.perf_counter() - t_start
                    self._ctl("status", tick=k, ticks=node.last + 1, rtf=(k * dt) / el if el > 0 else 0.0,
                              worst_late_us=worst_late / 1e3)
        except RunError as e:
            error = str(e)
        except KeyboardInterrupt:
            error = "interrupted (SIGINT/SIGTERM)"
            self._event("interrupted", k, cause=error)
        except Exception as e:  # a bug or a non-finite state: stop cleanly, keep the records
            import traceback
            self.log(traceback.format_exc())
            error = watch.reason or f"{type(e).__name__} at tick {k}: {e}"
        finally:
            # the loop is over: the wrap-up (records, summary, rerun export) must not run at
            # real-time priority while the peers may still be ticking on these two cores
            drop_rt()
            acct.close()
            if cpu0 is not None:
                self._cpu = _cpu_use(cpu0, k)
            # the loop is over (teleop start gives the wrap-up its own, longer bound)
            try:
                self._ctl("stopped", ok=error is None, error=error, tick=k)
            except Exception:
                pass
            # "alive" means ticking: the peers learn at once that this process stopped, not
            # after its wrap-up (records, summary, rerun export) when the session closes
            self._alive.drop()
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            watch.stop.set()
            self.recording = {name: r.close() for name, r in self._recorders.items()}
            if not all(isinstance(v, dict) for v in self.recording.values()):
                self.recording = None
        self.gc_collected = gc.collect()
        self.missed = missed
        wall = time.perf_counter() - t_start
        self.error_ns = monotonic_ns() if error else None
        summary = self._summary(k, wall, error)
        (self.dir / f"meta_{node.name}.json").write_text(json.dumps(summary, indent=1))
        try:
            self._ctl("done", ok=error is None, error=error, tick=k)
        except Exception:
            pass
        try:                       # the rerun recording, off the real-time path
            if live is not None:
                live.close()
            elif self.rerun:
                from .viz import export_process
                export_process(self.dir, node.name, self.run_id, self.sc)
        except Exception as e:
            self.log(f"{node.name}: no rerun recording: {e}")
        if error:
            raise RunError(error)
        return summary

    def _summary(self, k, wall, error):
        from .record import read_table, to_arrays
        t, _ = read_table(self.dir / f"timing_{self.node.name}.arrows")
        a = to_arrays(t)
        period_us = self.period_ns / 1e3
        def pct(v, ps):
            return {f"p{str(p).replace('.', '')}": float(np.percentile(v, p)) for p in ps} if len(v) else {}
        late, comp = a.get("lateness_us", np.array([])), a.get("compute_us", np.array([]))
        wait = a.get("wait_us", np.array([]))
        timing = {
            "lateness_us": {**pct(late, (50, 99, 99.9)), "max": float(late.max()) if len(late) else None},
            "compute_us": {**pct(comp, (50, 99)), "max": float(comp.max()) if len(comp) else None},
            "input_wait_us": {**pct(wait, (50, 99)), "max": float(wait.max()) if len(wait) else None},
            "overruns": int(np.count_nonzero(late + comp > period_us)) if self.mode == "realtime" else 0,
            # where the ticks' time went (_TickAccount) and what the overruns owe to it
            "tick_account_us": _account(a, late, wait, comp, period_us, self.mode == "realtime"),
            "missed_cycles": int(getattr(self, "missed", 0)),
            "host_stalls": sum(1 for e in self.events if e["kind"] == "host_stall"),
            "host_stall_ms": float(sum(e["stall_ms"] for e in self.events if e["kind"] == "host_stall")),
            "late_wakes": sum(1 for e in self.events if e["kind"] == "late_wake"),
            "inputs": {},
        }
        for link, inp in self.inputs.items():
            ages = a.get(f"age_ticks_{link}", np.array([]))
            ages = ages[ages >= 0] if len(ages) else ages
            lat = a.get(f"latency_us_{link}", np.array([]))
            lat = lat[np.isfinite(lat)] if len(lat) else lat
            timing["inputs"][link] = {
                "fresh_input_rate": float(np.mean(ages == 0)) if len(ages) else None,
                "age_ticks": {"p50": float(np.percentile(ages, 50)) if len(ages) else None,
                              "p99": float(np.percentile(ages, 99)) if len(ages) else None,
                              "max": float(ages.max()) if len(ages) else None},
                "latency_us": {**pct(lat, (50, 99)), "max": float(lat.max()) if len(lat) else None},
                "received": inp.received,
                "rejected": {r: c for r, c in inp.rejected.items() if c},
                "channel": {"lost": inp.rx.lost, "duplicated": inp.rx.duplicated,
                            "superseded": inp.rx.superseded},
            }
        return {"process": self.node.name, "mode": self.mode, "run_id": self.run_id,
                "last_tick": k, "ticks": self.node.last - self.node.first + 1,
                "wall_time_s": wall, "error": error, "error_monotonic_ns": self.error_ns,
                "peer_gone": self.peer_gone, "warm_up": getattr(self, "warm_up", None),
                "events": self.events, "events_dropped": self.events_dropped,
                "host_stall_policy": self.host_stall,
                "safety": {k: v for k, v in (("protective_stop", getattr(self.node, "stopped", "")),
                                             ("brake_since_tick", getattr(self.node, "safe_since", -1)),
                                             ("frozen_since_tick", getattr(self.node, "frozen_since", -1)))
                           if v not in ("", -1)},
                "gc_collected_after_run": getattr(self, "gc_collected", None),
                "recording": getattr(self, "recording", None),
                "pid": os.getpid(),
                "cpu": getattr(self, "_cpu", None),
                "scheduling": {**getattr(self, "_sched_desc", describe_scheduling()), **self.sched}, "timing": timing}

    def close(self):
        self._alive.close()
        self.bus.close()
