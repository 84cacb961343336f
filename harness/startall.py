"""``teleop start`` (what ``scripts/start_all.sh`` runs): start plant, slave and master
with one run id, show live progress, stop everything at the end or on Ctrl-C, report.

Only this command's own children are ever signalled, by process group (each child is
started in a new session).  Exit status: the run's verdict (``harness.verdict``: 0 ok,
3 fault, 4 safety_stop, 5 degraded, 6 host_stall, 130 interrupted; 2 bad input), and the
name of the process that failed first.
"""
from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from common.nodes import NAMES
from common.procutil import stop_groups


def can_server_policy(args) -> tuple[str, int | None]:
    """(rt mode, SCHED_FIFO priority or None) of the CAN stand-in's relay: in real time the
    run's ``--rt`` (``--sched-fifo``: that priority, as the nodes), since below the SCHED_FIFO
    nodes the relay waits for their computation and every frame arrives late (docs/can.md);
    lock-step: the default policy, as the nodes."""
    if args.mode == "lockstep":
        return "off", None
    return getattr(args, "rt", "auto"), getattr(args, "sched_fifo", 0) or None


def _cmd(name, args, run_id, out, peer_timeout, join_timeout, can_url=None):
    c = [sys.executable, "-m", f"{name}_proc", "--scenario", str(args.scenario), "--run-id", run_id,
         "--out", str(out), "--mode", args.mode, "--transport", args.transport,
         "--peer-timeout", str(peer_timeout), "--join-timeout", str(join_timeout)]
    if args.ticks:
        c += ["--ticks", str(args.ticks)]
    if args.viewer:
        c += ["--viewer"]
    if getattr(args, "no_rerun", False):
        c += ["--no-rerun"]
    c += ["--rt", getattr(args, "rt", "auto"), "--host-stall", getattr(args, "host_stall", "pause")]
    if args.sched_fifo:
        c += ["--sched-fifo", str(args.sched_fifo)]
    if getattr(args, "tick_account", False):
        c += ["--tick-account"]
    if getattr(args, "secure", None):
        c += ["--secure", args.secure]
    jio = getattr(args, "joint_io_resolved", "zenoh")
    if jio != "zenoh" and name in ("plant", "slave"):
        c += ["--joint-io", jio] + (["--can-channel", can_url] if can_url else [])
    pin = getattr(args, "pin", None)
    if pin:
        c += ["--cpu", str(pin[name])]
    return c


def parse_pin_layout(text: str) -> dict:
    """``--pin`` LAYOUT: ``plant=0,slave=0,master=1`` -> {name: cpu}; every process named
    once, each CPU one this process may use."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    out = {}
    for item in text.split(","):
        name, sep, cpu = item.strip().partition("=")
        if not sep or name not in NAMES:
            raise ValueError(f"{item.strip()!r} is not NAME=CPU with NAME one of {', '.join(NAMES)}")
        if name in out:
            raise ValueError(f"{name} named twice")
        try:
            n = int(cpu)
        except ValueError:
            raise ValueError(f"{name}={cpu!r}: the CPU must be an integer") from None
        if allowed is not None and n not in allowed:
            raise ValueError(f"{name}={n}: CPU {n} is not one of this process's CPUs {allowed}")
        out[name] = n
    missing = [n for n in NAMES if n not in out]
    if missing:
        raise ValueError(f"no CPU for {', '.join(missing)}")
    return out


def _stop(procs, sig=signal.SIGTERM, grace_s=5.0):
    stop_groups(procs.values(), sig, grace_s)


SURVIVOR_MARGIN_TICKS = 100     # beyond the runtime's grace ticks
SURVIVOR_WRAPUP_S = 30.0        # after their last tick: summary, rerun recording, exit


def _survivor_wait_s(sc) -> float:
    """How long the others may tick on after a process failed: the runtime's grace
    (common.runtime.grace_ticks: ticks in which the watchdogs bring a survivor to its safe
    state) plus a margin, and 2 s for noticing the loss."""
    from common.runtime import grace_ticks
    return (grace_ticks(sc) + SURVIVOR_MARGIN_TICKS) * sc.run.period_s + 2.0


class _Survivors:
    """After the first failure the survivors are not signalled at once: each ticks on for
    its grace ticks (its watchdogs take it to its safe state, recorded) and exits by
    itself.  Bounded: a process that stops ticking (its ``stopped`` control message, or
    its summary ``meta_<name>.json`` when the control stream is not heard) or exits gives the others ``wait_s`` again (it is a loss for its peers, and in
    lock-step they wait for it until it has gone); so does a survivor whose status shows a
    later tick than before (it is still on its way to its safe state: in lock-step on a
    loaded host a tick can take far longer than the period); once every one left has
    stopped ticking they get ``SURVIVOR_WRAPUP_S`` to finish (rerun recording) and exit;
    then the rest are stopped."""

    def __init__(self, out: Path, wait_s: float, launched_wall: float):
        self.out, self.wait_s, self.launched = out, wait_s, launched_wall
        self.until = None
        self.changes = 0
        self.stopped: set[str] = set()   # "stopped" control messages: loop over, wrap-up begun
        self.ticks: dict[str, int] = {}  # the last tick each process reported
        self.advances = 0                # reports of a later tick than the one before

    def progress(self, name: str, tick: int) -> None:
        if tick > self.ticks.get(name, -1):
            if name in self.ticks:
                self.advances += 1
            self.ticks[name] = tick

    def _done_ticking(self, name) -> bool:
        if name in self.stopped:
            return True
        try:
            return (self.out / f"meta_{name}.json").stat().st_mtime >= self.launched
        except OSError:
            return False

    def expired(self, procs, failed) -> bool:
        now = time.monotonic()
        alive = [n for n, p in procs.items() if p.poll() is None]
        changes = len(procs) - len(alive) + sum(self._done_ticking(n) for n in procs) + self.advances
        if self.until is None:
            print(f"start: {failed[0]} failed (exit {failed[1]}); letting {', '.join(alive)} tick on to "
                  f"a safe state and exit (up to {self.wait_s:.1f} s)", flush=True)
        if self.until is None or changes > self.changes:
            self.until, self.changes = now + self.wait_s, changes
        if now <= self.until:
            return False
        if all(self._done_ticking(n) for n in alive):
            if now <= self.until + SURVIVOR_WRAPUP_S:
                return False
        print(f"start: {', '.join(alive)} still running after the failure of {failed[0]}; stopping "
              f"{'it' if len(alive) == 1 else 'them'}", flush=True)
        return True


def _progress_bus(run_id, transport, out=None, secure=None):
    """A connect-only Zenoh session to the three listeners, for status events (as the
    ``observer`` user, which may only subscribe, when the run is secured)."""
    from common.transport import Bus, mesh_endpoints
    if secure:
        from common import security
        sec = security.ensure(run_id, out, auth=secure)
        names = tuple(NAMES) + ("observer",)
        eps = mesh_endpoints(None, run_id, names, transport="tls" if secure == "tls" else transport)
        bus = Bus.mesh(run_id, "observer", names, endpoints=eps, **sec.mesh_kwargs("observer"))
    else:
        eps = mesh_endpoints(None, run_id, NAMES, transport=transport)
        bus = Bus(run_id, role="connect", endpoints=[], connect=list(eps.values()))
    return bus, bus.subscriber("ctl/events", mode="fifo", depth=1024)


def _publish_endpoints(run_id, args, out):
    """``endpoints.json`` (docs/wire.md), written before any process listens; first the
    socket directories of dead runs (a SIGKILLed ``teleop start``) are swept."""
    from common.transport import endpoints_document, run_endpoints, sweep_stale_socket_dirs, write_endpoints_file
    sweep_stale_socket_dirs()
    secure = getattr(args, "secure", None)
    eps = run_endpoints(run_id, NAMES, transport=args.transport, secure=secure)
    doc = endpoints_document(run_id, eps, transport=args.transport, secure=secure)
    if doc["socket_dir_note"]:
        print(f"start: {doc['socket_dir_note']}", flush=True)
    write_endpoints_file(out, doc, writer="teleop start")


def _remove_sockets(run_id):
    """The run's private socket directory goes at the end, also after a killed process."""
    from common.transport import remove_socket_dir
    try:
        left = remove_socket_dir(run_id)
    except OSError as e:
        print(f"start: socket directory not removed: {e}", file=sys.stderr)
        return
    if left:
        print(f"start: still in use, not removed: {', '.join(left)}", file=sys.stderr)


def main(args) -> int:
    from common import config
    from common.schema import DecodeError, check_wire, decode_control
    sc = config.load(args.scenario)           # fail fast on a bad scenario, naming the key
    check_wire(sc, getattr(args, "joint_io", "zenoh"))
    run_id = args.run_id or time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid() % 10000}"
    out = Path(args.out or f"runs/{run_id}")
    out.mkdir(parents=True, exist_ok=True)
    skip = set(args.except_ or [])
    bad = skip - set(NAMES)
    if bad:
        print(f"start: --except takes one of {', '.join(NAMES)}, got {', '.join(sorted(bad))}", file=sys.stderr)
        return 2
    # a process started by hand may sit in a debugger: then nobody times out on silence
    peer_timeout = 0.0 if skip else args.peer_timeout
    join_timeout = 0.0 if skip else args.join_timeout
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    can_server = can_url = None
    args.joint_io_resolved = "zenoh"
    if getattr(args, "joint_io", "zenoh") != "zenoh":
        from common.canio import resolve_joint_io
        from .canserver import start_server_process
        args.joint_io_resolved = resolve_joint_io(args.joint_io, args.can_channel)
        if args.joint_io_resolved == "remote":
            rt, prio = can_server_policy(args)
            can_server, can_url = start_server_process(0, f"teleop-{run_id}", rt=rt, prio=prio)
            print(f"joint I/O over CAN: python-can-remote stand-in at {can_url} (no SocketCAN here)")
        else:
            can_url = args.can_channel or "vcan0"
            print(f"joint I/O over CAN: SocketCAN {can_url}")
    if args.viewer:
        # the viewer is the user's window: started detached, left open after the run
        try:
            subprocess.Popen([sys.executable, "-m", "rerun"], start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=open(out / "viewer.log", "w"))
            time.sleep(1.5)
        except OSError as e:
            print(f"start: cannot start the rerun viewer: {e}", file=sys.stderr)
    print(f"run {run_id} ({args.mode}) -> {out}", flush=True)
    _publish_endpoints(run_id, args, out)
    if args.mode == "realtime":
        from common.rtclock import RT_PRIORITY, rt_permission
        ok, why = rt_permission()
        rt = getattr(args, "rt", "auto")
        if rt == "off":
            print("real-time scheduling off (--rt off): default policy, expect more jitter", flush=True)
        elif ok:
            print(f"real-time scheduling: SCHED_FIFO ({', '.join(f'{n} {p}' for n, p in RT_PRIORITY.items())}"
                  f"{'' if not args.sched_fifo else f'; all at {args.sched_fifo}'}), mlockall ({why})", flush=True)
        elif rt == "auto":
            print(f"WARNING: real-time scheduling unavailable ({why}); running with the default "
                  "policy: expect more jitter", flush=True)
    interrupted = False
    failed = None
    bus = sub = None
    spinners = None
    args.keep_awake_resolved = None
    if args.mode == "realtime":
        from . import awake
        on, why = awake.decide(getattr(args, "keep_awake", "off"))
        print(f"keep-awake: {why}", flush=True)
        args.keep_awake_resolved = {"on": on, "why": why}
        if on:
            ticks = args.ticks or sc.run.ticks
            # bounded by itself: the run, the join time, the wrap-up; stopped in the finally
            spinners = awake.KeepAwake(ticks * sc.run.period_s + (join_timeout or 60.0) + 120.0)
            if spinners.errors:
                print(f"keep-awake: {'; '.join(spinners.errors)}", flush=True)
    try:
        by_hand = []
        for name in NAMES:
            cmd = _cmd(name, args, run_id, out, peer_timeout, join_timeout, can_url)
            if name in skip:
                by_hand.append((name, cmd))
                continue
            logs[name] = open(out / f"{name}.log", "w")
            procs[name] = subprocess.Popen(cmd, stdout=logs[name], stderr=subprocess.STDOUT,
                                           start_new_session=True, cwd=os.getcwd())
        # after the others are spawned: when the user reads this, they are already waiting for it
        for name, cmd in by_hand:
            print(f"not starting {name}; start it by hand (in a debugger or profiler) with:\n  "
                  + " ".join(shlex.quote(c) for c in cmd), flush=True)
        try:
            bus, sub = _progress_bus(run_id, args.transport, out, getattr(args, "secure", None))
        except Exception as e:  # progress is a convenience; the run goes on without it
            print(f"(no live progress: {e})", file=sys.stderr)
        status: dict[str, dict] = {}
        started = False
        last_print = 0.0
        survivors = _Survivors(out, _survivor_wait_s(sc), time.time())
        while True:
            for name, p in procs.items():
                rc = p.poll()
                if rc not in (None, 0) and failed is None:
                    failed = (name, rc)
            if all(p.poll() is not None for p in procs.values()):
                break
            if failed and survivors.expired(procs, failed):
                break
            if sub is not None:
                for raw in sub.drain():
                    try:
                        ev = decode_control(raw, run_id)
                    except DecodeError:
                        continue
                    if ev["kind"] == "start" and not started:
                        started = True
                        print("all three processes ready; running", flush=True)
                    elif ev["kind"] == "status":
                        status[ev["from"]] = ev
                        if isinstance(ev.get("tick"), int):
                            survivors.progress(ev["from"], ev["tick"])
                    elif ev["kind"] == "stopped" and ev["from"] in procs:
                        survivors.stopped.add(ev["from"])
            now = time.monotonic()
            if status and now - last_print > 1.0 and sys.stdout.isatty() or (status and now - last_print > 5.0):
                last_print = now
                ticks = min(s["tick"] for s in status.values())
                total = max(s["ticks"] for s in status.values())
                rtf = min(s["rtf"] for s in status.values())
                worst = max(s["worst_late_us"] for s in status.values())
                print(f"  tick {ticks}/{total}  {rtf:5.2f}x real time  worst lateness {worst / 1e3:6.2f} ms",
                      flush=True)
            time.sleep(0.1)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping the processes", flush=True)
    finally:
        _stop(procs)
        if spinners is not None:
            spinners.stop()
            if spinners.errors:
                print(f"keep-awake: {'; '.join(spinners.errors)}", file=sys.stderr)
        if can_server is not None:
            from .canserver import stop_process
            stop_process(can_server)
        for f in logs.values():
            f.close()
        if bus is not None:
            bus.close()
        _remove_sockets(run_id)
    if failed is None and not interrupted:
        for name, p in procs.items():
            if p.returncode not in (0, None):
                failed = (name, p.returncode)
                break
    rc = 0
    if failed:
        name, code = failed
        tail = (out / f"{name}.log").read_text().strip().splitlines()[-3:]
        print(f"start: process {name!r} failed (exit {code}); last lines of {out / (name + '.log')}:",
              file=sys.stderr)
        for line in tail:
            print(f"  {line}", file=sys.stderr)
        rc = 1
    elif interrupted:
        rc = 130
    if getattr(args, "secure", None):
        import shutil
        shutil.rmtree(out / "secrets", ignore_errors=True)      # per-run credentials: done
    # a second Ctrl-C must not cost the report: it is short, and it is what says what happened
    old_int = signal.signal(signal.SIGINT, lambda *_: print(
        "\n(writing the report; it takes a few seconds)", file=sys.stderr, flush=True))
    try:
        write_run_summary(out, args.mode, started=sorted(procs), interrupted=interrupted,
                          keep_awake=args.keep_awake_resolved)
        from . import report
        m = report.report(out, figs=not args.no_figures)
        from .report import print_metrics as _print_metrics
        _print_metrics(m)
        print(f"metrics: {out / 'metrics.json'}   figures: {out / 'figures'}")
        # the exit status is the verdict's (harness.verdict: 0 only for ok)
        rc = m["exit_status"] if not (skip and m["verdict"] == "fault" and rc == 0) else rc
    except Exception as e:
        print(f"start: no report: {e}", file=sys.stderr)
        rc = rc or 1
    finally:
        signal.signal(signal.SIGINT, old_int)
    return rc


def write_run_summary(out: Path, mode: str, started=(), interrupted: bool = False, keep_awake=None):
    """run.json for ``teleop report``: mode, wall time and the per-process timing objects,
    and the merged record (``record.arrows``) from the per-process ones."""
    metas = {}
    for p in NAMES:
        f = out / f"meta_{p}.json"
        if f.exists():
            metas[p] = json.loads(f.read_text())
    info = {"mode": mode, "processes": sorted(metas), "started": list(started),
            "interrupted": bool(interrupted),
            "wall_time_s": max((m["wall_time_s"] for m in metas.values()), default=None),
            "timing": {p: m["timing"] for p, m in metas.items()},
            "errors": {p: m["error"] for p, m in metas.items() if m.get("error")},
            "scheduling": {p: m.get("scheduling") for p, m in metas.items()},
            "keep_awake": keep_awake}
    (out / "run.json").write_text(json.dumps(info, indent=1))
    rrds = [str(out / f"{p}.rrd") for p in NAMES if (out / f"{p}.rrd").exists()]   # none: --no-rerun
    if len(rrds) > 1:
        try:
            # rerun_cli: the same binary as `-m rerun`, without importing the SDK first
            subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "merge", "-o", str(out / "recording.rrd")]
                           + rrds, check=True, timeout=120, capture_output=True)
        except (subprocess.SubprocessError, OSError) as e:
            print(f"start: could not merge the rerun files: {e}", file=sys.stderr)
    parts = [out / f"record_{p}.arrows" for p in NAMES if (out / f"record_{p}.arrows").exists()]
    if len(parts) == len(NAMES):
        from common.record import read_table, write_merged
        tabs = []
        for p in parts:
            # a record writer (common.ring) finishes after its producer: give it a moment
            end = time.monotonic() + 5.0
            while True:
                try:
                    tabs.append(read_table(p)[0])
                    break
                except ValueError as e:
                    if time.monotonic() > end:
                        print(f"start: no merged record: {e}", file=sys.stderr)
                        return
                    time.sleep(0.1)
        write_merged(out / "record.arrows", tabs, 100)
