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
from common.schemes import fresh, split_energy, tdpa_force, wave_master
from common.trajectory import DesiredForce, make_path


PUSH_BLEND_N = 1.0     # [N]: below this felt force the push direction is the fed-back normal
# The operator's joint-space task law inverts J_m: below a smallest singular value of
# SINGULAR_REACH_FRACTION x the device's reach (0.049 m for the paper's arm; its runs stay
# above 0.21 m) the inverse is damped least squares with mu^2 = (1 - (sigma/eps)^2) eps^2
# (variable damping: 0 at the threshold, eps^2 at the singularity), so a device pushed to
# its workspace boundary (the operator leaning on a surface whose feedback is late) stays
# finite instead of dividing by det J_m -> 0.
SINGULAR_REACH_FRACTION = 0.065
# A shortcut of that test, exact in its outcome (the master's step): sigma_min^2 =
# det^2 / sigma_max^2 >= det^2 / |J|_F^2 and |J|_F^2 = |x|^2 + l1^2 <= (l0 + l1)^2 + l1^2, so
# det^2 >= SURELY_REGULAR eps^2 ((l0 + l1)^2 + l1^2) means sigma_min^2 >= 1.001 eps^2, and the
# computed sigma_min^2 is then >= eps^2 as well: its rounding error is below 1e-7 |J|_F^2 (the
# square root of a difference that may cancel), |J|_F^2 <= 2 reach^2 = 473 eps^2, so below
# 5e-5 eps^2, far inside the 1e-3 eps^2 of room.  Only nearer the singularity is sigma_min^2
# computed (for the paper's arm: |sin q_1| < 0.29).
SURELY_REGULAR = 1.001


def _sigma_min2(J00: float, J01: float, J10: float, J11: float, det: float) -> float:
    """The smallest singular value squared of a 2x2 J (its determinant given)."""
    fro = J00 * J00 + J01 * J01 + J10 * J10 + J11 * J11
    return 0.5 * (fro - math.sqrt(max(fro * fro - 4.0 * det * det, 0.0)))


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
        # the device's constants (Arm.terms2), the gains and the singularity test, unpacked
        # once a tick; sure: SURELY_REGULAR eps2 |J|_F^2 with the largest |J|_F^2 of the arm,
        # (l0 + l1)^2 + l1^2 (1 + 1e-9 for the rounding of the computed J)
        l0, l1 = arm.l
        sure = SURELY_REGULAR * self.sigma_min2 * ((l0 + l1) ** 2 + l1 * l1) * (1.0 + 1e-9)
        self._c = arm.k2 + self.Kp + self.Kv + self.Ki + (self.sigma_min2, sure)
        # the last output's kinematics: step() of the same state and tick reuses them
        self._out = None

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

    def _pose(self, st: SchemeMasterState, k: int):
        """(x, y, J00, J01, J10, J11, xd_0, xd_1, lambda_sd) of state ``st`` at tick k: the
        output's, reused by the step of the same state and tick."""
        o = self._out
        if o is not None and o[0] is st and o[1] == k:
            return o[2]
        (q0, q1), (v0, v1) = st.q, st.qd
        x, y, J00, J01, J10, J11 = self.arm.fkj2(q0, q1)
        p = (x, y, J00, J01, J10, J11, J00 * v0 + J01 * v1, J10 * v0 + J11 * v1, self.force(k * self.dt))
        self._out = (st, k, p)
        return p

    def output_values(self, st: SchemeMasterState, k: int) -> tuple[float, ...]:
        """``output(st, k).values()`` without the message object (the node's path)."""
        x, y, _, _, _, _, xd0, xd1, lam_sd = self._pose(st, k)
        u0, u1 = st.wave_u
        return (x, y, xd0, xd1, lam_sd, u0, u1, st.e_in)

    def output(self, st: SchemeMasterState, k: int) -> SchemeCommand:
        return SchemeCommand.from_values(self.output_values(st, k))

    def step(self, st: SchemeMasterState, fb: SchemeFeedback, k: int, render: bool = True,
             stamp: int = 0):
        """One tick; returns (state', diagnostics row).  ``stamp``: the stamp of the feedback
        delivered (the wave scheme uses each once).  ``render = False`` (no feedback, or the
        slave in its safe state): no force rendered and none pushed, the integrals hold, the
        channel takes no energy (F_m = 0, u_m = 0)."""
        return self.step_values(st, fb.values(), k, render, stamp)

    def step_values(self, st: SchemeMasterState, fb, k: int, render: bool = True, stamp: int = 0):
        """``step`` with the feedback as its payload values (``SchemeFeedback.values()``).

        The arithmetic is that of the plain formulas in the module docstring, operation for
        operation, so the results are the same bit for bit; where it is written differently
        the difference is exact in IEEE arithmetic: K00 = -ls1 - ls12 = -y, (-a) * b =
        -(a b), a - (-b) = a + b, and the RK4 stages are one loop instead of four calls."""
        dt = self.dt
        t = k * dt
        xm, ym, J00, J01, J10, J11, xdm0, xdm1, lam_sd = self._pose(st, k)
        x_d, (pv0, pv1) = self.path(t)                  # the human's intent (34)-(36)
        xd0, xd1 = x_d
        q_d = self.arm.ik(x_d, self.elbow)
        lam_r = lam_sd * min(1.0, t / self.ramp) if self.ramp > 0.0 else lam_sd
        lam_hat, fe0, fe1, jx, jy, xs0, xs1, _, _, wv0, wv1, e_s, _ = fb
        u = (0.0, 0.0)
        last = st.last_stamp
        e_in, e_out, ctl = st.e_in, st.e_out, 0.0
        kind = self.kind
        if not render:
            Fm0 = Fm1 = 0.0
        elif kind == "wave":
            use = fresh(stamp, last)
            last = max(last, stamp) if use else last
            (Fm0, Fm1), u = wave_master((xdm0, xdm1), (wv0, wv1) if use else (0.0, 0.0), self.b)
        elif kind == "tdpa":
            (Fm0, Fm1), ctl = tdpa_force((-fe0, -fe1), (xdm0, xdm1), e_s, e_out, dt)
        else:
            Fm0, Fm1 = -fe0, -fe1
        p_m = Fm0 * xdm0 + Fm1 * xdm1
        e_in, e_out = split_energy(e_in, e_out, p_m, dt)
        F0, F1 = -Fm0, -Fm1                                             # rendered on the hand
        # the operator pushes along the force it feels (blended into the fed-back normal
        # below ~PUSH_BLEND_N): pushing a convex surface along a lagging direction buckles
        g0, g1 = F0 + PUSH_BLEND_N * jx, F1 + PUSH_BLEND_N * jy
        gn = math.hypot(g0, g1)
        n0, n1 = (g0 / gn, g1 / gn) if gn > 0.0 else (jx, jy)
        lam_f = n0 * F0 + n1 * F1
        tm0, tm1 = J00 * F0 + J10 * F1, J01 * F0 + J11 * F1             # tau_m = J^T F_fb
        if render:
            fpush, bh, kh = lam_r + (0.0 if self.kh else self.ki * st.int_f), self.bh, self.kh
        else:
            fpush = bh = kh = 0.0
        M00, M01, M11, l0, l1, gr0, gr1, dm0, dm1, kp0, kp1, kv0, kv1, ki0, ki1, eps2, sure = self._c
        ie0, ie1 = st.int_e
        i0, i1 = ki0 * ie0, ki1 * ie1
        cos, sin = math.cos, math.sin
        # the device (1) with the operator's torque, RK4 over the tick, tau_m held; each
        # stage at (pa, pb, va, vb) and time s into the tick gives the acceleration (qa, qb)
        a0, a1 = q0, q1 = st.q
        u0, u1 = v0, v1 = st.qd
        nsub = self.substeps
        h = dt / nsub
        hh, h6 = 0.5 * h, h / 6.0
        for i in range(nsub):
            s0 = s = i * h
            pa, pb, va, vb = a0, a1, u0, u1
            for j in range(4):
                # H, N = C qd + D qd + g, x, J of Arm.terms2 (its Jdot qd not needed):
                # J = ((-y, -ls12), (x, lc12)), k = -ks
                c1, s1 = cos(pa), sin(pa)
                a01 = pa + pb
                c12, s12 = cos(a01), sin(a01)
                m01 = M01 * cos(pb)
                ks = M01 * sin(pb)
                w0 = va * va
                sv = va + vb
                ca1 = ks * w0
                gg1 = gr1 * c12
                G01 = m01 + M11
                G00 = M00 + 2.0 * m01 + M11
                N1 = ca1 + gg1 + dm1 * vb
                N0 = ca1 - ks * (sv * sv) + gr0 * c1 + gg1 + dm0 * va
                ls1, lc12, ls12 = l0 * s1, l1 * c12, l1 * s12
                x, y = l0 * c1 + lc12, ls1 + ls12
                dK = ls12 * x - y * lc12                                # det J
                # tangential task-space errors (the normal is the force law's), in joint space
                d0, d1 = x - xd0 - pv0 * s, y - xd1 - pv1 * s
                xv0, xv1 = -(y * va + ls12 * vb), x * va + lc12 * vb    # the tip velocity J qd
                w0, w1 = xv0 - pv0, xv1 - pv1
                dn, wn = n0 * d0 + n1 * d1, n0 * w0 + n1 * w1
                d0, d1, w0, w1 = d0 - dn * n0, d1 - dn * n1, w0 - wn * n0, w1 - wn * n1
                # sigma_min^2 >= eps2: at once where SURELY_REGULAR says so, else from s2
                if dK * dK >= sure or (s2 := _sigma_min2(y, ls12, x, lc12, dK)) >= eps2:
                    e0, e1 = (lc12 * d0 + ls12 * d1) / dK, -(y * d1 + x * d0) / dK
                    f0, f1 = (lc12 * w0 + ls12 * w1) / dK, -(y * w1 + x * w0) / dK
                    r0 = kp0 * e0 + kv0 * f0 + i0
                    r1 = kp1 * e1 + kv1 * f1 + i1
                    H0, H1 = (lc12 * r0 - x * r1) / dK, (ls12 * r0 - y * r1) / dK     # J^-T r
                else:       # near a singularity: damped least squares, P = (J^T J + mu^2 I)^-1 J^T
                    P00, P01, P10, P11 = dls_inverse(-y, -ls12, x, lc12, (1.0 - s2 / eps2) * eps2)
                    e0, e1 = P00 * d0 + P01 * d1, P10 * d0 + P11 * d1
                    f0, f1 = P00 * w0 + P01 * w1, P10 * w0 + P11 * w1
                    r0 = kp0 * e0 + kv0 * f0 + i0
                    r1 = kp1 * e1 + kv1 * f1 + i1
                    H0, H1 = P00 * r0 + P10 * r1, P01 * r0 + P11 * r1                 # P^T r
                Fn = n0 * H0 + n1 * H1
                nf = fpush + bh * (n0 * xv0 + n1 * xv1) + kh * dn
                H0, H1 = H0 - Fn * n0 + nf * n0, H1 - Fn * n1 + nf * n1
                th0, th1 = x * H1 - y * H0, lc12 * H1 - ls12 * H0             # tau_h = J^T F
                g0, g1 = tm0 - th0 - N0, tm1 - th1 - N1
                dG = G00 * M11 - G01 * G01
                qa, qb = (M11 * g0 - G01 * g1) / dG, (G00 * g1 - G01 * g0) / dG
                # RK4: k1 + k2 + k3 (positions) and k1 + 2 k2 + 2 k3 + k4 (velocities)
                if j == 0:
                    if i == 0:
                        th_e = (th0, th1, e0, e1)       # the operator at the start of the tick
                    Pa, Pb, Va, Vb = qa, qb, qa, qb
                    c, s = hh, s0 + hh
                elif j < 3:
                    Pa, Pb, Va, Vb = Pa + qa, Pb + qb, Va + 2.0 * qa, Vb + 2.0 * qb
                    if j == 2:
                        c, s = h, s0 + h
                else:
                    Va, Vb = Va + qa, Vb + qb
                    break
                pa, pb, va, vb = a0 + c * va, a1 + c * vb, u0 + c * qa, u1 + c * qb
            a0 += h * (u0 + h6 * Pa)
            a1 += h * (u1 + h6 * Pb)
            u0 += h6 * Va
            u1 += h6 * Vb
        th0, th1, e0, e1 = th_e
        if not render:
            e0 = e1 = 0.0
        int_f = st.int_f + (dt * (lam_r - lam_f) if render else 0.0)
        new = SchemeMasterState((a0, a1), (u0, u1), (ie0 + dt * e0, ie1 + dt * e1), int_f, u, e_in,
                                e_out, last)
        pen = n0 * (xm - xs0) + n1 * (ym - xs1)
        diag = (xd0, xd1, q_d[0], q_d[1], q0, q1, xm, ym, lam_sd, lam_f, st.int_f, 0.0, xs0, xs1, pen,
                th0, th1, lam_hat, n0, n1, xs0, xs1, tm0, tm1, v0, v1, xdm0, xdm1, F0, F1, p_m,
                st.e_in, st.e_out, ctl, fpush)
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
