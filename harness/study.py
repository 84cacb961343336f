"""``teleop study delay``: sweep the master <-> slave delay (lock-step, reproducible);
``teleop study loss``: sweep the loss probability on both master links at one delay.

For each master (``ideal``, ``physical``, ``literal``: ``master.kind``) and each delay d
(ticks, applied to both ``links.master_to_slave`` and ``links.slave_to_master``, so the
round trip is 2 d), optionally with Bernoulli loss on both master links, one run of the
scenario.  Every run is the in-process reference run (``harness.sim.run_reference``), which
is equal bit for bit to the lock-step three-process run (same nodes, same schedule, same
channel receiver), so the study is reproducible and fast.

Per run: the metrics of ``harness.report`` (t >= 1 s) plus, from the record, the slave's
tracking error of the command it received (|x_s - x_m_cmd|: tracking without the pure lag),
the master's distance from its virtual surface, and the checks below; then a status:

* ``diverged``: the run raised, a recorded state is not finite, the slave's protective stop
  fired, or the force error exceeded ``FORCE_BLOWUP_N`` (a blow-up);
* ``lost_contact``: ``contact_lost_ticks > 0``;
* ``degraded``: finite and in contact, but an error above the paper-level ``BOUNDS``;
* ``ok``.

``--schemes paper,direct,wave,tdpa`` (docs/schemes.md) runs each bilateral scheme of
``[scheme] kind`` on the same scenario: the paper's scheme once per master (default: the
scenario's ``master.kind``), each other scheme once per delay (its own master device),
``--force measured`` giving those the plant's true contact force instead of the observer's.
Without ``--schemes`` the study is the paper scheme's, as before.

The study is a preset of ``teleop sweep`` (harness/sweep.py): ``study_cells`` lists its runs
as the sweep's explicit cells (not a grid: the paper scheme once per master, every other
scheme once), and ``sweep.run_cells`` runs them, every run in
``OUT/cells/<line>_d<delay>[_p<loss>]-<hash>/`` (``cell.json``: its parameters and scenario;
``result.json``: its metrics, checks and status; ``run/``: the run directory), with the
sweep's table (``sweep.csv``, ``sweep.md``, ``sweep.json``, ``sweep.parquet``: one row per
run), progress bar, ``--jobs``, ``--mode`` (real time one run at a time) and ``--cluster
ADDRESS`` (the runs as tasks on a Dask cluster, harness/cluster.py). Everything is validated
before anything runs. The same command into the same ``--out`` resumes: a run whose
``result.json`` exists is skipped (an interrupted or killed study runs only what is missing;
delete a run's ``result.json`` to run it again; a new delay, loss or line adds its runs to
the others), and a finished run that is not the one asked for now (another ``--ticks``,
scenario or ``--mode``) is refused before anything runs, naming the run and the keys that
differ: give a new ``--out`` for that.

Then writes, from the cells' results, ``study.json`` (every run; ``rows``: one line per run
with the scheme, the delay, ``stable`` (finite, in contact, no protective stop: status ok or
degraded) and the headline errors and ``channel_energy_min_j``; a summary per line of the
figure: where each status first appears) and ``delay_study.png`` (force tracking, position
tracking and transparency errors against delay, log y, one line per master or scheme,
markers for lost-contact and diverged runs); ``runs[].run_dir`` is ``cells/<id>/run``;
``ran`` and ``skipped`` count the runs this invocation ran and found finished.

``teleop study loss --losses 0,0.05,0.1,0.2 --delays 5`` runs the same lines at one delay
(``--delays``, default 5 ticks) over Bernoulli loss probabilities on both master links (one
channel seed, ``--seed``); its rows also hold ``loss_p``; the figure is ``loss_study.png``
with the loss on the x axis.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from common.config import DEFAULT_SCENARIO

# one run and how it is judged: harness/cellrun.py
from .cellrun import BOUNDS, FORCE_BLOWUP_N, MODE_NOTES, TIMING_KEYS, add_run_options, default_jobs

DEFAULT_DELAYS = "0,5,10,20,50,100,200"
DEFAULT_MASTERS = "ideal,physical"
MASTERS = ("ideal", "physical", "literal")
SCHEMES = ("paper", "direct", "wave", "tdpa")
ROW_METRICS = ("force_err_rms_n", "transparency_err_rms_n", "pos_err_rms_mm", "channel_energy_min_j")
ROW_KEYS = ("scheme", "master", "label", "force", "delay_ticks", "loss_p", "stable", "status") + ROW_METRICS
DEFAULT_LOSSES = "0,0.05,0.1,0.2"
LOSS_STUDY_DELAY = "5"
def add_arguments(p) -> None:
    """The arguments of ``teleop study delay`` (all optional)."""
    p.add_argument("--delays", default=None,
                   help=f"delays in ticks, each way, comma-separated (default {DEFAULT_DELAYS}; "
                        f"study loss: one delay, default {LOSS_STUDY_DELAY})")
    p.add_argument("--master", default=None,
                   help="masters of the paper scheme, comma-separated: ideal, physical, literal, or "
                        f"all (default {DEFAULT_MASTERS}; with --schemes the scenario's master.kind)")
    p.add_argument("--schemes", default=None,
                   help="bilateral schemes, comma-separated: paper, direct, wave, tdpa, or all "
                        "(default: paper only, the study as without this option)")
    p.add_argument("--force", choices=["estimated", "measured"], default="estimated",
                   help="the force the non-paper schemes feed back (default estimated: the observer's)")
    p.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="Bernoulli loss probability on both master links (default 0; study delay)")
    p.add_argument("--losses", default=None,
                   help=f"study loss: loss probabilities, comma-separated (default {DEFAULT_LOSSES}); "
                        f"the delay is --delays (one value, default {LOSS_STUDY_DELAY})")
    p.add_argument("--amplitude", type=float, default=None, metavar="N",
                   help="study transparency: the multisine's amplitude on lambda_sd [N] (default 2)")
    p.add_argument("--f-min", type=float, default=None, metavar="HZ",
                   help="study transparency: lowest frequency, also the spacing (default 0.5)")
    p.add_argument("--f-max", type=float, default=None, metavar="HZ",
                   help="study transparency: highest frequency (default 50)")
    p.add_argument("--n-freqs", type=int, default=None, help="study transparency: frequencies (default 12)")
    p.add_argument("--seed", type=int, default=1, help="channel seed (default 1)")
    p.add_argument("--out", help="output directory (default runs/delay-study)")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    p.add_argument("--ticks", type=int, help="shorten every run to this many ticks")
    add_run_options(p, "runs", scope="study delay/loss: ")
    p.add_argument("--keep-records", action="store_true", help="keep each run's record.arrows")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def parse_delays(text) -> list[int]:
    if isinstance(text, (list, tuple)):
        vals = [int(v) for v in text]
    else:
        try:
            vals = [int(v) for v in str(text).split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--delays: expected comma-separated tick counts, got {text!r}") from None
    if not vals or any(v < 0 for v in vals):
        raise ValueError(f"--delays: need one or more non-negative tick counts, got {text!r}")
    return sorted(set(vals))


def _parse_choices(text, choices, option: str) -> list[str]:
    """A comma-separated list (or a list) of ``choices`` or "all", in order, duplicates
    dropped; a ValueError naming ``option`` otherwise."""
    if isinstance(text, (list, tuple)):
        vals = list(text)
    else:
        vals = [v.strip() for v in str(text).split(",") if v.strip()]
    if vals == ["all"]:
        vals = list(choices)
    bad = [v for v in vals if v not in choices]
    if not vals or bad:
        raise ValueError(f"{option}: choose from {', '.join(choices)} or all, got {text!r}")
    return list(dict.fromkeys(vals))


def parse_losses(text) -> list[float]:
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--losses: expected comma-separated probabilities, got {text!r}") from None
    if not vals or any(not (0.0 <= v <= 1.0) for v in vals):
        raise ValueError(f"--losses: need one or more probabilities in [0, 1], got {text!r}")
    return sorted(dict.fromkeys(vals))


def parse_masters(text) -> list[str]:
    return _parse_choices(text, MASTERS, "--master")


def parse_schemes(text) -> list[str]:
    return _parse_choices(text, SCHEMES, "--schemes")


def scenario_for(base, master: str, delay: int, loss: float = 0.0, seed: int = 1,
                 scheme: str = "paper", force: str = "estimated"):
    """The base scenario with ``master.kind``, both master link delays and the loss; for a
    non-paper ``scheme``, ``[scheme] kind`` and ``force`` (``master`` is then unused)."""
    import msgspec

    from common import config
    sch = base.scheme
    if scheme != "paper":
        sch = msgspec.structs.replace(base.scheme, kind=scheme, force=force)
    elif base.scheme.kind != "paper":
        sch = config.Scheme()
    m = msgspec.structs.replace(base.master, kind=master)
    links = msgspec.structs.replace(base.links, master_to_slave=delay, slave_to_master=delay)
    ch = base.channel
    if loss > 0.0:
        lo = config.Loss(kind="bernoulli", p=loss)
        ch = msgspec.structs.replace(
            ch, master_to_slave=msgspec.structs.replace(ch.master_to_slave, seed=seed, loss=lo),
            slave_to_master=msgspec.structs.replace(ch.slave_to_master, seed=seed, loss=lo))
    who = master if scheme == "paper" else scheme + ("-measured" if force == "measured" else "")
    name = f"{base.run.name}-{who}-d{delay}" + (f"-loss{loss:g}" if loss > 0 else "")
    return config.replace(base, master=m, links=links, channel=ch, scheme=sch,
                          run=msgspec.structs.replace(base.run, name=name))


def _label(r: dict) -> str:
    """The line of the figure and the summary a run belongs to: its master for the paper
    scheme, else its scheme (with ``-measured`` for the measured force)."""
    return r.get("label", r["master"])


def _summary(runs: list[dict], masters: list[str], x: str = "delay_ticks") -> dict:
    """Per line: where each status first appears along ``x`` (the keys keep their delay
    names, ``..._ticks``; in a loss study their values are loss probabilities)."""
    out = {}
    for mk in masters:
        rs = sorted((r for r in runs if _label(r) == mk), key=lambda r: r[x])
        s = {"ok_up_to_ticks": None, "first_degraded_ticks": {}, "first_lost_contact_ticks": None,
             "first_diverged_ticks": None, "stops_working_ticks": None}
        for r in rs:
            if r["status"] != "ok":
                break
            s["ok_up_to_ticks"] = r[x]
        for key in BOUNDS:
            s["first_degraded_ticks"][key] = next(
                (r[x] for r in rs if r["status"] != "ok" and
                 (r["metrics"].get(key) is None or r["metrics"][key] > BOUNDS[key])), None)
        s["first_lost_contact_ticks"] = next((r[x] for r in rs if r["status"] == "lost_contact"), None)
        s["first_diverged_ticks"] = next((r[x] for r in rs if r["status"] == "diverged"), None)
        s["stops_working_ticks"] = next((r[x] for r in rs
                                         if r["status"] in ("lost_contact", "diverged")), None)
        out[mk] = s
    return out


def study_cells(sc, delays, masters, loss: float = 0.0, seed: int = 1,
                schemes: list[str] | None = None, force: str = "estimated",
                losses: list[float] | None = None) -> tuple[list[tuple], list[dict]]:
    """The study as the sweep's explicit cells (``harness.sweep.run_cells``): not a grid,
    the paper scheme once per master, every other scheme once (its own master device), each
    at every delay (or, with ``losses``, at the one delay over every loss probability).
    Returns (the lines of the figure: (scheme, master, label) each; the cells, each named
    ``<label>_d<delay>[_p<loss>]`` and with the params scheme, master, label, force,
    delay_ticks, loss_p: its row's columns)."""
    from common import config
    points = [(delays[0], p) for p in losses] if losses is not None else [(d, loss) for d in delays]
    lines = []            # (scheme, master, label): one line of the figure each
    for sch in schemes or ["paper"]:
        if sch == "paper":
            lines += [("paper", mk, mk) for mk in masters]
        else:
            lines.append((sch, None, sch + ("-measured" if force == "measured" else "")))
    cells = []
    for sch, mk, label in lines:
        for d, p in points:
            s = scenario_for(sc, mk or sc.master.kind, d, p, seed, sch, force)
            name = f"{label}_d{d:05d}" + (f"_p{p:g}" if losses is not None else "")
            params = {"scheme": sch, "master": mk, "label": None if sch == "paper" else label,
                      "force": None if sch == "paper" else force, "delay_ticks": d, "loss_p": p}
            cells.append({"name": name, "params": params, "seed": seed, "scenario": config.to_dict(s)})
    return lines, cells


def study_delay(sc, delays, masters, out, loss: float = 0.0, seed: int = 1,
                ticks: int | None = None, jobs: int = 1, progress: bool = True,
                keep_records: bool = False, scenario_path: str | None = None,
                schemes: list[str] | None = None, force: str = "estimated",
                losses: list[float] | None = None, mode: str = "reference",
                cluster: str | None = None) -> dict:
    """Run (or resume) the study in ``out`` as a preset of the sweep (``study_cells`` run by
    ``harness.sweep.run_cells``: ``cells/<id>/``, ``sweep.csv|md|json|parquet``), then write
    ``study.json`` and ``delay_study.png`` from the cells' results; return the study
    dictionary.  ``losses``: a loss study instead (``delays``: its one delay),
    ``loss_study.png``.  ``mode``: how each run runs (``cellrun.run_one``); ``cluster``: on the Dask
    scheduler at that address (harness/cluster.py)."""
    from common import config

    from . import sweep
    sweep.check_mode(mode, jobs, cluster, what="run")
    if not 0.0 <= loss <= 1.0:
        raise ValueError(f"--loss: a probability in [0, 1], got {loss}")
    if losses is not None and len(delays) != 1:
        raise ValueError(f"--delays: a loss study runs at one delay, got {list(delays)}")
    if ticks is not None:
        sc = config.with_ticks(sc, ticks)
    out = Path(out)
    dt = sc.run.period_s
    lines, cells = study_cells(sc, delays, masters, loss, seed, schemes, force, losses)
    t0 = time.perf_counter()

    def describe(cell, res):
        c, m = cell["params"], res["metrics"]
        f = lambda k: "-" if m.get(k) is None else f"{m[k]:.3g}"   # noqa: E731
        at = f"p = {c['loss_p']:<5g}" if losses is not None else f"d = {c['delay_ticks']:5d} ticks"
        return (f"  {c['label'] or c['master']:8s} {at}: {res['status']:12s} force {f('force_err_rms_n')} N, "
                f"pos {f('pos_err_rms_mm')} mm, transparency {f('transparency_err_rms_n')} N "
                f"({res['wall_time_s']:.1f} s)")

    what = "loss" if losses is not None else "delay"
    res = sweep.run_cells(cells, out, {"preset": f"study {what}", "seed": seed, "ticks": sc.run.ticks},
                          jobs=jobs, progress=progress, cluster=cluster, mode=mode,
                          keep_records=keep_records, desc=f"teleop study {what}", describe=describe)
    runs = []
    for cid, cell, r in zip(res["ids"], cells, res["results"]):
        c, m = cell["params"], r["metrics"]
        d, sch = c["delay_ticks"], c["scheme"]
        run = {"master": c["master"], "delay_ticks": d, "delay_s": d * dt, "round_trip_s": 2 * d * dt,
               "loss_p": c["loss_p"], "status": r["status"], "reason": r["reason"], "metrics": m,
               "checks": r["checks"], "wall_time_s": r["wall_time_s"],
               "run_dir": f"cells/{cid}/run", "scheme": sch,
               "stable": r["status"] in ("ok", "degraded")}
        if sch != "paper":
            run["label"], run["force"] = c["label"], c["force"]
        run.update({k: m.get(k) for k in ROW_METRICS + (TIMING_KEYS if mode == "realtime" else ())})
        runs.append(run)
    x = "loss_p" if losses is not None else "delay_ticks"
    study = {
        "study": "loss" if losses is not None else "delay",
        "x": x,
        "mode": mode,
        "note": MODE_NOTES[mode],
        "scenario": scenario_path,
        "ticks": sc.run.ticks,
        "period_s": dt,
        "delay_links": ["master_to_slave", "slave_to_master"],
        "loss": ({"kind": "bernoulli", "p": list(losses), "seed": seed,
                  "links": ["master_to_slave", "slave_to_master"]} if losses is not None else
                 {"kind": "bernoulli", "p": loss, "seed": seed,
                  "links": ["master_to_slave", "slave_to_master"]} if loss > 0 else {"kind": "none"}),
        "delays_ticks": list(delays),
        "masters": list(masters),
        "schemes": list(schemes or ["paper"]),
        "lines": [label for _, _, label in lines],
        "bounds": dict(BOUNDS),
        "force_blowup_n": FORCE_BLOWUP_N,
        "runs": runs,
        "rows": [{k: r.get(k) for k in ROW_KEYS + (TIMING_KEYS if mode == "realtime" else ())}
                 for r in runs],
        "summary": _summary(runs, [label for _, _, label in lines], x),
        "wall_time_s": time.perf_counter() - t0,
        "cells": res["cells"], "ran": res["ran"], "skipped": res["skipped"],
        "table": ["sweep.csv", "sweep.md", "sweep.json", "sweep.parquet"],
    }
    if losses is not None:
        study["losses"] = list(losses)
    (out / "study.json").write_text(json.dumps(study, indent=1))
    plot(study, out / figure_name(study))
    return study


def figure_name(study: dict) -> str:
    return "loss_study.png" if study.get("study") == "loss" else "delay_study.png"


COLORS = {"ideal": "tab:blue", "physical": "tab:orange", "literal": "tab:red", "direct": "tab:green",
          "wave": "tab:purple", "tdpa": "tab:brown", "direct-measured": "tab:olive",
          "wave-measured": "tab:pink", "tdpa-measured": "tab:gray"}
STYLES = {"ideal": ("o", "-"), "physical": ("s", "--"), "literal": ("^", "-."), "direct": ("v", "-"),
          "wave": ("P", "--"), "tdpa": ("*", "-."), "direct-measured": ("v", ":"),
          "wave-measured": ("P", ":"), "tdpa-measured": ("*", ":")}
PANELS = (("force_err_rms_n", "force tracking error rms |λ_s − λ_sd| [N]"),
          ("pos_err_rms_mm", "position tracking error rms ‖x_s − x_m‖ [mm]"),
          ("transparency_err_rms_n", "transparency error rms |λ_v − λ_s| [N]"))
ENERGY_PANEL = ("channel_energy_min_j", "channel energy, minimum over the run [J] (< 0: active)")


def plot(study: dict, path) -> None:
    """Three panels against the delay (symlog x, log y): one line per master; a hollow
    diamond marks a run that lost contact, a cross at the top of the panel a diverged run
    (one row per master)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.lines import Line2D
    panels = PANELS + ((ENERGY_PANEL,) if any(s != "paper" for s in study.get("schemes", ())) else ())
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 5.0), constrained_layout=True)
    xkey = study.get("x", "delay_ticks")
    loss_x = xkey == "loss_p"
    delays = study["losses"] if loss_x else study["delays_ticks"]
    masters = study.get("lines", study["masters"])
    pos = [d for d in delays if d > 0]
    for ax, (key, label) in zip(axes, panels):
        energy = key == ENERGY_PANEL[0]
        good = [r["metrics"].get(key) for r in study["runs"] if r["status"] != "diverged" or energy]
        good = [abs(v) if energy else v for v in good if v is not None and math.isfinite(v)]
        good = [v for v in good if v > 0]
        if key in BOUNDS:
            good.append(BOUNDS[key])
        top = max(good) * 10 if good else 1e3
        bottom = min(good) / 3 if good else 1e-3
        for im, mk in enumerate(masters):
            rs = sorted((r for r in study["runs"] if _label(r) == mk), key=lambda r: r[xkey])
            x = np.array([r[xkey] for r in rs], dtype=float)
            y = np.array([np.nan if r["status"] == "diverged" or r["metrics"].get(key) is None
                          else r["metrics"][key] for r in rs], dtype=float)
            c = COLORS.get(mk)
            mrk, ls = STYLES.get(mk, ("o", "-"))
            main_line, = ax.plot(x, y, marker=mrk, ls=ls, color=c, label=mk, ms=5 if im == 0 else 4, lw=1.4)
            if key == "pos_err_rms_mm":
                yc = np.array([np.nan if r["status"] == "diverged" or r["checks"].get("pos_cmd_err_rms_mm") is None
                               else r["checks"]["pos_cmd_err_rms_mm"] for r in rs], dtype=float)
                ax.plot(x, yc, ls=":", color=c, lw=1.3)
            div = [i for i, r in enumerate(rs) if r["status"] == "diverged"]
            if energy:            # every run's value: diverged runs' channels too
                y = np.array([np.nan if r["metrics"].get(key) is None else r["metrics"][key] for r in rs])
                main_line.set_ydata(y)
                div = []
            lost = [i for i, r in enumerate(rs) if r["status"] == "lost_contact"]
            if lost:
                ax.plot(x[lost], y[lost], "D", mfc="none", mec="k", ms=11, mew=1.5)
            if div:   # one row per master at the top of the panel
                ax.plot(x[div], np.full(len(div), top / 1.8 ** (im + 1)), "X", color=c, ms=10, mec="k")
        if key in BOUNDS:
            ax.axhline(BOUNDS[key], color="0.5", ls="--", lw=1)
        if energy:
            ax.set_yscale("symlog", linthresh=1e-6)
            ax.axhline(0.0, color="0.5", ls="--", lw=1)
            bottom = -top
        else:
            ax.set_yscale("log")
        if loss_x:
            span = max(delays) - min(delays) or 1.0
            ax.set_xlim(min(delays) - 0.05 * span, max(delays) + 0.05 * span)
            ax.set_xticks(delays)
            ax.set_xticklabels([f"{100 * p:g} %" for p in delays], fontsize=8)
            ax.set_xlabel(f"Bernoulli loss on both master links, delay {study['delays_ticks'][0]} ticks each way")
        else:
            ax.set_xscale("symlog", linthresh=max(1, min(pos, default=1)), linscale=0.5)
            ax.set_xlim(-0.6, max(delays + [1]) * 1.4)
            ax.set_xticks(delays)
            ax.set_xticklabels([str(d) for d in delays], fontsize=8, rotation=45 if len(delays) > 8 else 0)
            ax.set_xlabel("delay each way master ↔ slave [ticks = ms at 1 kHz]")
        ax.minorticks_off()
        ax.set_ylim(bottom, top)
        ax.set_title(label, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    handles = [Line2D([], [], color=COLORS.get(mk), marker=STYLES.get(mk, ("o", "-"))[0],
                      ls=STYLES.get(mk, ("o", "-"))[1], label=f"{mk} master" if mk in MASTERS else mk)
               for mk in masters]
    handles += [Line2D([], [], ls=":", color="0.3", label="‖x_s − x_m received‖ (without the lag)"),
                Line2D([], [], ls="none", marker="D", mfc="none", mec="k", ms=9, label="lost contact"),
                Line2D([], [], ls="none", marker="X", color="0.5", mec="k", ms=9,
                       label="diverged (row per master, at the top)"),
                Line2D([], [], ls="--", color="0.5", label="paper-level bound")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    lo = study["loss"]
    if loss_x:
        head = f"loss study: {study['ticks']} ticks per run, channel seed {lo['seed']}"
    else:
        head = f"delay study: {study['ticks']} ticks per run, " + (
            f"Bernoulli loss p = {lo['p']:g} on both master links" if lo["kind"] != "none" else "no loss")
    fig.suptitle(head + " (lock-step reference runs)", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_summary(study: dict) -> None:
    loss_x = study.get("x") == "loss_p"
    print(f"{study.get('study', 'delay')} study ({study['note']})")
    print(f"{'line':15s} {'loss' if loss_x else 'delay':>6s} {'status':13s} {'force rms':>10s} {'pos rms':>9s} "
          f"{'pos/cmd':>8s} {'transp rms':>10s} {'E_ch min':>9s}")
    for r in study["runs"]:
        m, c = r["metrics"], r["checks"]
        f = lambda v: "-" if v is None else f"{v:.3g}"   # noqa: E731
        at = f"{r['loss_p']:6g}" if loss_x else f"{r['delay_ticks']:6d}"
        print(f"{_label(r):15s} {at} {r['status']:13s} {f(m.get('force_err_rms_n')):>10s} "
              f"{f(m.get('pos_err_rms_mm')):>9s} {f(c.get('pos_cmd_err_rms_mm')):>8s} "
              f"{f(m.get('transparency_err_rms_n')):>10s} {f(m.get('channel_energy_min_j')):>9s}")
    unit = " loss" if loss_x else " ticks"
    for mk, s in study["summary"].items():
        print(f"{mk}: within the bounds up to {s['ok_up_to_ticks']}{unit}; each bound first exceeded "
              f"at {s['first_degraded_ticks']}; stops working (lost contact or diverged) from "
              f"{s['stops_working_ticks']}{unit} (lost contact: {s['first_lost_contact_ticks']}, "
              f"diverged: {s['first_diverged_ticks']})")


def arg_getter(args):
    """``g(name, default)``: ``args.name`` unless it is missing or None (a namespace with
    only some of the arguments, as tests and other callers pass)."""
    return lambda k, d=None: getattr(args, k, d) if getattr(args, k, None) is not None else d


def main(args) -> int:
    """``teleop study delay``; ``args`` as from ``add_arguments`` (missing ones take their
    defaults).  Returns the exit status."""
    from common import config
    g = arg_getter(args)
    what = g("what", "delay")
    if what not in ("delay", "loss"):          # transparency: harness.transparency.main
        print(f"teleop study: unknown study {what!r} (delay or loss; transparency: "
              "harness.transparency)", file=sys.stderr)
        return 2
    scenario_path = str(g("scenario", DEFAULT_SCENARIO))
    sc = config.load(scenario_path)
    losses = None
    if what == "loss":
        losses = parse_losses(g("losses", DEFAULT_LOSSES))
        delays = parse_delays(g("delays", LOSS_STUDY_DELAY))
        if g("loss", 0.0):
            raise ValueError("--loss: a loss study sweeps --losses")
    else:
        if g("losses") is not None:
            raise ValueError("--losses: only for teleop study loss")
        delays = parse_delays(g("delays", DEFAULT_DELAYS))
    schemes = parse_schemes(g("schemes")) if g("schemes") is not None else None
    # with --schemes one paper line (the scenario's master) unless --master says otherwise
    masters = parse_masters(g("master", sc.master.kind if schemes else DEFAULT_MASTERS))
    force = g("force", "estimated")
    if force not in ("estimated", "measured"):
        raise ValueError(f"--force: estimated or measured, got {force!r}")
    out = Path(g("out", "runs/delay-study"))
    from .cluster import ClusterError
    try:
        study = study_delay(sc, delays, masters, out, loss=float(g("loss", 0.0)), seed=int(g("seed", 1)),
                            ticks=g("ticks"), jobs=int(g("jobs", default_jobs(g("mode", "reference")))),
                            progress=not g("quiet", False),
                            keep_records=bool(g("keep_records", False)), scenario_path=scenario_path,
                            schemes=schemes, force=force, losses=losses, mode=g("mode", "reference"),
                            cluster=g("cluster"))
    except ClusterError as e:              # no Dask, a silent scheduler, cells that failed there
        print(f"teleop study: error: {e}", file=sys.stderr)
        return 2
    _print_summary(study)
    print(f"wrote {out / 'study.json'} and {out / figure_name(study)} ({study['wall_time_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(prog="python -m harness.study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    sys.exit(main(ap.parse_args()))
