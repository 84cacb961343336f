"""``teleop faults``: inject faults into bounded runs and report how the emulator coped.

Each row of ``faults.json``: ``fault``, ``detected_after_ms`` (from the injection to the
detection: a survivor's error for a killed peer, the watchdog's transition for lost
messages), ``safe_state_reached``, ``records_complete`` (survivors' records complete, the
killed process's record readable and short of the survivors' by at most one flush
interval), ``messages_rejected`` and ``messages_applied`` (bad messages: rejected by the
decoder; applied: 0 when the run is bit-identical to the reference without them).
"""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

from . import config, schema, sim
from .cli import DEFAULT_SCENARIO
from .compare import diff_runs
from .nodes import NAMES
from .record import read_table, to_arrays
from .rtclock import monotonic_ns


def _spawn(sc_path, run_id, out, mode, ticks):
    procs = {}
    for n in NAMES:
        log = open(Path(out) / f"{n}.log", "w")
        procs[n] = subprocess.Popen(
            [sys.executable, "-m", f"{n}_proc", "--scenario", str(sc_path), "--run-id", run_id,
             "--out", str(out), "--mode", mode, "--ticks", str(ticks), "--peer-timeout", "20",
             "--join-timeout", "60"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return procs


def _reap(procs, timeout=60.0):
    end = time.monotonic() + timeout
    for p in procs.values():
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _wait_records(path: Path, min_bytes: int, timeout=60.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size >= min_bytes:
            return True
        time.sleep(0.05)
    return False


def kill_fault(sc_path, victim: str, mode: str, workdir: Path, ticks: int = 30000) -> dict:
    run_id = f"f{victim[0]}{mode[0]}{os.getpid() % 10000}"
    out = workdir / f"kill-{victim}-{mode}"
    out.mkdir(parents=True, exist_ok=True)
    procs = _spawn(sc_path, run_id, out, mode, ticks)
    row = {"fault": f"kill -9 {victim} ({mode})"}
    try:
        ok = _wait_records(out / f"record_{victim}.arrows", 400_000)
        t_kill = monotonic_ns()
        os.killpg(procs[victim].pid, signal.SIGKILL)
        procs[victim].wait()
        survivors = {n: p for n, p in procs.items() if n != victim}
        _reap(survivors, 60.0)
    finally:
        _reap(procs, 5.0)
    metas = {n: json.loads((out / f"meta_{n}.json").read_text()) for n in NAMES if n != victim
             and (out / f"meta_{n}.json").exists()}
    det = [m["peer_gone"]["monotonic_ns"] for m in metas.values() if m.get("peer_gone")]
    named = all(victim in (m.get("error") or "") for m in metas.values()) and len(metas) == 2
    exits = {n: procs[n].returncode for n in NAMES if n != victim}
    row["detected_after_ms"] = (max(det) - t_kill) / 1e6 if len(det) == 2 and ok else None
    last, flags = {}, {}
    complete = True
    # the survivor whose watchdog must fire, and the record column that shows it
    expect = {"plant": ("slave", "slave_no_state"), "slave": ("plant", "plant_safe_state"),
              "master": ("slave", "slave_hold")}[victim]
    for n in NAMES:
        t, c = read_table(out / f"record_{n}.arrows")
        last[n] = int(t.column("tick").to_numpy()[-1]) if t.num_rows else -1
        if n != victim:
            complete &= c
        if n == expect[0] and t.num_rows:
            flags[expect[1]] = bool(np.any(t.column(expect[1]).to_numpy() > 0.5))
    gone_tick = min((m["peer_gone"]["tick"] for m in metas.values() if m.get("peer_gone")), default=None)
    sc = config.load(sc_path)
    lost_ok = gone_tick is not None and last[victim] >= gone_tick - sc.run.flush_ticks - 3
    row["safe_state_reached"] = bool(named and all(rc not in (0, None) for rc in exits.values())
                                     and flags.get(expect[1]))
    row["records_complete"] = bool(complete and lost_ok)
    row["messages_rejected"] = sum(sum(i["rejected"].values()) for m in metas.values()
                                   for i in m["timing"]["inputs"].values())
    row["messages_applied"] = 0
    row["detail"] = {"exit_codes": exits, "errors": {n: m.get("error") for n, m in metas.items()},
                     "last_recorded_tick": last, "peer_gone_tick": gone_tick, "safe_state_flags": flags}
    return row


def _bad_messages(run_id: str, k: int) -> list[tuple[str, bytes]]:
    c = schema.Codec(schema.JOINT_STATE, run_id)
    good = c.encode(k, 0, monotonic_ns(), (1.0, -1.0, 0.0))
    other = schema.Codec(schema.JOINT_STATE, run_id + "-other").encode(k, 0, 0, (1.0, -1.0, 0.0))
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
            ("range", bytes(big)), ("stale", c.encode(0, 0, 0, (1.0, -1.0, 0.0))),
            ("future", c.encode(k + 100000, 0, 0, (1.0, -1.0, 0.0)))]


def bad_input_fault(sc_path, workdir: Path, ticks: int = 5000) -> dict:
    """A faulty publisher sends every kind of bad joint_state message to the slave during a
    lock-step run; the run must equal the reference run without them."""
    from .transport import Bus, mesh_endpoints
    run_id = f"fb{os.getpid() % 10000}"
    out = workdir / "bad-input"
    out.mkdir(parents=True, exist_ok=True)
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
                for reason, raw in _bad_messages(run_id, 1000 + rnd * 50):
                    pub(raw)
                    sent[reason] = sent.get(reason, 0) + 1
                time.sleep(0.02)
        _reap(procs, 120.0)
    finally:
        _reap(procs, 5.0)
    meta = json.loads((out / "meta_slave.json").read_text())
    rej = meta["timing"]["inputs"]["joint_state"]["rejected"]
    sc = config.load(sc_path)
    sc = config.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=ticks * sc.run.period_s))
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
    sc2 = config.replace(sc, channel=msgspec.structs.replace(sc.channel, **{link: ch}),
                         run=msgspec.structs.replace(sc.run, duration_s=ticks * sc.run.period_s))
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
        print(f"{'ok' if row['safe_state_reached'] and row['records_complete'] else 'NOT OK'} "
              f"({time.monotonic() - t0:.0f} s)", flush=True)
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
