"""``teleop bench compute``: per-component cost per tick and the real-time factor of the
in-process reference run.  Figures are printed (median over repeats); nothing is asserted.
"""
from __future__ import annotations

import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

from common import config
from . import sim
from .system import build


def _instrumented(sc, parts: dict | None = None):
    """One pass over the scenario timing each core separately (ns per tick lists).  With
    ``parts`` (a dict), also the parts of the cores that have them (``_PARTS``): name ->
    ns per tick list, from timers around those calls (their overhead, ~0.2 us a call, is
    in the figures)."""
    s = build(sc)
    plant, slave, master = s.plant, s.slave, s.master
    ps, ss, ms = s.initial_states()
    pc = time.perf_counter_ns
    acc = _time_parts(s) if parts is not None else {}
    tp, tsl, tm = [], [], []
    for k in range(sc.run.ticks):
        for name in acc:
            acc[name] = 0
        a = pc()
        y = plant.measure(ps)
        b = pc()
        mc = master.output(ms, k)
        c = pc()
        ss, tau, fb, _ = slave.step(ss, y, mc)
        d = pc()
        ps, _ = plant.step(ps, tau)
        e = pc()
        ms, _ = master.step(ms, fb, k)
        f = pc()
        tp.append((b - a) + (e - d))
        tm.append((c - b) + (f - e))
        tsl.append(d - c)
        for name, v in acc.items():
            parts.setdefault(name, []).append(v)
    return tp, tsl, tm


# (label, core, attribute path of the timed callable) of the parts ``_instrumented`` times
_PARTS = (("plant: dynamics evaluations (RK4 stages)", "plant", "_accel_n"),
          ("slave: observer (13)-(17)", "slave", "obs.step"),
          ("slave: gradient estimator (19)", "slave", "est.step"),
          ("slave: IK q_sd (22)", "slave", "ik.solve"),
          ("slave: IK velocity qd_sd", "slave", "ik.velocity"),
          ("master: IK q_d (34)", "master", "ik.solve"),
          ("master: IK velocity qd_d", "master", "ik.velocity"))


def _time_parts(system) -> dict:
    """Wrap the ``_PARTS`` the cores of ``system`` have (instance attributes shadowing
    the methods) with timers adding to the returned dict."""
    acc = {}
    pc = time.perf_counter_ns
    for label, core, path in _PARTS:
        *owners, attr = path.split(".")
        obj = getattr(system, core)
        for o in owners:
            obj = getattr(obj, o, None)
        if obj is None or not hasattr(obj, attr):
            continue

        def timed(*a, _f=getattr(obj, attr), _label=label, **kw):
            t = pc()
            try:
                return _f(*a, **kw)
            finally:
                acc[_label] += pc() - t
        setattr(obj, attr, timed)
        acc[label] = 0
    return acc


def _pct(v, p):
    v = sorted(v)
    return v[min(len(v) - 1, int(p / 100.0 * len(v)))]


def main(args) -> int:
    sc = config.load(args.scenario)
    rows, parts = {}, {}
    tp, tsl, tm = _instrumented(sc)
    _instrumented(sc, parts)          # a second pass with the parts' timers
    for name, v in (("plant (measure + step)", tp), ("slave (observer + estimator + law)", tsl),
                    ("master (output + step)", tm), *parts.items()):
        rows[name] = {"p50_us": _pct(v, 50) / 1e3, "p99_us": _pct(v, 99) / 1e3,
                      "mean_us": statistics.fmean(v) / 1e3}
    rtf, walls = [], []
    with tempfile.TemporaryDirectory() as td:
        for i in range(max(1, args.repeat)):
            info = sim.run_reference(sc, Path(td) / f"r{i}", progress=False)
            rtf.append(info["realtime_factor"])
            walls.append(info["wall_time_s"])
    per_tick_us = statistics.median(walls) / sc.run.ticks * 1e6
    print(f"teleop bench compute: {sc.run.name}, {sc.run.ticks} ticks, "
          f"{sc.plant.substeps} plant substeps, Python {platform.python_version()}")
    print(f"{'component':42s} {'p50 us':>8s} {'p99 us':>8s} {'mean us':>8s}")
    for name, r in rows.items():
        print(f"{name:42s} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['mean_us']:8.1f}")
    print(f"{'whole tick incl. links and recording':42s} {'':8s} {'':8s} {per_tick_us:8.1f}")
    print(f"real-time factor of the whole run: median {statistics.median(rtf):.1f}x "
          f"(runs: {', '.join(f'{x:.1f}' for x in rtf)}); budget at 1 kHz: 1000 us per tick")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_compute.json").write_text(json.dumps(
            {"components": rows, "whole_tick_us": per_tick_us, "realtime_factor": rtf,
             "ticks": sc.run.ticks}, indent=1))
    return 0
