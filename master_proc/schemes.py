"""The master of the non-paper schemes (``[scheme] kind = direct | wave | tdpa``,
docs/schemes.md): a master device with its own dynamics driven by the operator, rendering
the channel's force.  The device is ``master.arm`` or, as for the paper's master, the slave
arm ([arm]: "the master is identical unless [master.arm] is given").

Device (1), RK4 over the tick (``master.device_substeps``), rendered torque held (ZOH):

    H_m(q) qdd + C_m qd + D_m qd + g_m = tau_m - tau_h,     tau_m = J_m^T F_fb,  F_fb = -F_m

Operator (the scheme's human model), evaluated at every RK4 stage from the device state:
along the push direction n the hand pushes into the surface, along the tangent it tracks
the human's desired path with the gains of (34) (joint PID on the tangential task error):

    e = J_m^-1 Q_n (x_m - x_d(t)),  de = J_m^-1 Q_n (xd_m - xd_d),   Q_n = I - n n^T
    F_hand = -Q_n J_m^-T (K_ph e + K_vh de + K_ih int e) - (f_push + b_h n . xd_m) n
    force operator:     f_push = r(t) lambda_sd(t) + k_i int (r lambda_sd - lambda_f) dt
    impedance operator: f_push = r(t) lambda_sd(t) + k_h n . (x_m - x_d)   (a preloaded spring)
    tau_h = -J_m^T F_hand,   lambda_f = n . F_fb (the force felt along n)

with b_h = ``hand_damping_ns_m``, k_i = ``human_force_ki_per_s``, k_h =
``hand_stiffness_n_m``, r(t) = min(1, t / ``human_force_ramp_s``) (the operator leans in).
n is the direction of F_fb + PUSH_BLEND_N Jhat (Jhat the slave's estimated normal): the
operator pushes along the force it feels (pushing a convex surface along a lagging
direction buckles: a tangential negative stiffness lambda / R).  The force operator is an
active source, the impedance operator is passive for a fixed x_d.

Channel at the master port (``common.schemes``), per tick with the velocity measured at the
start of the tick, xd_m = J_m qd, and the feedback received (F_env: the force fed back):
 * direct: F_m = -F_env;
 * wave:   (F_m, u_m) = wave_master(xd_m, v_m, b); a lost or already used v_m reads as 0;
 * tdpa:   F_m = -F_env, then the passivity controller tdpa_force with the slave port's
           energy E_in^S received; E_in^M, E_out^M updated with P_m = F_m . xd_m.
The outgoing wave and E_in^M are state, sent in the next command (no feedthrough).

Output (a function of the state): SchemeCommand(x_m, xd_m, lambda_sd(t), u_m, E_in^M).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from common.linalg import Vec
from common.schema import SchemeCommand, SchemeFeedback
from common.schemes import dot, fresh, split_energy, tdpa_force, wave_master
from common.trajectory import DesiredForce, make_path

from .master import human_intent


PUSH_BLEND_N = 1.0     # [N]: below this felt force the push direction is the fed-back normal
# The operator's joint-space task law inverts J_m: below a smallest singular value of
# SINGULAR_REACH_FRACTION x the device's reach (0.049 m for the paper's arm; its runs stay
# above 0.21 m) the inverse is damped least squares with mu^2 = (1 - (sigma/eps)^2) eps^2
# (variable damping: 0 at the threshold, eps^2 at the singularity), so a device pushed to
# its workspace boundary (the operator leaning on a surface whose feedback is late) stays
# finite instead of dividing by det J_m -> 0.
SINGULAR_REACH_FRACTION = 0.065


def dls_inverse(J00: float, J01: float, J10: float, J11: float, mu2: float):
    """(J^T J + mu2 I)^-1 J^T of a 2x2 J, row-major; J^-1 when mu2 = 0 and J is regular."""
    A00, A01, A11 = J00 * J00 + J10 * J10 + mu2, J00 * J01 + J10 * J11, J01 * J01 + J11 * J11 + mu2
    dA = A00 * A11 - A01 * A01
    return ((A11 * J00 - A01 * J01) / dA, (A11 * J10 - A01 * J11) / dA,
            (A00 * J01 - A01 * J00) / dA, (A00 * J11 - A01 * J10) / dA)


class SchemeMasterState(NamedTuple):
    q: Vec              # device joint positions [rad]
    qd: Vec             # device joint velocities [rad/s]
    int_e: Vec          # int e_m [rad s]
    int_f: float        # int (lambda_sd - lambda_f) [N s]
    wave_u: Vec         # the wave to send [sqrt(W)]
    e_in: float         # energy into the channel at this port [J]
    e_out: float        # energy out of the channel at this port [J]
    last_stamp: int     # stamp of the last feedback used (wave)


def rk4_device(acc, q: Vec, qd: Vec, dt: float, substeps: int):
    """Classical RK4 of qdd = acc(s, q, qd) over [0, dt] in ``substeps`` steps; returns
    (q, qd) at dt and the ``acc`` extra outputs of the first evaluation."""
    h = dt / substeps
    a0, a1 = q
    u0, u1 = qd
    first = None
    for i in range(substeps):
        s = i * h
        k1a, k1b, extra = acc(s, a0, a1, u0, u1)
        if first is None:
            first = extra
        k2a, k2b, _ = acc(s + 0.5 * h, a0 + 0.5 * h * u0, a1 + 0.5 * h * u1,
                          u0 + 0.5 * h * k1a, u1 + 0.5 * h * k1b)
        k3a, k3b, _ = acc(s + 0.5 * h, a0 + 0.5 * h * (u0 + 0.5 * h * k1a),
                          a1 + 0.5 * h * (u1 + 0.5 * h * k1b), u0 + 0.5 * h * k2a, u1 + 0.5 * h * k2b)
        k4a, k4b, _ = acc(s + h, a0 + h * (u0 + 0.5 * h * k2a), a1 + h * (u1 + 0.5 * h * k2b),
                          u0 + h * k3a, u1 + h * k3b)
        a0 += h * (u0 + h / 6.0 * (k1a + k2a + k3a))
        a1 += h * (u1 + h / 6.0 * (k1b + k2b + k3b))
        u0 += h / 6.0 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        u1 += h / 6.0 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
    return (a0, a1), (u0, u1), first


class SchemeMaster:
    command_type = SchemeCommand
    feedback_type = SchemeFeedback

    def __init__(self, arm, kind: str, K_ph, K_vh, K_ih, path, force, elbow: str, dt: float,
                 b: float, k_i: float, b_h: float, substeps: int = 1, ramp_s: float = 0.0,
                 k_h: float = 0.0):
        if arm.n != 2:
            raise ValueError("the scheme master is written for 2-link arms")
        if kind not in ("direct", "wave", "tdpa"):
            raise ValueError(f"scheme kind {kind!r}: direct, wave or tdpa")
        self.arm, self.n, self.dim, self.kind, self.dt = arm, arm.n, 2, kind, dt
        self.Kp, self.Kv, self.Ki = tuple(K_ph), tuple(K_vh), tuple(K_ih)
        self.path, self.force = path, force
        self.elbow = -1 if elbow == "up" else 1
        self.b, self.ki, self.bh, self.substeps, self.ramp = b, k_i, b_h, substeps, ramp_s
        self.kh = k_h             # > 0: the impedance operator (a preloaded spring, no integral)
        self.sigma_min2 = (SINGULAR_REACH_FRACTION * sum(arm.l)) ** 2

    @classmethod
    def from_scenario(cls, sc):
        h, m, s = sc.human, sc.master, sc.scheme
        arm = (m.arm or sc.arm).build()
        return cls(arm, s.kind, h.K_ph, h.K_vh, h.K_ih, make_path(h.path), DesiredForce(h.force),
                   h.elbow, sc.run.period_s, s.wave_impedance_ns_m, s.human_force_ki_per_s,
                   s.hand_damping_ns_m, m.device_substeps, s.human_force_ramp_s,
                   s.hand_stiffness_n_m if s.operator == "impedance" else 0.0)

    def initial(self, q0: Vec, x_s0: Vec) -> SchemeMasterState:
        q = self.arm.ik(x_s0, self.elbow)
        return SchemeMasterState(tuple(q), (0.0, 0.0), (0.0, 0.0), 0.0, (0.0, 0.0), 0.0, 0.0, -1)

    def output(self, st: SchemeMasterState, k: int) -> SchemeCommand:
        (q0, q1), (v0, v1) = st.q, st.qd
        x, y, J00, J01, J10, J11 = self.arm.fkj2(q0, q1)
        return SchemeCommand((x, y), (J00 * v0 + J01 * v1, J10 * v0 + J11 * v1), self.force(k * self.dt),
                             st.wave_u, st.e_in)

    def step(self, st: SchemeMasterState, fb: SchemeFeedback, k: int, render: bool = True,
             stamp: int = 0):
        """One tick; returns (state', diagnostics row).  ``stamp``: the stamp of the feedback
        delivered (the wave scheme uses each once).  ``render = False`` (no feedback, or the
        slave in its safe state): no force rendered and none pushed, the integrals hold, the
        channel takes no energy (F_m = 0, u_m = 0)."""
        arm, dt = self.arm, self.dt
        x_d, q_d, vd0, vd1, lam_sd = human_intent(arm, self.path, self.force, self.elbow, k * dt)
        lam_r = lam_sd * min(1.0, k * dt / self.ramp) if self.ramp > 0.0 else lam_sd
        q0, q1 = st.q
        v0, v1 = st.qd
        xm, ym, J00, J01, J10, J11 = arm.fkj2(q0, q1)
        xd = (J00 * v0 + J01 * v1, J10 * v0 + J11 * v1)
        n = fb.jhat
        Fs = (-fb.f[0], -fb.f[1])
        u = (0.0, 0.0)
        last = st.last_stamp
        e_in, e_out, ctl = st.e_in, st.e_out, 0.0
        if not render:
            Fm = (0.0, 0.0)
        elif self.kind == "wave":
            use = fresh(stamp, last)
            last = max(last, stamp) if use else last
            Fm, u = wave_master(xd, fb.wave if use else (0.0, 0.0), self.b)
        elif self.kind == "tdpa":
            Fm, ctl = tdpa_force(Fs, xd, fb.energy_in, e_out, dt)
        else:
            Fm = Fs
        p_m = dot(Fm, xd)
        e_in, e_out = split_energy(e_in, e_out, p_m, dt)
        F0, F1 = -Fm[0], -Fm[1]                                         # rendered on the hand
        # the operator pushes along the force it feels (blended into the fed-back normal
        # below ~PUSH_BLEND_N): pushing a convex surface along a lagging direction buckles
        g0, g1 = F0 + PUSH_BLEND_N * n[0], F1 + PUSH_BLEND_N * n[1]
        gn = math.hypot(g0, g1)
        n = (g0 / gn, g1 / gn) if gn > 0.0 else n
        lam_f = n[0] * F0 + n[1] * F1
        tm0, tm1 = J00 * F0 + J10 * F1, J01 * F0 + J11 * F1             # tau_m = J^T F_fb
        if render:
            fpush, bh = lam_r + (0.0 if self.kh else self.ki * st.int_f), self.bh
        else:
            fpush = bh = 0.0
        kp0, kp1 = self.Kp
        kv0, kv1 = self.Kv
        ki0, ki1 = self.Ki
        n0, n1 = n
        (xd0, xd1), (vd0_, vd1_) = self.path(k * dt)
        t2 = arm.terms2
        kh = self.kh if render else 0.0
        eps2 = self.sigma_min2

        def acc(s, a0, a1, u0, u1):
            G00, G01, G11, M0, M1, x, y, K00, K01, K10, K11, _, _ = t2(a0, a1, u0, u1)
            dK = K00 * K11 - K01 * K10
            # tangential task-space errors (the normal is the force law's), in joint space
            d0, d1 = x - xd0 - vd0_ * s, y - xd1 - vd1_ * s
            w0, w1 = K00 * u0 + K01 * u1 - vd0_, K10 * u0 + K11 * u1 - vd1_
            dn, wn = n0 * d0 + n1 * d1, n0 * w0 + n1 * w1
            d0, d1, w0, w1 = d0 - dn * n0, d1 - dn * n1, w0 - wn * n0, w1 - wn * n1
            fro = K00 * K00 + K01 * K01 + K10 * K10 + K11 * K11
            s2 = 0.5 * (fro - math.sqrt(max(fro * fro - 4.0 * dK * dK, 0.0)))   # sigma_min^2
            if s2 >= eps2:
                e0, e1 = (K11 * d0 - K01 * d1) / dK, (K00 * d1 - K10 * d0) / dK
                f0, f1 = (K11 * w0 - K01 * w1) / dK, (K00 * w1 - K10 * w0) / dK
                r0 = kp0 * e0 + kv0 * f0 + ki0 * st.int_e[0]
                r1 = kp1 * e1 + kv1 * f1 + ki1 * st.int_e[1]
                F0, F1 = (K11 * r0 - K10 * r1) / dK, (K00 * r1 - K01 * r0) / dK     # J^-T r
            else:       # near a singularity: damped least squares, P = (J^T J + mu^2 I)^-1 J^T
                P00, P01, P10, P11 = dls_inverse(K00, K01, K10, K11, (1.0 - s2 / eps2) * eps2)
                e0, e1 = P00 * d0 + P01 * d1, P10 * d0 + P11 * d1
                f0, f1 = P00 * w0 + P01 * w1, P10 * w0 + P11 * w1
                r0 = kp0 * e0 + kv0 * f0 + ki0 * st.int_e[0]
                r1 = kp1 * e1 + kv1 * f1 + ki1 * st.int_e[1]
                F0, F1 = P00 * r0 + P10 * r1, P01 * r0 + P11 * r1                 # P^T r
            Fn = n0 * F0 + n1 * F1
            nf = fpush + bh * (n0 * (K00 * u0 + K01 * u1) + n1 * (K10 * u0 + K11 * u1)) + kh * dn
            F0, F1 = F0 - Fn * n0 + nf * n0, F1 - Fn * n1 + nf * n1
            th0, th1 = K00 * F0 + K10 * F1, K01 * F0 + K11 * F1              # tau_h = J^T F
            g0, g1 = tm0 - th0 - M0, tm1 - th1 - M1
            dG = G00 * G11 - G01 * G01
            return (G11 * g0 - G01 * g1) / dG, (G00 * g1 - G01 * g0) / dG, ((th0, th1), (e0, e1))

        qn, qdn, (th, (e0, e1)) = rk4_device(acc, st.q, st.qd, dt, self.substeps)
        if not render:
            e0 = e1 = 0.0
        int_f = st.int_f + (dt * (lam_r - lam_f) if render else 0.0)
        new = SchemeMasterState(qn, qdn, (st.int_e[0] + dt * e0, st.int_e[1] + dt * e1), int_f,
                                u, e_in, e_out, last)
        xs = fb.x_s
        pen = n[0] * (xm - xs[0]) + n[1] * (ym - xs[1])
        diag = (x_d + q_d + st.q + (xm, ym, lam_sd, lam_f, st.int_f, 0.0, xs[0], xs[1], pen)
                + th + (fb.lambda_hat, n[0], n[1], xs[0], xs[1])
                + (tm0, tm1, v0, v1, xd[0], xd[1], F0, F1, p_m, st.e_in, st.e_out, ctl, fpush))
        return new, diag

    def diag_columns(self) -> list[str]:
        """The ideal master's columns where they mean the same (lambda_v_n: the force the
        operator feels along the normal, n . F_fb; phi_v_m: the master tip's distance from
        the slave tip along the normal; dF_vd_ns: int (lambda_sd - lambda_f))."""
        from .master import IdealMaster
        return (IdealMaster.diag_columns(self)
                + ["tau_m_nm_0", "tau_m_nm_1", "qd_m_rad_s_0", "qd_m_rad_s_1", "xd_m_m_s_0",
                   "xd_m_m_s_1", "f_render_n_0", "f_render_n_1", "p_chan_m_w", "e_in_m_j",
                   "e_out_m_j", "tdpa_alpha_ns_m", "f_push_n"])
