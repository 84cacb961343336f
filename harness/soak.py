"""``teleop soak``: N real-time runs of ``teleop start``, optionally beside CPU burners, with
the bare 1 kHz loop floor measured in the same session.

    teleop soak [--runs N] [--load 0|1|2] [--ticks T] [--out DIR] [--scenario F]
                [--floor-s S] [--keep-rrd] [-- extra teleop start arguments]

Each run is ``python -m harness.cli start --mode realtime`` (what ``scripts/start_all.sh``
runs, without figures) into ``DIR/run-XX``.  Before the runs the floor is measured with
bench.py's bare-loop child (:func:`harness.bench.measure_loops`: ``PeriodicTimer.wait``,
timer slack 1 ns) for ``--floor-s`` seconds, idle, and again under the load when
``--load`` > 0.  The load is ``--load`` pure-Python CPU burners (bench.py's ``burn`` child):
started before the loaded floor, each ends by itself after a deadline and when this process
is gone, and is killed by its process group at the end (also on Ctrl-C / SIGTERM).

Per run, read back from ``metrics.json`` (``run.json`` when the report failed): exit code,
``verdict`` (and its reasons, events), per-link fresh-input rate, per-process lateness
p50/p99/max, overruns, missed cycles, host stalls, ``force_err_rms_n``, ``pos_err_rms_mm``;
fields an older run does not have are ``null`` in ``soak.json`` and ``n/a`` in ``soak.md``.

Outputs in ``DIR`` (default ``runs/soak-<time>``): ``soak.md`` (tables, the floors, each
process's p99 over the floor's p99 of the same condition, median/min/max over the runs),
``soak.json`` and ``soak.png`` (the worst run's lateness over time above its force error).
Exit status: 0 iff every run's verdict is ``ok`` (a run without a ``verdict`` field: exit
code 0 and a complete record), 1 otherwise, 2 bad arguments, 130 interrupted.  Nothing here
judges a timing figure: the runs' own verdicts do.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.runtime import OVERRUN_CAUSES

from . import bench

DEFAULT_SCENARIO = bench.DEFAULT_SCENARIO
MAX_RUNS = 200
MAX_LOAD = 2
RUN_OVERHEAD_S = 120.0      # start-up, report, rerun merge of one run (bounds the burners' life)
# options soak sets itself; the rest after `--` go to every `teleop start`
OWN_START_OPTIONS = ("--mode", "--out", "--scenario", "--ticks", "--run-id", "--except")
NA = "n/a"


@dataclass
class SoakConfig:
    runs: int = 5
    load: int = 0
    ticks: int | None = None          # None: the scenario's whole run
    scenario: str = str(DEFAULT_SCENARIO)
    floor_s: float = 3.0              # bare-loop floor, each condition
    extra: tuple = ()                 # extra `teleop start` arguments
    keep_rrd: bool = False            # rerun recordings are ~30 MB a run
    out: str = ""

    def validate(self):
        if not (1 <= int(self.runs) <= MAX_RUNS):
            raise ValueError(f"--runs must be 1..{MAX_RUNS}, got {self.runs}")
        if int(self.load) not in range(MAX_LOAD + 1):
            raise ValueError(f"--load must be 0, 1 or 2, got {self.load}")
        if self.ticks is not None and int(self.ticks) < 1:
            raise ValueError(f"--ticks must be >= 1, got {self.ticks}")
        if not (0.2 <= float(self.floor_s) <= 60.0):
            raise ValueError(f"--floor-s must be 0.2..60 s, got {self.floor_s}")
        for a in self.extra:
            opt = a.split("=", 1)[0]
            if opt in OWN_START_OPTIONS:
                raise ValueError(f"{opt} is set by soak (real time, DIR/run-XX, --scenario, --ticks); "
                                 "it cannot be passed after --")


# =========================================================================== reading a run


def _num(v):
    """A finite float/int or None."""
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, (int, float)):
        return v if (not isinstance(v, float) or math.isfinite(v)) else None
    return None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def summarize_run(run_dir: Path, rc, floor_p99_us=None, name: str | None = None) -> dict:
    """One row of the soak table from a ``teleop start`` run directory: the values are
    taken as they are in ``metrics.json`` (its ``timing`` objects are run.json's), or in
    ``run.json`` when there is no metrics.json; absent fields are None."""
    run_dir = Path(run_dir)
    m = _read_json(run_dir / "metrics.json")
    info = _read_json(run_dir / "run.json")
    timing = (m or {}).get("timing") or (info or {}).get("timing") or {}
    procs, links = {}, {}
    for p in sorted(timing):
        t = timing[p] or {}
        lat = t.get("lateness_us") or {}
        procs[p] = {"lateness_p50_us": _num(lat.get("p50")), "lateness_p99_us": _num(lat.get("p99")),
                    "lateness_max_us": _num(lat.get("max")), "overruns": _num(t.get("overruns")),
                    "missed_cycles": _num(t.get("missed_cycles")), "host_stalls": _num(t.get("host_stalls")),
                    "p99_vs_floor_p99": bench.ratio(lat.get("p99"), floor_p99_us)}
        meta = _read_json(run_dir / f"meta_{p}.json") or {}
        cpu = meta.get("cpu") or {}
        acct = (meta.get("timing") or {}).get("tick_account_us") or {}
        # the overruns by cause (docs/realtime.md, Tick account), None for older runs
        procs[p]["overruns_by_cause"] = ({c: acct[f"overruns_{c}"] for c in OVERRUN_CAUSES}
                                         if "overruns_host" in acct else None)
        procs[p]["queued_p50_us"] = _num((acct.get("queued") or {}).get("p50"))
        procs[p]["cpu_us_per_tick"] = _num(cpu.get("process_us_per_tick"))
        procs[p]["tick_thread_cpu_us_per_tick"] = _num(cpu.get("tick_thread_us_per_tick"))
        for link, i in sorted((t.get("inputs") or {}).items()):
            links[link] = {"receiver": p, "fresh_input_rate": _num((i or {}).get("fresh_input_rate"))}
    fresh = [(l["fresh_input_rate"], k) for k, l in links.items() if l["fresh_input_rate"] is not None]
    low = min(fresh) if fresh else (None, None)
    events = (m or {}).get("events")
    verdict = (m or {}).get("verdict")
    row = {"run": name or run_dir.name, "dir": run_dir.name, "exit_code": rc,
           "verdict": verdict, "verdict_reasons": (m or {}).get("verdict_reasons"),
           "events": len(events) if isinstance(events, list) else None,
           "event_kinds": _count_kinds(events),
           "partial": (m or {}).get("partial"),
           "force_err_rms_n": _num((m or {}).get("force_err_rms_n")),
           "pos_err_rms_mm": _num((m or {}).get("pos_err_rms_mm")),
           "lowest_fresh_input_rate": low[0], "lowest_fresh_link": low[1],
           "missed_cycles": _sum_or_none(p["missed_cycles"] for p in procs.values()),
           "host_stalls": _sum_or_none(p["host_stalls"] for p in procs.values()),
           "processes": procs, "links": links,
           "keep_awake": ((info or {}).get("keep_awake") or {}).get("on"),
           "source": "metrics.json" if m is not None else ("run.json" if info is not None else None)}
    if verdict is not None:
        row["ok"], row["judged_by"] = verdict == "ok", "verdict"
    else:
        row["ok"] = rc == 0 and m is not None and not m.get("partial")
        row["judged_by"] = "exit code and a complete record (no verdict in metrics.json)"
    return row


def _count_kinds(events):
    if not isinstance(events, list):
        return None
    out: dict = {}
    for e in events:
        k = (e or {}).get("kind", "?") if isinstance(e, dict) else "?"
        out[k] = out.get(k, 0) + 1
    return out


def _sum_or_none(values):
    vals = [v for v in values if v is not None]
    return sum(vals) if vals else None


# =========================================================================== aggregate


def metric_paths(rows: list[dict]) -> list[tuple[str, tuple]]:
    """(label, path in a row) of every numeric figure tabulated over the runs."""
    out = [("lowest fresh-input rate", ("lowest_fresh_input_rate",))]
    links = sorted({l for r in rows for l in r["links"]})
    out += [(f"fresh-input rate {l}", ("links", l, "fresh_input_rate")) for l in links]
    procs = sorted({p for r in rows for p in r["processes"]})
    for key, label in (("lateness_p50_us", "lateness p50 µs"), ("lateness_p99_us", "lateness p99 µs"),
                       ("lateness_max_us", "lateness max µs"), ("p99_vs_floor_p99", "p99 / floor p99"),
                       ("overruns", "overruns"), ("missed_cycles", "missed cycles"),
                       ("host_stalls", "host stalls"), ("cpu_us_per_tick", "CPU µs per tick"),
                       ("tick_thread_cpu_us_per_tick", "tick-thread CPU µs per tick")):
        out += [(f"{p} {label}", ("processes", p, key)) for p in procs]
    out += [("force_err_rms_n", ("force_err_rms_n",)), ("pos_err_rms_mm", ("pos_err_rms_mm",))]
    return out


def _at(d, path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return _num(d)


def aggregate(rows: list[dict]) -> dict:
    """``{label: {median, min, max, n}}`` over the runs that have the figure."""
    out = {}
    for label, path in metric_paths(rows):
        v = [x for r in rows if (x := _at(r, path)) is not None]
        out[label] = ({"median": float(np.median(v)), "min": min(v), "max": max(v), "n": len(v)}
                      if v else {"median": None, "min": None, "max": None, "n": 0})
    return out


def worst_run(rows: list[dict]) -> int | None:
    """Index of the worst run: one that is not ok before any that is, then the largest
    lateness of any process."""
    if not rows:
        return None

    def key(i):
        r = rows[i]
        mx = max((p["lateness_max_us"] or 0.0 for p in r["processes"].values()), default=0.0)
        return (0 if not r["ok"] else 1, -mx)
    return min(range(len(rows)), key=key)


# =========================================================================== output

FMT = {"rate": "{:.4f}", "us": "{:.1f}", "ratio": "{:.3g}", "err": "{:.4g}", "int": "{:d}"}


def fmt(v, kind: str) -> str:
    if v is None:
        return NA
    if kind == "int":
        return FMT["int"].format(int(v))
    return FMT[kind].format(v)


def _kind_of(label: str) -> str:
    if "rate" in label:
        return "rate"
    if "µs" in label:
        return "us"
    if "/ floor" in label:
        return "ratio"
    if label.endswith(("_n", "_mm")):
        return "err"
    return "int" if label.endswith(("overruns", "cycles", "stalls")) else "err"


def _floor_row(name, f):
    lat = (f or {}).get("lateness") or {}
    if not lat.get("n"):
        return f"| {name} | {NA} | {NA} | {NA} | {NA} | {NA} | {NA} |" + (
            f" {f['error']} |" if f and f.get("error") else "")
    return (f"| {name} | {lat['n']} | {fmt(lat.get('p50_us'), 'us')} | {fmt(lat.get('p99_us'), 'us')} | "
            f"{fmt(lat.get('p999_us'), 'us')} | {fmt(lat.get('max_us'), 'us')} | {f.get('overruns', NA)} |")


def render_markdown(soak: dict, image: str | None) -> str:
    c, rows, fl = soak["config"], soak["runs"], soak["floors"]
    L = ["# teleop soak", ""]
    L.append(f"{soak['started']}; {len(rows)} of {c['runs']} real-time runs of `teleop start`"
             f" ({c['ticks'] or 'all'} ticks each, scenario `{Path(c['scenario']).name}`"
             + (f", extra arguments `{' '.join(c['extra'])}`" if c["extra"] else "") + f"); load: "
             + (f"{c['load']} CPU-burning process(es) beside the runs" if c["load"] else "none")
             + f"; {soak['machine']['cpu_count']} CPUs; load average at start {soak['machine']['loadavg_start']}"
             f", at end {soak['machine'].get('loadavg_end')}.")
    if soak.get("interrupted"):
        L.append("")
        L.append("**Interrupted**: the tables hold the runs completed before the interruption.")
    L += ["", "**" + ("every run ok" if soak["all_ok"] else
                     f"{sum(not r['ok'] for r in rows)} of {len(rows)} run(s) not ok") + "**"
          + f" (soak exit status {soak['exit_code']}).", ""]
    L += ["## Floor: bare 1 kHz loop, this session", "",
          f"bench.py's bare loop (`PeriodicTimer.wait`, timer slack 1 ns), one process, "
          f"{soak.get('floor_policy') or ''}, {c['floor_s']:g} s per condition; the ratios below use "
          f"the floor of the runs' condition ({soak['floor_condition']}).", "",
          "| condition | n | p50 µs | p99 µs | p99.9 µs | max µs | ticks late > 1 period |",
          "|---|---:|---:|---:|---:|---:|---:|"]
    L.append(_floor_row("idle", fl.get("idle")))
    if "load" in fl:
        L.append(_floor_row(f"under load ({c['load']} burner(s))", fl.get("load")))
    links = sorted({l for r in rows for l in r["links"]})
    L += ["", "## Runs", "",
          "| run | exit | verdict | lowest fresh (link) | " + " | ".join(f"fresh {l}" for l in links)
          + " | missed cycles | host stalls | force_err_rms_n | pos_err_rms_mm | events |",
          "|---|---:|---|---|" + "---:|" * len(links) + "---:|---:|---:|---:|---|"]
    for r in rows:
        ev = NA if r["events"] is None else (
            str(r["events"]) + (" (" + ", ".join(f"{k} {n}" for k, n in sorted(r["event_kinds"].items())) + ")"
                                if r["event_kinds"] else ""))
        low = (f"{fmt(r['lowest_fresh_input_rate'], 'rate')} ({r['lowest_fresh_link']})"
               if r["lowest_fresh_input_rate"] is not None else NA)
        L.append(f"| {r['run']} | {NA if r['exit_code'] is None else r['exit_code']} | "
                 f"{r['verdict'] if r['verdict'] is not None else NA}{'' if r['ok'] else ' (not ok)'} | {low} | "
                 + " | ".join(fmt(_at(r, ("links", l, "fresh_input_rate")), "rate") for l in links)
                 + f" | {fmt(r['missed_cycles'], 'int')} | {fmt(r['host_stalls'], 'int')} | "
                 f"{fmt(r['force_err_rms_n'], 'err')} | {fmt(r['pos_err_rms_mm'], 'err')} | {ev} |")
    notok = [r for r in rows if not r["ok"]]
    if notok:
        L.append("")
        for r in notok:
            why = "; ".join(r["verdict_reasons"] or []) or r["judged_by"]
            L.append(f"- {r['run']}: {r['verdict'] or NA} (exit {r['exit_code']}): {why}")
    L += ["", "## Timing per process", "",
          "| run | process | lateness p50 µs | p99 µs | max µs | p99 / floor p99 | overruns | "
          + " / ".join(OVERRUN_CAUSES) + " | queued p50 µs | missed cycles | host stalls |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        for p, t in r["processes"].items():
            by = t.get("overruns_by_cause")
            L.append(f"| {r['run']} | {p} | {fmt(t['lateness_p50_us'], 'us')} | {fmt(t['lateness_p99_us'], 'us')} | "
                     f"{fmt(t['lateness_max_us'], 'us')} | {fmt(t['p99_vs_floor_p99'], 'ratio')} | "
                     f"{fmt(t['overruns'], 'int')} | {' / '.join(str(by[c]) for c in OVERRUN_CAUSES) if by else NA} | "
                     f"{fmt(t.get('queued_p50_us'), 'us')} | "
                     f"{fmt(t['missed_cycles'], 'int')} | {fmt(t['host_stalls'], 'int')} |")
    L += ["", "## Over the runs", "", "| figure | median | min | max | runs |", "|---|---:|---:|---:|---:|"]
    for label, a in soak["aggregate"].items():
        k = _kind_of(label)
        kk = "err" if k == "int" else k          # a median of counts may be x.5
        L.append(f"| {label} | {fmt(a['median'], kk)} | {fmt(a['min'], k)} | {fmt(a['max'], k)} | {a['n']} |")
    if image:
        w = soak.get("worst_run")
        L += ["", f"## The worst run ({rows[w]['run'] if w is not None else NA})", "",
              "Wake-up lateness of each process over time (log scale, the floor's p99 dashed) above "
              "the force error |λ_s − λ_sd| over time; events (where the run has them) marked.", "",
              f"![lateness and force error of the worst run]({image})"]
    L += ["", "Values are copied from each run's `metrics.json` (`timing` objects of `run.json`); "
          "`n/a`: the run does not have the field. A shared machine: compare the runs with the "
          "floor of the same session, not with other sessions.", ""]
    return "\n".join(L)


def plot_worst(run_dir: Path, out_png: Path, floor_p99_us=None, title="") -> bool:
    """``soak.png``: lateness over time per process (timing_<process>.arrows) above the force
    error over time (the merged record); events of metrics.json as vertical lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from common.record import read_table, to_arrays
    run_dir = Path(run_dir)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    drew = False
    for f in sorted(run_dir.glob("timing_*.arrows")):
        try:
            a = to_arrays(read_table(f)[0])
        except (OSError, ValueError):
            continue
        if len(a.get("lateness_us", [])):
            ax0.plot(a["t_s"], np.maximum(a["lateness_us"], 0.1), lw=0.6, label=f.stem[len("timing_"):])
            drew = True
    if floor_p99_us:
        ax0.axhline(floor_p99_us, ls="--", color="k", lw=0.8, label=f"floor p99 {floor_p99_us:.0f} µs")
    ax0.set_yscale("log")
    ax0.set_ylabel("wake-up lateness [µs]")
    ax0.grid(alpha=0.3, which="both")
    try:
        from .report import load_run
        a, _, _ = load_run(run_dir)
        if len(a.get("t_s", [])) and "lambda_s_n" in a and "lambda_sd_n" in a:
            ax1.plot(a["t_s"], np.abs(a["lambda_s_n"] - a["lambda_sd_n"]), lw=0.7, color="C3",
                     label="|λ_s − λ_sd|")
            drew = True
    except (OSError, ValueError, KeyError) as e:
        ax1.text(0.5, 0.5, f"no record: {e}", transform=ax1.transAxes, ha="center")
    ax1.set_ylabel("force error [N]")
    ax1.set_xlabel("t [s]")
    ax1.grid(alpha=0.3)
    m = _read_json(run_dir / "metrics.json") or {}
    for e in (m.get("events") or [])[:200]:
        t = _num(e.get("t_s")) if isinstance(e, dict) else None
        if t is not None:
            for ax in (ax0, ax1):
                ax.axvline(t, color="C1", lw=0.8, alpha=0.7)
            ax1.annotate(str(e.get("kind", "")), (t, 1.0), xycoords=("data", "axes fraction"),
                         fontsize=6, rotation=90, va="top", ha="right", color="C1")
    for ax in (ax0, ax1):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return drew


# =========================================================================== measuring


def floor_policy(extra=()) -> tuple[int | None, str]:
    """The scheduling the runs' processes get, for the floor: (SCHED_FIFO priority or None,
    description).  ``teleop start`` uses SCHED_FIFO where permitted unless ``--rt off``
    (common.rtclock); ``--sched-fifo N`` sets the priority."""
    from common import rtclock
    extra = list(extra)
    rt = "auto"
    prio = None
    for i, a in enumerate(extra):
        opt, _, val = a.partition("=")
        if opt in ("--rt", "--sched-fifo"):
            v = val or (extra[i + 1] if i + 1 < len(extra) else "")
            if opt == "--rt":
                rt = v
            else:
                try:
                    prio = int(v) or None
                except ValueError:
                    pass
    perm = getattr(rtclock, "rt_permission", None)
    if rt == "off" or perm is None or not hasattr(os, "SCHED_FIFO"):
        return None, "SCHED_OTHER" + (" (--rt off)" if rt == "off" else "")
    ok, why = perm()
    if not ok:
        return None, f"SCHED_OTHER (SCHED_FIFO not permitted: {why})"
    prio = prio or max(getattr(rtclock, "RT_PRIORITY", {"plant": 50}).values())
    return prio, f"SCHED_FIFO {prio}, as the runs' processes"


def awake_policy(extra=()) -> tuple[bool, str]:
    """Whether the runs keep the CPUs awake (``--keep-awake``, harness.awake), for the floor."""
    from . import awake
    extra = list(extra)
    mode = "off"                     # teleop start's default
    for i, a in enumerate(extra):
        opt, _, val = a.partition("=")
        if opt == "--keep-awake":
            mode = val or (extra[i + 1] if i + 1 < len(extra) else "off")
    try:
        return awake.decide(mode)
    except ValueError as e:
        return False, str(e)


def measure_floor(children: bench.Children, seconds: float, tmpdir: str, fifo_prio: int | None = None,
                  keep_awake: bool = False) -> dict:
    """:func:`_measure_floor`, beside the keep-awake spinners when the runs have them."""
    if not keep_awake:
        return _measure_floor(children, seconds, tmpdir, fifo_prio)
    from .awake import KeepAwake
    with KeepAwake(seconds + 60.0):
        time.sleep(0.2)
        return _measure_floor(children, seconds, tmpdir, fifo_prio)


def _measure_floor(children: bench.Children, seconds: float, tmpdir: str, fifo_prio: int | None = None) -> dict:
    """The bare-loop floor (bench.py's :func:`~harness.bench.measure_loops`), one process,
    ``seconds`` long; with ``fifo_prio`` the loop process runs SCHED_FIFO at that priority
    (inherited from this thread, which holds it only while the loop is started)."""
    ticks = max(200, int(seconds * 1e9 / bench.PERIOD_NS))
    old = None
    try:
        if fifo_prio:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(fifo_prio)))
        res = bench.measure_loops(children, ticks, (0.0,), tmpdir)
    except Exception as e:
        return {"error": f"{type(e).__name__}: {e}"}
    finally:
        if old is not None:
            try:
                os.sched_setscheduler(0, old[0], old[1])
            except OSError:
                pass
    late_us = np.asarray(res[0]["lateness_ns"], dtype=np.float64) / 1e3
    return {"ticks": int(len(late_us)), "lateness": bench.latency_summary(late_us),
            "overruns": int(np.count_nonzero(late_us > bench.PERIOD_NS / 1e3)),
            "scheduling": res[0].get("scheduling")}


class Burners:
    """``n`` CPU burners (bench.py's ``burn`` child: ends by itself after ``seconds`` and
    when its parent is gone), each in its own session, stopped by process group."""

    def __init__(self, children: bench.Children, n: int, seconds: float):
        self.procs = [children.bench_child("burn", "--seconds", f"{seconds:.0f}") for _ in range(n)]
        self.pids = [p.pid for p in self.procs]

    def stop(self):
        from common.procutil import stop_groups
        stop_groups(self.procs, signal.SIGKILL, 5.0)


def run_soak(cfg: SoakConfig, out: Path, say=print, children: bench.Children | None = None) -> tuple[dict, int]:
    """Measure the floors, do the runs, write soak.md / soak.json / soak.png into ``out``;
    returns (soak dict, exit status).  KeyboardInterrupt stops the burners and the current
    run, writes what was done and returns 130."""
    cfg.validate()
    from common import config
    sc = config.load(cfg.scenario)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    own_children = children is None
    children = children or bench.Children()
    ticks = int(cfg.ticks) if cfg.ticks else int(sc.run.ticks)
    run_s = ticks * sc.run.period_s
    started = time.strftime("%Y-%m-%d %H:%M:%S %z")
    try:
        load_start = list(os.getloadavg())
    except OSError:
        load_start = None
    floors: dict = {}
    rows: list[dict] = []
    burners = None
    interrupted = False
    quiet = bench.Progress(quiet=True)
    floor_cond = "load" if cfg.load else "idle"
    prio, policy = floor_policy(cfg.extra)
    awake_on, awake_why = awake_policy(cfg.extra)
    policy += ", keep-awake on" if awake_on else ", keep-awake off"
    try:
        with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
            say(f"soak: floor, bare 1 kHz loop, idle, {cfg.floor_s:g} s, {policy}")
            floors["idle"] = measure_floor(children, cfg.floor_s, tmp, prio, awake_on)
            say(f"  {_floor_text(floors['idle'])}")
            if cfg.load:
                life = 2 * cfg.floor_s + cfg.runs * (run_s + RUN_OVERHEAD_S) + 30.0
                burners = Burners(children, int(cfg.load), life)
                say(f"soak: {cfg.load} CPU burner(s) started (pids {', '.join(map(str, burners.pids))}; "
                    f"they end by themselves after {life:.0f} s at the latest)")
                time.sleep(0.3)
                say(f"soak: floor, bare 1 kHz loop, under load, {cfg.floor_s:g} s, {policy}")
                floors["load"] = measure_floor(children, cfg.floor_s, tmp, prio, awake_on)
                say(f"  {_floor_text(floors['load'])}")
        floor_p99 = ((floors.get(floor_cond) or {}).get("lateness") or {}).get("p99_us")
        for i in range(cfg.runs):
            name = f"run-{i + 1:02d}"
            d = out / name
            # no rerun recording unless kept: the wrap-up is seconds shorter (after the loop)
            extra = tuple(cfg.extra) + (() if cfg.keep_rrd or "--no-rerun" in cfg.extra else ("--no-rerun",))
            info = bench.run_teleop_start(children, d, "realtime", cfg.ticks, cfg.scenario, quiet,
                                          run_s, extra)
            row = summarize_run(d, info["rc"], floor_p99, name)
            row["timed_out"] = info["timed_out"]
            row["command_wall_s"] = info["command_wall_s"]
            rows.append(row)
            say(_progress_line(i + 1, cfg.runs, row))
    except KeyboardInterrupt:
        interrupted = True
        say("\nsoak: interrupted; stopping the burners and the current run")
    finally:
        if burners is not None:
            burners.stop()
        if own_children:
            children.stop_all()
    try:
        load_end = list(os.getloadavg())
    except OSError:
        load_end = None
    floor_p99 = ((floors.get(floor_cond) or {}).get("lateness") or {}).get("p99_us")
    all_ok = bool(rows) and len(rows) == cfg.runs and all(r["ok"] for r in rows)
    code = 130 if interrupted else (0 if all_ok else 1)
    w = worst_run(rows)
    soak = {"started": started, "config": {**asdict(cfg), "extra": list(cfg.extra), "ticks": ticks,
                                           "out": str(out)},
            "machine": {"cpu_count": os.cpu_count(), "loadavg_start": load_start, "loadavg_end": load_end},
            "floors": floors, "floor_condition": floor_cond, "floor_p99_us": floor_p99,
            "floor_policy": policy,
            "burner_pids": burners.pids if burners else [],
            "runs": rows, "aggregate": aggregate(rows), "worst_run": w,
            "all_ok": all_ok, "interrupted": interrupted, "exit_code": code}
    image = None
    if w is not None:
        try:
            if plot_worst(out / rows[w]["dir"], out / "soak.png", floor_p99,
                          f"worst run: {rows[w]['run']} (verdict {rows[w]['verdict'] or NA}, exit {rows[w]['exit_code']})"):
                image = "soak.png"
        except Exception as e:   # the figure is a convenience
            soak["figure_error"] = f"{type(e).__name__}: {e}"
    (out / "soak.json").write_text(json.dumps(soak, indent=1, default=bench._json_default))
    (out / "soak.md").write_text(render_markdown(soak, image))
    return soak, code


def _floor_text(f: dict) -> str:
    if f.get("error"):
        return f"FAILED: {f['error']}"
    lat = f["lateness"]
    return (f"lateness p50 {fmt(lat['p50_us'], 'us')} / p99 {fmt(lat['p99_us'], 'us')} / "
            f"max {fmt(lat['max_us'], 'us')} µs over {f['ticks']} ticks")


def _progress_line(i: int, n: int, r: dict) -> str:
    p99 = [t["lateness_p99_us"] for t in r["processes"].values() if t["lateness_p99_us"] is not None]
    mx = [t["lateness_max_us"] for t in r["processes"].values() if t["lateness_max_us"] is not None]
    return (f"[{i}/{n}] {r['run']}: verdict {r['verdict'] or NA}{'' if r['ok'] else ' (NOT OK)'}, "
            f"exit {r['exit_code']}, lowest fresh {fmt(r['lowest_fresh_input_rate'], 'rate')}"
            f" ({r['lowest_fresh_link'] or NA}), worst p99 {fmt(max(p99) if p99 else None, 'us')} µs, "
            f"max {fmt(max(mx) if mx else None, 'us')} µs, force_err_rms {fmt(r['force_err_rms_n'], 'err')} N")


# =========================================================================== bench section


def bench_section(cfg_bench, children: bench.Children, progress, out: Path) -> dict:
    """``teleop bench``'s soak section: ``cfg_bench.soak_runs`` runs of
    ``cfg_bench.emulator_ticks`` ticks beside ``cfg_bench.load_procs`` burners, written to
    ``out`` (soak.md/json/png); returns the summary kept in bench.json."""
    cfg = SoakConfig(runs=int(cfg_bench.soak_runs), load=min(MAX_LOAD, int(cfg_bench.load_procs)),
                     ticks=cfg_bench.emulator_ticks, scenario=str(cfg_bench.scenario),
                     floor_s=float(getattr(cfg_bench, "soak_floor_s", 2.0)), out=str(out))
    progress.say(f"soak: {cfg.runs} real-time runs beside {cfg.load} CPU burner(s) -> {out}")
    s, code = run_soak(cfg, out, say=progress.note, children=children)
    if s.get("interrupted"):
        raise KeyboardInterrupt
    return bench_summary(s, out)


def bench_summary(s: dict, out: Path) -> dict:
    """What bench.json keeps of a soak (soak.json has everything)."""
    return {"dir": str(out), "config": s["config"], "floors": s["floors"], "floor_p99_us": s["floor_p99_us"],
            "floor_policy": s.get("floor_policy"),
            "runs": [{k: r[k] for k in ("run", "exit_code", "verdict", "ok", "lowest_fresh_input_rate",
                                        "force_err_rms_n")} for r in s["runs"]],
            "aggregate": s["aggregate"], "all_ok": s["all_ok"], "exit_code": s["exit_code"]}


def bench_markdown(sec: dict | None) -> str:
    """The soak section of bench.md."""
    if not sec:
        return ""
    if sec.get("error") or sec.get("skipped"):
        return f"\n## Soak\n\n{sec.get('error') or sec.get('skipped')}\n"
    c = sec["config"]
    L = ["", f"## Soak ({c['runs']} real-time runs, {c['ticks']} ticks, {c['load']} CPU burner(s))", "",
         f"Details: `{Path(sec['dir']).name}/soak.md`. Floor p99 (bare loop, {('under load' if c['load'] else 'idle')}, "
         f"this session): {fmt(sec['floor_p99_us'], 'us')} µs. "
         + ("Every run ok." if sec["all_ok"] else
            f"Not ok: {', '.join(r['run'] + ' ' + str(r['verdict'] or 'exit ' + str(r['exit_code'])) for r in sec['runs'] if not r['ok'])}."),
         "", "| figure | median | min | max | runs |", "|---|---:|---:|---:|---:|"]
    for label, a in sec["aggregate"].items():
        if label.startswith("fresh-input rate") or "missed" in label or "stalls" in label:
            continue
        k = _kind_of(label)
        L.append(f"| {label} | {fmt(a['median'], 'err' if k == 'int' else k)} | {fmt(a['min'], k)} | "
                 f"{fmt(a['max'], k)} | {a['n']} |")
    return "\n".join(L) + "\n"


# =========================================================================== command line


def add_arguments(p: argparse.ArgumentParser):
    p.add_argument("--runs", type=int, default=5, help=f"number of real-time runs (1..{MAX_RUNS}, default 5)")
    p.add_argument("--load", type=int, default=0, choices=range(MAX_LOAD + 1),
                   help="CPU-burning processes beside the runs (0, 1 or 2; default 0)")
    p.add_argument("--ticks", type=int, help="ticks per run (default: the scenario's whole run)")
    p.add_argument("--out", help="output directory (default runs/soak-<time>)")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    p.add_argument("--floor-s", type=float, default=3.0,
                   help="seconds of bare 1 kHz loop per floor measurement (default 3)")
    p.add_argument("--keep-rrd", action="store_true", help="keep the runs' rerun recordings (~30 MB each)")
    p.add_argument("extra", nargs="*", metavar="-- START_ARGS",
                   help="arguments after -- go to every `teleop start` (e.g. -- --rt off)")


def main(args) -> int:
    cfg = SoakConfig(runs=args.runs, load=args.load, ticks=args.ticks, scenario=str(args.scenario),
                     floor_s=args.floor_s, extra=tuple(args.extra or ()), keep_rrd=args.keep_rrd)
    try:
        cfg.validate()
    except ValueError as e:
        print(f"teleop soak: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    cfg.out = str(out)
    from common.procutil import sigterm_as_interrupt
    with sigterm_as_interrupt():                  # SIGTERM cleans up like Ctrl-C
        print(f"teleop soak: {cfg.runs} run(s), load {cfg.load}, {cfg.ticks or 'all'} ticks -> {out}", flush=True)
        soak, code = run_soak(cfg, out, say=lambda s: print(s, flush=True))
    n_ok = sum(r["ok"] for r in soak["runs"])
    print(f"\n{n_ok} of {len(soak['runs'])} run(s) ok; wrote {out / 'soak.md'}, {out / 'soak.json'}"
          + (f", {out / 'soak.png'}" if (out / "soak.png").exists() else ""))
    return code
