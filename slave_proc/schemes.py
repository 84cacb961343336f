"""The slave of the non-paper schemes (``[scheme] kind = direct | wave | tdpa``,
docs/schemes.md): the paper's observer (13)-(18) and surface estimator (19) for the force
and the normal (no force or velocity sensor), and a position controller.

One tick (period dt), inputs: measured q [rad], the latest SchemeCommand and its stamp, and
with ``force = "measured"`` the force sensor's reading.  Order within the tick:
 1. H(q), N(q, q2hat), x_s, J (one ``arm.terms2`` call); f_hat = J^-T H zhat_1 (18)
 2. the force fed back F_env: f_hat, or the sensor's; the slave port's effort F_s = -F_env
 3. the channel at the slave port (``common.schemes``):
    * direct: x_sd = x_m, xd_sd = xd_m as received;
    * wave:   (xd_sd, v_s, F_s) = wave_slave(u_s, F_env, b, J q2hat): F_s = -F_env +
              b (xd_sd - J q2hat), matched to the line; a lost or already used u_s reads
              0; x_sd is the integral of xd_sd (state);
    * tdpa:   xd_sd = xd_m (0 when the command is lost or already used), then the passivity
              controller tdpa_velocity with the master port's E_in^M received; x_sd is the
              integral of the controlled xd_sd (state).
    P_s = F_s . xd_sd; E_in^S, E_out^S updated with -P_s (the slave port's power in)
 4. the position controller: "task": tau = J^T (kp (x_sd - x_s) + kd (xd_sd - J q2hat));
    "joint": q_sd = IK(x_sd), qd_sd = J(q_sd)^-1 xd_sd,
    tau = -K_ps (q - q_sd) - K_vs (q2hat - qd_sd)
 5. Jhat <- estimator step with f_hat (19); observer step with (q, tau) (13)-(17)
Outputs: tau, SchemeFeedback(lambda_hat, F_env, Jhat, x_s, J q2hat, v_s, E_in^S), a
diagnostics row.
"""
from __future__ import annotations

from typing import NamedTuple

from common.linalg import Vec
from common.schema import SchemeCommand, SchemeFeedback
from common.schemes import dot, fresh, split_energy, tdpa_velocity, wave_slave

from .estimator import GradientEstimator
from .observer import GPIObserver, ObserverState, force_estimate2, observer_columns


class SchemeSlaveState(NamedTuple):
    obs: ObserverState
    jhat: Vec
    x_sd: Vec           # desired tip position (wave, tdpa: the integral of xd_sd) [m]
    q_sd: Vec           # last good IK solution (joint PD) [rad]
    e_in: float         # energy into the channel at the slave port [J]
    e_out: float        # energy out of the channel at the slave port [J]
    last_stamp: int     # stamp of the last command used (wave, tdpa)
    ik_failures: int


class SchemeSlave:
    command_type = SchemeCommand
    feedback_type = SchemeFeedback

    def __init__(self, arm, kind: str, lambdas, gamma, epsilon, dt: float, slave_pd: str,
                 kp: float, kd: float, K_ps, K_vs, b: float, elbow: str):
        if arm.n != 2:
            raise ValueError("the scheme slave is written for 2-link arms")
        if kind not in ("direct", "wave", "tdpa"):
            raise ValueError(f"scheme kind {kind!r}: direct, wave or tdpa")
        self.arm, self.n, self.dim, self.kind, self.dt = arm, arm.n, 2, kind, dt
        self.obs = GPIObserver(arm, lambdas, dt)
        self.est = GradientEstimator(gamma, epsilon, dt)
        self.pd, self.kp, self.kd = slave_pd, kp, kd
        self.Kp, self.Kv = tuple(K_ps), tuple(K_vs)
        self.b = b
        self.elbow = -1 if elbow == "up" else 1

    @classmethod
    def from_scenario(cls, sc):
        s, c = sc.slave, sc.slave.controller
        return cls(sc.arm.build(), sc.scheme.kind, s.observer.lambdas(), s.estimator.gamma,
                   s.estimator.epsilon_n, sc.run.period_s, sc.scheme.slave_pd, sc.scheme.kp_n_m,
                   sc.scheme.kd_ns_m, c.K_ps, c.K_vs, sc.scheme.wave_impedance_ns_m, c.elbow)

    def initial(self, q0: Vec, jhat0: Vec) -> SchemeSlaveState:
        return SchemeSlaveState(self.obs.initial(q0), tuple(jhat0), self.arm.fk(q0), tuple(q0),
                                0.0, 0.0, -1, 0)

    def initial_feedback(self, q0: Vec, jhat0: Vec) -> SchemeFeedback:
        return SchemeFeedback(0.0, (0.0, 0.0), tuple(jhat0), self.arm.fk(q0), (0.0, 0.0))

    def hold_command(self, x: Vec, lambda_sd: float) -> SchemeCommand:
        """The command of the master-silent watchdog: stay at x (no motion, no energy)."""
        return SchemeCommand(tuple(x), (0.0, 0.0), lambda_sd)

    def step(self, st: SchemeSlaveState, q: Vec, cmd: SchemeCommand, stamp: int = 0,
             f_meas: Vec | None = None):
        """One tick; returns (state', tau, feedback, diagnostics row)."""
        obs, arm, dt = st.obs, self.arm, self.dt
        (q0, q1), (w0, w1) = q, obs.q2hat
        H00, H01, H11, N0, N1, xs, ys, J00, J01, J10, J11, _, _ = arm.terms2(q0, q1, w0, w1)
        fx, fy, lam_hat = force_estimate2(H00, H01, H11, J00, J01, J10, J11, obs.z[0])   # (18)
        Fe = (fx, fy) if f_meas is None else (f_meas[0], f_meas[1])
        Fs = (-Fe[0], -Fe[1])
        v_s, ctl, last, x_sd = (0.0, 0.0), 0.0, st.last_stamp, st.x_sd
        use = fresh(stamp, last)
        if use:
            last = stamp
        if self.kind == "direct":
            x_sd, xd_sd = cmd.x_m, cmd.xd_m
        elif self.kind == "wave":
            xd_sd, v_s, Fs = wave_slave(cmd.wave if use else (0.0, 0.0), Fe, self.b,
                                        (J00 * w0 + J01 * w1, J10 * w0 + J11 * w1))
        else:
            xd_sd, ctl = tdpa_velocity(cmd.xd_m if use else (0.0, 0.0), Fs, cmd.energy_in,
                                       st.e_out, dt)
        p_s = dot(Fs, xd_sd)
        e_in, e_out = split_energy(st.e_in, st.e_out, -p_s, dt)
        xdh0, xdh1 = J00 * w0 + J01 * w1, J10 * w0 + J11 * w1               # J q2hat
        q_sd, fails = st.q_sd, st.ik_failures
        if self.pd == "task":
            F0 = self.kp * (x_sd[0] - xs) + self.kd * (xd_sd[0] - xdh0)
            F1 = self.kp * (x_sd[1] - ys) + self.kd * (xd_sd[1] - xdh1)
            tau = (J00 * F0 + J10 * F1, J01 * F0 + J11 * F1)
        else:
            try:
                q_sd = arm.ik(x_sd, self.elbow)
            except ValueError:
                fails += 1
            _, _, D00, D01, D10, D11 = arm.fkj2(q_sd[0], q_sd[1])
            detD = D00 * D11 - D01 * D10
            qdd0 = (D11 * xd_sd[0] - D01 * xd_sd[1]) / detD
            qdd1 = (D00 * xd_sd[1] - D10 * xd_sd[0]) / detD
            tau = (-self.Kp[0] * (q0 - q_sd[0]) - self.Kv[0] * (w0 - qdd0),
                   -self.Kp[1] * (q1 - q_sd[1]) - self.Kv[1] * (w1 - qdd1))
        jhat = self.est.step(st.jhat, (fx, fy), lam_hat)                      # (19)
        obs_new = self.obs.step(obs, q, tau, ((H00, H01), (H01, H11)), (N0, N1))   # (13)-(17)
        nxt = x_sd if self.kind == "direct" else (x_sd[0] + dt * xd_sd[0], x_sd[1] + dt * xd_sd[1])
        fb = SchemeFeedback(lam_hat, Fe, st.jhat, (xs, ys), (xdh0, xdh1), v_s, e_in)
        zs = obs.z[0] + obs.z[1] if len(obs.z) == 2 else sum(obs.z, ())
        diag = ((q0, q1, obs.qhat[0], obs.qhat[1], w0, w1) + zs
                + (lam_hat, fx, fy, st.jhat[0], st.jhat[1], tau[0], tau[1], q_sd[0], q_sd[1],
                   x_sd[0], x_sd[1], xd_sd[0], xd_sd[1], Fe[0], Fe[1], p_s, st.e_in, st.e_out, ctl,
                   cmd.x_m[0], cmd.x_m[1], cmd.xd_m[0], cmd.xd_m[1], cmd.lambda_sd, float(fails)))
        return (SchemeSlaveState(obs_new, jhat, nxt, q_sd, e_in, e_out, last, fails), tau, fb, diag)

    def diag_columns(self) -> list[str]:
        n = self.n
        cols = observer_columns(n, self.obs.p)
        return cols + ["lambda_hat_n", "f_hat_n_0", "f_hat_n_1", "jhat_0", "jhat_1", "tau_s_nm_0",
                       "tau_s_nm_1", "q_sd_rad_0", "q_sd_rad_1", "x_sd_m_0", "x_sd_m_1",
                       "xd_sd_m_s_0", "xd_sd_m_s_1", "f_fb_n_0", "f_fb_n_1", "p_chan_s_w",
                       "e_in_s_j", "e_out_s_j", "tdpa_beta_m_ns", "x_m_cmd_m_0", "x_m_cmd_m_1",
                       "xd_m_cmd_m_s_0", "xd_m_cmd_m_s_1", "lambda_sd_cmd_n", "ik_failures"]
