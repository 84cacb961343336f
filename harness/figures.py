"""PNG figures of a run, after the paper's Figures 2-9 (matplotlib, no display needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import grad_angle_deg  # noqa: E402

STYLE = {"desired": dict(color="k", ls="--", lw=1.2), "master": dict(color="tab:blue", lw=1.2),
         "slave": dict(color="tab:red", ls="-.", lw=1.2)}


_EVENTS: list = []          # events of the run being drawn (make_all), marked on time axes
_EVENT_COLOR = {"brake": "tab:red", "protective_stop": "tab:red", "freeze": "tab:purple",
                "state_lost": "tab:orange", "hold": "tab:orange", "feedback_lost": "tab:orange",
                "host_stall": "tab:gray", "missed_cycles": "tab:gray", "peer_gone": "k", "fault": "k"}


def _mark_events(fig):
    """A vertical line at each event (not their ends) on every time axis, labelled once."""
    if not _EVENTS:
        return
    evs = [e for e in _EVENTS if not e["kind"].endswith("_end")][:50]
    for ax in fig.axes:
        if ax.get_xlabel() != "t [s]" and not any(
                a.get_xlabel() == "t [s]" for a in ax.get_shared_x_axes().get_siblings(ax)):
            continue
        seen = set()
        for e in evs:
            k = e["kind"]
            ax.axvline(e["t_s"], color=_EVENT_COLOR.get(k, "tab:gray"), lw=0.8, ls=":", alpha=0.9,
                       label=(f"event: {k}" if k not in seen else None))
            seen.add(k)
        if ax.get_legend() is not None:
            ax.legend(fontsize=7)


def _save(fig, path):
    _mark_events(fig)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_all(a: dict, out_dir: str | Path, surface=None, title: str = "", events=None) -> list[Path]:
    """The paper's figures; ``events`` (harness.verdict) are marked on the time axes."""
    global _EVENTS
    _EVENTS = list(events or [])
    try:
        return _make_all(a, out_dir, surface, title)
    finally:
        _EVENTS = []


def _make_all(a: dict, out_dir: str | Path, surface=None, title: str = "") -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = a["t_s"]
    paths = []

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, lab in enumerate("xy"):
        ax[i].plot(t, a[f"x_d_m_{i}"], label="desired", **STYLE["desired"])
        ax[i].plot(t, a[f"x_m_m_{i}"], label="master", **STYLE["master"])
        ax[i].plot(t, a[f"x_s_m_{i}"], label="slave", **STYLE["slave"])
        ax[i].set_ylabel(f"{lab} [m]")
        ax[i].grid(alpha=0.3)
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_title(f"Position tracking in Cartesian coordinates {title}".strip())
    ax[1].set_xlabel("t [s]")
    paths.append(out / "fig2_position.png")
    _save(fig, paths[-1])

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, (a["x_s_m_0"] - a["x_m_m_0"]) * 1e3, label="x_s - x_m")
    ax.plot(t, (a["x_s_m_1"] - a["x_m_m_1"]) * 1e3, label="y_s - y_m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [mm]")
    ax.set_title("Position tracking error")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    paths.append(out / "fig3_position_error.png")
    _save(fig, paths[-1])

    fig, ax = plt.subplots(figsize=(5.5, 5))
    if surface is not None:
        th = np.linspace(0, 2 * np.pi, 721)
        if hasattr(surface, "r") and hasattr(surface, "h"):
            ax.fill(surface.h + surface.r * np.cos(th), surface.k + surface.r * np.sin(th),
                    color="0.85", label="surface (unknown to the slave)")
    ax.plot(a["x_d_m_0"], a["x_d_m_1"], label="desired", **STYLE["desired"])
    ax.plot(a["x_m_m_0"], a["x_m_m_1"], label="master", **STYLE["master"])
    ax.plot(a["x_s_m_0"], a["x_s_m_1"], label="slave", **STYLE["slave"])
    xs = np.concatenate([a["x_s_m_0"], a["x_d_m_0"]])
    ys = np.concatenate([a["x_s_m_1"], a["x_d_m_1"]])
    pad = 0.02
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Position tracking in the xy plane")
    ax.legend(fontsize=8, loc="lower center")
    ax.grid(alpha=0.3)
    paths.append(out / "fig4_xy.png")
    _save(fig, paths[-1])

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, a["lambda_sd_n"], label="desired $\\lambda_{sd}$", **STYLE["desired"])
    ax.plot(t, a["lambda_s_n"], label="real $\\lambda_s$", color="tab:red", lw=1.2)
    ax.plot(t, a["lambda_hat_n"], label="estimated $\\hat\\lambda_s$", color="tab:green", lw=1.0)
    ax.plot(t, a["lambda_v_n"], label="virtual $\\lambda_v$", color="tab:blue", ls=":", lw=1.4)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force [N]")
    ax.set_title("Force tracking and estimation")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    paths.append(out / "fig5_force.png")
    _save(fig, paths[-1])

    for name, y, ttl in (("fig6_force_error.png", a["lambda_s_n"] - a["lambda_sd_n"],
                          "Force tracking error $\\lambda_s - \\lambda_{sd}$"),
                         ("fig7_force_estimation_error.png", a["lambda_hat_n"] - a["lambda_s_n"],
                          "Force estimation error $\\hat\\lambda_s - \\lambda_s$")):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(t, y, lw=1.0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("[N]")
        ax.set_title(ttl)
        ax.grid(alpha=0.3)
        if len(t) and t[-1] > 1.0:
            m = t >= 1.0
            lim = max(1e-3, float(np.max(np.abs(y[m]))) * 1.3)
            ax.set_ylim(-lim, lim)
            ax.text(0.01, 0.95, "y range set by t >= 1 s", transform=ax.transAxes, fontsize=7, va="top")
        paths.append(out / name)
        _save(fig, paths[-1])

    for name, tmax, ttl in (("fig8_gradient.png", None, "Estimation of the surface gradient"),
                            ("fig9_gradient_zoom.png", 1.0, "Surface gradient, first second")):
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        m = slice(None) if tmax is None else t <= tmax
        for i in range(2):
            ax[i].plot(t[m], a[f"n_true_{i}"][m], label="true $J_{\\varphi xs}$", **STYLE["desired"])
            ax[i].plot(t[m], a[f"jhat_{i}"][m], label="estimate $\\hat J_{\\varphi xs}$", color="tab:red")
            ax[i].set_ylabel(f"component {i + 1}")
            ax[i].grid(alpha=0.3)
        ax[0].legend(fontsize=8)
        ax[0].set_title(ttl)
        ax[1].set_xlabel("t [s]")
        paths.append(out / name)
        _save(fig, paths[-1])

    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.semilogy(t, np.maximum(grad_angle_deg(a), 1e-6))
    ax.axhline(2.0, color="k", ls=":", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("angle [deg]")
    ax.set_title("Angle between estimated and true surface normal")
    ax.grid(alpha=0.3, which="both")
    paths.append(out / "fig_gradient_angle.png")
    _save(fig, paths[-1])
    return paths


def timing_figure(timing: dict, out_path: str | Path, mode: str = "") -> Path:
    """Wake-up lateness and compute time per process (histograms, log counts), the age of
    each input in ticks, and where a tick's time went (the tick account: the mean, and the
    p99 of each part stacked, of the tick thread's own CPU, queued and unaccounted time;
    docs/realtime.md).  ``timing``
    maps process -> {column: array}."""
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))
    for name, a in timing.items():
        if mode == "realtime" and len(a.get("lateness_us", [])):
            v = np.maximum(a["lateness_us"], 0.1)
            ax[0].hist(v, bins=np.logspace(-1, 5, 80), histtype="step", label=name)
        if len(a.get("compute_us", [])):
            ax[1].hist(np.maximum(a["compute_us"], 0.1), bins=np.logspace(0, 5, 80), histtype="step", label=name)
        for c in a:
            if c.startswith("age_ticks_"):
                vals, counts = np.unique(a[c].astype(int), return_counts=True)
                ax[2].plot(vals, counts, "o-", ms=3, label=f"{name}: {c[10:]}")
    ax[0].set_title("wake-up lateness" + ("" if mode == "realtime" else " (real-time mode only)"))
    ax[0].set_xscale("log")
    ax[0].set_xlabel("us")
    ax[1].set_title("compute time per tick")
    ax[1].set_xscale("log")
    ax[1].set_xlabel("us")
    ax[2].set_title("input age (0 = the schedule's message)")
    ax[2].set_xlabel("ticks")
    parts = (("cpu_us", "own CPU", "tab:blue"), ("queued_us", "queued", "tab:orange"),
             ("unaccounted_us", "unaccounted (host)", "tab:gray"))
    names = [n for n, a in timing.items() if all(len(a.get(c, [])) for c, _, _ in parts)]
    for row, stat in enumerate(("mean", "p99")):
        left = np.zeros(len(names))
        for c, label, color in parts:
            v = np.array([float(np.mean(timing[n][c])) if stat == "mean" else
                          float(np.percentile(timing[n][c], 99)) for n in names])
            ax[3].barh([f"{n} {'mean' if stat == 'mean' else 'p99 of each'}" for n in names], v, left=left, color=color,
                       label=label if row == 0 else None, alpha=1.0 if stat == "mean" else 0.55)
            left = left + v
    ax[3].set_title("where a tick's time went")
    ax[3].set_xlabel("us")
    for x in ax[:3]:
        x.set_yscale("log")
        x.grid(alpha=0.3, which="both")
        if x.get_legend_handles_labels()[0]:        # (lock-step: no lateness histogram)
            x.legend(fontsize=7)
    ax[3].grid(alpha=0.3, axis="x")
    if names:
        ax[3].legend(fontsize=7)
    else:
        ax[3].text(0.5, 0.5, "no tick account in this record", ha="center", va="center",
                   transform=ax[3].transAxes)
    out_path = Path(out_path)
    _save(fig, out_path)
    return out_path


def plants_figure(builtin: dict, mujoco: dict, out_path: str | Path) -> Path:
    """docs/plants.md's figure: the same scenario on the built-in (rigid) and the MuJoCo
    (soft) plant -- contact forces, their differences, and MuJoCo's penetration against its
    force (the contact's compliance).  ``builtin``/``mujoco``: record arrays of the two runs."""
    t = builtin["t_s"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    ax[0, 0].plot(t, builtin["lambda_sd_n"], label="lambda_sd", **STYLE["desired"])
    ax[0, 0].plot(t, builtin["lambda_s_n"], color="tab:red", lw=1.2, label="lambda_s built-in")
    ax[0, 0].plot(t, mujoco["lambda_s_n"], color="tab:green", lw=1.0, ls="--", label="lambda_s MuJoCo")
    ax[0, 0].set(xlabel="t [s]", ylabel="force [N]", title="Contact force")
    ax[0, 0].legend(fontsize=8)
    ax[0, 1].plot(t, mujoco["lambda_s_n"] - builtin["lambda_s_n"], lw=1.0, label="lambda_s")
    ax[0, 1].plot(t, mujoco["lambda_hat_n"] - builtin["lambda_hat_n"], lw=1.0, label="lambda_hat (observer)")
    ax[0, 1].set(xlabel="t [s]", ylabel="MuJoCo - built-in [N]", title="Difference between the plants",
                 ylim=(-0.05, 0.05))
    ax[0, 1].legend(fontsize=8)
    m = t >= 1.0
    ax[1, 0].plot(t, mujoco["lambda_hat_n"] - mujoco["lambda_s_n"], color="tab:green", lw=1.0, label="MuJoCo")
    ax[1, 0].plot(t, builtin["lambda_hat_n"] - builtin["lambda_s_n"], color="tab:red", lw=1.0, ls="--",
                  label="built-in")
    ax[1, 0].set(xlabel="t [s]", ylabel="lambda_hat - lambda_s [N]", title="Force estimation error",
                 ylim=(-1.0, 1.0))
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].plot(mujoco["lambda_s_n"][m], -mujoco["phi_m"][m] * 1e6, ".", ms=1, color="tab:green")
    ax[1, 1].set(xlabel="lambda_s [N] (t >= 1 s)", ylabel="penetration -phi [um]",
                 title="MuJoCo soft contact: penetration against force")
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
