"""Extended-state high-gain (GPI) observer, (13)-(17), and the force estimate (18).

State (per joint, n joints): qhat [rad], q2hat [rad/s] and the p disturbance states
zhat_1 .. zhat_p (zhat_1 [rad/s^2] estimates z_1 = H^-1 J_phi^T lambda of (9)).
Inputs per tick: measured q [rad] and the torque tau [N m] applied over the tick.
Gains lambda_0 .. lambda_{p+1} (scalars times identity) are the coefficients of the
observer's characteristic polynomial s^{p+2} + lambda_{p+1} s^{p+1} + ... + lambda_0.

Discretisation (period dt): forward Euler with the measurement of the tick and the torque
held over it,

    qhat'    = q2hat + lambda_{p+1} qtilde                                   (13)
    q2hat'   = H(q)^-1 (tau - N(q, q2hat)) + zhat_1 + lambda_p qtilde        (14)
    zhat_i'  = zhat_{i+1} + lambda_{p-i} qtilde,  i = 1 .. p-1               (15)-(16)
    zhat_p'  = lambda_0 qtilde                                               (17)

with qtilde = q - qhat.  For the linear error dynamics this maps the continuous poles s to
1 + s dt (0.96 for the paper's -40 rad/s at 1 kHz): stable and within 0.1 % of exact.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.linalg import Vec, cho_factor, cho_solve, solve, spd_solve


class ObserverState(NamedTuple):
    qhat: Vec
    q2hat: Vec
    z: tuple[Vec, ...]          # (zhat_1, ..., zhat_p)


class GPIObserver:
    def __init__(self, arm, lambdas: tuple[float, ...], dt: float):
        if arm.n != 2:
            raise ValueError("the observer's hot path is written for 2-link arms")
        self.arm = arm
        self.lam = tuple(lambdas)
        self.p = len(lambdas) - 2
        self.dt = dt

    def initial(self, q0: Vec) -> ObserverState:
        n = len(q0)
        return ObserverState(tuple(q0), (0.0,) * n, tuple((0.0,) * n for _ in range(self.p)))

    def step(self, st: ObserverState, q: Vec, tau: Vec, H=None, N=None) -> ObserverState:
        """One tick.  ``H = H(q)`` and ``N = N(q, q2hat)`` may be passed in when the caller
        already computed them (the slave controller does)."""
        if H is None:
            T = self.arm.terms(q, st.q2hat)
            H, N = T.H, T.N
        dt, lam, p = self.dt, self.lam, self.p
        (H00, H01), (_, H11) = H
        r0, r1 = tau[0] - N[0], tau[1] - N[1]
        det = H00 * H11 - H01 * H01
        acc0 = (H11 * r0 - H01 * r1) / det
        acc1 = (H00 * r1 - H01 * r0) / det
        e0, e1 = q[0] - st.qhat[0], q[1] - st.qhat[1]
        (x0, x1), (w0, w1), z = st.qhat, st.q2hat, st.z
        lq, lw = lam[p + 1], lam[p]
        qhat = (x0 + dt * (w0 + lq * e0), x1 + dt * (w1 + lq * e1))
        q2hat = (w0 + dt * (acc0 + z[0][0] + lw * e0), w1 + dt * (acc1 + z[0][1] + lw * e1))
        if p == 2:                      # the paper's case, written out
            (a0, a1), (b0, b1) = z
            l1, l0 = lam[1], lam[0]
            return ObserverState(qhat, q2hat, ((a0 + dt * (b0 + l1 * e0), a1 + dt * (b1 + l1 * e1)),
                                               (b0 + dt * l0 * e0, b1 + dt * l0 * e1)))
        znew = []
        for i in range(p - 1):
            li = lam[p - 1 - i]
            zi, zn = z[i], z[i + 1]
            znew.append((zi[0] + dt * (zn[0] + li * e0), zi[1] + dt * (zn[1] + li * e1)))
        zl = z[p - 1]
        znew.append((zl[0] + dt * lam[0] * e0, zl[1] + dt * lam[0] * e1))
        return ObserverState(qhat, q2hat, tuple(znew))


def force_estimate(J, H, z1) -> tuple[float, Vec]:
    """(18): the Cartesian force of the surface on the tip, f = J^-T H zhat_1 [N], and its
    norm lambda_hat = ||f|| [N] (the paper's estimate; always >= 0)."""
    hz = tuple(sum(h * z for h, z in zip(row, z1)) for row in H)
    f = solve(tuple(zip(*J)), hz)
    return (f[0] * f[0] + f[1] * f[1]) ** 0.5, f


class GPIObserverN:
    """(13)-(17) for n joints, the same discretisation as ``GPIObserver`` on numpy vectors
    (every gain acts per joint: lambda_i I_n).  State: ``ObserverState`` of arrays."""

    def __init__(self, arm, lambdas: tuple[float, ...], dt: float):
        self.arm = arm
        self.lam = tuple(float(v) for v in lambdas)
        self.p = len(lambdas) - 2
        self.dt = dt

    def initial(self, q0) -> ObserverState:
        n = len(q0)
        return ObserverState(np.array(q0, dtype=float), np.zeros(n),
                             tuple(np.zeros(n) for _ in range(self.p)))

    def step(self, st: ObserverState, q, tau, H=None, N=None) -> ObserverState:
        """One tick; ``H = H(q)``, ``N = N(q, q2hat)`` (computed here when not given)."""
        if H is None:
            H, N = self.arm.dyn(q, st.q2hat)[:2]
        dt, lam, p = self.dt, self.lam, self.p
        acc = spd_solve(H, np.asarray(tau, dtype=float) - N)                # H^-1 (tau - N)
        e = np.asarray(q, dtype=float) - st.qhat
        qhat = st.qhat + dt * (st.q2hat + lam[p + 1] * e)                    # (13)
        q2hat = st.q2hat + dt * (acc + st.z[0] + lam[p] * e)                 # (14)
        z = st.z
        znew = [z[i] + dt * (z[i + 1] + lam[p - 1 - i] * e) for i in range(p - 1)]   # (15)-(16)
        znew.append(z[p - 1] + dt * lam[0] * e)                              # (17)
        return ObserverState(qhat, q2hat, tuple(znew))


class GPIObserverF(GPIObserverN):
    """``GPIObserverN`` for the planar n-joint arms on Python floats (state of tuples;
    ``H`` and ``N`` as ``arm.dynf`` gives them; H^-1 (tau - N) by ``linalg.cho_solve``)."""

    def initial(self, q0) -> ObserverState:
        n = len(q0)
        return ObserverState(tuple(float(v) for v in q0), (0.0,) * n,
                             tuple((0.0,) * n for _ in range(self.p)))

    def step(self, st: ObserverState, q, tau, H=None, N=None) -> ObserverState:
        if H is None:
            H, N = self.arm.dynf(q, st.q2hat, False)[:2]
        dt, lam, p = self.dt, self.lam, self.p
        acc = cho_solve(cho_factor(H), [t - n_ for t, n_ in zip(tau, N)])      # H^-1 (tau - N)
        e = [a - b for a, b in zip(q, st.qhat)]
        lq, lw = lam[p + 1], lam[p]
        qhat = tuple([x + dt * (w + lq * ei) for x, w, ei in zip(st.qhat, st.q2hat, e)])      # (13)
        q2hat = tuple([w + dt * (a + z + lw * ei)
                       for w, a, z, ei in zip(st.q2hat, acc, st.z[0], e)])                   # (14)
        z = st.z
        znew = []
        for i in range(p - 1):                                                  # (15)-(16)
            li = lam[p - 1 - i]
            znew.append(tuple([a + dt * (b + li * ei) for a, b, ei in zip(z[i], z[i + 1], e)]))
        l0 = lam[0]
        znew.append(tuple([a + dt * l0 * ei for a, ei in zip(z[p - 1], e)]))      # (17)
        return ObserverState(qhat, q2hat, tuple(znew))


def force_estimate_f(jx, jy, H, z1) -> tuple[float, tuple[float, float]]:
    """``force_estimate_n`` for a planar task space on Python floats (``jx``, ``jy``: the
    rows of J): f = (J J^T)^-1 J H zhat_1 by the closed-form 2 x 2 solve."""
    b0 = b1 = a00 = a01 = a11 = 0.0
    for p, r, Hr in zip(jx, jy, H):
        hz = sum([h * z for h, z in zip(Hr, z1)])
        b0 += p * hz
        b1 += r * hz
        a00 += p * p
        a01 += p * r
        a11 += r * r
    det = a00 * a11 - a01 * a01
    f0, f1 = (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det
    return math.sqrt(f0 * f0 + f1 * f1), (f0, f1)


def force_estimate_n(J, H, z1):
    """(18) for n joints: the least-squares Cartesian force with J^T f = H zhat_1,
    f = (J J^T)^-1 J H zhat_1 (J^-T H zhat_1 when J is square), and lambda_hat = ||f||."""
    f = spd_solve(J.dot(J.T), J.dot(H.dot(z1)))       # ndarray.dot: @'s BLAS calls, cheaper
    return math.sqrt(f.dot(f)), f


def force_estimate2(H00, H01, H11, J00, J01, J10, J11, z1) -> tuple[float, float, float]:
    """(18) for two joints, written out: f = J^-T H zhat_1 [N] and lambda_hat = ||f||;
    returns (f_x, f_y, lambda_hat)."""
    z0, z1_ = z1
    hz0, hz1 = H00 * z0 + H01 * z1_, H01 * z0 + H11 * z1_
    detJ = J00 * J11 - J01 * J10
    fx = (J11 * hz0 - J10 * hz1) / detJ
    fy = (J00 * hz1 - J01 * hz0) / detJ
    return fx, fy, math.sqrt(fx * fx + fy * fy)


def observer_columns(n: int, p: int) -> list[str]:
    """Record columns of the measured q and the observer's state (the slave cores' first
    columns): q_meas, qhat, q2hat, zhat1 .. zhat_p, each per joint."""
    cols = [f"q_meas_rad_{i}" for i in range(n)] + [f"qhat_rad_{i}" for i in range(n)]
    cols += [f"q2hat_rad_s_{i}" for i in range(n)]
    for j in range(p):
        cols += [f"zhat{j + 1}_{i}" for i in range(n)]
    return cols
