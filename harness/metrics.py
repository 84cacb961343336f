"""Run metrics from a record (``metrics.json``); definitions in docs/model.md.

Errors are taken over t >= ``settle_s`` (1 s) unless stated: position |x_s - x_m|, force
|lambda_s - lambda_sd|, force estimate |lambda_hat - lambda_s|, transparency
|lambda_v - lambda_s|; the gradient error is the angle between the estimated and the true
unit normal at the slave tip.  The contact metrics use the same window (``compute``).
``channel_energy_min_j`` / ``_final_j``: the minimum over the whole run and the final value
of the net energy the communication channel has absorbed since t = 0 (``common.schemes``).
"""
from __future__ import annotations

import math

import numpy as np

GRAD_TIMES_S = (0.5, 1.0, 2.0, 10.0)


def _rms(v):
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else float("nan")


def _max(v):
    return float(np.max(v)) if len(v) else float("nan")


def grad_angle_deg(a) -> np.ndarray:
    j0, j1, n0, n1 = a["jhat_0"], a["jhat_1"], a["n_true_0"], a["n_true_1"]
    if "jhat_2" in a:             # a spatial task space: |j x n| and j . n in 3-D
        j2, n2 = a["jhat_2"], a["n_true_2"]
        cross = np.sqrt((j1 * n2 - j2 * n1) ** 2 + (j2 * n0 - j0 * n2) ** 2 + (j0 * n1 - j1 * n0) ** 2)
        return np.degrees(np.arctan2(cross, j0 * n0 + j1 * n1 + j2 * n2))
    return np.degrees(np.arctan2(np.abs(j0 * n1 - j1 * n0), j0 * n0 + j1 * n1))


def compute(a: dict, period_s: float, settle_s: float = 1.0) -> dict:
    """The metrics of a record (module docstring).

    The contact metrics are taken over the same window as the errors, t >= ``settle_s``:
    ``constraint_violation_max_mm`` (max |phi| over the in-contact ticks),
    ``contact_force_min_n`` (min lambda_s over the in-contact ticks) and
    ``contact_lost_ticks`` (ticks with the tip off the surface).  So the minimum force and
    the lost count describe the same ticks, and neither depends on tick 0, which differs
    between the reference (the slave's first torque is applied) and a real-time run (the
    plant may start before the first command arrives: zero torque, lambda_s = -0 with the
    tip on the surface).  ``contact_lost_ticks_total`` counts the ticks off the surface over
    the whole run, the transient included.

    A run with no tick at t >= ``settle_s`` has ``None`` for every error and contact
    metric (0 lost ticks) and a ``metrics_note`` saying why.
    """
    t = a["t_s"]
    m = t >= settle_s - 1e-12
    pos = np.hypot(a["x_s_m_0"] - a["x_m_m_0"], a["x_s_m_1"] - a["x_m_m_1"]) * 1e3
    if "x_s_m_2" in a:            # a spatial task space
        pos = np.hypot(pos, (a["x_s_m_2"] - a["x_m_m_2"]) * 1e3)
    ferr = np.abs(a["lambda_s_n"] - a["lambda_sd_n"])
    fest = np.abs(a["lambda_hat_n"] - a["lambda_s_n"])
    transp = np.abs(a["lambda_v_n"] - a["lambda_s_n"])
    ang = grad_angle_deg(a)
    contact = a["contact"] > 0.5
    cw = contact & m                  # in contact, within the window
    grad = {}
    for ts in GRAD_TIMES_S:
        k = int(round(ts / period_s))
        k = min(k, len(t) - 1)
        grad[f"{ts:g}"] = float(ang[k]) if len(t) and t[k] >= ts - period_s - 1e-9 else None
    out = {
        "pos_err_rms_mm": _rms(pos[m]),
        "pos_err_max_mm": _max(pos[m]),
        "force_err_rms_n": _rms(ferr[m]),
        "force_err_max_n": _max(ferr[m]),
        "force_est_err_rms_n": _rms(fest[m]),
        "transparency_err_rms_n": _rms(transp[m]),
        "grad_angle_err_deg": grad,
        "grad_angle_err_max_after_settle_deg": _max(ang[m]),
        "constraint_violation_max_mm": (_max(np.abs(a["phi_m"][cw]) * 1e3) if cw.any()
                                        else 0.0 if m.any() else float("nan")),
        "contact_force_min_n": float(np.min(a["lambda_s_n"][cw])) if cw.any() else float("nan"),
        "contact_lost_ticks": int(np.count_nonzero(~contact & m)),
        "contact_lost_ticks_total": int(np.count_nonzero(~contact)),
        "ticks": int(len(t)),
        "sim_time_s": float(len(t) * period_s),
        "settle_s": settle_s,
    }
    # the channel energy (common.schemes: the passivity observer's value for every scheme),
    # from t = 0: min < 0 means the communication channel generated energy
    try:
        from common.schemes import channel_energy
        with np.errstate(all="ignore"):
            E = channel_energy(a, period_s)
        out["channel_energy_min_j"] = float(np.min(E)) if len(E) else float("nan")
        out["channel_energy_final_j"] = float(E[-1]) if len(E) else float("nan")
    except KeyError:              # a record without the columns it needs
        out["channel_energy_min_j"] = out["channel_energy_final_j"] = float("nan")
    if not m.any():
        dur = len(t) * period_s
        out["metrics_note"] = (f"run of {dur:g} s ({len(t)} ticks) is shorter than the {settle_s:g} s "
                               f"settle time: error and contact metrics need t >= {settle_s:g} s")
    for k, v in list(out.items()):
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
    return out
