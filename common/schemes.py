"""Channel laws of the non-paper bilateral schemes (docs/schemes.md): pure functions of one
tick, shared by the master and the slave cores, and the channel energy of a record.

Port variables, in task space (2-vectors), with the power convention of Niemeyer & Slotine:

* master port: the master tip velocity ``xd_m`` [m/s] goes in, the effort ``F_m`` [N] comes
  out; ``F_m`` is the force the operator side applies to the channel, so the force rendered
  on the hand is ``-F_m`` and the power into the channel is ``P_m = F_m . xd_m`` [W];
* slave port: the effort ``F_s`` [N] goes in (minus the environment force on the slave tip,
  estimated or measured: the slave side resists being pushed into the surface), the desired
  slave velocity ``xd_sd`` [m/s] comes out; the power out of the channel is
  ``P_s = F_s . xd_sd`` [W].

The channel energy (the passivity observer's value, whatever the scheme) is
E[k] = dt sum_{j <= k} (P_m[j] - P_s[j]) [J], the net energy the channel has absorbed since
t = 0: a passive channel keeps E >= 0.  Every law works on samples held over a tick (1 kHz),
so each identity below holds exactly per tick, not only in the continuous limit.
"""
from __future__ import annotations

import math

Vec = tuple[float, float]


def dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1]


# ----------------------------------------------------------------------------- wave variables
def wave_master(xd_m: Vec, v_m: Vec, b: float) -> tuple[Vec, Vec]:
    """Master side of the wave transform (Niemeyer & Slotine 1991), impedance b [N s/m]:
    from the master velocity and the returning wave v_m, the effort
    F_m = b xd_m - sqrt(2b) v_m and the outgoing wave u_m = (b xd_m + F_m) / sqrt(2b).
    Per tick F_m . xd_m = (|u_m|^2 - |v_m|^2) / 2 exactly."""
    r = math.sqrt(2.0 * b)
    F = (b * xd_m[0] - r * v_m[0], b * xd_m[1] - r * v_m[1])
    return F, ((b * xd_m[0] + F[0]) / r, (b * xd_m[1] + F[1]) / r)


def wave_slave(u_s: Vec, F_env: Vec, b: float, xd_s: Vec) -> tuple[Vec, Vec, Vec]:
    """Slave side, with the slave's effort matched to the line at high frequency:
    F_s = -F_env + b (xd_sd - xd_s) (F_env the environment force fed back, xd_s the slave
    tip velocity): the slave looks like the line's impedance b to a fast wave, which is
    then absorbed instead of echoed (a bare F_s = -F_env reflects every wave in free motion:
    u + u(k-2) = sqrt(2b) xd_m, a resonance at a quarter of the tick rate), and like the
    environment to slow motion.  Solved with the transform xd_sd = (sqrt(2b) u_s - F_s) / b:
        xd_sd = (sqrt(2b) u_s + F_env + b xd_s) / (2b),  v_s = (b xd_sd - F_s) / sqrt(2b).
    Returns (xd_sd, v_s, F_s); per tick F_s . xd_sd = (|u_s|^2 - |v_s|^2) / 2 exactly."""
    r = math.sqrt(2.0 * b)
    xd = ((r * u_s[0] + F_env[0] + b * xd_s[0]) / (2.0 * b), (r * u_s[1] + F_env[1] + b * xd_s[1]) / (2.0 * b))
    F = (-F_env[0] + b * (xd[0] - xd_s[0]), -F_env[1] + b * (xd[1] - xd_s[1]))
    return xd, ((b * xd[0] - F[0]) / r, (b * xd[1] - F[1]) / r), F


# ----------------------------------------------------------- time-domain passivity control
def split_energy(e_in: float, e_out: float, p: float, dt: float) -> tuple[float, float]:
    """The port's cumulative energies after a tick of power ``p`` into the channel:
    (E_in + max(p, 0) dt, E_out + max(-p, 0) dt) (Ryu, Artigas & Preusche)."""
    return (e_in + p * dt, e_out) if p > 0.0 else (e_in, e_out - p * dt)


def tdpa_force(F: Vec, xd: Vec, e_in_remote: float, e_out: float, dt: float) -> tuple[Vec, float]:
    """Passivity controller of an impedance port (the master: velocity in, force out).

    Passivity observer W = E_in(remote, delayed) - E_out(this port, after this tick).  If
    the tick's output energy -F.xd dt would make W < 0, a damping alpha is added,
    F' = F + alpha xd with alpha = (excess) / (|xd|^2 dt), so that the output energy is
    exactly what the remote port has put in.  Returns (F', alpha [N s/m])."""
    out = -dot(F, xd) * dt
    avail = max(e_in_remote - e_out, 0.0)
    vv = dot(xd, xd)
    if out <= avail or vv <= 0.0:
        return F, 0.0
    a = (out - avail) / (vv * dt)
    return (F[0] + a * xd[0], F[1] + a * xd[1]), a


def tdpa_velocity(xd: Vec, F: Vec, e_in_remote: float, e_out: float, dt: float) -> tuple[Vec, float]:
    """Passivity controller of an admittance port (the slave: force in, velocity out).

    W = E_in(remote, delayed) - E_out(this port, after this tick); if the output energy
    F.xd dt would make W < 0, a series conductance beta reduces the velocity,
    xd' = xd - beta F with beta = (excess) / (|F|^2 dt).  Returns (xd', beta [m/(N s)])."""
    out = dot(F, xd) * dt
    avail = max(e_in_remote - e_out, 0.0)
    ff = dot(F, F)
    if out <= avail or ff <= 0.0:
        return xd, 0.0
    bta = (out - avail) / (ff * dt)
    return (xd[0] - bta * F[0], xd[1] - bta * F[1]), bta


def fresh(stamp: int, last_stamp: int) -> bool:
    """True when a received message is one not used before (its stamp is newer): the wave
    scheme uses each wave sample once and reads a lost or late one as zero, which keeps the
    channel passive under loss, jitter and duplication (holding a wave is not passive)."""
    return stamp > last_stamp


# ------------------------------------------------------------------------ channel energy
def channel_power(a: dict, period_s: float):
    """(P_m, P_s) per tick [W] of a merged record (numpy arrays).  The non-paper schemes
    record them (``p_chan_m_w``, ``p_chan_s_w``).  For the paper's scheme they are taken
    with the same conventions from what it records: at the master the operator feels
    lambda_v along the fed-back normal (F_m = -lambda_v jhat_fb) with the velocity of x_m
    over the tick; at the slave F_s = -lambda_hat jhat and xd_sd is the commanded velocity
    xd_m it received.  While the slave is frozen in its safe state (its record repeats the
    last row) its port passes no power."""
    import numpy as np
    if "p_chan_m_w" in a and "p_chan_s_w" in a:
        pm, ps = a["p_chan_m_w"], a["p_chan_s_w"]
        if "slave_frozen" in a:       # a frozen slave repeats its last row: it passes nothing
            ps = np.where(a["slave_frozen"] > 0.5, 0.0, ps)
        return pm, ps
    x0, x1 = a["x_m_m_0"], a["x_m_m_1"]
    v0 = np.append(np.diff(x0), 0.0) / period_s
    v1 = np.append(np.diff(x1), 0.0) / period_s
    pm = -a["lambda_v_n"] * (a["jhat_fb_0"] * v0 + a["jhat_fb_1"] * v1)
    ps = -a["lambda_hat_n"] * (a["jhat_0"] * a["xd_m_cmd_m_s_0"] + a["jhat_1"] * a["xd_m_cmd_m_s_1"])
    if "slave_frozen" in a:
        ps = np.where(a["slave_frozen"] > 0.5, 0.0, ps)
    return pm, ps


def channel_energy(a: dict, period_s: float):
    """E[k] = dt sum_{j <= k} (P_m[j] - P_s[j]) [J] (module docstring), over the ticks up
    to the first non-finite power (a diverged run: nothing after it is energy)."""
    import numpy as np
    pm, ps = channel_power(a, period_s)
    p = (pm - ps) * period_s
    bad = np.flatnonzero(~np.isfinite(p))
    return np.cumsum(p[:bad[0]] if len(bad) else p)
