"""The plant process's node: ports, state, period and safety behaviour in one place.

Ports: in ``joint_command`` (tau [N m], from the slave), out ``joint_state`` (encoder q
[rad] and the plant_safe flag).  Period: the scenario's ``run.period_s``; ticks 0..N:
tick k >= 1 applies tau[k-1-d_sp] over tick k-1 (record row k-1); k < N publishes q[k].

Safety: the command watchdog (``safety.plant_command_timeout_ticks``) latches the brake
(zero torque with damping ``plant_brake_damping_nms``; it is never released within a run),
and every torque is clamped to the drives' ``tau_max_nm`` before it is applied.
"""
from __future__ import annotations

from common.initial import initial_conditions
from common.nodes import InputSpec, Node, clamp_torque

from .engine import make_plant


class PlantNode(Node):
    name = "plant"
    outputs = ("joint_state",)

    def __init__(self, sc):
        self.sc, self.p = sc, make_plant(sc)
        ic = initial_conditions(sc)
        self.state = self.p.initial(ic.q0)
        self.inputs = (InputSpec("joint_command", sc.links.slave_to_plant, tuple(ic.joint_command), 1),)
        self.N = sc.run.ticks
        self.first, self.last = 0, self.N
        self.dt = sc.run.period_s
        self.sf = sc.safety
        self._lag = 1 + self.inputs[0].delay
        # [scheme] force = "measured": a force sensor, lambda_s times the true normal at the
        # start of the last tick, published with each joint state (docs/schemes.md)
        self._sensor = sc.scheme.kind != "paper" and sc.scheme.force == "measured"
        if self._sensor:
            self.outputs = ("joint_state", "force_sensor")
        self._force = (0.0, 0.0)
        cols = self.p.truth_columns()
        self._fidx = tuple(cols.index(c) for c in ("lambda_s_n", "n_true_0", "n_true_1"))

    def needed(self, k):
        return {"joint_command": k - self._lag} if k >= 1 else {}

    safe = False          # latched safe state (brake): stays for the rest of the run
    safe_since = -1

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
            tau = clamp_torque(tau, sf.tau_max_nm)          # drive saturation
            self.state, truth = self.p.step(self.state, tau)
            if self._sensor:                 # only runs with a force sensor pay for it
                il, ix, iy = self._fidx
                lam, nx, ny = truth[il], truth[ix], truth[iy]
                self._force = (lam * nx, lam * ny)
            row = (k - 1, (k - 1) * self.dt) + truth + tau + (1.0 if self.safe else 0.0, float(age))
        out = ({"joint_state": self.p.measure(self.state) + (1.0 if self.safe else 0.0,)}
               if k < self.N else {})
        if k < self.N and self._sensor:
            out["force_sensor"] = self._force
        return self.guard(k, out), row

    def columns(self):
        return (self.p.truth_columns() + [f"tau_applied_nm_{i}" for i in range(self.p.n)]
                + ["plant_safe_state", "age_joint_command_ticks"])
