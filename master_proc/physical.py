"""A realisable master: a haptic device with its own dynamics (1), driven by the human
model (34)-(36), with the virtual contact force lambda_v from the Bayo-Avello iteration (30)
on the virtual surface (26)-(29) and a master torque in the spirit of (31) that uses only
what a device measures.  docs/master.md has the derivation, the stability analysis and the
measurements; this docstring is the summary.

Device (1), integrated with classical RK4 (``device_substeps`` per tick), torque held over
the tick (zero-order hold, like a real drive):

    H_m(q) qdd + C_m(q, qd) qd + D_m qd + g_m(q) = tau_m - tau_h(q, qd, t)

The human (34) is a physical impedance on the handle, so tau_h is evaluated at every RK4
stage from the device state: e_m = q - q_d(t) (q_d advanced linearly over the tick),
Qhat_v, Jhat_v, lambda_v and the integrals held over the tick; optional normal damping
``human_normal_damping_ns_m`` (b): tau_h += Jhat_v^T b (Jhat_v qd).

Measurements: joint positions and velocities at the start of the tick (exact).  The
acceleration is never measured: a_hat = (qd[k] - qd[k-1]) / dt is the mean acceleration over
the *previous* tick (optionally low-passed, ``accel_filter_hz``).

Per tick (period dt), inputs: slave feedback (lambda_hat, Jhat, x_s, xd_s):
 1. the human's desired x_d(t), q_d = IK(x_d), qd_d, lambda_sd(t) (as ``IdealMaster``)
 2. measure q, qd; a_hat; H, N = C qd + D qd + g, x_m, J, Jdot qd (one ``terms2`` call)
 3. virtual surface (26)-(29) (``master.virtual_surface``) with x_sd = x_m, xd_sd = J qd,
    xdd_sd = J qdd + Jdot qd (qdd: a_hat or the prediction below), xd_sa the mean rate of
    the exactly discretised filter (27) over the tick, xdd_sa = 0 (``surface_accel``),
    Jhat' = (Jhat[k] - Jhat[k-1]) / dt from the feedback
 4. lambda_v by the variant's update of (30) (below)
 5. tau_m = N + c_H H a_hat - Jhat_v^T (k_Fv (lambda_v - lambda_hat) + k_Fiv dF_vs)     (31)
    (c_H = ``inertia_compensation``: 1 is (31) with the estimated acceleration)
 6. integrate (1) over the tick; integrals int e_m, dF_vd (36), dF_vs (33) by Euler;
    x_sa += (1 - exp(-eta dt)) (x_s - x_sa)

Updates of (30), lambda_{i+1} = lambda_i + alpha (phidd + 2 xi wn phid + wn^2 phi):
 * ``explicit`` (the literal paper, kind = "literal"): ``iterations`` steps per tick from
   last tick's lambda_v, with phidd from a_hat (the only acceleration a device has).
   Unstable at 1 kHz with the paper's gains for every device mass (docs/master.md).
 * ``iterated``: each step uses the *predicted* phidd(lambda_i): the device model
   qdd(lambda) = H^-1 (tau_m(lambda) - N) + e_hat, where e_hat = a_hat - H^-1 (tau_m - N)
   of the previous tick is the acceleration the model did not explain (the human's torque,
   a disturbance estimate from measured velocities).  phidd is affine in lambda,
   phidd(lambda) = phidd(0) - g lambda, g = k_Fv Jhat_v H^-1 Jhat_v^T, so the iteration
   contracts by (1 - alpha g) per step.
 * ``implicit`` (kind = "physical"): the fixed point of ``iterated``,
   lambda_v = (phidd(0) + 2 xi wn phid + wn^2 phi) / g: the predicted constraint error obeys
   phidd + 2 xi wn phid + wn^2 phi = 0 (Baumgarte), whatever the device's mass.

``render = False`` (no slave feedback: the watchdog's state): lambda_v = 0, tau_m = N
(+ c_H H a_hat), the human's law (34) unprojected and without force terms; the force
integrals hold.

Output (a function of the state only): x_m = x(q), xd_m = J(q) qd, lambda_sd(t).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from common.linalg import Vec
from common.trajectory import DesiredForce, make_path
from common.schema import MasterCommand, SlaveFeedback

from .master import IdealMaster, bayo_avello_step, human_intent, master_command, virtual_surface

# The default device of kind = "physical" when the scenario gives no [master.arm]: a light
# two-link haptic device with the slave's link lengths (x_sd = x_m without scaling needs the
# same workspace), 0.2 kg and 0.1 kg uniform links, 0.02 N m s/rad joint friction.  Its
# apparent mass along the normal is 0.03-0.22 kg on the paper's path (the paper arm's:
# 0.2-2.7 kg), that of desktop haptic devices.  Stability does not need it (the implicit
# update is stable for any device mass, docs/master.md); transparency does: the device's
# inertia enters lambda_v as m_n a_n / (k_Fv + k_Fh), so the paper arm as the device gives a
# 15 % larger transparency error.  kind = "literal" keeps the paper's device (= slave arm).
HAPTIC_DEVICE = dict(lengths_m=[0.38, 0.38], masses_kg=[0.2, 0.1], com_fractions=[0.5, 0.5],
                     friction_nms=[0.02, 0.02], gravity_mps2=0.0)

# Variant defaults per kind (scenario keys of [master] override them).
VARIANTS = {
    "literal": dict(update="explicit", iterations=1, inertia_compensation=1.0),
    "physical": dict(update="implicit", iterations=1, inertia_compensation=0.0),
}


def variant_kwargs(m) -> dict:
    """The device keywords of a scenario's ``[master]``: the kind's defaults (``VARIANTS``)
    with the keys the scenario sets."""
    v = dict(VARIANTS[m.kind])
    for key in ("update", "iterations", "inertia_compensation"):
        if getattr(m, key) is not None:
            v[key] = getattr(m, key)
    return dict(v, human_normal_damping=m.human_normal_damping_ns_m, accel_filter_hz=m.accel_filter_hz,
                substeps=m.device_substeps, kind=m.kind)


class PhysicalMasterState(NamedTuple):
    q: Vec              # device joint positions [rad]
    qd: Vec             # device joint velocities [rad/s]
    int_e: Vec          # int e_m [rad s]
    dF_vd: float        # (36) [N s]
    dF_vs: float        # (33) [N s]
    x_sa: Vec           # filtered slave position (27) [m]
    lam_v: float        # lambda_v of the last tick [N]
    qd_prev: Vec        # measured joint velocities of the last tick [rad/s]
    acc_f: Vec          # (filtered) acceleration estimate [rad/s^2]
    acc_model: Vec      # H^-1 (tau_m - N) of the last tick [rad/s^2]
    jhat_prev: Vec      # Jhat of the last feedback
    started: bool       # False before the first step (no history yet)


class PhysicalMaster:
    """Same interface as ``IdealMaster``: ``initial``, ``output``, ``step``,
    ``diag_columns``, ``from_scenario``, ``force``."""

    # The virtual surface's own acceleration xdd_sa = eta (xd_s_hat - xd_sa) in phidd (29)
    # would make the device's normal acceleration follow the slave's *estimated*
    # acceleration with gain eta = 500 /s, a loop through the channel: measured at zero
    # delay, the slave's protective stop fires at tick 11 and the state is non-finite at tick
    # 36.  The device treats the surface as moving at constant velocity over a tick
    # (xdd_sa = 0); True restores the term for experiments.
    surface_accel = False

    def __init__(self, arm, K_ph, K_vh, K_ih, k_Fh, k_Fih, k_Fv, k_Fiv, eta, alpha, xi, wn,
                 path, force, elbow: str, dt: float, update: str = "implicit",
                 iterations: int = 1, inertia_compensation: float = 0.0,
                 human_normal_damping: float = 0.0, accel_filter_hz: float = 0.0,
                 substeps: int = 1, kind: str = "physical"):
        if arm.n != 2:
            raise ValueError("the master is written for 2-link arms")
        self._configure(arm, dt, kind, k_Fh, k_Fih, k_Fv, k_Fiv, eta, alpha, xi, wn, path, force,
                        update, iterations, inertia_compensation, human_normal_damping,
                        accel_filter_hz, substeps)
        self.dim = 2
        self.Kp, self.Kv, self.Ki = tuple(K_ph), tuple(K_vh), tuple(K_ih)
        self.elbow = -1 if elbow == "up" else 1

    def _configure(self, arm, dt, kind, k_Fh, k_Fih, k_Fv, k_Fiv, eta, alpha, xi, wn, path, force,
                   update, iterations, inertia_compensation, human_normal_damping,
                   accel_filter_hz, substeps):
        """The gains and the variant, checked (shared with ``PhysicalMasterN``)."""
        if update not in ("explicit", "iterated", "implicit"):
            raise ValueError(f"unknown update {update!r}")
        if update == "implicit" and k_Fv <= 0.0:
            raise ValueError("master.update = 'implicit' needs master.k_Fv > 0")
        self.arm, self.n, self.dt, self.kind = arm, arm.n, dt, kind
        self.kFh, self.kFih, self.kFv, self.kFiv = k_Fh, k_Fih, k_Fv, k_Fiv
        self.eta = eta
        self.fa = 1.0 - math.exp(-eta * dt)
        self.alpha, self.xi, self.wn = alpha, xi, wn
        self.path, self.force = path, force
        self.update, self.iterations = update, int(iterations)
        self.cH = float(inertia_compensation)
        self.bh = float(human_normal_damping)
        self.beta = 1.0 - math.exp(-2.0 * math.pi * accel_filter_hz * dt) if accel_filter_hz > 0 else 1.0
        self.substeps = int(substeps)
        if self.substeps < 1 or self.iterations < 1:
            raise ValueError("substeps and iterations must be >= 1")

    @classmethod
    def from_scenario(cls, sc):
        from common import config
        h, m = sc.human, sc.master
        if m.arm is not None:
            arm = m.arm.build()
        elif m.kind == "physical":
            arm = config.Arm(**HAPTIC_DEVICE).build()
        else:                                       # literal: the paper's master = slave arm
            arm = sc.arm.build()
        return cls(arm, h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv, m.eta_per_s,
                   m.alpha_v, m.xi, m.omega_n_rad_s, make_path(h.path), DesiredForce(h.force),
                   h.elbow, sc.run.period_s, **variant_kwargs(m))

    def initial(self, q0: Vec, x_s0: Vec) -> PhysicalMasterState:
        z = (0.0,) * self.n
        return PhysicalMasterState(tuple(q0), z, z, 0.0, 0.0, tuple(x_s0), 0.0, z, z, z,
                                   (0.0, 0.0), False)

    def output(self, st: PhysicalMasterState, k: int) -> MasterCommand:
        """The master command of tick k: the device's measured pose (no feedthrough)."""
        return master_command(self.arm, st.q, st.qd, self.force(k * self.dt))

    def multiplier(self, lam: float, phi: float, phid: float, phidd: float, g: float | None = None) -> float:
        """lambda_v of the tick by the variant's update of (30), from last tick's ``lam``:
        ``explicit`` (``g`` None): ``iterations`` steps with the measured phidd; ``iterated``:
        steps with the predicted phidd(lambda) = phidd - g lambda; ``implicit``: its fixed point."""
        a, xi, wn = self.alpha, self.xi, self.wn
        if g is None:
            for _ in range(self.iterations):
                lam = bayo_avello_step(lam, phi, phid, phidd, a, xi, wn)
            return lam
        if self.update == "implicit":
            return (phidd + 2.0 * xi * wn * phid + wn * wn * phi) / g
        for _ in range(self.iterations):
            lam = bayo_avello_step(lam, phi, phid, phidd - g * lam, a, xi, wn)
        return lam

    # ------------------------------------------------------------------ one tick
    def step(self, st: PhysicalMasterState, fb: SlaveFeedback, k: int, render: bool = True):
        arm, dt = self.arm, self.dt
        t = k * dt
        x_d, q_d, vd0, vd1, lam_sd = human_intent(arm, self.path, self.force, self.elbow, t)
        lam_hat = fb.lambda_hat
        jx, jy = fb.jhat
        xs, ys = fb.x_s
        sa0, sa1 = st.x_sa
        # ---- measurements and the device model at the start of the tick
        q0, q1 = st.q
        v0, v1 = st.qd
        H00, H01, H11, N0, N1, xm, ym, J00, J01, J10, J11, c0, c1 = arm.terms2(q0, q1, v0, v1)
        detH = H00 * H11 - H01 * H01
        if st.started:
            ah0, ah1 = (v0 - st.qd_prev[0]) / dt, (v1 - st.qd_prev[1]) / dt
            b = self.beta
            af0, af1 = st.acc_f[0] + b * (ah0 - st.acc_f[0]), st.acc_f[1] + b * (ah1 - st.acc_f[1])
            jdx, jdy = (jx - st.jhat_prev[0]) / dt, (jy - st.jhat_prev[1]) / dt
            eh0, eh1 = af0 - st.acc_model[0], af1 - st.acc_model[1]     # unexplained accel
        else:
            af0 = af1 = jdx = jdy = eh0 = eh1 = 0.0
        xdm0, xdm1 = J00 * v0 + J01 * v1, J10 * v0 + J11 * v1
        j0, j1 = jx * J00 + jy * J10, jx * J01 + jy * J11              # Jhat_v
        jj = j0 * j0 + j1 * j1
        fa = self.fa
        xds0, xds1 = fa * (xs - sa0) / dt, fa * (ys - sa1) / dt       # mean xd_sa over the tick
        eta = self.eta
        xdds0, xdds1 = eta * (fb.xd_s[0] - xds0), eta * (fb.xd_s[1] - xds1)
        if not self.surface_accel:
            xdds0 = xdds1 = 0.0
        cH, kFv = self.cH, self.kFv
        # lambda-independent part of tau_m: N + c_H H a_hat - Jhat_v^T (-k_Fv lam_hat + k_Fiv dF_vs)
        fext = -kFv * lam_hat + self.kFiv * st.dF_vs if render else 0.0
        tb0 = N0 + cH * (H00 * af0 + H01 * af1) - j0 * fext
        tb1 = N1 + cH * (H01 * af0 + H11 * af1) - j1 * fext
        lam = 0.0
        phi = phid = phidd = 0.0
        if render:
            if self.update == "explicit":
                ax0 = J00 * af0 + J01 * af1 + c0
                ax1 = J10 * af0 + J11 * af1 + c1
                phi, phid, phidd = virtual_surface((jx, jy), (jdx, jdy), (xm, ym), (xdm0, xdm1),
                                                   (ax0, ax1), (sa0, sa1), (xds0, xds1), (xdds0, xdds1))
                lam = self.multiplier(st.lam_v, phi, phid, phidd)
            else:
                # predicted joint acceleration at lambda = 0 and its sensitivity to lambda
                p0 = (H11 * (tb0 - N0) - H01 * (tb1 - N1)) / detH + eh0
                p1 = (H00 * (tb1 - N1) - H01 * (tb0 - N0)) / detH + eh1
                w0, w1 = (H11 * j0 - H01 * j1) / detH, (H00 * j1 - H01 * j0) / detH   # H^-1 Jhat_v^T
                g = kFv * (j0 * w0 + j1 * w1)
                ax0 = J00 * p0 + J01 * p1 + c0
                ax1 = J10 * p0 + J11 * p1 + c1
                phi, phid, phidd0 = virtual_surface((jx, jy), (jdx, jdy), (xm, ym), (xdm0, xdm1),
                                                    (ax0, ax1), (sa0, sa1), (xds0, xds1), (xdds0, xdds1))
                lam = self.multiplier(st.lam_v, phi, phid, phidd0, g)
                phidd = phidd0 - g * lam
        else:
            phi = jx * (xm - sa0) + jy * (ym - sa1)
        tm0, tm1 = tb0 - j0 * kFv * lam, tb1 - j1 * kFv * lam          # (31), measurable terms
        am0 = (H11 * (tm0 - N0) - H01 * (tm1 - N1)) / detH
        am1 = (H00 * (tm1 - N1) - H01 * (tm0 - N0)) / detH
        # ---- the human (34) on the handle, the device (1), over the tick
        kp0, kp1 = self.Kp
        kv0, kv1 = self.Kv
        ki0, ki1 = self.Ki
        ie0, ie1 = st.int_e
        i0, i1 = ki0 * ie0, ki1 * ie1
        if render:
            fh = self.kFh * (lam - lam_sd) + self.kFih * st.dF_vd
            pj0, pj1 = j0 / jj, j1 / jj                                  # Jhat_v^+
            bh = self.bh
        else:
            fh = 0.0
            pj0 = pj1 = bh = 0.0
        qd0, qd1 = q_d
        h = dt / self.substeps

        def acc(s, a0_, a1_, u0, u1):
            """Device acceleration at time t_k + s, state (a0_, a1_, u0, u1)."""
            G00, G01, G11, M0, M1, _, _, _, _, _, _, _, _ = arm.terms2(a0_, a1_, u0, u1)
            r0 = kp0 * (a0_ - qd0 - vd0 * s) + kv0 * (u0 - vd0) + i0
            r1 = kp1 * (a1_ - qd1 - vd1 * s) + kv1 * (u1 - vd1) + i1
            jr = j0 * r0 + j1 * r1
            nf = fh + bh * (j0 * u0 + j1 * u1)
            th0 = r0 - pj0 * jr + j0 * nf                               # (34)
            th1 = r1 - pj1 * jr + j1 * nf
            f0, f1 = tm0 - th0 - M0, tm1 - th1 - M1
            dG = G00 * G11 - G01 * G01
            return (G11 * f0 - G01 * f1) / dG, (G00 * f1 - G01 * f0) / dG, th0, th1

        a0, a1, u0, u1 = q0, q1, v0, v1
        th_start = None
        for i in range(self.substeps):                                  # classical RK4
            s = i * h
            k1a, k1b, t0_, t1_ = acc(s, a0, a1, u0, u1)
            if th_start is None:
                th_start = (t0_, t1_)
            k2a, k2b, _, _ = acc(s + 0.5 * h, a0 + 0.5 * h * u0, a1 + 0.5 * h * u1,
                                 u0 + 0.5 * h * k1a, u1 + 0.5 * h * k1b)
            k3a, k3b, _, _ = acc(s + 0.5 * h, a0 + 0.5 * h * (u0 + 0.5 * h * k1a),
                                 a1 + 0.5 * h * (u1 + 0.5 * h * k1b),
                                 u0 + 0.5 * h * k2a, u1 + 0.5 * h * k2b)
            k4a, k4b, _, _ = acc(s + h, a0 + h * (u0 + 0.5 * h * k2a), a1 + h * (u1 + 0.5 * h * k2b),
                                 u0 + h * k3a, u1 + h * k3b)
            a0 += h * (u0 + h / 6.0 * (k1a + k2a + k3a))
            a1 += h * (u1 + h / 6.0 * (k1b + k2b + k3b))
            u0 += h / 6.0 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
            u1 += h / 6.0 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
        g_ = dt if render else 0.0
        e0, e1 = q0 - qd0, q1 - qd1
        new = PhysicalMasterState((a0, a1), (u0, u1), (ie0 + dt * e0, ie1 + dt * e1),
                                  st.dF_vd + g_ * (lam - lam_sd), st.dF_vs + g_ * (lam - lam_hat),
                                  (sa0 + fa * (xs - sa0), sa1 + fa * (ys - sa1)), lam,
                                  (v0, v1), (af0, af1), (am0, am1), (jx, jy), True)
        diag = (x_d + q_d + st.q + (xm, ym, lam_sd, lam, st.dF_vd, st.dF_vs, sa0, sa1, phi)
                + th_start + (lam_hat, jx, jy, xs, ys) + (tm0, tm1, v0, v1, phid, phidd))
        return new, diag

    def diag_columns(self) -> list[str]:
        n = self.n
        return (IdealMaster.diag_columns(self)
                + [f"tau_m_nm_{i}" for i in range(n)] + [f"qd_m_rad_s_{i}" for i in range(n)]
                + ["phid_v_m_s", "phidd_v_m_s2"])


# ---------------------------------------------------------------------- linear analysis
def linear_update_matrix(m: float, *, update: str = "implicit", iterations: int = 1,
                         c_H: float = 0.0, alpha: float = 1.0, xi: float = 0.1, wn: float = 200.0,
                         k_Fv: float = 0.1, k_Fiv: float = 0.1, k_Fh: float = 0.01, k_Fih: float = 0.1,
                         d: float = 0.0, b_h: float = 0.0, K_p: float = 0.0, K_v: float = 0.0,
                         constraint: bool = True, m_model: float | None = None, beta: float = 1.0,
                         dt: float = 1e-3):
    """The tick map x[k+1] = A x[k] of ``PhysicalMaster.step`` linearised along one task
    direction, as a 7x7 matrix (docs/master.md section 3).

    Along the estimated normal (``constraint = True``) the device is a mass ``m`` (its
    apparent mass 1/(Jhat_v H^-1 Jhat_v^T)) with friction ``d`` (cancelled with the velocity
    measured at the start of the tick) and the human's normal damping ``b_h``; the virtual
    surface is at rest at s = 0 (phi_v = s) and lambda_hat, lambda_sd are zero (the
    homogeneous part).  Along a tangent (``constraint = False``) lambda_v = 0 and the human's
    PD (34) acts with task-space gains ``K_p``, ``K_v``.  ``m_model`` is the mass the device
    model believes (default ``m``).  The step mirrors the implementation:

        a_hat = (v - v_prev)/dt, a_f += beta (a_hat - a_f), e_hat = a_f - a_model_prev
        F_b = c_H m_model a_f - k_Fiv I                (the lambda-independent device force)
        explicit: iterations x  lambda += alpha (a_f + 2 xi wn v + wn^2 s)
        iterated: iterations x  lambda += alpha (phidd(lambda) + 2 xi wn v + wn^2 s),
                  phidd(lambda) = (F_b - k_Fv lambda)/m_model + e_hat
        implicit: phidd(lambda) + 2 xi wn v + wn^2 s = 0
        F = F_b - k_Fv lambda, a_model = F/m_model
        m s'' = F + d v[k] - k_Fh lambda - k_Fih I - K_p s - (K_v + b_h + d) s'   (exact ZOH)
        I += dt lambda

    State order: (s, v, v_prev, lambda_prev, I, a_f, a_model_prev); I is the homogeneous part
    of both force integrals dF_vs, dF_vd.
    """
    import numpy as np
    from scipy.linalg import expm
    mm = m if m_model is None else m_model
    # continuous part over one tick: z = (s, v, u) with u the held input force
    Ac = np.array([[0.0, 1.0, 0.0], [-K_p / m, -(K_v + b_h + d) / m, 1.0 / m], [0.0, 0.0, 0.0]])
    Phi = expm(Ac * dt)

    def step(x):
        s, v, vp, lp, I, af, amp = x
        ah = (v - vp) / dt
        af = af + beta * (ah - af)
        eh = af - amp
        Fb = c_H * mm * af - k_Fiv * I
        r = 2.0 * xi * wn * v + wn * wn * s
        lam = 0.0
        if constraint:
            if update == "explicit":
                lam = lp
                for _ in range(iterations):
                    lam = lam + alpha * (af + r)
            elif update == "iterated":
                lam = lp
                for _ in range(iterations):
                    lam = lam + alpha * ((Fb - k_Fv * lam) / mm + eh + r)
            elif update == "implicit":
                lam = (Fb / mm + eh + r) / (k_Fv / mm)
            else:
                raise ValueError(f"unknown update {update!r}")
        F = Fb - k_Fv * lam
        u = F + d * v - (k_Fh * lam + k_Fih * I if constraint else 0.0)
        sn, vn, _ = Phi @ np.array([s, v, u])
        if not constraint:                     # no multiplier, no force integrals
            return np.array([sn, vn, v, 0.0, 0.0, af, F / mm])
        return np.array([sn, vn, v, lam, I + dt * lam, af, F / mm])

    A = np.zeros((7, 7))
    for j in range(7):
        e = np.zeros(7)
        e[j] = 1.0
        A[:, j] = step(e)
    return A


def spectral_radius(A) -> float:
    import numpy as np
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def variant_matrix(master: "PhysicalMaster", m_n: float, **kw):
    """``linear_update_matrix`` with the gains and the variant of a built master."""
    args = dict(update=master.update, iterations=master.iterations, c_H=master.cH,
                alpha=master.alpha, xi=master.xi, wn=master.wn, k_Fv=master.kFv,
                k_Fiv=master.kFiv, k_Fh=master.kFh, k_Fih=master.kFih, b_h=master.bh,
                beta=master.beta, dt=master.dt)
    args.update(kw)
    return linear_update_matrix(m_n, **args)


def apparent_normal_mass(arm, q: Vec, jhat: Vec) -> float:
    """1 / (Jhat_v H^-1 Jhat_v^T), Jhat_v = Jhat J(q): the device's mass along Jhat [kg]."""
    H00, H01, H11, _, _, _, _, J00, J01, J10, J11, _, _ = arm.terms2(q[0], q[1], 0.0, 0.0)
    jx, jy = jhat
    j0, j1 = jx * J00 + jy * J10, jx * J01 + jy * J11
    det = H00 * H11 - H01 * H01
    return det / (H11 * j0 * j0 - 2.0 * H01 * j0 * j1 + H00 * j1 * j1)


def normal_mode(arm, q: Vec, jhat: Vec) -> tuple[float, float]:
    """(m_n, d_n): the device's apparent mass [kg] and joint friction [N s/m] along Jhat at
    q, for ``linear_update_matrix(m_n, d=d_n)``.  The normal mode moves the joints along
    w = m_n H^-1 Jhat_v^T per unit normal velocity, so d_n = w^T D w."""
    m_n = apparent_normal_mass(arm, q, jhat)
    H00, H01, H11, _, _, _, _, J00, J01, J10, J11, _, _ = arm.terms2(q[0], q[1], 0.0, 0.0)
    jx, jy = jhat
    j0, j1 = jx * J00 + jy * J10, jx * J01 + jy * J11
    det = H00 * H11 - H01 * H01
    w0, w1 = m_n * (H11 * j0 - H01 * j1) / det, m_n * (H00 * j1 - H01 * j0) / det
    return m_n, arm.d[0] * w0 * w0 + arm.d[1] * w1 * w1
