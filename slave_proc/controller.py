"""The slave controller: observer + surface estimator + hybrid position/force law.

One tick (period dt), inputs: measured joint positions q [rad] and the latest master
command (x_m [m], xd_m [m/s], lambda_sd [N]).  Order within the tick:

1. H(q), N(q, q2hat), x_s = x(q), J(q)                     (one ``arm.terms`` call)
2. f = J^-T H zhat_1, lambda_hat = |f|                      (18)
3. Jhat_s = Jhat J(q), Jhat_s^+ , Qhat_s                    (21)
4. q_sd = IK(x_m) on the configured elbow branch, qd_sd = J(q_sd)^-1 xd_m       (22)
5. tau = -K_ps e_s - K_vs (q2hat - qd_sd) - Qhat_s K_is int e_s
         - Jhat_s^T lambda_sd + Jhat_s^+ k_Fis dFbar_s                           (23)-(25)
6. integrals: int e_s += dt e_s, dFbar_s += dt (lambda_hat - lambda_sd)
7. Jhat <- estimator step with f                             (19)
8. observer step with (q, tau)                               (13)-(17)

Outputs: tau [N m] to the plant, feedback (lambda_hat [N], Jhat, x_s [m], xd_s_hat [m/s])
to the master, and a diagnostics row for the record.  State: observer, Jhat, the two
integrals and the last good q_sd (kept when x_m is out of reach).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.linalg import Vec
from common.schema import MasterCommand, SlaveFeedback

from .estimator import GradientEstimator, GradientEstimatorF, GradientEstimatorN
from .observer import (GPIObserver, GPIObserverF, GPIObserverN, ObserverState, force_estimate2,
                       force_estimate_f, force_estimate_n, observer_columns)


class SlaveState(NamedTuple):
    obs: ObserverState
    jhat: Vec
    int_e: Vec
    dFbar: float
    q_sd: Vec
    ik_failures: int


class SlaveController:
    def __init__(self, arm, lambdas, gamma, epsilon, K_ps, K_vs, K_is, k_Fis, elbow: str, dt: float):
        if arm.n != 2:
            raise ValueError("the slave controller is written for 2-link arms")
        self.arm = arm
        self.n, self.dim = arm.n, 2
        self.obs = GPIObserver(arm, lambdas, dt)
        self.est = GradientEstimator(gamma, epsilon, dt)
        self.Kp, self.Kv, self.Ki = tuple(K_ps), tuple(K_vs), tuple(K_is)
        self.kF = float(k_Fis)
        self.elbow = -1 if elbow == "up" else 1
        self.dt = dt

    @classmethod
    def from_scenario(cls, sc):
        return cls(*_common_args(sc), sc.slave.controller.elbow, sc.run.period_s)

    def initial(self, q0: Vec, jhat0: Vec) -> SlaveState:
        n = self.n
        return SlaveState(self.obs.initial(q0), tuple(jhat0), (0.0,) * n, 0.0, tuple(q0), 0)

    def initial_feedback(self, q0: Vec, jhat0: Vec) -> SlaveFeedback:
        return SlaveFeedback(0.0, tuple(jhat0), self.arm.fk(q0), (0.0, 0.0))

    def step(self, st: SlaveState, q: Vec, cmd: MasterCommand):
        """One tick; returns (state', tau, feedback, diagnostics row)."""
        arm, dt = self.arm, self.dt
        obs = st.obs
        q0, q1 = q
        w0, w1 = obs.q2hat
        H00, H01, H11, N0, N1, xs, ys, J00, J01, J10, J11, _, _ = arm.terms2(q0, q1, w0, w1)
        fx, fy, lam_hat = force_estimate2(H00, H01, H11, J00, J01, J10, J11, obs.z[0])   # (18)
        jx, jy = st.jhat
        js0, js1 = jx * J00 + jy * J10, jx * J01 + jy * J11                  # (21)
        jj = js0 * js0 + js1 * js1
        jp0, jp1 = js0 / jj, js1 / jj                                         # Jhat_s^+
        # desired joint motion from the master pose (22)
        q_sd, fails = st.q_sd, st.ik_failures
        try:
            q_sd = arm.ik(cmd.x_m, self.elbow)
        except ValueError:
            fails += 1
        _, _, D00, D01, D10, D11 = arm.fkj2(q_sd[0], q_sd[1])
        xdm0, xdm1 = cmd.xd_m
        detD = D00 * D11 - D01 * D10
        qdd0 = (D11 * xdm0 - D01 * xdm1) / detD
        qdd1 = (D00 * xdm1 - D10 * xdm0) / detD
        e0, e1 = q0 - q_sd[0], q1 - q_sd[1]
        kp0, kp1 = self.Kp
        kv0, kv1 = self.Kv
        ki0, ki1 = self.Ki
        ie0, ie1 = st.int_e
        i0, i1 = ki0 * ie0, ki1 * ie1
        pi = js0 * i0 + js1 * i1
        lam_sd = cmd.lambda_sd
        fterm = self.kF * st.dFbar
        tau = (-kp0 * e0 - kv0 * (w0 - qdd0) - (i0 - jp0 * pi) - js0 * lam_sd + jp0 * fterm,
               -kp1 * e1 - kv1 * (w1 - qdd1) - (i1 - jp1 * pi) - js1 * lam_sd + jp1 * fterm)   # (23)
        int_e = (ie0 + dt * e0, ie1 + dt * e1)
        dFbar = st.dFbar + dt * (lam_hat - lam_sd)                            # (24)-(25)
        jhat = self.est.step(st.jhat, (fx, fy), lam_hat)                      # (19)
        obs_new = self.obs.step(obs, q, tau, ((H00, H01), (H01, H11)), (N0, N1))   # (13)-(17)
        xd_s = (J00 * w0 + J01 * w1, J10 * w0 + J11 * w1)
        fb = SlaveFeedback(lam_hat, st.jhat, (xs, ys), xd_s)
        zs = obs.z[0] + obs.z[1] if len(obs.z) == 2 else sum(obs.z, ())
        diag = (q0, q1, obs.qhat[0], obs.qhat[1], w0, w1) + zs + (
            lam_hat, fx, fy, jx, jy, tau[0], tau[1], q_sd[0], q_sd[1], e0, e1, st.dFbar,
            cmd.x_m[0], cmd.x_m[1], xdm0, xdm1, lam_sd, float(fails))
        return SlaveState(obs_new, jhat, int_e, dFbar, q_sd, fails), tau, fb, diag

    def diag_columns(self) -> list[str]:
        n, p, m = self.n, self.obs.p, range(self.dim)
        cols = observer_columns(n, p)
        cols += ["lambda_hat_n"] + [f"f_hat_n_{i}" for i in m] + [f"jhat_{i}" for i in m]
        cols += [f"tau_s_nm_{i}" for i in range(n)] + [f"q_sd_rad_{i}" for i in range(n)]
        cols += [f"e_s_rad_{i}" for i in range(n)]
        cols += (["dFbar_s_ns"] + [f"x_m_cmd_m_{i}" for i in m] + [f"xd_m_cmd_m_s_{i}" for i in m]
                 + ["lambda_sd_cmd_n", "ik_failures"])
        return cols


class SlaveControllerN(SlaveController):
    """The slave controller for n joints and a task space of dimension m (2 or 3), numpy.

    The same tick as ``SlaveController`` (module docstring) with the n-joint forms
    (docs/model.md, "n joints"):

    * (18)  f = (J J^T)^-1 J H zhat_1 (least squares; J^-T H zhat_1 for a square J)
    * (21)  Jhat_s = Jhat J (1 x n), Jhat_s^+ = Jhat_s^T / |Jhat_s|^2, Qhat_s = I - Jhat_s^+ Jhat_s
    * (22)  q_sd = IK(x_m) by ``common.ik.RedundantIK`` from the last q_sd (null-space pull
            towards the rest posture), qd_sd = J(q_sd)^+ xd_m (minimum norm)
    * (23)  tau = -K_ps e_s - K_vs (q2hat - qd_sd) - Qhat_s K_is int e_s - Jhat_s^T lambda_sd
            + Jhat_s^+ k_Fis dFbar_s  (+ g(q) with ``gravity_compensation``)
    """

    def __init__(self, arm, lambdas, gamma, epsilon, K_ps, K_vs, K_is, k_Fis, dt: float,
                 q_rest, null_space_gain: float = 0.002, gravity_compensation: bool = False):
        from common.ik import RedundantIK
        self.arm = arm
        self.n, self.dim = arm.n, arm.dim
        self.obs = GPIObserverN(arm, lambdas, dt)
        self.est = GradientEstimatorN(gamma, epsilon, dt)
        self.Kp, self.Kv, self.Ki = (np.array(v, dtype=float) for v in (K_ps, K_vs, K_is))
        self._mKp = -self.Kp
        self.kF = float(k_Fis)
        self.ik = RedundantIK(arm, q_rest, null_space_gain)
        self.gcomp = bool(gravity_compensation)
        self.dt = dt

    @classmethod
    def from_scenario(cls, sc):
        c = sc.slave.controller
        return cls(*_common_args(sc), sc.run.period_s, sc.arm.rest(), c.null_space_gain,
                   c.gravity_compensation)

    def _desired(self, st: SlaveState, cmd: MasterCommand):
        """(22): (q_sd, IK failures, qd_sd), q_sd = IK(x_m) from the last q_sd (kept, and
        the failure counted, when the IK fails) and qd_sd = J(q_sd)^+ xd_m."""
        q_sd, fails, Jsd = st.q_sd, st.ik_failures, None
        try:
            q_sd = self.ik.solve(cmd.x_m, q_sd)
            Jsd = self.ik.last_J
        except ValueError:
            fails += 1
        return q_sd, fails, self.ik.velocity(q_sd, cmd.xd_m, Jsd)

    def initial(self, q0, jhat0) -> SlaveState:
        q0 = np.array(q0, dtype=float)
        return SlaveState(self.obs.initial(q0), np.array(jhat0, dtype=float), np.zeros(self.n),
                          0.0, q0, 0)

    def initial_feedback(self, q0, jhat0) -> SlaveFeedback:
        m = self.dim
        return SlaveFeedback(0.0, tuple(jhat0), self.arm.fk(q0), (0.0,) * m)

    def step(self, st: SlaveState, q, cmd: MasterCommand):
        """One tick; returns (state', tau, feedback, diagnostics row)."""
        dt = self.dt
        obs = st.obs
        q = np.asarray(q, dtype=float)
        H, N, xs, J, _ = self.arm.dyn(q, obs.q2hat, jdq=False)
        lam_hat, f = force_estimate_n(J, H, obs.z[0])                      # (18)
        js = st.jhat.dot(J)                                                # (21)
        jp = js / float(js.dot(js))
        q_sd, fails, qd_sd = self._desired(st, cmd)                        # (22)
        e = q - q_sd
        i = self.Ki * st.int_e
        lam_sd = cmd.lambda_sd
        tau = (self._mKp * e - self.Kv * (obs.q2hat - qd_sd) - (i - jp * float(js.dot(i)))
               - js * lam_sd + jp * (self.kF * st.dFbar))                   # (23)
        if self.gcomp:
            tau = tau + self.arm.gravity(q)
        int_e = st.int_e + dt * e
        dFbar = st.dFbar + dt * (lam_hat - lam_sd)                         # (24)-(25)
        jhat = self.est.step(st.jhat, f, lam_hat)                          # (19)
        obs_new = self.obs.step(obs, q, tau, H, N)                         # (13)-(17)
        jh, tl = st.jhat.tolist(), tau.tolist()     # Python floats (faster to record and send)
        fb = SlaveFeedback(lam_hat, tuple(jh), tuple(xs.tolist()), tuple(J.dot(obs.q2hat).tolist()))
        zs = []
        for z in obs.z:
            zs += z.tolist()
        diag = tuple(q.tolist() + obs.qhat.tolist() + obs.q2hat.tolist() + zs + [lam_hat]
                     + f.tolist() + jh + tl + q_sd.tolist() + e.tolist() + [st.dFbar]) + (
            tuple(cmd.x_m) + tuple(cmd.xd_m) + (lam_sd, float(fails)))
        return SlaveState(obs_new, jhat, int_e, dFbar, q_sd, fails), tuple(tl), fb, diag


class SlaveControllerF(SlaveControllerN):
    """``SlaveControllerN`` for planar arms of any number of links on Python floats: the
    same tick with ``arm.dynf``, ``GPIObserverF``, ``force_estimate_f``,
    ``GradientEstimatorF`` and ``common.ik.RedundantIKF`` (states and outputs tuples)."""

    def __init__(self, arm, lambdas, gamma, epsilon, K_ps, K_vs, K_is, k_Fis, dt: float,
                 q_rest, null_space_gain: float = 0.002, gravity_compensation: bool = False):
        from common.ik import RedundantIKF
        super().__init__(arm, lambdas, gamma, epsilon, K_ps, K_vs, K_is, k_Fis, dt, q_rest,
                         null_space_gain, gravity_compensation)
        self.obs = GPIObserverF(arm, lambdas, dt)
        self.est = GradientEstimatorF(gamma, epsilon, dt)
        self.Kp, self.Kv, self.Ki = (tuple(float(x) for x in v) for v in (K_ps, K_vs, K_is))
        self._mKp = tuple(-k for k in self.Kp)
        self.ik = RedundantIKF(arm, q_rest, null_space_gain)

    def initial(self, q0, jhat0) -> SlaveState:
        q0 = tuple(float(v) for v in q0)
        return SlaveState(self.obs.initial(q0), tuple(jhat0), (0.0,) * self.n, 0.0, q0, 0)

    def step(self, st: SlaveState, q, cmd: MasterCommand):
        """One tick; returns (state', tau, feedback, diagnostics row)."""
        dt = self.dt
        obs = st.obs
        w = obs.q2hat
        H, N, xs, ys, jx, jy, _, _ = self.arm.dynf(q, w, False)
        lam_hat, f = force_estimate_f(jx, jy, H, obs.z[0])                   # (18)
        j0, j1 = st.jhat
        js = [j0 * p + j1 * r for p, r in zip(jx, jy)]                       # (21)
        jj = sum([v * v for v in js])
        q_sd, fails, qd_sd = self._desired(st, cmd)                          # (22)
        e = [a - b for a, b in zip(q, q_sd)]
        i = [k * v for k, v in zip(self.Ki, st.int_e)]
        ji = sum([a * b for a, b in zip(js, i)])
        lam_sd = cmd.lambda_sd
        fterm = self.kF * st.dFbar
        tau = tuple([mkp * ei - kv * (wi - vi) - (ii - (s / jj) * ji) - s * lam_sd + (s / jj) * fterm
                     for mkp, ei, kv, wi, vi, ii, s in zip(self._mKp, e, self.Kv, w, qd_sd, i, js)])  # (23)
        if self.gcomp:
            tau = tuple([t + g for t, g in zip(tau, self.arm.gravity(q))])
        int_e = tuple([a + dt * b for a, b in zip(st.int_e, e)])
        dFbar = st.dFbar + dt * (lam_hat - lam_sd)                          # (24)-(25)
        jhat = self.est.step(st.jhat, f, lam_hat)                           # (19)
        obs_new = self.obs.step(obs, q, tau, H, N)                          # (13)-(17)
        xd_s = (sum([a * b for a, b in zip(jx, w)]), sum([a * b for a, b in zip(jy, w)]))
        fb = SlaveFeedback(lam_hat, st.jhat, (xs, ys), xd_s)
        diag = (tuple(q) + obs.qhat + w + sum(obs.z, ()) + (lam_hat,) + f + st.jhat + tau
                + tuple(q_sd) + tuple(e) + (st.dFbar,) + tuple(cmd.x_m) + tuple(cmd.xd_m)
                + (lam_sd, float(fails)))
        return SlaveState(obs_new, jhat, int_e, dFbar, q_sd, fails), tau, fb, diag


def _common_args(sc):
    """(arm, lambdas, gamma, epsilon, K_ps, K_vs, K_is, k_Fis) of a scenario."""
    s = sc.slave
    c = s.controller
    return (sc.arm.build(), s.observer.lambdas(), s.estimator.gamma, s.estimator.epsilon_n,
            c.K_ps, c.K_vs, c.K_is, c.k_Fis)


def make_slave_controller(sc):
    """The slave controller of a scenario: the 2-link fast path for the paper arm, the
    float path for other planar arms, numpy for URDF arms."""
    if sc.is_paper_arm:
        return SlaveController.from_scenario(sc)
    if sc.arm.kind == "planar":
        return SlaveControllerF.from_scenario(sc)
    return SlaveControllerN.from_scenario(sc)
