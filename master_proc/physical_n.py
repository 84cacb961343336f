"""The realisable master (``physical.PhysicalMaster``) for n-joint arms, numpy.

The same tick as the 2-link device (``master_proc/physical.py``, docs/master.md) written for a
device of n joints and a task space of dimension m (2 or 3), with the arm interface of the
n-joint cores (``dyn(q, qd) -> (H, N, x, J, Jdot qd)``, ``fkj(q) -> (x, J)``, numpy arrays:
``common.arm.PlanarArm`` and ``common.pinarm.PinArm``):

* the human (34) in joint space, as ``IdealMasterN``: q_d = IK(x_d) from
  ``common.ik.RedundantIK`` seeded with the last q_d, qd_d = J(q_d)^+ xd_d; on the handle
  tau_h = r - Jhat_v^+ (Jhat_v r) + Jhat_v^T (f_h + b_h Jhat_v qd), r = K_ph (q - q_d - qd_d s)
  + K_vh (qd - qd_d) + K_ih int e_m, Jhat_v = Jhat J(q) (1 x n), Jhat_v^+ = Jhat_v^T / |Jhat_v|^2;
* the virtual surface (26)-(29) with dot products over m dimensions;
* the updates of (30) (``explicit``, ``iterated``, ``implicit``) with H^-1 applied by a linear
  solve (n x n): p = H^-1 (tau_b - N) + e_hat, w = H^-1 Jhat_v^T, g = k_Fv Jhat_v w;
* the device (1) integrated by classical RK4 (``device_substeps``), torque held over the tick.

On the 2-link paper arm it computes what ``PhysicalMaster`` computes, to rounding (a test
checks every variant tick by tick).  The device of an n-joint scenario is the slave arm's own
model (as a Franka used as the master of a Franka); docs/master.md, *n-joint arms*.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.schema import MasterCommand, SlaveFeedback
from common.trajectory import DesiredForce, make_path

from .master import IdealMasterN
from .physical import PhysicalMaster, variant_kwargs


class PhysicalMasterStateN(NamedTuple):
    q: np.ndarray           # device joint positions [rad]
    qd: np.ndarray          # device joint velocities [rad/s]
    int_e: np.ndarray       # int e_m [rad s]
    dF_vd: float            # (36) [N s]
    dF_vs: float            # (33) [N s]
    x_sa: np.ndarray        # filtered slave position (27) [m]
    lam_v: float            # lambda_v of the last tick [N]
    qd_prev: np.ndarray     # measured joint velocities of the last tick [rad/s]
    acc_f: np.ndarray       # (filtered) acceleration estimate [rad/s^2]
    acc_model: np.ndarray   # H^-1 (tau_m - N) of the last tick [rad/s^2]
    jhat_prev: np.ndarray   # Jhat of the last feedback
    started: bool           # False before the first step (no history yet)
    q_d: np.ndarray         # the human's desired joints of the last tick (the IK's seed)


class PhysicalMasterN:
    """Same interface as ``PhysicalMaster`` (``initial``, ``output``, ``step``,
    ``diag_columns``, ``from_scenario``, ``force``)."""

    surface_accel = False           # as PhysicalMaster.surface_accel (xdd_sa = 0)

    def __init__(self, arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, alpha, xi, wn,
                 path, force, dt: float, q_rest, null_space_gain: float = 0.002,
                 update: str = "implicit", iterations: int = 1, inertia_compensation: float = 0.0,
                 human_normal_damping: float = 0.0, accel_filter_hz: float = 0.0,
                 substeps: int = 1, kind: str = "physical"):
        from common.ik import RedundantIK
        PhysicalMaster._configure(self, arm, dt, kind, k_Fh, k_Fih, k_Fv, k_Fiv, eta, alpha, xi, wn,
                                  path, force, update, iterations, inertia_compensation,
                                  human_normal_damping, accel_filter_hz, substeps)
        self.dim = arm.dim
        self.Kp, self.Kv, self.Ki = (np.array(v, dtype=float) for v in (K_ph, K_vh, K_ih))
        self.ik = RedundantIK(arm, q_rest, null_space_gain)

    @classmethod
    def from_scenario(cls, sc):
        """The device is the slave arm's model (``master.arm`` is refused for n-joint arms)."""
        h, m = sc.human, sc.master
        return cls(sc.arm.build(), h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv,
                   m.eta_per_s, m.alpha_v, m.xi, m.omega_n_rad_s, make_path(h.path),
                   DesiredForce(h.force), sc.run.period_s, sc.arm.rest(), h.null_space_gain,
                   **variant_kwargs(m))

    def initial(self, q0, x_s0) -> PhysicalMasterStateN:
        q0 = np.array(q0, dtype=float)
        z = np.zeros(self.n)
        return PhysicalMasterStateN(q0, z, z, 0.0, 0.0, np.array(x_s0, dtype=float), 0.0, z, z, z,
                                    np.zeros(self.dim), False, q0)

    def output(self, st, k: int) -> MasterCommand:
        """The master command of tick k: the device's measured pose (no feedthrough)."""
        x, J = self.arm.fkj(st.q)
        return MasterCommand(tuple(x.tolist()), tuple((J @ st.qd).tolist()), self.force(k * self.dt))

    def _intent(self, st, k: int):
        """(x_d, q_d, qd_d, lambda_sd) at tick k: ``IdealMasterN._intent``'s human."""
        x_d, lam_sd, q_d, qd_d = IdealMasterN._intent(self, st, k)
        return tuple(x_d), q_d, qd_d, lam_sd

    multiplier = PhysicalMaster.multiplier      # the update of (30), on floats as there

    # ------------------------------------------------------------------ one tick
    def step(self, st, fb: SlaveFeedback, k: int, render: bool = True):
        arm, dt = self.arm, self.dt
        x_d, q_d, vd, lam_sd = self._intent(st, k)
        lam_hat = fb.lambda_hat
        jhat = np.array(fb.jhat, dtype=float)
        xs = np.array(fb.x_s, dtype=float)
        sa = st.x_sa
        # ---- measurements and the device model at the start of the tick
        q, v = st.q, st.qd
        H, N, xm, J, c = arm.dyn(q, v)
        if st.started:
            af = st.acc_f + self.beta * ((v - st.qd_prev) / dt - st.acc_f)
            jdot = (jhat - st.jhat_prev) / dt
            eh = af - st.acc_model                                      # unexplained accel
        else:
            af, jdot, eh = np.zeros(self.n), np.zeros(self.dim), np.zeros(self.n)
        xdm = J @ v
        jv = jhat @ J                                                   # Jhat_v
        jj = float(jv @ jv)
        fa = self.fa
        xds = fa * (xs - sa) / dt                                       # mean xd_sa over the tick
        xdds = self.eta * (np.array(fb.xd_s, dtype=float) - xds) if self.surface_accel else np.zeros(self.dim)
        cH, kFv = self.cH, self.kFv
        fext = -kFv * lam_hat + self.kFiv * st.dF_vs if render else 0.0
        tb = N + cH * (H @ af) - jv * fext
        dx, dv = xm - sa, xdm - xds
        lam = phi = phid = phidd = 0.0
        if render:
            phi = float(jhat @ dx)                                      # (26)
            phid = float(jhat @ dv) + float(jdot @ dx)
            if self.update == "explicit":
                ax = J @ af + c
                phidd = float(jhat @ (ax - xdds)) + 2.0 * float(jdot @ dv)
                lam = self.multiplier(st.lam_v, phi, phid, phidd)
            else:
                # predicted joint acceleration at lambda = 0 and its sensitivity to lambda
                pw = np.linalg.solve(H, np.column_stack((tb - N, jv)))
                p, w = pw[:, 0] + eh, pw[:, 1]                          # H^-1 (tb - N) + e_hat, H^-1 Jhat_v^T
                g = kFv * float(jv @ w)
                ax = J @ p + c
                phidd0 = float(jhat @ (ax - xdds)) + 2.0 * float(jdot @ dv)
                lam = self.multiplier(st.lam_v, phi, phid, phidd0, g)
                phidd = phidd0 - g * lam
        else:
            phi = float(jhat @ dx)
        tm = tb - jv * (kFv * lam)                                      # (31), measurable terms
        am = np.linalg.solve(H, tm - N)
        # ---- the human (34) on the handle, the device (1), over the tick
        Kp, Kv = self.Kp, self.Kv
        i_e = self.Ki * st.int_e
        if render:
            fh = self.kFh * (lam - lam_sd) + self.kFih * st.dF_vd
            pj, bh = jv / jj, self.bh                                   # Jhat_v^+
        else:
            fh, pj, bh = 0.0, np.zeros(self.n), 0.0
        h = dt / self.substeps
        dyn = arm.dyn

        def acc(s, a, u):
            """Device acceleration and the human's torque at time t_k + s, state (a, u)."""
            G, M = dyn(a, u, False)[:2]
            r = Kp * (a - q_d - vd * s) + Kv * (u - vd) + i_e
            th = r - pj * float(jv @ r) + jv * (fh + bh * float(jv @ u))   # (34)
            return np.linalg.solve(G, tm - th - M), th

        a, u = q, v
        th_start = None
        for i in range(self.substeps):                                  # classical RK4
            s = i * h
            k1, th = acc(s, a, u)
            if th_start is None:
                th_start = th
            k2, _ = acc(s + 0.5 * h, a + 0.5 * h * u, u + 0.5 * h * k1)
            k3, _ = acc(s + 0.5 * h, a + 0.5 * h * (u + 0.5 * h * k1), u + 0.5 * h * k2)
            k4, _ = acc(s + h, a + h * (u + 0.5 * h * k2), u + h * k3)
            a = a + h * (u + h / 6.0 * (k1 + k2 + k3))
            u = u + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        g_ = dt if render else 0.0
        new = PhysicalMasterStateN(a, u, st.int_e + dt * (q - q_d), st.dF_vd + g_ * (lam - lam_sd),
                                   st.dF_vs + g_ * (lam - lam_hat), sa + fa * (xs - sa), lam,
                                   v, af, am, jhat, True, q_d)
        diag = tuple(list(x_d) + q_d.tolist() + q.tolist() + xm.tolist()
                     + [lam_sd, lam, st.dF_vd, st.dF_vs] + sa.tolist() + [phi]
                     + th_start.tolist() + [lam_hat] + jhat.tolist() + xs.tolist()
                     + tm.tolist() + v.tolist() + [phid, phidd])
        return new, diag

    diag_columns = PhysicalMaster.diag_columns     # the same record columns, sized by n and m
