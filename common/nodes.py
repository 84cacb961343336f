"""The three process cores as tick-driven nodes with declared inputs and outputs.

A node says, for tick k, which message it needs on each input link (the stamp, or None)
and turns those inputs into outputs and a record row.  The same nodes run under the
lock-step and the real-time runtime (``common.runtime``); the maths inside are the cores
the reference run uses, on the schedule of ``common.sim``, so a lock-step run reproduces
the reference record exactly.

Per tick k (N = scenario ticks):
* plant  k = 0..N : k >= 1 applies tau[k-1-d_sp] over tick k-1 (record row k-1); k < N
  publishes q[k].
* slave  k = 0..N-1 : q[k-d_ps], MC[k-d_ms] -> tau[k], FB[k] (record row k).
* master k = 0..N : k >= 1 consumes FB[k-1-d_sm] for tick k-1 (record row k-1); k < N
  publishes MC[k].
"""
from __future__ import annotations

from typing import NamedTuple

from . import schema
from .system import System

LINKS = {
    # link: (key name, message type, scenario delay attribute)
    "joint_state": ("plant/joint_state", schema.JOINT_STATE, "plant_to_slave"),
    "joint_command": ("slave/joint_command", schema.JOINT_COMMAND, "slave_to_plant"),
    "master_command": ("master/command", schema.MASTER_COMMAND, "master_to_slave"),
    "slave_feedback": ("slave/feedback", schema.SLAVE_FEEDBACK, "slave_to_master"),
}
NAMES = ("plant", "slave", "master")
PEERS = {  # who produces each input of a node
    "joint_state": "plant", "joint_command": "slave", "master_command": "master",
    "slave_feedback": "slave",
}


class InputSpec(NamedTuple):
    link: str
    delay: int
    initial: tuple      # payload values delivered before the first real message
    offset: int         # tick k needs the message stamped k - offset - delay


def _finite(vals) -> bool:
    for v in vals:
        if not (v - v == 0.0):     # False for NaN and +-inf
            return False
    return True


class Node:
    name: str
    fault = ""            # set when an output went non-finite (the process stops publishing it)

    def guard(self, k: int, outs: dict) -> dict:
        """Never send a non-finite value: drop that output (its receiver's watchdog takes it
        to a safe state) and remember the fault, which ends the run with an error."""
        for link, vals in list(outs.items()):
            if not _finite(vals):
                del outs[link]
                if not self.fault:
                    self.fault = f"non-finite {link} at tick {k}: {self.name} stopped sending it"
        return outs
    def watchdogs(self) -> dict:
        """{input link: age in ticks} of the watchdogs whose action is latched (the plant's
        brake): in real time such a trip first waits to learn whether its producer is frozen
        by a host stall (``runtime``).  The others (hold, freeze, no rendering) recover by
        themselves when the input returns, and act at once.  0: none."""
        return {}

    def in_safe_state(self) -> bool:
        """True while the node is in its safe state (brake / hold, freeze or stop / no
        force rendered): a survivor of a lost peer stops once it has been there a few ticks."""
        return False

    inputs: tuple[InputSpec, ...]
    outputs: tuple[str, ...]
    first: int
    last: int           # inclusive

    def needed(self, k: int):
        """{link: stamp} of the inputs tick k consumes (stamps < 0 mean the initial value)."""
        raise NotImplementedError

    def tick(self, k: int, inputs: dict, ages: dict):
        """-> ({link: payload values}, record row or None).  ``ages[link]`` is the age in
        ticks of each input (0: the message the schedule asks for; more: stale)."""
        raise NotImplementedError

    def columns(self) -> list[str]:
        raise NotImplementedError


def _mc_values(mc):
    return mc.x_m + mc.xd_m + (mc.lambda_sd,)


def _fb_values(fb, safe: float = 0.0):
    return (fb.lambda_hat,) + fb.jhat + fb.x_s + fb.xd_s + (safe,)


class PlantNode(Node):
    name = "plant"
    outputs = ("joint_state",)

    def __init__(self, s: System):
        self.s, self.p = s, s.plant
        self.state = s.initial_states()[0]
        q_i, mc_i, tau_i, fb_i = s.initial_messages()
        self.inputs = (InputSpec("joint_command", s.sc.links.slave_to_plant, tuple(tau_i), 1),)
        self.N = s.sc.run.ticks
        self.first, self.last = 0, self.N
        self.dt = s.sc.run.period_s
        self.sf = s.sc.safety
        self._lag = 1 + self.inputs[0].delay

    def needed(self, k):
        return {"joint_command": k - self._lag} if k >= 1 else {}

    safe = False          # latched safe state (brake), cleared only by rearm()
    safe_since = -1

    def rearm(self):
        self.safe = False

    def in_safe_state(self):
        return self.safe

    def watchdogs(self):
        return {} if self.safe else {"joint_command": self.sf.plant_command_timeout_ticks}

    def tick(self, k, inputs, ages):
        row = None
        if k >= 1:
            sf = self.sf
            tmo = sf.plant_command_timeout_ticks
            age = ages["joint_command"]
            if tmo and age >= tmo and not self.safe:
                self.safe, self.safe_since = True, k - 1
            if self.safe:                                   # brake: zero torque with damping
                b = sf.plant_brake_damping_nms
                tau = tuple(-b * v for v in self.state.qd)
            else:
                tau = inputs["joint_command"]
            m0, m1 = sf.tau_max_nm                          # drive saturation
            t0, t1 = tau
            if not (-m0 <= t0 <= m0 and -m1 <= t1 <= m1):
                tau = (max(-m0, min(m0, t0)), max(-m1, min(m1, t1)))
            self.state, truth = self.p.step(self.state, tau)
            row = (k - 1, (k - 1) * self.dt) + truth + tau + (1.0 if self.safe else 0.0, float(age))
        out = ({"joint_state": self.p.measure(self.state) + (1.0 if self.safe else 0.0,)}
               if k < self.N else {})
        return self.guard(k, out), row

    def columns(self):
        return self.s.plant_columns() + ["plant_safe_state", "age_joint_command_ticks"]


class SlaveNode(Node):
    name = "slave"
    outputs = ("joint_command", "slave_feedback")

    def __init__(self, s: System):
        from slave_proc.controller import MasterCommand
        self.s, self.c = s, s.slave
        self._MC = MasterCommand
        self.state = s.initial_states()[1]
        q_i, mc_i, tau_i, fb_i = s.initial_messages()
        L = s.sc.links
        self.inputs = (InputSpec("joint_state", L.plant_to_slave, tuple(q_i) + (0.0,), 0),
                       InputSpec("master_command", L.master_to_slave, _mc_values(mc_i), 0))
        self.first, self.last = 0, s.sc.run.ticks - 1
        self.dt = s.sc.run.period_s
        self.sf = s.sc.safety
        self._dq, self._dm = self.inputs[0].delay, self.inputs[1].delay

    def needed(self, k):
        return {"joint_state": k - self._dq, "master_command": k - self._dm}

    hold = None           # (x, y, lambda_sd, tick) while the master is silent
    stopped = ""          # protective stop reason (latched until rearm)
    frozen_since = -1     # tick the controller froze at (anti-windup), -1 while running
    _last = None          # (feedback values, diagnostics row) of the last computed tick

    def rearm(self):
        self.stopped = ""

    def in_safe_state(self):
        return self.hold is not None or self.frozen_since >= 0 or bool(self.stopped)


    def tick(self, k, inputs, ages):
        sf = self.sf
        m = inputs["master_command"]
        mc = self._MC((m[0], m[1]), (m[2], m[3]), m[4])
        q = inputs["joint_state"]
        age_m, age_q = ages["master_command"], ages["joint_state"]
        no_state = bool(sf.slave_state_timeout_ticks) and age_q >= sf.slave_state_timeout_ticks
        braked = q[2] > 0.5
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
            return {"slave_feedback": fbv}, (k, k * self.dt) + diag + status
        self.frozen_since = -1
        if sf.slave_master_timeout_ticks and age_m >= sf.slave_master_timeout_ticks:
            if self.hold is None:             # hold the slave's pose, ramp the force to zero
                self.hold = (self.c.arm.fk(q[:2]), mc.lambda_sd, k)
            x_h, f0, k0 = self.hold
            r = max(0.0, 1.0 - (k - k0) * self.dt / sf.slave_force_ramp_s)
            mc = self._MC(x_h, (0.0, 0.0), f0 * r)
        else:
            self.hold = None
        self.state, tau, fb, diag = self.c.step(self.state, (q[0], q[1]), mc)
        if not self.stopped:
            w0, w1 = self.state.obs.q2hat
            vmax = sf.speed_max_rad_s
            if fb.lambda_hat > sf.contact_force_max_n:
                self.stopped = f"contact force estimate {fb.lambda_hat:.1f} N > {sf.contact_force_max_n:g} N"
            elif not (-vmax <= w0 <= vmax and -vmax <= w1 <= vmax):
                self.stopped = f"joint speed estimate above {vmax:g} rad/s"
        m0, m1 = sf.tau_max_nm
        t0, t1 = tau
        if not (-m0 <= t0 <= m0 and -m1 <= t1 <= m1):
            tau = (max(-m0, min(m0, t0)), max(-m1, min(m1, t1)))
        fbv = _fb_values(fb)
        outs = {"slave_feedback": fbv}
        if not (no_state or self.stopped):    # no joint state / protective stop: stop commanding;
            outs["joint_command"] = tau       # the drives' watchdog brakes on their own speed
        outs = self.guard(k, outs)
        if "slave_feedback" in outs:
            self._last = (fbv, diag)
        status = (1.0 if self.hold is not None else 0.0, 1.0 if no_state else 0.0,
                  1.0 if self.stopped else 0.0, float(age_q), float(age_m), 0.0)
        return outs, (k, k * self.dt) + diag + status

    def columns(self):
        return self.c.diag_columns() + ["slave_hold", "slave_no_state", "slave_protective_stop",
                                        "age_joint_state_ticks", "age_master_command_ticks",
                                        "slave_frozen"]


class MasterNode(Node):
    name = "master"
    outputs = ("master_command",)

    def __init__(self, s: System):
        from slave_proc.controller import SlaveFeedback
        self.s, self.m = s, s.master
        self._FB = SlaveFeedback
        self.state = s.initial_states()[2]
        q_i, mc_i, tau_i, fb_i = s.initial_messages()
        self.inputs = (InputSpec("slave_feedback", s.sc.links.slave_to_master, _fb_values(fb_i), 1),)
        self.N = s.sc.run.ticks
        self.first, self.last = 0, self.N
        self.dt = s.sc.run.period_s
        self.tmo = s.sc.safety.master_feedback_timeout_ticks
        self._lag = 1 + self.inputs[0].delay

    def needed(self, k):
        return {"slave_feedback": k - self._lag} if k >= 1 else {}

    def tick(self, k, inputs, ages):
        row = None
        if k >= 1:
            f = inputs["slave_feedback"]
            fb = self._FB(f[0], (f[1], f[2]), (f[3], f[4]), (f[5], f[6]))
            age = ages["slave_feedback"]
            tmo = self.tmo
            # no feedback, or the slave in its safe state: stop rendering force
            render = not (tmo and age >= tmo) and not f[7] > 0.5
            self.state, diag = self.m.step(self.state, fb, k - 1, render=render)
            self.rendering = render
            row = (k - 1, (k - 1) * self.dt) + diag + (0.0 if render else 1.0, float(age))
        out = {"master_command": _mc_values(self.m.output(self.state, k))} if k < self.N else {}
        return self.guard(k, out), row

    rendering = True

    def in_safe_state(self):
        return not self.rendering


    def columns(self):
        return self.m.diag_columns() + ["master_feedback_lost", "age_slave_feedback_ticks"]


def make_node(name: str, s: System) -> Node:
    return {"plant": PlantNode, "slave": SlaveNode, "master": MasterNode}[name](s)
