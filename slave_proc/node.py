"""The slave process's node: ports, state, period and safety behaviour in one place.

Ports: in ``joint_state`` (q [rad] and the plant's brake flag) and ``master_command``
(``schema.MasterCommand``); out ``joint_command`` (tau [N m]) and ``slave_feedback``
(``schema.SlaveFeedback``).  Period: ``run.period_s``; ticks 0..N-1: q[k-d_ps],
MC[k-d_ms] -> tau[k], FB[k] (record row k).

Safety:
* master silent (``safety.slave_master_timeout_ticks``): hold the slave's pose and ramp the
  desired force to zero over ``slave_force_ramp_s``; released when commands return;
* joint state lost (``slave_state_timeout_ticks``): stop commanding torque (the plant's
  watchdog brakes);
* protective stop (latched): the contact force estimate above ``contact_force_max_n`` or a
  joint speed estimate above ``speed_max_rad_s``: no more torque for the rest of the run;
* anti-windup: while the plant is braked, the state is stale or the stop is latched, the
  controller is frozen and the last feedback is repeated flagged ``slave_safe``;
* every torque is clamped to ``tau_max_nm``.
"""
from __future__ import annotations

from common.initial import initial_conditions
from common.nodes import InputSpec, Node, clamp_torque
from common.schema import MasterCommand

from .controller import make_slave_controller
from .schemes import SchemeSlave


class SlaveNode(Node):
    name = "slave"
    outputs = ("joint_command", "slave_feedback")

    def __init__(self, sc):
        paper = sc.scheme.kind == "paper"          # else the non-paper schemes (docs/schemes.md)
        self.sc, self.c = sc, (make_slave_controller(sc) if paper else SchemeSlave.from_scenario(sc))
        self.n = sc.n
        ic = initial_conditions(sc)
        self.state = self.c.initial(ic.q0, ic.jhat0)
        L = sc.links
        cmd0 = ic.master_command
        self._cmd, self._fb = ("master_command", "slave_feedback") if paper else ("scheme_command", "scheme_feedback")
        self._Cmd = MasterCommand if paper else self.c.command_type
        if not paper:
            cmd0 = self.c.command_type(cmd0.x_m, cmd0.xd_m, cmd0.lambda_sd)
        self.outputs = ("joint_command", self._fb)
        self.inputs = (InputSpec("joint_state", L.plant_to_slave, tuple(ic.joint_state) + (0.0,), 0),
                       InputSpec(self._cmd, L.master_to_slave, cmd0.values(), 0))
        self._sensor = not paper and sc.scheme.force == "measured"
        if self._sensor:
            self.inputs += (InputSpec("force_sensor", L.plant_to_slave, (0.0, 0.0), 0),)
        self.first, self.last = 0, sc.run.ticks - 1
        self.dt = sc.run.period_s
        self.sf = sc.safety
        self._dq, self._dm = self.inputs[0].delay, self.inputs[1].delay

    def needed(self, k):
        need = {"joint_state": k - self._dq, self._cmd: k - self._dm}
        if self._sensor:
            need["force_sensor"] = k - self._dq
        return need

    hold = None           # (x, y, lambda_sd, tick) while the master is silent
    stopped = ""          # protective stop reason (latched for the rest of the run)
    frozen_since = -1     # tick the controller froze at (anti-windup), -1 while running
    _last = None          # (feedback values, diagnostics row) of the last computed tick

    def in_safe_state(self):
        return self.hold is not None or self.frozen_since >= 0 or bool(self.stopped)

    def tick(self, k, inputs, ages):
        sf = self.sf
        mc = self._Cmd.from_values(inputs[self._cmd])
        q = inputs["joint_state"]
        age_m, age_q = ages[self._cmd], ages["joint_state"]
        no_state = bool(sf.slave_state_timeout_ticks) and age_q >= sf.slave_state_timeout_ticks
        braked = q[self.n] > 0.5
        # anti-windup: while the plant reports its brake, the joint state is stale or the
        # protective stop is latched, nothing the controller computes can act on the arm:
        # observer, estimator and integrators are held in their last state (no step), the
        # last feedback is repeated and no torque is commanded.  It resumes only when the
        # state is fresh again and the plant is not braked (the brake is latched).
        if (braked or no_state or self.stopped) and self._last is not None:
            if self.frozen_since < 0:
                self.frozen_since = k
            fbv, diag = self._last
            fbv = fbv[:-1] + (1.0,)          # the same values, flagged: the master stops rendering
            status = (1.0 if self.hold is not None else 0.0, 1.0 if no_state else 0.0,
                      1.0 if self.stopped else 0.0, float(age_q), float(age_m), 1.0)
            return {self._fb: fbv}, (k, k * self.dt) + diag + status
        self.frozen_since = -1
        if sf.slave_master_timeout_ticks and age_m >= sf.slave_master_timeout_ticks:
            if self.hold is None:             # hold the slave's pose, ramp the force to zero
                self.hold = (self.c.arm.fk(q[:self.n]), mc.lambda_sd, k)
            x_h, f0, k0 = self.hold
            r = max(0.0, 1.0 - (k - k0) * self.dt / sf.slave_force_ramp_s)
            mc = MasterCommand(x_h, (0.0,) * len(x_h), f0 * r) if self._Cmd is MasterCommand else \
                self.c.hold_command(x_h, f0 * r)
        else:
            self.hold = None
        qm = (q[0], q[1]) if self.n == 2 else q[:self.n]
        if self._Cmd is MasterCommand:
            self.state, tau, fb, diag = self.c.step(self.state, qm, mc)
        else:
            self.state, tau, fb, diag = self.c.step(
                self.state, qm, mc, k - self._dm - age_m,
                inputs["force_sensor"] if self._sensor else None)
        if not self.stopped:
            vmax = sf.speed_max_rad_s
            if fb.lambda_hat > sf.contact_force_max_n:
                self.stopped = f"contact force estimate {fb.lambda_hat:.1f} N > {sf.contact_force_max_n:g} N"
            else:
                for w in self.state.obs.q2hat:
                    if not -vmax <= w <= vmax:
                        self.stopped = f"joint speed estimate above {vmax:g} rad/s"
                        break
        tau = clamp_torque(tau, sf.tau_max_nm)
        fbv = fb.values()
        outs = {self._fb: fbv}
        if not (no_state or self.stopped):    # no joint state / protective stop: stop commanding;
            outs["joint_command"] = tau       # the drives' watchdog brakes on their own speed
        outs = self.guard(k, outs)
        if self._fb in outs:
            self._last = (fbv, diag)
        status = (1.0 if self.hold is not None else 0.0, 1.0 if no_state else 0.0,
                  1.0 if self.stopped else 0.0, float(age_q), float(age_m), 0.0)
        return outs, (k, k * self.dt) + diag + status

    def columns(self):
        return self.c.diag_columns() + ["slave_hold", "slave_no_state", "slave_protective_stop",
                                        "age_joint_state_ticks", "age_master_command_ticks",
                                        "slave_frozen"]
