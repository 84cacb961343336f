"""``teleop faults``: inject faults into bounded runs and report how the emulator coped.

Each row of ``faults.json``: ``fault``, ``detected_after_ms`` (from the injection to the
detection: a survivor's error for a killed peer, the watchdog's transition for lost
messages), ``safe_state_reached`` (a killed process: under ``teleop start``, every survivor
ended by itself naming it and its own record ends with its safe-state flag set,
:data:`SAFE_FLAGS`), ``records_complete`` (survivors' records complete, the
killed process's record readable and short of the tick it was killed at by at most one
flush interval), ``messages_rejected`` and ``messages_applied`` (bad messages: rejected by the
decoder; applied: 0 when the run is bit-identical to the reference without them).
"""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import msgspec
import numpy as np

from common import config, schema
from common.nodes import NAMES
from common.record import read_table, to_arrays
from common.rtclock import monotonic_ns

from . import sim
from .compare import diff_runs

ROOT = Path(__file__).resolve().parents[1]


def _spawn(sc_path, run_id, out, mode, ticks):
    """The three processes as ``teleop start`` starts them (``startall._cmd``)."""
    from .startall import _cmd
    args = SimpleNamespace(scenario=sc_path, mode=mode, transport="unixsock", ticks=ticks,
                           viewer=False, sched_fifo=0)
    procs = {}
    for n in NAMES:
        log = open(Path(out) / f"{n}.log", "w")
        procs[n] = subprocess.Popen(_cmd(n, args, run_id, out, 20, 60), stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
    return procs


def _reap(procs, timeout=60.0):
    end = time.monotonic() + timeout
    for p in procs.values():
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _wait_records(path: Path, min_bytes: int, timeout=60.0, proc=None, console: Path | None = None,
                  running_s: float | None = None) -> bool:
    """Wait until ``path`` holds ``min_bytes`` - or, with ``console``, until ``running_s``
    seconds after ``teleop start`` printed that the run is running (a record writer is a
    low-priority process: on a loaded machine its file may grow long after the ticks)."""
    end = time.monotonic() + timeout
    since = None
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size >= min_bytes:
            return True
        if console is not None and since is None:
            try:
                if "processes ready; running" in console.read_text(errors="replace"):
                    since = time.monotonic()
            except OSError:
                pass
        if since is not None and time.monotonic() - since >= running_s:
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


# the safe-state flag(s) of each process, in its own record (record_<process>.arrows)
SAFE_FLAGS = {"plant": ("plant_safe_state",),
              "slave": ("slave_hold", "slave_no_state", "slave_protective_stop", "slave_frozen"),
              "master": ("master_feedback_lost",)}


def survivor_safe_states(run_dir: Path, survivors) -> dict:
    """Each survivor's safe-state flags at the end of the run, read from its own record:
    ``{name: {"last_tick", "flags": {column: value at the last row}, "safe"}}``; ``safe``
    when one of its flags is set on its last recorded row (the plant braked; the slave
    holding, without joint state, in a protective stop, or frozen because the plant braked;
    the master no longer rendering force)."""
    out = {}
    for n in survivors:
        e = {"last_tick": None, "flags": {}, "safe": False}
        try:
            t, _ = read_table(Path(run_dir) / f"record_{n}.arrows")
        except (OSError, ValueError) as ex:
            e["error"] = str(ex)
            t = None
        if t is not None and t.num_rows:
            e["last_tick"] = int(t.column("tick")[-1].as_py())
            for c in SAFE_FLAGS[n]:
                if c in t.column_names:
                    e["flags"][c] = float(t.column(c)[-1].as_py())
            e["safe"] = any(v > 0.5 for v in e["flags"].values())
        out[n] = e
    return out


def survivors_safe(run_dir: Path, victim: str) -> tuple[bool, dict]:
    """The safety check of a killed-process row: (every survivor's own record ends in its
    safe state, the per-survivor states of :func:`survivor_safe_states`)."""
    states = survivor_safe_states(run_dir, [n for n in NAMES if n != victim])
    return bool(states) and all(e["safe"] for e in states.values()), states


def unsafe_survivors(states: dict) -> list[str]:
    """Survivors whose record does not end in a safe state, as ``name (col=v, ... at tick k)``."""
    out = []
    for n, e in states.items():
        if e["safe"]:
            continue
        what = ", ".join(f"{c}={v:g}" for c, v in e["flags"].items()) or e.get("error", "no rows")
        at = f" at its last tick {e['last_tick']}" if e["last_tick"] is not None else ""
        out.append(f"{n} ({what}{at})")
    return out


def _proc_stats():
    """(pid, the fields of /proc/<pid>/stat after the command name) of every process."""
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                st = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            yield int(d), st[st.rfind(")") + 2:].split()


def _children_of(pid: int) -> list[int]:
    return [p for p, f in _proc_stats() if int(f[1]) == pid]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _emulator_pid(start_pid: int, name: str, run_id: str) -> int | None:
    """The pid of process ``name`` of this run, a child of the ``teleop start`` process."""
    for c in _children_of(start_pid):
        cl = _cmdline(c)
        if f"-m {name}_proc" in cl and run_id in cl:
            return c
    return None


def _killpg_ours(pid: int, run_id: str, sig=signal.SIGKILL, group=True):
    """Signal ``pid`` (a session leader started for this run), or its process group, if its
    command line still names this run (a recycled pid is never signalled)."""
    if run_id in _cmdline(pid):
        try:
            (os.killpg if group else os.kill)(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def _group_members(pgid: int) -> list[int]:
    """Live processes in process group ``pgid`` (e.g. a killed process's record writer)."""
    return [p for p, f in _proc_stats() if int(f[2]) == pgid and f[0] != "Z"]


def _remove_run_sockets(run_id: str, victim: str):
    """The killed process's unix socket (start removes the run's sockets itself; this is for
    whatever it left)."""
    from common import transport
    try:
        if hasattr(transport, "remove_socket_dir"):
            transport.remove_socket_dir(run_id)
        else:
            ep = transport.mesh_endpoints(None, run_id, [victim])[victim]
            if transport.remove_stale_socket(ep):
                Path(ep.split("/", 1)[1].split("?", 1)[0] + ".lock").unlink(missing_ok=True)
    except (OSError, RuntimeError, ValueError):
        pass


def kill_fault(sc_path, victim: str, mode: str, workdir: Path, ticks: int = 30000, extra=()) -> dict:
    """``kill -9`` of ``victim`` mid-run under ``teleop start`` (what scripts/start_all.sh
    runs): the survivors must notice, tick on to their safe states (each one's flag set at
    the end of its own record), exit by themselves with an error naming the victim, and
    leave readable records.  ``extra``: further ``teleop start`` arguments."""
    from common.procutil import stop_groups
    run_id = f"f{victim[0]}{mode[0]}{os.getpid() % 10000}"
    out = (workdir / f"kill-{victim}-{mode}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    survivors = [n for n in NAMES if n != victim]
    row = {"fault": f"kill -9 {victim} ({mode})"}
    cmd = [sys.executable, "-m", "harness.cli", "start", "--mode", mode, "--scenario", str(Path(sc_path).resolve()),
           "--run-id", run_id, "--out", str(out), "--ticks", str(ticks), "--peer-timeout", "20",
           "--join-timeout", "60", "--no-figures", *extra]
    log = open(out / "start.log", "w")
    start = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, cwd=str(ROOT))
    t_kill = None
    pids: dict[str, int] = {}
    try:
        ok = _wait_records(out / f"record_{victim}.arrows", 400_000, proc=start, console=out / "start.log",
                           running_s=min(3.0, 0.25 * ticks * config.load(sc_path).run.period_s))
        for n in NAMES:
            if (pid := _emulator_pid(start.pid, n, run_id)) is not None:
                pids[n] = pid
        if ok and victim in pids:
            # the process alone, as a crash would: its record writer (common.ring, same
            # process group) sees it die and drains what it had appended
            t_kill = monotonic_ns()
            _killpg_ours(pids[victim], run_id, group=False)
        try:
            start.wait(120.0)
        except subprocess.TimeoutExpired:
            pass
    finally:
        if start.poll() is None:
            stop_groups([start], signal.SIGINT, 20.0)
        for pid in pids.values():                 # whatever start left (it should leave nothing)
            _killpg_ours(pid, run_id)
        if victim in pids:                        # the killed process's writer ends by itself
            end = time.monotonic() + 15.0
            while _group_members(pids[victim]) and time.monotonic() < end:
                time.sleep(0.1)
            for pid in _group_members(pids[victim]):
                if "common.ring" in _cmdline(pid):
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
        log.close()
        _remove_run_sockets(run_id, victim)
    metas = {n: json.loads((out / f"meta_{n}.json").read_text()) for n in survivors
             if (out / f"meta_{n}.json").exists()}
    det = [m["peer_gone"]["monotonic_ns"] for m in metas.values() if m.get("peer_gone")]
    errors = {n: (metas.get(n) or {}).get("error") for n in survivors}
    # each survivor ended by itself (the runtime's error names the lost peer), not stopped
    named = all(victim in (errors[n] or "") for n in survivors)
    row["detected_after_ms"] = (max(det) - t_kill) / 1e6 if len(det) == len(survivors) and t_kill else None
    last = {}
    complete = True
    for n in NAMES:
        try:
            t, c = read_table(out / f"record_{n}.arrows")
        except (OSError, ValueError):
            t, c = None, False
        last[n] = int(t.column("tick")[-1].as_py()) if t is not None and t.num_rows else -1
        if n != victim:
            complete &= c
    all_safe, states = survivors_safe(out, victim)
    gone_tick = min((m["peer_gone"]["tick"] for m in metas.values() if m.get("peer_gone")), default=None)
    sc = config.load(sc_path)
    # the victim's tick when it was killed: in real time the survivors ticked on while they
    # noticed; in lock-step they cannot run ahead of it (they wait for its messages)
    kill_tick = None
    if gone_tick is not None:
        kill_tick = gone_tick - (int(row["detected_after_ms"] / (sc.run.period_s * 1e3))
                                 if mode == "realtime" and row["detected_after_ms"] is not None else 0)
    lost_ok = kill_tick is not None and last[victim] >= kill_tick - sc.run.flush_ticks - 3
    row["safe_state_reached"] = bool(t_kill and named and start.returncode not in (0, None)
                                     and all_safe)
    row["records_complete"] = bool(complete and lost_ok)
    row["messages_rejected"] = sum(sum(i["rejected"].values()) for m in metas.values()
                                   for i in m["timing"]["inputs"].values())
    row["messages_applied"] = 0
    row["detail"] = {"start_exit_code": start.returncode, "errors": errors,
                     "ended_by_themselves": named, "last_recorded_tick": last, "peer_gone_tick": gone_tick,
                     "kill_tick_estimate": kill_tick,
                     "safe_states": states, "unsafe_survivors": unsafe_survivors(states),
                     "killed": t_kill is not None}
    return row


def _bad_messages(run_id: str, k: int, mt: schema.MessageType = schema.JOINT_STATE
                  ) -> list[tuple[str, bytes]]:
    """One message of every kind a receiver must reject, as joint states of type ``mt``
    (the scenario's arm: ``schema.scenario_types``), with the reason it must give."""
    vals = (1.0,) + (0.0,) * (len(mt.fields) - 1)
    c = schema.Codec(mt, run_id)
    good = c.encode(k, 0, monotonic_ns(), vals)
    other = schema.Codec(mt, run_id + "-other").encode(k, 0, 0, vals)
    hdr = struct.calcsize(schema._HEADER)
    nan = bytearray(good)
    struct.pack_into("<d", nan, hdr, float("nan"))
    inf = bytearray(good)
    struct.pack_into("<d", inf, hdr, float("inf"))
    big = bytearray(good)
    struct.pack_into("<d", big, hdr, 1e9)
    ver = bytearray(good)
    struct.pack_into("<H", ver, 0, schema.SCHEMA_VERSION + 1)
    typ = bytearray(good)
    struct.pack_into("<B", typ, 2, schema.JOINT_COMMAND.code)
    return [("size", good[:-3]), ("size", good + b"\0"), ("version", bytes(ver)), ("type", bytes(typ)),
            ("run_id", other), ("non_finite", bytes(nan)), ("non_finite", bytes(inf)),
            ("range", bytes(big)), ("stale", c.encode(0, 0, 0, vals)),
            ("future", c.encode(k + 100000, 0, 0, vals))]


def bad_input_fault(sc_path, workdir: Path, ticks: int = 5000) -> dict:
    """A faulty publisher sends every kind of bad joint_state message to the slave during a
    lock-step run; the run must equal the reference run without them."""
    from common.transport import Bus, mesh_endpoints
    run_id = f"fb{os.getpid() % 10000}"
    out = workdir / "bad-input"
    out.mkdir(parents=True, exist_ok=True)
    mt = schema.scenario_types(config.load(sc_path))["joint_state"]
    procs = _spawn(sc_path, run_id, out, "lockstep", ticks)
    sent = {}
    t_first = None
    try:
        eps = mesh_endpoints(None, run_id, NAMES)
        with Bus(run_id, role="connect", endpoints=[], connect=list(eps.values())) as bus:
            pub = bus.publisher("plant/joint_state", congestion="block")
            bus.wait_matching("plant/joint_state", 30.0)
            _wait_records(out / "record_slave.arrows", 60_000)
            t_first = monotonic_ns()
            for rnd in range(20):
                for reason, raw in _bad_messages(run_id, 1000 + rnd * 50, mt):
                    pub(raw)
                    sent[reason] = sent.get(reason, 0) + 1
                time.sleep(0.02)
        _reap(procs, 120.0)
    finally:
        _reap(procs, 5.0)
    meta = json.loads((out / "meta_slave.json").read_text())
    rej = meta["timing"]["inputs"]["joint_state"]["rejected"]
    sc = config.load(sc_path)
    sc = config.with_ticks(sc, ticks)
    ref = workdir / "bad-input-ref"
    sim.run_reference(sc, ref, progress=False)
    from .startall import write_run_summary
    write_run_summary(out, "lockstep")
    diffs, n, _ = diff_runs(ref, out)
    identical = n == ticks and all(v == 0.0 for v in diffs.values())
    complete = all(read_table(out / f"record_{p}.arrows")[1] for p in NAMES)
    return {"fault": "bad joint_state messages (size, version, type, run id, NaN, inf, range, stale, future)",
            "detected_after_ms": 0.0 if sum(rej.values()) else None,
            "safe_state_reached": bool(identical and all(p.returncode == 0 for p in procs.values())),
            "records_complete": bool(complete),
            "messages_rejected": int(sum(rej.values())),
            "messages_applied": 0 if identical else int(sum(sent.values())),
            "detail": {"sent": sent, "rejected_by_reason": rej, "identical_to_reference": identical}}


def watchdog_fault(sc, link: str, column: str, timeout_attr: str, workdir: Path, start=1000,
                   length=200, ticks=2000) -> dict:
    """Messages of ``link`` lost for ``length`` ticks from ``start`` (lock-step reference
    run, deterministic): the watchdog must switch at the exact tick."""
    ch = msgspec.convert({"loss": {"kind": "window", "from_tick": start, "to_tick": start + length}},
                         type=config.Channel)
    sc2 = config.with_ticks(config.replace(sc, channel=msgspec.structs.replace(sc.channel, **{link: ch})), ticks)
    out = workdir / f"watchdog-{link}"
    sim.run_reference(sc2, out, progress=False)
    t, complete = read_table(out / "record.arrows")
    a = to_arrays(t)
    flag = a[column] > 0.5
    tmo = getattr(sc.safety, timeout_attr)
    first = int(a["tick"][np.argmax(flag)]) if flag.any() else None
    return {"fault": f"{link} messages lost for {length} ticks from tick {start}",
            "detected_after_ms": (first - start + 1) * sc.run.period_s * 1e3 if first is not None else None,
            "safe_state_reached": first is not None,
            "records_complete": bool(complete and len(a["tick"]) == ticks),
            "messages_rejected": 0, "messages_applied": 0,
            "detail": {"watchdog_ticks": tmo, "first_flagged_tick": first, "column": column}}


def main(args) -> int:
    sc_path = Path(args.scenario)
    sc = config.load(sc_path)
    out = Path(args.out or f"runs/faults-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    steps = [("watchdog: joint commands lost", lambda: watchdog_fault(
                 sc, "slave_to_plant", "plant_safe_state", "plant_command_timeout_ticks", out)),
             ("watchdog: master commands lost", lambda: watchdog_fault(
                 sc, "master_to_slave", "slave_hold", "slave_master_timeout_ticks", out)),
             ("watchdog: joint states lost", lambda: watchdog_fault(
                 sc, "plant_to_slave", "slave_no_state", "slave_state_timeout_ticks", out)),
             ("watchdog: slave feedback lost", lambda: watchdog_fault(
                 sc, "slave_to_master", "master_feedback_lost", "master_feedback_timeout_ticks", out)),
             ("bad input", lambda: bad_input_fault(sc_path, out))]
    for mode in ("lockstep", "realtime"):
        for victim in NAMES:
            steps.append((f"kill -9 {victim} ({mode})",
                          lambda v=victim, m=mode: kill_fault(sc_path, v, m, out)))
    t0 = time.monotonic()
    for i, (name, fn) in enumerate(steps, 1):
        print(f"[{i}/{len(steps)}] {name} ... ", end="", flush=True)
        try:
            row = fn()
        except Exception as e:       # a harness failure is a result too
            row = {"fault": name, "detected_after_ms": None, "safe_state_reached": False,
                   "records_complete": False, "messages_rejected": 0, "messages_applied": 0,
                   "detail": {"harness_error": f"{type(e).__name__}: {e}"}}
        rows.append(row)
        why = "; ".join((row.get("detail") or {}).get("unsafe_survivors") or [])
        print(f"{'ok' if row['safe_state_reached'] and row['records_complete'] else 'NOT OK'} "
              f"({time.monotonic() - t0:.0f} s)" + (f"  not in a safe state at the end: {why}" if why else ""),
              flush=True)
    (out / "faults.json").write_text(json.dumps(rows, indent=1))
    w = max(len(r["fault"]) for r in rows)
    print(f"\n{'fault':{w}s}  detected [ms]  safe  records  rejected  applied")
    for r in rows:
        d = r["detected_after_ms"]
        print(f"{r['fault']:{w}s}  {('%.1f' % d) if d is not None else '-':>13s}  "
              f"{'yes' if r['safe_state_reached'] else 'NO':>4s}  {'yes' if r['records_complete'] else 'NO':>7s}"
              f"  {r['messages_rejected']:8d}  {r['messages_applied']:7d}")
    print(f"\nwrote {out / 'faults.json'}")
    return 0 if all(r["safe_state_reached"] and r["records_complete"] for r in rows) else 1
