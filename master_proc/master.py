"""The operator station: human model (34)-(36), virtual surface (26)-(29), Lagrange
multiplier iteration (30) and master law (31)-(33).

``IdealMaster`` is the default master: the closed loop (62) of a master whose dynamics are
exactly cancelled by (31), so that (1) + (31) + (34) reduce to the algebraic balance

    Jhat_v^T {k_Fv dlam_vs + k_Fiv dF_vs + k_Fh dlam_vd + k_Fih dF_vd}
        + Qhat_v {K_ph e_m + K_vh de_m + K_ih int e_m} = 0                       (62)

and the master tip is pinned to its virtual surface phi_v = Jhat (x_m - x_sa) = 0 (26).
(62) splits (65)-(67) into
 * the normal balance, which fixes the virtual contact force (docs/model.md):
       lambda_v = (k_Fv lambda_hat + k_Fh lambda_sd - k_Fiv dF_vs - k_Fih dF_vd) / (k_Fv + k_Fh)
 * the tangential motion (67), Qhat_v K_vh de_m = -Qhat_v (K_ph e_m + K_ih int e_m),
   completed by the normal velocity of the moving virtual surface into one n x n solve
       (Qhat_v K_vh + Phat_v) qd_m = Qhat_v (K_vh qd_d - K_ph e_m - K_ih int e_m) + Jhat_v^+ v_n,
   v_n = Jhat xd_sa.

Per tick (period dt), inputs: slave feedback (lambda_hat, Jhat, x_s).  Order:
 1. human's desired x_d(t), qd_d, q_d = IK(x_d), lambda_sd(t)
 2. lambda_v from the normal balance
 3. qd_m from the solve above; q_m += dt qd_m (explicit Euler)
 4. x_sa: exact discretisation of (27), x_sa += (1 - exp(-eta dt)) (x_s - x_sa)
 5. q_m projected onto Jhat (x(q_m) - x_sa) = 0 (one Newton step: the residual is of
    second order in a correction of ~1 um, below 1e-12 m): pinned
 6. integrals int e_m, dF_vd (36), dF_vs (33) by Euler
Output (a function of the state only): the master command x_m, xd_m (the velocity of the
last step), lambda_sd(t).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.linalg import Vec
from common.trajectory import DesiredForce, make_path
from common.schema import MasterCommand, SlaveFeedback


class MasterState(NamedTuple):
    q: Vec          # master joint positions [rad]
    qd: Vec         # master joint velocities over the last tick [rad/s]
    int_e: Vec      # int e_m [rad s]
    dF_vd: float    # (36) [N s]
    dF_vs: float    # (33) [N s]
    x_sa: Vec       # filtered slave position (27) [m]


def bayo_avello_step(lam: float, phi: float, phid: float, phidd: float, alpha: float,
                     xi: float, wn: float) -> float:
    """One iteration of (30) with the second derivative in the first term (Bayo-Avello):
    lambda_{i+1} = lambda_i + alpha (phidd + 2 xi wn phid + wn^2 phi)."""
    return lam + alpha * (phidd + 2.0 * xi * wn * phid + wn * wn * phi)


def virtual_surface(jhat: Vec, jhat_dot: Vec, x_sd: Vec, xd_sd: Vec, xdd_sd: Vec,
                    x_sa: Vec, xd_sa: Vec, xdd_sa: Vec) -> tuple[float, float, float]:
    """(26) and dimensionally consistent forms of (28)-(29) (docs/model.md):
    phi_v = Jhat (x_sd - x_sa), phid_v = Jhat (xd_sd - xd_sa) + Jhat' (x_sd - x_sa),
    phidd_v ~ Jhat (xdd_sd - xdd_sa) + 2 Jhat' (xd_sd - xd_sa) (Jhat'' neglected)."""
    dx = (x_sd[0] - x_sa[0], x_sd[1] - x_sa[1])
    dv = (xd_sd[0] - xd_sa[0], xd_sd[1] - xd_sa[1])
    da = (xdd_sd[0] - xdd_sa[0], xdd_sd[1] - xdd_sa[1])
    phi = jhat[0] * dx[0] + jhat[1] * dx[1]
    phid = jhat[0] * dv[0] + jhat[1] * dv[1] + jhat_dot[0] * dx[0] + jhat_dot[1] * dx[1]
    phidd = jhat[0] * da[0] + jhat[1] * da[1] + 2.0 * (jhat_dot[0] * dv[0] + jhat_dot[1] * dv[1])
    return phi, phid, phidd


def human_intent(arm, path, force, elbow: int, t: float):
    """What the operator wants at time t (34)-(36): desired tip x_d, joints q_d = IK(x_d),
    joint velocity qd_d = J(q_d)^-1 xd_d and desired force lambda_sd (87)."""
    x_d, (xdd0, xdd1) = path(t)
    q_d = arm.ik(x_d, elbow)
    _, _, D00, D01, D10, D11 = arm.fkj2(q_d[0], q_d[1])
    detD = D00 * D11 - D01 * D10
    return (x_d, q_d, (D11 * xdd0 - D01 * xdd1) / detD, (D00 * xdd1 - D10 * xdd0) / detD, force(t))


def master_command(arm, q, qd, lam_sd: float) -> MasterCommand:
    """The command a master sends: its tip pose and velocity (no feedthrough) and lambda_sd."""
    (q0, q1), (v0, v1) = q, qd
    x, y, J00, J01, J10, J11 = arm.fkj2(q0, q1)
    return MasterCommand((x, y), (J00 * v0 + J01 * v1, J10 * v0 + J11 * v1), lam_sd)


class IdealMaster:
    def __init__(self, arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force,
                 elbow: str, dt: float):
        if arm.n != 2:
            raise ValueError("the master is written for 2-link arms")
        self._setup(arm, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force, dt)
        self.dim = 2
        self.Kp, self.Kv, self.Ki = tuple(K_ph), tuple(K_vh), tuple(K_ih)
        self.elbow = -1 if elbow == "up" else 1

    def _setup(self, arm, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force, dt):
        self.arm, self.n, self.dt = arm, arm.n, dt
        self.kFh, self.kFih, self.kFv, self.kFiv = k_Fh, k_Fih, k_Fv, k_Fiv
        if k_Fv + k_Fh <= 0.0:
            raise ValueError("master.k_Fv + human.k_Fh must be positive (normal force balance)")
        self.eta = eta
        self.fa = 1.0 - math.exp(-eta * dt)
        self.path, self.force = path, force

    @classmethod
    def from_scenario(cls, sc):
        h, m = sc.human, sc.master
        arm = (m.arm or sc.arm).build()
        return cls(arm, h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv, m.eta_per_s,
                   make_path(h.path), DesiredForce(h.force), h.elbow, sc.run.period_s)

    def initial(self, q0: Vec, x_s0: Vec) -> MasterState:
        n = self.n
        return MasterState(tuple(q0), (0.0,) * n, (0.0,) * n, 0.0, 0.0, tuple(x_s0))

    def output(self, st: MasterState, k: int) -> MasterCommand:
        """The master command of tick k: a function of the state (no feedthrough)."""
        return master_command(self.arm, st.q, st.qd, self.force(k * self.dt))

    def step(self, st: MasterState, fb: SlaveFeedback, k: int, render: bool = True):
        """One tick; returns (state', diagnostics row).  ``render = False`` (no slave
        feedback: the watchdog's state) renders no force: lambda_v = 0, no virtual surface,
        the human's law (34) moves the master freely, the force integrals hold."""
        arm, dt = self.arm, self.dt
        x_d, q_d, vd0, vd1, lam_sd = human_intent(arm, self.path, self.force, self.elbow, k * dt)
        lam_hat = fb.lambda_hat
        jx, jy = fb.jhat
        lam_v = (self.kFv * lam_hat + self.kFh * lam_sd - self.kFiv * st.dF_vs
                 - self.kFih * st.dF_vd) / (self.kFv + self.kFh) if render else 0.0
        q0, q1 = st.q
        xm, ym, J00, J01, J10, J11 = arm.fkj2(q0, q1)
        j0, j1 = jx * J00 + jy * J10, jx * J01 + jy * J11              # Jhat_v
        jj = j0 * j0 + j1 * j1
        e0, e1 = q0 - q_d[0], q1 - q_d[1]
        kp0, kp1 = self.Kp
        kv0, kv1 = self.Kv
        ki0, ki1 = self.Ki
        ie0, ie1 = st.int_e
        r0 = kv0 * vd0 - kp0 * e0 - ki0 * ie0
        r1 = kv1 * vd1 - kp1 * e1 - ki1 * ie1
        jr = j0 * r0 + j1 * r1
        xs, ys = fb.x_s
        sa0, sa1 = st.x_sa
        v_n = self.eta * (jx * (xs - sa0) + jy * (ys - sa1))          # Jhat xd_sa
        # (Qhat K_vh + Phat) qd = Qhat r + Jhat^+ v_n   (no surface: K_vh qd = r)
        p00, p01, p11 = (j0 * j0 / jj, j0 * j1 / jj, j1 * j1 / jj) if render else (0.0, 0.0, 0.0)
        if not render:
            jr = v_n = 0.0
        A00 = kv0 - p00 * kv0 + p00
        A01 = -p01 * kv1 + p01
        A10 = -p01 * kv0 + p01
        A11 = kv1 - p11 * kv1 + p11
        b0 = r0 - j0 * jr / jj + j0 * v_n / jj
        b1 = r1 - j1 * jr / jj + j1 * v_n / jj
        det = A00 * A11 - A01 * A10
        u0 = (A11 * b0 - A01 * b1) / det
        u1 = (A00 * b1 - A10 * b0) / det
        n0, n1 = q0 + dt * u0, q1 + dt * u1
        fa = self.fa
        sa0n, sa1n = sa0 + fa * (xs - sa0), sa1 + fa * (ys - sa1)
        for _ in range(1 if render else 0):                            # pin to the virtual surface
            xn, yn, K00, K01, K10, K11 = arm.fkj2(n0, n1)
            phi = jx * (xn - sa0n) + jy * (yn - sa1n)
            g0, g1 = jx * K00 + jy * K10, jx * K01 + jy * K11
            f = phi / (g0 * g0 + g1 * g1)
            n0 -= g0 * f
            n1 -= g1 * f
        phi_v = jx * (xm - sa0) + jy * (ym - sa1)                      # (26)
        # human torque (34), recorded for inspection
        h0 = kp0 * e0 + kv0 * (u0 - vd0) + ki0 * ie0
        h1 = kp1 * e1 + kv1 * (u1 - vd1) + ki1 * ie1
        jh = (j0 * h0 + j1 * h1) / jj
        fh = self.kFh * (lam_v - lam_sd) + self.kFih * st.dF_vd
        tau_h = (h0 - j0 * jh + j0 * fh, h1 - j1 * jh + j1 * fh)
        g = dt if render else 0.0
        new = MasterState((n0, n1), ((n0 - q0) / dt, (n1 - q1) / dt), (ie0 + dt * e0, ie1 + dt * e1),
                          st.dF_vd + g * (lam_v - lam_sd), st.dF_vs + g * (lam_v - lam_hat),
                          (sa0n, sa1n))
        diag = (x_d + q_d + st.q + (xm, ym, lam_sd, lam_v, st.dF_vd, st.dF_vs, sa0, sa1, phi_v)
                + tau_h + (lam_hat, jx, jy, xs, ys))
        return new, diag

    def diag_columns(self) -> list[str]:
        n, m = self.n, range(self.dim)
        return ([f"x_d_m_{i}" for i in m] + [f"q_d_rad_{i}" for i in range(n)]
                + [f"q_m_rad_{i}" for i in range(n)] + [f"x_m_m_{i}" for i in m]
                + ["lambda_sd_n", "lambda_v_n", "dF_vd_ns", "dF_vs_ns"]
                + [f"x_sa_m_{i}" for i in m] + ["phi_v_m"]
                + [f"tau_h_nm_{i}" for i in range(n)]
                + ["lambda_hat_fb_n"] + [f"jhat_fb_{i}" for i in m] + [f"x_s_fb_m_{i}" for i in m])


class MasterStateN(NamedTuple):
    q: np.ndarray       # master joint positions [rad]
    qd: np.ndarray      # master joint velocities over the last tick [rad/s]
    int_e: np.ndarray   # int e_m [rad s]
    dF_vd: float        # (36) [N s]
    dF_vs: float        # (33) [N s]
    x_sa: np.ndarray    # filtered slave position (27) [m]
    q_d: np.ndarray     # the human's desired joints of the last tick (the IK's seed)


def tangent_normal_velocity(jv, jj: float, Kv, r, v_n: float):
    """The solution u of the n x n system (Q K_vh + P) u = Q r + Jhat_v^+ v_n, with
    P = Jhat_v^+ Jhat_v, Q = I - P, Jhat_v^+ = jv^T / jj (jj = |jv|^2) and K_vh = diag(Kv),
    in closed form (O(n), no matrix): multiplied by jv the system reads jv u = v_n, so
    K_vh u = y + c jv^T with y = Q r + Jhat_v^+ v_n and c fixed by that row."""
    y = r + jv * ((v_n - float(jv.dot(r))) / jj)
    yk, jk = y / Kv, jv / Kv
    return yk + jk * ((v_n - float(jv.dot(yk))) / float(jv.dot(jk)))


class IdealMasterN(IdealMaster):
    """``IdealMaster`` for n joints and a task space of dimension m (2 or 3), numpy: the
    same tick (module docstring) with the virtual surface (26) phi_v = Jhat (x_m - x_sa) in
    m dimensions, Jhat_v = Jhat J(q_m) (1 x n), P = Jhat_v^+ Jhat_v, Q = I - P, and

        (Q K_vh + P) qd_m = Q (K_vh qd_d - K_ph e_m - K_ih int e_m) + Jhat_v^+ v_n

    an n x n system, solved in closed form (``tangent_normal_velocity``).  The human's
    q_d = IK(x_d) comes from ``common.ik.RedundantIK`` seeded
    with the last q_d (null-space pull towards the rest posture, ``human.null_space_gain``),
    qd_d = J(q_d)^+ xd_d."""

    def __init__(self, arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force,
                 dt: float, q_rest, null_space_gain: float = 0.002):
        from common.ik import RedundantIK
        self._setup(arm, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force, dt)
        self.dim = arm.dim
        self.Kp, self.Kv, self.Ki = (np.array(v, dtype=float) for v in (K_ph, K_vh, K_ih))
        self.ik = RedundantIK(arm, q_rest, null_space_gain)

    @classmethod
    def from_scenario(cls, sc):
        """The master of an n-joint scenario (``IdealMasterF`` for a planar arm)."""
        if cls is IdealMasterN and sc.arm.kind == "planar":
            cls = IdealMasterF
        h, m = sc.human, sc.master
        return cls(sc.arm.build(), h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv,
                   m.eta_per_s, make_path(h.path), DesiredForce(h.force), sc.run.period_s,
                   sc.arm.rest(), h.null_space_gain)

    def initial(self, q0, x_s0) -> MasterStateN:
        q0 = np.array(q0, dtype=float)
        z = np.zeros(self.n)
        return MasterStateN(q0, z, z, 0.0, 0.0, np.array(x_s0, dtype=float), q0)

    _out = (None, None, None)        # (q.tobytes(), x(q), J(q)) of the last output

    def output(self, st, k: int) -> MasterCommand:
        x, J = self.arm.fkj(st.q)
        self._out = (st.q.tobytes(), x, J)       # the next step starts from this state
        return MasterCommand(tuple(x.tolist()), tuple(J.dot(st.qd).tolist()), self.force(k * self.dt))

    def _intent(self, st, k: int):
        """The human's desired x_d, lambda_sd, q_d = IK(x_d) (seeded with the last q_d,
        which is kept when the IK fails) and qd_d = J(q_d)^+ xd_d at tick k (34)-(36)."""
        t = k * self.dt
        x_d, xd_d = self.path(t)
        try:
            q_d = self.ik.solve(x_d, st.q_d)
            Jd = self.ik.last_J
        except ValueError:
            q_d, Jd = st.q_d, None
        return x_d, self.force(t), q_d, self.ik.velocity(q_d, xd_d, Jd)

    def step(self, st, fb: SlaveFeedback, k: int, render: bool = True):
        arm, dt = self.arm, self.dt
        x_d, lam_sd, q_d, qd_d = self._intent(st, k)
        lam_hat = fb.lambda_hat
        jhat = np.asarray(fb.jhat, dtype=float)
        lam_v = (self.kFv * lam_hat + self.kFh * lam_sd - self.kFiv * st.dF_vs
                 - self.kFih * st.dF_vd) / (self.kFv + self.kFh) if render else 0.0
        key, xm, Jm = self._out
        if key != st.q.tobytes():
            xm, Jm = arm.fkj(st.q)
        jv = jhat.dot(Jm)                                                # Jhat_v
        jj = float(jv.dot(jv))
        e = st.q - q_d
        pe, ie = self.Kp * e, self.Ki * st.int_e
        r = self.Kv * qd_d - pe - ie
        xs = np.asarray(fb.x_s, dtype=float)
        dxs = xs - st.x_sa
        if render:
            v_n = self.eta * float(jhat.dot(dxs))                            # Jhat xd_sa
            u = tangent_normal_velocity(jv, jj, self.Kv, r, v_n)
        else:
            u = r / self.Kv
        qn = st.q + dt * u
        x_sa_n = st.x_sa + self.fa * dxs
        if render:                                                       # pin to the virtual surface
            xn, Jn = arm.fkj(qn)
            g = jhat.dot(Jn)
            qn = qn - g * (float(jhat.dot(xn - x_sa_n)) / float(g.dot(g)))
        phi_v = float(jhat.dot(xm - st.x_sa))                             # (26)
        h = pe + self.Kv * (u - qd_d) + ie                               # human torque (34)
        fh = self.kFh * (lam_v - lam_sd) + self.kFih * st.dF_vd
        tau_h = h - jv * (float(jv.dot(h)) / jj) + jv * fh
        gdt = dt if render else 0.0
        new = MasterStateN(qn, (qn - st.q) / dt, st.int_e + dt * e, st.dF_vd + gdt * (lam_v - lam_sd),
                           st.dF_vs + gdt * (lam_v - lam_hat), x_sa_n, q_d)
        diag = tuple(list(x_d) + q_d.tolist() + st.q.tolist() + xm.tolist()
                     + [lam_sd, lam_v, st.dF_vd, st.dF_vs] + st.x_sa.tolist() + [phi_v]
                     + tau_h.tolist() + [lam_hat] + jhat.tolist() + xs.tolist())
        return new, diag


def tangent_normal_velocity_f(jv, jj: float, Kv, r, v_n: float) -> list[float]:
    """``tangent_normal_velocity`` on sequences of Python floats."""
    jr = sum([a * b for a, b in zip(jv, r)])
    cy = (v_n - jr) / jj
    yk = [(ri + ji * cy) / k for ri, ji, k in zip(r, jv, Kv)]
    jk = [ji / k for ji, k in zip(jv, Kv)]
    c = (v_n - sum([a * b for a, b in zip(jv, yk)])) / sum([a * b for a, b in zip(jv, jk)])
    return [a + b * c for a, b in zip(yk, jk)]


class IdealMasterF(IdealMasterN):
    """``IdealMasterN`` for planar arms of any number of links on Python floats (the
    arm's ``kinf``, ``common.ik.RedundantIKF``, ``tangent_normal_velocity_f``; the state
    ``MasterStateN`` of tuples)."""

    def __init__(self, arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force,
                 dt: float, q_rest, null_space_gain: float = 0.002):
        from common.ik import RedundantIKF
        super().__init__(arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, path, force, dt,
                         q_rest, null_space_gain)
        self.Kp, self.Kv, self.Ki = (tuple(float(x) for x in v) for v in (K_ph, K_vh, K_ih))
        self.ik = RedundantIKF(arm, q_rest, null_space_gain)
        self._out = (None, None)         # (q, kinf(q)) of the last output

    def initial(self, q0, x_s0) -> MasterStateN:
        q0 = tuple(float(v) for v in q0)
        z = (0.0,) * self.n
        return MasterStateN(q0, z, z, 0.0, 0.0, tuple(x_s0), q0)

    def output(self, st, k: int) -> MasterCommand:
        x, y, jx, jy = kin = self.arm.kinf(st.q)
        self._out = (st.q, kin)                  # the next step starts from this state
        qd = st.qd
        return MasterCommand((x, y), (sum([a * b for a, b in zip(jx, qd)]),
                                      sum([a * b for a, b in zip(jy, qd)])), self.force(k * self.dt))

    def step(self, st, fb: SlaveFeedback, k: int, render: bool = True):
        arm, dt = self.arm, self.dt
        x_d, lam_sd, q_d, qd_d = self._intent(st, k)
        lam_hat = fb.lambda_hat
        j0, j1 = jhat = tuple(fb.jhat)
        lam_v = (self.kFv * lam_hat + self.kFh * lam_sd - self.kFiv * st.dF_vs
                 - self.kFih * st.dF_vd) / (self.kFv + self.kFh) if render else 0.0
        q = st.q
        key, kin = self._out
        xm, ym, jx, jy = kin if key == q else arm.kinf(q)
        jv = [j0 * p + j1 * r for p, r in zip(jx, jy)]                      # Jhat_v
        jj = sum([v * v for v in jv])
        e = [a - b for a, b in zip(q, q_d)]
        pe = [a * b for a, b in zip(self.Kp, e)]
        ie = [a * b for a, b in zip(self.Ki, st.int_e)]
        r = [kv * v - p - i for kv, v, p, i in zip(self.Kv, qd_d, pe, ie)]
        xs = tuple(fb.x_s)
        sa0, sa1 = st.x_sa
        dx0, dx1 = xs[0] - sa0, xs[1] - sa1
        if render:
            v_n = self.eta * (j0 * dx0 + j1 * dx1)                             # Jhat xd_sa
            u = tangent_normal_velocity_f(jv, jj, self.Kv, r, v_n)
        else:
            u = [a / b for a, b in zip(r, self.Kv)]
        qn = [a + dt * b for a, b in zip(q, u)]
        fa = self.fa
        san0, san1 = sa0 + fa * dx0, sa1 + fa * dx1
        if render:                                                        # pin to the virtual surface
            xn, yn, kx, ky = arm.kinf(qn)
            g = [j0 * p + j1 * r_ for p, r_ in zip(kx, ky)]
            c = (j0 * (xn - san0) + j1 * (yn - san1)) / sum([v * v for v in g])
            qn = [a - b * c for a, b in zip(qn, g)]
        qn = tuple(qn)
        phi_v = j0 * (xm - sa0) + j1 * (ym - sa1)                        # (26)
        h = [p + kv * (a - b) + i for p, kv, a, b, i in zip(pe, self.Kv, u, qd_d, ie)]   # (34)
        fh = self.kFh * (lam_v - lam_sd) + self.kFih * st.dF_vd
        c = sum([a * b for a, b in zip(jv, h)]) / jj
        tau_h = tuple([a - b * c + b * fh for a, b in zip(h, jv)])
        gdt = dt if render else 0.0
        new = MasterStateN(qn, tuple([(a - b) / dt for a, b in zip(qn, q)]),
                           tuple([a + dt * b for a, b in zip(st.int_e, e)]),
                           st.dF_vd + gdt * (lam_v - lam_sd), st.dF_vs + gdt * (lam_v - lam_hat),
                           (san0, san1), q_d)
        diag = (tuple(x_d) + q_d + q + (xm, ym, lam_sd, lam_v, st.dF_vd, st.dF_vs, sa0, sa1, phi_v)
                + tau_h + (lam_hat,) + jhat + xs)
        return new, diag
