"""A verdict for every run, and the events that led to it.

Events come from two places:

* the **records** (every run, the reference run included): each safety flag a node writes
  per tick (``plant_safe_state``, ``slave_hold``, ``slave_no_state``,
  ``slave_protective_stop``, ``slave_frozen``, ``master_feedback_lost``) gives an event on
  the tick it rises, with the input ages recorded on that tick, and a ``*_end`` event on the
  tick it falls;
* the **process summaries** (``meta_<process>.json`` of a multi-process run): host stalls,
  missed cycles, a lost peer, a fault, an interruption (``common.runtime``).

The verdict is the worst that applies, in this order (exit status of ``teleop start``,
``teleop sim`` and ``teleop report``):

============== ==== ==============================================================
verdict        exit meaning
============== ==== ==============================================================
``ok``            0 complete, no safety function acted, timing within the thresholds
``interrupted`` 130 stopped by SIGINT/SIGTERM
``host_stall``    6 the host stalled and the policy was ``fail`` (the run stopped
                    there: its record is partial, that is not a fault), or a safety
                    function acted during a stall of part of the host (the processes
                    on the other vCPU ran on, their watchdogs tripped before the
                    stall could be known): the run is spoiled by the host
``fault``         3 a process failed (non-finite output, lost peer, crash), or the
                    record is incomplete
``safety_stop``   4 a watchdog, the brake, a hold, a protective stop or the
                    anti-windup freeze acted
``degraded``      5 real time below the thresholds: an input link's fresh-input rate
                    < ``FRESH_MIN`` or more than ``OVERRUNS_PER_10K`` overruns or
                    missed cycles per 10 000 ticks in a process, or a process
                    overloaded (median tick, inputs and compute, above
                    ``OVERLOAD_FRACTION`` of the period: listed first under any
                    verdict, since it may explain the rest)
============== ==== ==============================================================

(2 stays the status of a bad scenario or command line.)  A host stall under the ``pause``
policy is an event and counted (``host_stalls``), but not a verdict: emulated time paused
for it, so the emulated robot saw nothing (docs/realtime.md).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.nodes import NAMES
from common.runtime import OVERRUN_CAUSES

FRESH_MIN = 0.99
AFTER_STALL_S = 0.12     # a transient watchdog this soon after a host stall is the stall's
OVERRUNS_PER_10K = 10
OVERLOAD_FRACTION = 0.5  # real time: a process whose median tick (inputs + compute) takes more
                         # than this share of the period cannot keep up: each leg of the
                         # schedule has half a period (the paper's processes: 0.15-0.31)

EXIT = {"ok": 0, "interrupted": 130, "fault": 3, "host_stall": 6, "safety_stop": 4, "degraded": 5}
ORDER = ("interrupted", "host_stall", "fault", "safety_stop", "degraded", "ok")

# record flag -> (process, event kind, the input age column that explains it, cause)
FLAGS = {
    "plant_safe_state": ("plant", "brake", "age_joint_command_ticks",
                         "no joint command for {age} ticks: drive watchdog, brake latched"),
    "slave_no_state": ("slave", "state_lost", "age_joint_state_ticks",
                       "no joint state for {age} ticks: the slave stops commanding"),
    "slave_hold": ("slave", "hold", "age_master_command_ticks",
                   "no master command for {age} ticks: pose held, force ramped to zero"),
    "slave_protective_stop": ("slave", "protective_stop", None,
                              "force or speed estimate above its limit: the slave stops commanding"),
    "slave_frozen": ("slave", "freeze", "age_joint_state_ticks",
                     "plant braked, state stale or protective stop: observer and integrators held"),
    "master_feedback_lost": ("master", "feedback_lost", "age_slave_feedback_ticks",
                             "no slave feedback for {age} ticks: force rendering stopped"),
}
# a flag whose value says more than "set": value -> cause (no input age: the input was fresh)
FLAG_VALUE_CAUSES = {
    "master_feedback_lost": {2: "the slave reports its safe state: force rendering stopped"},
}
SAFETY_KINDS = {k for _, k, _, _ in FLAGS.values()}
AGE_COLUMNS = ("age_joint_command_ticks", "age_joint_state_ticks", "age_master_command_ticks",
               "age_slave_feedback_ticks")


# the record's age columns carry the paper's link names; a run of another scheme
# ([scheme] kind) has its own links for them (common.nodes.LINKS)
SCHEME_LINK_NAMES = {"master_command": "scheme_command", "slave_feedback": "scheme_feedback"}


def scheme_links(d: Path) -> dict:
    """{paper link name: this run's link name} from the run's scenario.json (empty for the
    paper scheme, or when the file is missing or unreadable)."""
    try:
        kind = json.loads((Path(d) / "scenario.json").read_text())["scheme"]["kind"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return dict(SCHEME_LINK_NAMES) if kind != "paper" else {}


def record_events(a: dict, period_s: float, links: dict | None = None) -> list[dict]:
    """Rising and falling edges of the safety flags in one record (``{column: array}``);
    ``links`` renames the input ages' keys (``scheme_links``)."""
    links = links or {}
    out = []
    if "tick" not in a or not len(a["tick"]):
        return out
    ticks = a["tick"]
    for col, (proc, kind, age_col, cause) in FLAGS.items():
        if col not in a:
            continue
        f = np.asarray(a[col]) > 0.5
        edges = np.flatnonzero(np.diff(np.concatenate(([False], f))).astype(bool))
        for i in edges:
            rising = bool(f[i])
            k = int(ticks[i])
            ages = {c[4:-6]: float(a[c][i]) for c in AGE_COLUMNS if c in a}
            age = ages.get(age_col[4:-6]) if age_col else None
            ages = {links.get(l, l): v for l, v in ages.items()}
            why = FLAG_VALUE_CAUSES.get(col, {}).get(int(round(float(a[col][i])))) if rising else None
            ev = {"tick": k, "t_s": k * period_s, "process": proc,
                  "kind": kind if rising else f"{kind}_end",
                  "cause": (why or (cause.format(age=int(age) if age is not None and np.isfinite(age) else "?")
                            if rising else f"{kind} cleared")),
                  "input_age_ticks": ages}
            out.append(ev)
    return out


def _process_records(d: Path) -> dict[str, dict]:
    from common.record import read_table, to_arrays
    recs = {}
    for p in NAMES:
        f = d / f"record_{p}.arrows"
        if f.exists():
            try:
                recs[p] = to_arrays(read_table(f)[0])
            except (OSError, ValueError):
                pass
    return recs


def collect_events(d: Path, merged: dict, period_s: float, metas: dict) -> list[dict]:
    """Every event of a run directory, sorted by tick."""
    recs = _process_records(d)
    links = scheme_links(d)
    events = []
    if recs:
        for p, a in recs.items():
            events += [e for e in record_events(a, period_s, links) if e["process"] == p]
    else:
        events += record_events(merged, period_s, links)
    for p, m in metas.items():
        for e in m.get("events") or []:
            events.append({"process": p, **e})
    events.sort(key=lambda e: (e["tick"], e["process"], e["kind"]))
    return events


def decide(*, events: list[dict], metas: dict, mode: str, partial: bool, partial_reason: str = "",
           faults: dict | None = None, interrupted: bool = False, expected_processes=(),
           period_s: float = 0.001) -> tuple[str, list[str]]:
    """-> (verdict, reasons).  ``metas``: the processes' summaries (empty for the reference
    run); ``faults``: the reference run's faults by process."""
    reasons: dict[str, list[str]] = {v: [] for v in ORDER}
    if interrupted:
        reasons["interrupted"].append("the run was interrupted (SIGINT/SIGTERM)")
    for p, m in sorted(metas.items()):
        err = m.get("error")
        if not err:
            continue
        if "interrupted" in err:
            reasons["interrupted"].append(f"{p}: {err}")
        elif err.startswith("host stall"):
            reasons["host_stall"].append(f"{p}: {err}")
        else:
            reasons["fault"].append(f"{p}: {err}")
    for p, m in sorted(metas.items()):
        for name, st in sorted((m.get("recording") or {}).items()):
            if st and st.get("dropped"):
                reasons["fault"].append(f"{p}: {st['dropped']} {name} rows dropped (the record writer "
                                        f"fell a whole ring behind)")
            if st and st.get("error"):
                reasons["fault"].append(f"{p}: {name} recorder: {st['error']}")
    for p in expected_processes:
        if p not in metas:
            reasons["fault"].append(f"{p}: no summary (meta_{p}.json): the process died")
    for p, f in sorted((faults or {}).items()):
        reasons["fault"].append(f"{p}: {f}")
    if partial:
        reasons["fault"].append(f"partial run: {partial_reason}")
    # a stall of part of the host (one vCPU taken away) is known only when the stalled
    # processes wake; by then the others may have run on and their watchdogs tripped.  A
    # safety event inside the stall the plant decided on is the host's doing, not the
    # emulated system's: the run is spoiled by a host stall, and says so
    # (and the transient ones - hold, freeze, state or feedback lost - that begin within the
    # longest watchdog time after it: the processes on the other side are still catching up)
    windows = [(e["t_s"] - e.get("stall_ms", 0.0) / 1e3 - 0.002, e["t_s"] + 0.002, e)
               for e in events if e["kind"] == "host_stall" and e.get("process") == "plant"]
    transient = [(a, b + AFTER_STALL_S, e) for a, b, e in windows]
    for e in events:
        if e["kind"] in SAFETY_KINDS:
            ws = windows if e["kind"] in ("brake", "protective_stop") else transient
            w = next((w for w in ws if w[0] <= e["t_s"] <= w[1]), None)
            if w is not None:
                reasons["host_stall"].append(
                    f"{e['process']} {e['kind']} at tick {e['tick']} happened during a host stall of "
                    f"{w[2]['stall_ms']:.0f} ms ({w[2]['cause']}): the run is spoiled by the host")
            else:
                reasons["safety_stop"].append(f"{e['process']} {e['kind']} at tick {e['tick']}: {e['cause']}")
    overloads = []          # real time: processes that cannot keep up (they qualify the rest)
    if mode == "realtime":
        for p, m in sorted(metas.items()):
            t = m.get("timing") or {}
            n = max(int(m.get("ticks") or 0), 1)
            for link, inp in sorted((t.get("inputs") or {}).items()):
                r = inp.get("fresh_input_rate")
                if r is not None and r < FRESH_MIN:
                    reasons["degraded"].append(f"{p}: fresh-input rate of {link} {r:.4f} < {FRESH_MIN}")
            comp = (t.get("compute_us") or {}).get("p50")
            if comp is not None:
                comp += (t.get("input_wait_us") or {}).get("p50") or 0.0
            if comp is not None and comp > OVERLOAD_FRACTION * period_s * 1e6:
                # a stall of the host and a process that cannot keep up look alike from the
                # outside (every process late at once): the median work of a tick (inputs,
                # node, outputs, records) tells them apart
                overloads.append(
                    f"{p}: overloaded: its median tick takes {comp:.0f} us, over "
                    f"{OVERLOAD_FRACTION:g} of the {period_s * 1e6:.0f} us period - this machine "
                    f"cannot run this scenario in real time; late wake-ups and host stalls in "
                    f"this run may be its own")
            for key in ("overruns", "missed_cycles"):
                c = t.get(key)
                if c is not None and c * 10_000 / n > OVERRUNS_PER_10K:
                    why = ""
                    acct = t.get("tick_account_us") or {}
                    causes = OVERRUN_CAUSES
                    if key == "overruns" and all(f"overruns_{x}" in acct for x in causes):
                        # what the kernel's accounting of the tick thread says they owe to
                        why = ("; by cause: " + ", ".join(f"{acct['overruns_' + x]} {x}" for x in causes)
                               + " (docs/realtime.md, Tick account)")
                    reasons["degraded"].append(f"{p}: {c} {key.replace('_', ' ')} in {n} ticks "
                                               f"(> {OVERRUNS_PER_10K} per 10 000){why}")
    # an overload makes the run degraded and qualifies every other reason (the stalls and
    # watchdogs may be its doing): it is listed first whatever the verdict
    reasons["degraded"] = overloads + reasons["degraded"]
    for v in ORDER[:-1]:
        if reasons[v]:
            return v, overloads + [r for r in reasons[v] if r not in overloads]
    return "ok", []


def read_metas(d: Path) -> dict:
    metas = {}
    for p in NAMES:
        f = d / f"meta_{p}.json"
        if f.exists():
            try:
                metas[p] = json.loads(f.read_text())
            except ValueError:
                pass
    return metas


def banner(m: dict) -> list[str]:
    """The lines a command prints about a run's verdict (first thing the user sees)."""
    v = m.get("verdict", "?")
    lines = [f"VERDICT: {v}" + ("" if v == "ok" else "  (the metrics below describe a run that was not ok)")]
    for r in (m.get("verdict_reasons") or [])[:8]:
        lines.append(f"  - {r}")
    extra = len(m.get("verdict_reasons") or []) - 8
    if extra > 0:
        lines.append(f"  ... and {extra} more (metrics.json: verdict_reasons)")
    evs = [e for e in m.get("events") or [] if not e["kind"].endswith("_end")]
    if evs:
        lines.append(f"events ({len(evs)}; all in metrics.json):")
        for e in evs[:10]:
            lines.append(f"  t={e['t_s']:8.3f} s  tick {e['tick']:6d}  {e['process']:6s} {e['kind']}: {e['cause']}")
        if len(evs) > 10:
            lines.append(f"  ... {len(evs) - 10} more")
    hs = m.get("host_stalls")
    if hs and hs.get("count"):
        lines.append(f"host stalls: {hs['count']} ({hs['total_ms']:.1f} ms in all; emulated time paused)")
    return lines
