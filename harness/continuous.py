"""Independent continuous-time model of the whole closed loop, for cross-checking the 1 kHz run.

The tick-driven components (``plant_proc``, ``slave_proc``, ``master_proc``) discretise the
paper's scheme: zero-order-held torque, RK4 plant with projection, Euler observer and
integrals, exact-per-tick gradient estimator, explicit-Euler master with a Newton pin on the
virtual surface.  This module writes the *same* closed loop directly from the paper's
equations as one ODE and integrates it with ``scipy.integrate.solve_ivp``; it shares only the
arm model (``common.arm.PlanarArm``: H, N = C qd + D qd + g, FK, J, Jdot qd, IK), the surface
(``common.surface``) and the human's intentions (``common.trajectory``) with the discrete
code, never its step functions.  All links have zero delay and the torque is continuous, so
the differences to the 1 kHz run are the discretisation only.

State (25 scalars for p = 2; layout in ``ContinuousLoop.sl``):

  plant      q_s, qd_s                                     (2), constrained, Baumgarte below
  observer   qhat, q2hat, zhat_1 .. zhat_p                 (13)-(17)
  estimator  Jhat (unit row, task space)                   (19) as an ODE
  slave      int e_s, dFbar_s                              (23)-(25)
  master     q_m, x_sa, int e_m, dF_vd, dF_vs              (27), (33), (36), ideal master

Algebraic relations evaluated at every instant, in causal order:

  slave   x_s = x(q_s);  f = J_s^-T H_s zhat_1,  lambda_hat = |f|                    (18)
          Jhat_s = Jhat J_s,  Qhat_s = I - Jhat_s^+ Jhat_s                            (21)
          Jhat' = gamma/(lambda_hat + eps) (I - Jhat^+ Jhat) f                        (19)
  master  x_d(t), qd_d = J(q_d)^-1 xd_d, q_d = IK(x_d), lambda_sd(t)                  (34)-(36)
          lambda_v = (k_Fv lambda_hat + k_Fh lambda_sd - k_Fiv dF_vs - k_Fih dF_vd)
                     / (k_Fv + k_Fh)                           (normal part of (62), (66))
          Jhat_v = Jhat J(q_m);  phi_v = Jhat (x_m - x_sa);  xd_sa = eta (x_s - x_sa)  (26)-(27)
          v_n = Jhat xd_sa - Jhat' (x_m - x_sa) - beta_m phi_v     (keeps d/dt phi_v = -beta_m phi_v)
          (Qhat_v K_vh + Phat_v) qd_m = Qhat_v (K_vh qd_d - K_ph e_m - K_ih int e_m) + Jhat_v^+ v_n
                                                                   (tangential part (67))
  slave   q_sd = IK(x_m), qd_sd = J(q_sd)^-1 xd_m, xd_m = J(q_m) qd_m                 (22)
          tau = -K_ps e_s - K_vs (q2hat - qd_sd) - Qhat_s K_is int e_s
                - Jhat_s^T lambda_sd + Jhat_s^+ k_Fis dFbar_s                         (23)
  plant   H qdd + N = tau + J_phi^T lambda,  J_phi = grad phi(x)^T J                  (2)
          lambda = -(J_phi H^-1 J_phi^T)^-1 [J_phi H^-1 (tau - N) + Jdot_phi qd
                                             + 2 alpha phid + beta^2 phi]
          (Baumgarte; lambda > 0 pushes the tip out of the surface)

Solver: LSODA (ODEPACK's automatic Adams / BDF switching) by default.  The linearised loop
(finite-difference Jacobian along the paper run) has its fastest modes at -500 .. -830 1/s
(eta = 500 1/s, the slave's K_vs/H and K_ps/H modes, the Baumgarte and beta_m poles at
-100 1/s, the observer at -40 rad/s) next to integrator modes at ~0: mildly stiff.  At
rtol = 1e-8 an explicit DOP853 takes steps of ~3 ms, i.e. h |lambda_max| ~ 2, already near
its stability boundary, so an explicit method is partly stability-limited, whereas a fully
implicit Radau pays for Jacobians it hardly needs.  LSODA needed ~3000 right-hand sides
for 3 s (DOP853 ~9400, Radau ~9100) and was the most accurate of the three against a
Radau rtol = 1e-10 solution (|x_s| 2e-11 m, lambda 3e-7 N; DOP853: 2e-10 m, 1.5e-4 N in
lambda_s at one dense-output sample).  ``method="DOP853"`` / ``"Radau"`` give a second
opinion (tests/test_continuous.py compares DOP853 with LSODA).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from common.trajectory import DesiredForce, make_path

#: Baumgarte stabilisation of the plant constraint (phidd + 2 a phid + b^2 phi = 0) [1/s]
BAUMGARTE_ALPHA = 100.0
BAUMGARTE_BETA = 100.0
#: stabilisation of the master's virtual surface (d/dt phi_v = -BETA_M phi_v) [1/s]
BETA_M = 100.0

OUTPUT_COLUMNS = ["t_s", "x_s_m_0", "x_s_m_1", "x_m_m_0", "x_m_m_1", "lambda_s_n",
                  "lambda_sd_n", "lambda_hat_n", "lambda_v_n", "jhat_0", "jhat_1",
                  "n_true_0", "n_true_1"]
#: further columns (same names as the record where the record has them)
EXTRA_COLUMNS = ["q_s_rad_0", "q_s_rad_1", "qd_s_rad_s_0", "qd_s_rad_s_1",
                 "q2hat_rad_s_0", "q2hat_rad_s_1", "qhat_rad_0", "qhat_rad_1",
                 "zhat1_0", "zhat1_1", "tau_s_nm_0", "tau_s_nm_1", "q_m_rad_0", "q_m_rad_1",
                 "x_sa_m_0", "x_sa_m_1", "dFbar_s_ns", "dF_vd_ns", "dF_vs_ns", "phi_m",
                 "phi_v_m", "x_d_m_0", "x_d_m_1"]


_I2 = np.eye(2)


def _inv2(A: np.ndarray) -> np.ndarray:
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return np.array([[A[1, 1], -A[0, 1]], [-A[1, 0], A[0, 0]]]) / det


def _solve2(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return np.array([A[1, 1] * b[0] - A[0, 1] * b[1], A[0, 0] * b[1] - A[1, 0] * b[0]]) / det


class ContinuousLoop:
    """The closed loop of a scenario as ``dy/dt = f(t, y)``; see the module docstring."""

    def __init__(self, sc, alpha: float = BAUMGARTE_ALPHA, beta: float = BAUMGARTE_BETA,
                 beta_m: float = BETA_M):
        self.sc = sc
        self.arm = sc.arm.build()
        self.marm = (sc.master.arm or sc.arm).build()
        if self.arm.n != 2:
            raise ValueError("the continuous model is written for 2-link arms")
        self.surf = sc.surface.build()
        s, m, h = sc.slave, sc.master, sc.human
        self.lam = np.array(s.observer.lambdas(), dtype=float)     # lambda_0 .. lambda_{p+1}
        self.p = len(self.lam) - 2
        self.gamma, self.eps = s.estimator.gamma, s.estimator.epsilon_n
        c = s.controller
        self.Kps, self.Kvs, self.Kis = (np.diag(np.asarray(v, float)) for v in (c.K_ps, c.K_vs, c.K_is))
        self.kFis = c.k_Fis
        self.elbow_s = -1 if c.elbow == "up" else 1
        self.Kph, self.Kvh, self.Kih = (np.diag(np.asarray(v, float)) for v in (h.K_ph, h.K_vh, h.K_ih))
        self.kFh, self.kFih, self.kFv, self.kFiv = h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv
        self.elbow_h = -1 if h.elbow == "up" else 1
        self.eta = m.eta_per_s
        self.path, self.force = make_path(h.path), DesiredForce(h.force)
        self.a2, self.b2 = 2.0 * alpha, beta * beta
        self.beta_m = beta_m
        n, p = 2, self.p
        # state layout
        sl, i = {}, 0
        for name, size in (("q", n), ("qd", n), ("qhat", n), ("q2hat", n), ("z", n * p),
                           ("jhat", 2), ("ie_s", n), ("dFbar", 1), ("q_m", n), ("x_sa", 2),
                           ("ie_m", n), ("dF_vd", 1), ("dF_vs", 1)):
            sl[name] = slice(i, i + size)
            i += size
        self.sl, self.size = sl, i

    # ------------------------------------------------------------------ initial state
    def initial_state(self) -> np.ndarray:
        """As common/initial.py: everything at rest, master = slave = the human's start point
        (slave tip on the surface), observer at the measured q with zero velocity and
        disturbance, Jhat = slave.estimator.initial_gradient, all integrals zero."""
        sc, sl = self.sc, self.sl
        x0 = np.array(sc.human.path.start_m, float)
        q0 = np.array(self.arm.ik(tuple(x0), self.elbow_s), float)
        y = np.zeros(self.size)
        y[sl["q"]] = q0
        y[sl["qhat"]] = q0
        y[sl["jhat"]] = sc.slave.estimator.initial_gradient
        y[sl["q_m"]] = q0
        y[sl["x_sa"]] = x0
        return y

    # ------------------------------------------------------------------ right-hand side
    def rhs(self, t: float, y: np.ndarray, diag: dict | None = None) -> np.ndarray:
        sl, arm, n, p, lam = self.sl, self.arm, 2, self.p, self.lam
        q, qd = y[sl["q"]], y[sl["qd"]]
        qhat, q2hat = y[sl["qhat"]], y[sl["q2hat"]]
        z = y[sl["z"]].reshape(p, n)
        jhat = y[sl["jhat"]]
        ie_s, dFbar = y[sl["ie_s"]], y[sl["dFbar"]][0]
        q_m, x_sa, ie_m = y[sl["q_m"]], y[sl["x_sa"]], y[sl["ie_m"]]
        dF_vd, dF_vs = y[sl["dF_vd"]][0], y[sl["dF_vs"]][0]
        tq, tqd = tuple(q), tuple(qd)

        # ---- slave side, from the measured q_s and the observer state
        Tp = arm.terms(tq, tqd)                        # true (plant) terms at (q_s, qd_s)
        H = np.array(Tp.H)
        J = np.array(Tp.J)
        x_s = np.array(Tp.x)
        N_obs = np.array(arm.terms(tq, tuple(q2hat)).N)  # N(q_s, q2hat)
        f = _solve2(J.T, H @ z[0])                     # (18): f = J^-T H zhat_1
        lam_hat = math.hypot(f[0], f[1])
        jj = jhat @ jhat
        Qx = _I2 - np.outer(jhat, jhat) / jj     # Qhat_xs
        jhat_dot = (self.gamma / (lam_hat + self.eps)) * (Qx @ f)     # (19)
        js = jhat @ J                                   # Jhat_s (21)
        js_pinv = js / (js @ js)
        Qs = _I2 - np.outer(js_pinv, js)

        # ---- master (ideal): human's intention, force balance, tangential motion
        x_d, xd_d = self.path(t)
        q_d = np.array(self.marm.ik(x_d, self.elbow_h))
        qd_d = _solve2(np.array(self.marm.jacobian(tuple(q_d))), np.asarray(xd_d))
        lam_sd = self.force(t)
        lam_v = (self.kFv * lam_hat + self.kFh * lam_sd - self.kFiv * dF_vs
                 - self.kFih * dF_vd) / (self.kFv + self.kFh)
        Jm = np.array(self.marm.jacobian(tuple(q_m)))
        x_m = np.array(self.marm.fk(tuple(q_m)))
        jv = jhat @ Jm                                   # Jhat_v
        jv_pinv = jv / (jv @ jv)
        Pv = np.outer(jv_pinv, jv)
        Qv = _I2 - Pv
        xd_sa = self.eta * (x_s - x_sa)                 # (27)
        dxv = x_m - x_sa
        phi_v = jhat @ dxv                              # (26) with x_sd = x_m
        v_n = jhat @ xd_sa - jhat_dot @ dxv - self.beta_m * phi_v
        e_m = q_m - q_d
        r = self.Kvh @ qd_d - self.Kph @ e_m - self.Kih @ ie_m
        qd_m = _solve2(Qv @ self.Kvh + Pv, Qv @ r + jv_pinv * v_n)
        xd_m = Jm @ qd_m

        # ---- slave control law (22)-(25)
        q_sd = np.array(arm.ik(tuple(x_m), self.elbow_s))
        qd_sd = _solve2(np.array(arm.jacobian(tuple(q_sd))), xd_m)
        e_s = q - q_sd
        tau = (-self.Kps @ e_s - self.Kvs @ (q2hat - qd_sd) - Qs @ (self.Kis @ ie_s)
               - js * lam_sd + js_pinv * (self.kFis * dFbar))

        # ---- plant: constrained dynamics (2) with Baumgarte-stabilised multiplier
        phi, gx, gy, hxx, hxy, hyy = self.surf.eval(x_s[0], x_s[1])
        ngrad = np.array([gx, gy])
        jphi = ngrad @ J
        xd_s = J @ qd
        Hs = np.array([[hxx, hxy], [hxy, hyy]])
        jdphi_qd = xd_s @ Hs @ xd_s + ngrad @ np.array(Tp.Jdot_qd)
        Hinv = _inv2(H)
        N = np.array(Tp.N)
        a_free = Hinv @ (tau - N)
        w = Hinv @ jphi
        lam_s = -(jphi @ a_free + jdphi_qd + self.a2 * (jphi @ qd) + self.b2 * phi) / (jphi @ w)
        qdd = a_free + w * lam_s

        # ---- observer (13)-(17)
        qt = q - qhat
        dz = np.empty((p, n))
        for i in range(p - 1):
            dz[i] = z[i + 1] + lam[p - 1 - i] * qt
        dz[p - 1] = lam[0] * qt
        dqhat = q2hat + lam[p + 1] * qt
        dq2hat = Hinv @ (tau - N_obs) + z[0] + lam[p] * qt

        dy = np.empty_like(y)
        dy[sl["q"]] = qd
        dy[sl["qd"]] = qdd
        dy[sl["qhat"]] = dqhat
        dy[sl["q2hat"]] = dq2hat
        dy[sl["z"]] = dz.ravel()
        dy[sl["jhat"]] = jhat_dot
        dy[sl["ie_s"]] = e_s
        dy[sl["dFbar"]] = lam_hat - lam_sd              # (24)-(25)
        dy[sl["q_m"]] = qd_m
        dy[sl["x_sa"]] = xd_sa
        dy[sl["ie_m"]] = e_m
        dy[sl["dF_vd"]] = lam_v - lam_sd                # (36)
        dy[sl["dF_vs"]] = lam_v - lam_hat               # (33)
        if diag is not None:
            diag.update(x_s=x_s, x_m=x_m, lambda_s=lam_s, lambda_sd=lam_sd, lambda_hat=lam_hat,
                        lambda_v=lam_v, jhat=jhat, n_true=ngrad, q=q, qd=qd, q2hat=q2hat,
                        qhat=qhat, z1=z[0], tau=tau, q_m=q_m, x_sa=x_sa, dFbar=dFbar,
                        dF_vd=dF_vd, dF_vs=dF_vs, phi=phi, phi_v=phi_v, x_d=np.asarray(x_d))
        return dy


def simulate_continuous(sc, t_end: float, rtol: float = 1e-8, atol: float = 1e-10,
                        method: str = "LSODA", extra: bool = False) -> dict:
    """Integrate the continuous closed loop over [0, t_end] and sample it at the tick times
    t_k = k * sc.run.period_s, k = 0 .. K-1 with K = round(t_end / period) (the rows a
    reference run of K ticks records).  Returns a dict of numpy arrays with the record's
    column names (``OUTPUT_COLUMNS``; with ``extra`` also ``EXTRA_COLUMNS``) plus the
    solver statistics under ``"_info"`` (method, nfev, wall time)."""
    import time

    loop = ContinuousLoop(sc)
    dt = sc.run.period_s
    K = int(round(t_end / dt))
    t_eval = np.arange(K) * dt
    y0 = loop.initial_state()
    t0 = time.perf_counter()
    sol = solve_ivp(loop.rhs, (0.0, t_end), y0, method=method, t_eval=t_eval, rtol=rtol,
                    atol=atol)
    wall = time.perf_counter() - t0
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    cols = OUTPUT_COLUMNS + (EXTRA_COLUMNS if extra else [])
    out = {c: np.empty(K) for c in cols}
    out["t_s"][:] = t_eval
    d: dict = {}
    vec = {"x_s_m": "x_s", "x_m_m": "x_m", "jhat": "jhat", "n_true": "n_true", "q_s_rad": "q",
           "qd_s_rad_s": "qd", "q2hat_rad_s": "q2hat", "qhat_rad": "qhat", "zhat1": "z1",
           "tau_s_nm": "tau", "q_m_rad": "q_m", "x_sa_m": "x_sa", "x_d_m": "x_d"}
    sca = {"lambda_s_n": "lambda_s", "lambda_sd_n": "lambda_sd", "lambda_hat_n": "lambda_hat",
           "lambda_v_n": "lambda_v", "dFbar_s_ns": "dFbar", "dF_vd_ns": "dF_vd",
           "dF_vs_ns": "dF_vs", "phi_m": "phi", "phi_v_m": "phi_v"}
    for k in range(K):
        loop.rhs(t_eval[k], sol.y[:, k], d)
        for c in cols:
            if c == "t_s":
                continue
            if c in sca:
                out[c][k] = d[sca[c]]
            else:
                out[c][k] = d[vec[c[:-2]]][int(c[-1])]
    out["_info"] = {"method": method, "nfev": int(sol.nfev), "njev": int(getattr(sol, "njev", 0)),
                    "wall_time_s": wall, "rtol": rtol, "atol": atol}
    return out
