"""One cell of a study or a sweep: one run of a scenario and what is judged of it.

``run_one`` runs a scenario in one of three ``MODES``: the in-process reference run
(``harness.sim.run_reference``), or the three processes in lock-step (equal to it bit for bit)
or at 1 kHz (``teleop start``); then it reads the run's metrics (``harness.report``), checks
its record (finite states, contact, the slave's protective stop) and ``classify`` gives it a
status: ``diverged``, ``lost_contact``, ``degraded`` (an error above the paper-level
``BOUNDS``) or ``ok`` (harness/study.py describes them).  ``run_many`` runs a list of cells
in worker processes or in this one.  ``teleop study`` (harness/study.py) and ``teleop sweep``
(harness/sweep.py, on a Dask cluster through harness/cluster.py) are built on these.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

# Paper-level bounds (README: the figures the paper's Section 4 reaches) -> "degraded".
BOUNDS = {"pos_err_rms_mm": 0.1, "force_err_rms_n": 0.5, "transparency_err_rms_n": 0.5}
FORCE_BLOWUP_N = 100.0          # force error above this: diverged (lambda_sd <= 60 N)
FINITE_COLUMNS = ("x_m_m_0", "x_m_m_1", "lambda_v_n", "x_s_m_0", "x_s_m_1", "lambda_s_n",
                  "lambda_hat_n", "q_m_rad_0", "q_m_rad_1")
REFERENCE_NOTE = ("in-process reference runs (harness.sim.run_reference): equal bit for bit to "
                  "the lock-step three-process run of the same scenario")
MODES = ("reference", "lockstep", "realtime")
MODE_NOTES = {"reference": REFERENCE_NOTE,
              "lockstep": "three processes in lock-step (teleop start --mode lockstep): equal bit for "
                          "bit to the reference runs",
              "realtime": "three processes at 1 kHz (teleop start), one run at a time: each row "
                          "carries the run's verdict and its timing; its errors include the host's"}
# --mode realtime: the timing columns each row gains (timing_quality)
TIMING_KEYS = ("verdict", "lowest_fresh_input_rate", "lowest_fresh_link", "overruns_max",
               "missed_cycles_max", "host_stalls")



def _first(mask):
    import numpy as np
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def _record_checks(run_dir: Path, settle_s: float = 1.0) -> dict:
    import numpy as np

    from .report import load_run
    a, _, _ = load_run(run_dir)
    t = a["t_s"]
    ok = np.ones(len(t), dtype=bool)
    for c in FINITE_COLUMNS:
        if c in a:
            ok &= np.isfinite(a[c])
    m = t >= settle_s - 1e-12
    with np.errstate(all="ignore"):
        cmd = np.hypot(a["x_s_m_0"] - a["x_m_cmd_m_0"], a["x_s_m_1"] - a["x_m_cmd_m_1"]) * 1e3
        phi_v = np.abs(a["phi_v_m"]) * 1e3
        lam_v = np.abs(a["lambda_v_n"])
        out = {
            "finite": bool(ok.all()),
            "first_nonfinite_tick": _first(~ok),
            "first_contact_lost_tick": _first(a["contact"] < 0.5),
            "protective_stop": bool(np.any(a["slave_protective_stop"] > 0.5)),
            "first_protective_stop_tick": _first(a["slave_protective_stop"] > 0.5),
            "pos_cmd_err_rms_mm": float(np.sqrt(np.mean(cmd[m] ** 2))) if m.any() else None,
            "phi_v_max_mm": float(np.max(phi_v[m])) if m.any() else None,
            "lambda_v_max_n": float(np.max(lam_v)) if len(t) else None,
        }
    for k, v in list(out.items()):
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
    return out


def classify(metrics: dict | None, checks: dict | None, error: str | None) -> tuple[str, str]:
    """(status, reason) of one run (module docstring)."""
    if error is not None:
        return "diverged", f"the run raised: {error}"
    lost = checks.get("first_contact_lost_tick")
    first = f" (contact lost from tick {lost})" if lost is not None else ""
    if not checks["finite"]:
        return "diverged", f"non-finite state from tick {checks['first_nonfinite_tick']}{first}"
    if checks["protective_stop"]:
        return "diverged", f"slave protective stop at tick {checks['first_protective_stop_tick']}{first}"
    fmax = metrics.get("force_err_max_n")
    if fmax is None or fmax > FORCE_BLOWUP_N:
        return "diverged", f"force error blow-up (max {fmax} N > {FORCE_BLOWUP_N:g} N){first}"
    if metrics.get("contact_lost_ticks", 0) > 0:
        return "lost_contact", (f"{metrics['contact_lost_ticks']} ticks off the surface, first at "
                                f"tick {checks['first_contact_lost_tick']}")
    over = [f"{k} = {metrics[k]:.3g} > {b:g}" for k, b in BOUNDS.items()
            if metrics.get(k) is None or metrics[k] > b]
    if over:
        return "degraded", "; ".join(over)
    return "ok", "all errors within the paper-level bounds"


KEEP = ("pos_err_rms_mm", "pos_err_max_mm", "force_err_rms_n", "force_err_max_n",
        "force_est_err_rms_n", "transparency_err_rms_n", "grad_angle_err_max_after_settle_deg",
        "contact_force_min_n", "contact_lost_ticks", "ticks", "channel_energy_min_j",
        "channel_energy_final_j")


LOCKSTEP_TIMEOUT_S = 1800.0    # one lock-step cell (three processes) at most


def _run_processes(sc, d: Path, mode: str = "lockstep") -> str | None:
    """The three processes (``teleop start --mode lockstep|realtime``, their own run id) on
    ``sc`` into ``d``; None, or why the run did not complete (its verdict aside: a run that
    ends ``degraded`` or in a safety stop has its metrics like any other)."""
    import subprocess

    from common import config
    d.mkdir(parents=True, exist_ok=True)
    scen = d.parent / "scenario_in.json"
    scen.write_text(json.dumps(config.to_dict(sc)))
    cmd = [sys.executable, "-m", "harness.cli", "start", "--mode", mode, "--scenario", str(scen),
           "--out", str(d), "--no-figures", "--no-rerun"]
    root = Path(__file__).resolve().parent.parent
    # real time lasts the run's own duration; lock-step as long as the machine needs
    bound = LOCKSTEP_TIMEOUT_S if mode == "lockstep" else 120.0 + 3.0 * sc.run.ticks * sc.run.period_s
    try:
        r = subprocess.run(cmd, cwd=str(root), capture_output=True, text=True, stdin=subprocess.DEVNULL,
                           timeout=bound, start_new_session=True)
    except subprocess.TimeoutExpired:
        return f"the {mode} run did not end within {bound:g} s"
    if not (d / "metrics.json").exists():
        tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
        return f"teleop start --mode {mode} exited {r.returncode}: " + " | ".join(tail)
    return None


def timing_quality(d: Path) -> dict:
    """A real-time run's timing, from its ``meta_<process>.json``: the lowest fresh-input rate
    over every link (and which), the most overruns and missed cycles of any process, the host
    stalls (counted once, by the plant that decides them)."""
    from .verdict import read_metas
    lowest, link, overruns, missed, stalls = None, None, 0, 0, 0
    for p, meta in read_metas(d).items():
        t = meta.get("timing") or {}
        overruns = max(overruns, int(t.get("overruns") or 0))
        missed = max(missed, int(t.get("missed_cycles") or 0))
        if p == "plant":
            stalls = int(t.get("host_stalls") or 0)
        for l, inp in (t.get("inputs") or {}).items():
            r = inp.get("fresh_input_rate")
            if r is not None and (lowest is None or r < lowest):
                lowest, link = float(r), l
    return {"lowest_fresh_input_rate": lowest, "lowest_fresh_link": link, "overruns_max": overruns,
            "missed_cycles_max": missed, "host_stalls": stalls}


def run_one(sc_dict: dict, run_dir: str, keep_record: bool = False, mode: str = "reference") -> dict:
    """One run of the study (picklable arguments: runs in a worker process too): the
    in-process reference run, or with ``mode = "lockstep"`` the three processes in lock-step
    (equal to it bit for bit; slower: it checks the multi-process path), or with ``mode =
    "realtime"`` the three processes at 1 kHz (the result adds the run's verdict and its
    ``timing_quality``)."""
    import msgspec

    from common import config
    from . import report, sim
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: one of {', '.join(MODES)}")
    sc = msgspec.convert(sc_dict, type=config.Scenario)
    d = Path(run_dir)
    if d.exists():
        shutil.rmtree(d)
    t0 = time.perf_counter()
    metrics = checks = error = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # NaN/overflow in diverged runs
        try:
            if mode != "reference":
                error = _run_processes(sc, d, mode)
            else:
                sim.run_reference(sc, d, progress=False)
        except Exception as e:                                # divergence can raise anywhere
            error = f"{type(e).__name__}: {e}"
        try:
            m = report.report(d, figs=False)
            metrics = {k: m.get(k) for k in KEEP}
            metrics["verdict"] = m.get("verdict")
            if mode == "realtime":
                metrics.update(timing_quality(d))
            checks = _record_checks(d)
        except Exception as e:
            error = error or f"{type(e).__name__}: {e}"
    status, reason = classify(metrics, checks, error)
    if not keep_record:
        for p in list(d.glob("record*.arrows")) + list(d.glob("timing_*.arrows")):
            p.unlink()
    return {"status": status, "reason": reason, "metrics": metrics or {}, "checks": checks or {},
            "wall_time_s": time.perf_counter() - t0, "mode": mode}


def add_run_options(p, unit: str, scope: str = "") -> None:
    """``--jobs``, ``--cluster`` and ``--mode`` of ``teleop sweep`` and ``teleop study``:
    ``unit`` names what runs ("cells", "runs"); ``scope`` prefixes the help of the two that
    only some subcommands take (e.g. "study delay/loss: ")."""
    p.add_argument("--jobs", type=int, default=None,
                   help=f"{unit} in parallel (local processes; default: one per CPU, 1 with --mode realtime)")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help=f"{scope}run the {unit} on the Dask scheduler at ADDRESS (tcp://HOST:PORT) "
                        "instead of local processes (--jobs is then unused)")
    p.add_argument("--mode", choices=MODES, default="reference",
                   help=f"{scope}each of the {unit}: the in-process reference run (default), the three "
                        "processes in lock-step, or the three processes in real time (one at a time; "
                        "the table gains the verdict and the timing)")


def default_jobs(mode: str = "reference") -> int:
    """``--jobs`` when it is not given: one worker process per CPU this process may use, but
    one in real time (runs side by side would share the CPUs and measure each other)."""
    if mode == "realtime":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):            # not Linux
        return max(1, os.cpu_count() or 1)


def run_many(cells: list[tuple[dict, str]], jobs: int, done, keep_records: bool = False,
             mode: str = "reference") -> None:
    """``run_one`` of each (scenario dict, run dir), in ``jobs`` worker processes (spawned)
    or in this one; ``done(i, result)`` as each finishes (in completion order)."""
    if jobs > 1 and len(cells) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(run_one, c[0], c[1], keep_records, mode): i for i, c in enumerate(cells)}
            for fu in as_completed(futs):
                done(futs[fu], fu.result())
    else:
        for i, c in enumerate(cells):
            done(i, run_one(c[0], c[1], keep_records, mode))
