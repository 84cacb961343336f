"""Metrics and figures from a run directory (``teleop report RUN_DIR``)."""
from __future__ import annotations

import json
from pathlib import Path

from common import config
from common.record import merge_on_tick, read_table, to_arrays

from . import metrics, verdict


def load_run(run_dir: str | Path):
    """Return (arrays, complete, scenario) of a run directory: ``record.arrows`` (reference
    run) or the per-process ``record_*.arrows`` files merged on tick."""
    d = Path(run_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such run directory")
    single = d / "record.arrows"
    if single.exists():
        table, complete = read_table(single)
    else:
        parts = sorted(d.glob("record_*.arrows"))
        if not parts:
            raise FileNotFoundError(f"{d}: no record.arrows or record_*.arrows in the run directory")
        tabs = [read_table(p) for p in parts]
        complete = all(c for _, c in tabs)
        table = merge_on_tick([t for t, _ in tabs])
    sc_path = d / "scenario.json"
    sc = None
    if sc_path.exists():
        import sys

        import msgspec
        try:
            sc = msgspec.convert(json.loads(sc_path.read_text()), type=config.Scenario)
        except (msgspec.ValidationError, ValueError) as e:
            # e.g. a run written by an older version: the record is still readable
            print(f"warning: {sc_path} does not load ({e}); using the record alone", file=sys.stderr)
    return to_arrays(table), complete, sc


def report(run_dir: str | Path, figs: bool = True) -> dict:
    d = Path(run_dir)
    a, complete, sc = load_run(d)
    n_ticks = len(a.get("tick", []))
    if n_ticks == 0 and sc is None:
        raise ValueError(f"{d}: the record holds no ticks and the run directory no scenario.json")
    period = sc.run.period_s if sc is not None else float(a["t_s"][1] - a["t_s"][0])
    # a run that ended before its first row (e.g. a host stall at tick 1 under
    # ``--host-stall fail``) still gets its verdict and events; it has no error metrics
    m = metrics.compute(a, period) if n_ticks else {"ticks": 0}
    info_path = d / "run.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    m["mode"] = info.get("mode", "unknown")
    m["wall_time_s"] = info.get("wall_time_s")
    if "timing" in info:
        m["timing"] = info["timing"]
    expected = sc.run.ticks if sc is not None else None
    m["partial"] = (not complete) or (expected is not None and m["ticks"] < expected)
    if m["partial"]:
        m["partial_reason"] = ("record file cut short" if not complete else
                               f"{m['ticks']} of {expected} ticks recorded")
    # the verdict and the events that led to it (harness.verdict)
    metas = verdict.read_metas(d)
    m["events"] = verdict.collect_events(d, a, period, metas)
    stalls = [e for e in m["events"] if e["kind"] == "host_stall"]
    stall_ms = {}
    for e in stalls:      # one stall is seen (and paused) by every process: count it once
        stall_ms[e.get("stall", e["tick"])] = max(stall_ms.get(e.get("stall", e["tick"]), 0.0),
                                                   e.get("paused_ms", 0.0))
    m["host_stalls"] = {"count": len(stall_ms), "total_ms": float(sum(stall_ms.values()))}
    multi = m["mode"] in ("lockstep", "realtime")
    m["verdict"], m["verdict_reasons"] = verdict.decide(
        events=m["events"], metas=metas, mode=m["mode"], partial=m["partial"],
        partial_reason=m.get("partial_reason", ""), faults=info.get("faults"),
        interrupted=bool(info.get("interrupted")),
        expected_processes=info.get("started", ()) if multi else (), period_s=period)
    m["exit_status"] = verdict.EXIT[m["verdict"]]
    # verdict first in the file: it qualifies every number after it
    m = {"verdict": m.pop("verdict"), "verdict_reasons": m.pop("verdict_reasons"),
         "exit_status": m.pop("exit_status"), **m}
    (d / "metrics.json").write_text(json.dumps(m, indent=1))
    if figs and n_ticks:
        from . import figures       # matplotlib: only when figures are drawn
        surf = sc.surface.build() if sc is not None else None
        figures.make_all(a, d / "figures", surf, title=f"({m['mode']}, {m['verdict']})",
                         events=m["events"])
        timing = {}
        for p in sorted(d.glob("timing_*.arrows")):
            timing[p.stem[len("timing_"):]] = to_arrays(read_table(p)[0])
        if timing:
            figures.timing_figure(timing, d / "figures" / "timing.png", m["mode"])
    return m


def print_metrics(m):
    """The verdict banner and the headline metrics of a run (``teleop sim/start/report``)."""
    lines = verdict.banner(m) if "verdict" in m else []
    for line in lines:
        print(line)
    keys = ["pos_err_rms_mm", "pos_err_max_mm", "force_err_rms_n", "force_err_max_n",
            "force_est_err_rms_n", "transparency_err_rms_n", "grad_angle_err_max_after_settle_deg",
            "constraint_violation_max_mm", "contact_force_min_n", "contact_lost_ticks"]
    if not m.get("ticks"):
        print("  no tick was recorded: no metrics")
    else:
        for k in keys:
            v = m.get(k)
            print(f"  {k:40s} {v:.6g}" if isinstance(v, float) else f"  {k:40s} {v}")
        print("  grad_angle_err_deg at t [s]:", {k: (round(v, 4) if v is not None else None)
                                                 for k, v in m["grad_angle_err_deg"].items()})
    if m.get("metrics_note"):
        print(f"  NOTE: {m['metrics_note']}")
    if m.get("partial"):
        print(f"  PARTIAL RUN: {m.get('partial_reason')}")
    if lines and m["verdict"] != "ok":
        print(f"VERDICT: {m['verdict']} (see above; exit status {m['exit_status']})")
