"""``teleop study transparency``: transparency over frequency (Lawrence 1993) from runs with
a small excitation.

Each line (a scheme, or the paper's scheme with the scenario's master) at each delay runs
the scenario with the operator still (``human.path`` held at its start) and the desired
force a multisine around its base (``[human.force] kind = "multisine"``: integer multiples
of ``f_min_hz`` up to ``f_max_hz``, amplitude ``--amplitude`` N in all, from ``start_s``).
The record of the reference run gives, at each excited frequency f_i, from the DFT of whole
periods of the excitation (no leakage, no window: the first period after ``start_s`` is
skipped as the transient), along the contact normal n (the plant's true normal, averaged
over the window):

* the impedance transmitted to the operator  Z_t = Lambda_v / (j w X_m)  (lambda_v: the
  force the operator feels; x_m: the master tip's displacement into the surface, along -n);
* the environment's impedance                Z_e = Lambda_s / (j w X_s)  (lambda_s, and the
  slave tip into the surface); the built-in plant's rigid constraint has none (its tip
  does not move along n: Z_e = infinity), so there Z_e is ``null`` and the environment
  ``rigid``; on MuJoCo's soft contact it is measured;
* the force transmission                     G_f = Lambda_v / Lambda_s  (ideal: 1).

Perfect transparency is Z_t = Z_e (Lawrence): against a rigid wall Z_t should be as large as
possible; the figure shows |Z_t| (and |Z_e| where it exists), its phase and |G_f|.  Each
frequency also gets ``snr_db``: the excited bin of x_m,n over the median of the bins between
excited ones (below ~10 dB the point is noise).  Scalars per run: the transmitted
stiffness at the lowest frequency |Z_t| w_1, and where Z_e exists the rms over frequency of
20 log10 |Z_t / Z_e| (``transparency_db_rms``).

Writes ``transparency.json`` (``rows``: one per run) and ``transparency.png`` in ``--out``.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from common.config import DEFAULT_SCENARIO

DEFAULT_DELAYS = "0,5,20"
DEFAULT_AMPLITUDE_N = 2.0
RIGID_M = 1e-9          # below this amplitude of x_s at every frequency the surface is rigid


def excited(base, line: tuple[str, str | None], delay: int, force: str, amplitude: float,
            f_min: float, f_max: float, n_freqs: int, start_s: float):
    """The study's scenario of one run: the line's scheme at ``delay`` each way, the operator
    still at the path's start, the desired force a multisine around its base."""
    import msgspec

    from common import config

    from .study import scenario_for
    scheme, master = line
    sc = scenario_for(base, master or base.master.kind, delay, 0.0, 1, scheme, force)
    h = sc.human
    path = msgspec.structs.replace(h.path, end_m=list(h.path.start_m))
    f = config.Force(kind="multisine", base_n=h.force.base_n, amplitude_n=amplitude, f_min_hz=f_min,
                     f_max_hz=f_max, n_freqs=n_freqs, start_s=start_s)
    human = msgspec.structs.replace(h, path=path, force=f)
    name = sc.run.name.replace(f"-d{delay}", f"-transparency-d{delay}")
    return config.replace(sc, human=human, run=msgspec.structs.replace(sc.run, name=name))


def frequency_response(a: dict, period_s: float, fcfg, rigid_env: bool = False) -> dict:
    """Z_t, Z_e, G_f and the SNR at the excited frequencies of one record (``{column:
    array}``, as ``harness.report.load_run`` gives it); see the module's doc."""
    import numpy as np

    from common.trajectory import multisine_plan
    freqs, _ = multisine_plan(fcfg)
    per = int(round(1.0 / (fcfg.f_min_hz * period_s)))          # ticks of one excitation period
    if abs(per * fcfg.f_min_hz * period_s - 1.0) > 1e-9:
        raise ValueError(f"human.force.f_min_hz: 1 / f_min_hz = {1.0 / fcfg.f_min_hz:g} s is not a whole "
                         f"number of ticks of {period_s:g} s")
    t = np.asarray(a["t_s"])
    i0 = int(np.searchsorted(t, fcfg.start_s - 1e-12)) + per    # skip the first period (transient)
    P = (len(t) - i0) // per
    if P < 1:
        raise ValueError(f"the run is too short: it needs more than {fcfg.start_s + 2 / fcfg.f_min_hz:g} s "
                         f"(start_s + two periods of 1 / f_min_hz)")
    sl = slice(i0, i0 + P * per)
    n = np.array([np.mean(a["n_true_0"][sl]), np.mean(a["n_true_1"][sl])]
                 + ([np.mean(a["n_true_2"][sl])] if "n_true_2" in a else []))
    n /= np.linalg.norm(n)
    dim = len(n)

    def into(prefix):           # the tip's displacement into the surface (-n)
        x = np.stack([np.asarray(a[f"{prefix}_{i}"][sl]) for i in range(dim)], axis=1)
        return -((x - x.mean(axis=0)) @ n)

    M = P * per
    bins = np.array([int(round(f / fcfg.f_min_hz)) * P for f in freqs])
    spec = lambda x: np.fft.rfft(np.asarray(x) - np.mean(x))    # noqa: E731
    Xm, Xs = spec(into("x_m_m")), spec(into("x_s_m"))
    Lv, Ls = spec(a["lambda_v_n"][sl]), spec(a["lambda_s_n"][sl])
    jw = 2j * np.pi * np.asarray(freqs)
    with np.errstate(all="ignore"):
        Zt = Lv[bins] / (jw * Xm[bins])
        Ze = Ls[bins] / (jw * Xs[bins])
        Gf = Lv[bins] / Ls[bins]
    rigid = rigid_env or bool(np.all(2.0 * np.abs(Xs[bins]) / M < RIGID_M))
    # noise floor: the bins between excited ones (not harmonics of the excitation period)
    mask = np.zeros(len(Xm), dtype=bool)
    mask[1:] = True
    mask[bins] = False
    mask[::P] = False
    floor = np.abs(Xm)
    snr = []
    for b in bins:
        lo, hi = max(1, b - 3 * P), min(len(Xm), b + 3 * P + 1)
        ref = np.median(floor[lo:hi][mask[lo:hi]]) if mask[lo:hi].any() else float("nan")
        snr.append(float(20 * np.log10(floor[b] / ref)) if ref > 0 else float("inf"))
    fin = lambda v: [float(x) if math.isfinite(x) else None for x in v]    # noqa: E731
    out = {
        "freqs_hz": [float(f) for f in freqs], "periods": int(P), "normal": [float(v) for v in n],
        "environment": "rigid" if rigid else "compliant",
        "zt_mag_ns_m": fin(np.abs(Zt)), "zt_phase_deg": fin(np.degrees(np.angle(Zt))),
        "ze_mag_ns_m": None if rigid else fin(np.abs(Ze)),
        "ze_phase_deg": None if rigid else fin(np.degrees(np.angle(Ze))),
        "gf_mag": fin(np.abs(Gf)), "gf_phase_deg": fin(np.degrees(np.angle(Gf))),
        "snr_db": snr,
        "stiffness_t_n_m": float(np.abs(Zt[0]) * 2 * np.pi * freqs[0]) if np.isfinite(Zt[0]) else None,
        "transparency_db_rms": None,
    }
    if not rigid:
        r = np.abs(Zt / Ze)
        ok = np.isfinite(r) & (r > 0)
        out["transparency_db_rms"] = float(np.sqrt(np.mean((20 * np.log10(r[ok])) ** 2))) if ok.any() else None
    return out


def study(sc, lines: list[tuple[str, str | None]], delays: list[int], out, force: str = "estimated",
          amplitude: float = DEFAULT_AMPLITUDE_N, f_min: float = 0.5, f_max: float = 50.0,
          n_freqs: int = 12, start_s: float = 2.0, ticks: int | None = None, jobs: int = 1,
          progress: bool = True, keep_records: bool = False, scenario_path: str | None = None) -> dict:
    """Run every (line, delay), analyse each record, write transparency.json and .png."""
    from common import config

    from .report import load_run
    from .cellrun import run_many
    if ticks is not None:
        sc = config.with_ticks(sc, ticks)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for line in lines:
        for d in delays:
            s = excited(sc, line, d, force, amplitude, f_min, f_max, n_freqs, start_s)
            label = line[0] if line[0] != "paper" else f"paper-{line[1] or sc.master.kind}"
            if line[0] != "paper" and force == "measured":
                label += "-measured"
            cells.append((label, d, s, out / "runs" / f"{label}_d{d:05d}"))
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(cells), unit="run", desc="teleop study transparency", file=sys.stderr)
    res: dict[int, dict] = {}

    def done(i, r):
        res[i] = r
        if bar is not None:
            bar.update(1)

    run_many([(config.to_dict(c[2]), str(c[3])) for c in cells], jobs, done, keep_records=True)
    if bar is not None:
        bar.close()
    rows = []
    for i, (label, d, s, rdir) in enumerate(cells):
        r = res[i]
        row = {"label": label, "scheme": s.scheme.kind, "delay_ticks": d, "status": r["status"],
               "reason": r["reason"], "run_dir": str(rdir.relative_to(out))}
        if r["status"] != "diverged":
            try:
                a, _, _ = load_run(rdir)
                row.update(frequency_response(a, s.run.period_s, s.human.force,
                                              rigid_env=s.plant.engine == "builtin"))
            except (ValueError, KeyError, OSError) as e:
                row["error"] = str(e)
        if not keep_records:
            for p in rdir.glob("record*.arrows"):
                p.unlink()
        rows.append(row)
    doc = {"study": "transparency", "mode": "reference", "scenario": scenario_path, "ticks": sc.run.ticks,
           "period_s": sc.run.period_s, "force": force,
           "excitation": {"kind": "multisine", "amplitude_n": amplitude, "f_min_hz": f_min, "f_max_hz": f_max,
                          "n_freqs": n_freqs, "start_s": start_s},
           "rows": rows, "wall_time_s": time.perf_counter() - t0}
    (out / "transparency.json").write_text(json.dumps(doc, indent=1))
    plot(doc, out / "transparency.png")
    return doc


def plot(doc: dict, path) -> None:
    """|Z_t| (solid) and |Z_e| (dashed, where the environment moves), the phase of Z_t and
    |G_f| against frequency, one line per run that did not diverge."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.0), constrained_layout=True)
    cmap = plt.get_cmap("tab10")
    shown = [r for r in doc["rows"] if r.get("freqs_hz")]
    for i, r in enumerate(shown):
        c = cmap(i % 10)
        lab = f"{r['label']} d = {r['delay_ticks']}"
        f = r["freqs_hz"]
        nan = lambda v: [float("nan") if x is None else x for x in v]     # noqa: E731
        axes[0].loglog(f, nan(r["zt_mag_ns_m"]), "o-", color=c, ms=3, label=lab)
        if r.get("ze_mag_ns_m"):
            axes[0].loglog(f, nan(r["ze_mag_ns_m"]), "--", color=c, lw=1)
        axes[1].semilogx(f, nan(r["zt_phase_deg"]), "o-", color=c, ms=3)
        axes[2].loglog(f, nan(r["gf_mag"]), "o-", color=c, ms=3)
    axes[0].set_title("|Z_t| = |Λ_v / (jω X_m)| [N s/m]" + ("  (dashed: |Z_e|)" if any(
        r.get("ze_mag_ns_m") for r in shown) else "  (environment rigid: Z_e = ∞)"), fontsize=10)
    axes[1].set_title("phase of Z_t [deg] (a spring: −90°, a damper: 0°)", fontsize=10)
    axes[1].set_ylim(-185, 185)
    axes[1].set_yticks([-180, -90, 0, 90, 180])
    axes[2].set_title("|G_f| = |Λ_v / Λ_s| (force transmission, ideal 1)", fontsize=10)
    axes[2].axhline(1.0, color="0.5", ls="--", lw=1)
    for ax in axes:
        ax.set_xlabel("frequency [Hz]")
        ax.grid(True, which="both", alpha=0.3)
    diverged = [f"{r['label']} d = {r['delay_ticks']}" for r in doc["rows"] if not r.get("freqs_hz")]
    if shown:
        fig.legend(loc="outside lower center", ncol=min(6, len(shown)), fontsize=8, frameon=False)
    e = doc["excitation"]
    fig.suptitle(f"transparency (Lawrence 1993): multisine of {e['amplitude_n']:g} N on λ_sd, "
                 f"{e['f_min_hz']:g}–{e['f_max_hz']:g} Hz, force fed back: {doc['force']}"
                 + (f"\ndiverged (not shown): {', '.join(diverged)}" if diverged else ""), fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args) -> int:
    """``teleop study transparency``; ``args`` as from ``harness.study.add_arguments``
    (missing ones take their defaults)."""
    from common import config

    from .cellrun import default_jobs
    from .study import arg_getter
    g = arg_getter(args)

    from .study import parse_delays, parse_masters, parse_schemes
    scenario_path = str(g("scenario", DEFAULT_SCENARIO))
    sc = config.load(scenario_path)
    schemes = parse_schemes(g("schemes", "paper"))
    masters = parse_masters(g("master", sc.master.kind))
    lines = [(s, m) for s in schemes for m in (masters if s == "paper" else [None])]
    delays = parse_delays(g("delays", DEFAULT_DELAYS))
    amplitude = float(g("amplitude", DEFAULT_AMPLITUDE_N))
    f_min, f_max = float(g("f_min", 0.5)), float(g("f_max", 50.0))
    n_freqs, start_s = int(g("n_freqs", 12)), 2.0
    # the excitation's keys are validated by the scenario's own checks, naming the key
    config.Force(kind="multisine", base_n=sc.human.force.base_n, amplitude_n=amplitude, f_min_hz=f_min,
                 f_max_hz=f_max, n_freqs=n_freqs, start_s=start_s)
    if abs(round(1.0 / (f_min * sc.run.period_s)) * f_min * sc.run.period_s - 1.0) > 1e-9:
        raise ValueError(f"--f-min: 1 / f_min = {1.0 / f_min:g} s must be a whole number of ticks")
    out = Path(g("out", "runs/transparency"))
    doc = study(sc, lines, delays, out, force=g("force", "estimated"), amplitude=amplitude, f_min=f_min,
                f_max=f_max, n_freqs=n_freqs, start_s=start_s, ticks=g("ticks"),
                jobs=int(g("jobs", default_jobs())),
                progress=not g("quiet", False), keep_records=bool(g("keep_records", False)),
                scenario_path=scenario_path)
    print(f"{'line':22s} {'delay':>5s} {'status':12s} {'environment':11s} {'k_t(f1) [N/m]':>14s} "
          f"{'|G_f| f1..fN':>16s} {'dB rms Zt/Ze':>12s}")
    for r in doc["rows"]:
        fm = lambda v: "-" if v is None else f"{v:.3g}"     # noqa: E731
        gf = r.get("gf_mag") or []
        gfs = f"{fm(gf[0])}..{fm(gf[-1])}" if gf else "-"
        print(f"{r['label']:22s} {r['delay_ticks']:5d} {r['status']:12s} {r.get('environment', '-'):11s} "
              f"{fm(r.get('stiffness_t_n_m')):>14s} {gfs:>16s} {fm(r.get('transparency_db_rms')):>12s}")
    print(f"wrote {out / 'transparency.json'} and {out / 'transparency.png'} ({doc['wall_time_s']:.1f} s)")
    return 0
