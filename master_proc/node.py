"""The master process's node: ports, state, period and safety behaviour in one place.

Ports: in ``slave_feedback`` (``schema.SlaveFeedback``), out ``master_command``
(``schema.MasterCommand``).  Period: ``run.period_s``; ticks 0..N: tick k >= 1 consumes
FB[k-1-d_sm] for tick k-1 (record row k-1); k < N publishes MC[k].  The device is the
scenario's ``master.kind`` (``kinds.make_master``).

Safety: feedback lost (``safety.master_feedback_timeout_ticks``) or the slave reporting its
safe state: no force is rendered (the human moves the master freely) until feedback returns.
The record's ``master_feedback_lost`` says which: 1 (timed out) or 2 (the slave's safe state).
"""
from __future__ import annotations

from common.initial import initial_conditions
from common.nodes import InputSpec, Node
from common.schema import SlaveFeedback

from .kinds import make_master
from .schemes import SchemeMaster


class MasterNode(Node):
    name = "master"
    outputs = ("master_command",)

    def __init__(self, sc):
        paper = sc.scheme.kind == "paper"          # else the non-paper schemes (docs/schemes.md)
        self.sc, self.m = sc, make_master(sc) if paper else SchemeMaster.from_scenario(sc)
        ic = initial_conditions(sc)
        self.state = self.m.initial(ic.q0, ic.x0)
        fb0 = ic.slave_feedback
        self._fb, self._Fb = "slave_feedback", SlaveFeedback
        if not paper:
            self._fb, self._Fb = "scheme_feedback", self.m.feedback_type
            fb0 = self._Fb(fb0.lambda_hat, (0.0, 0.0), fb0.jhat, fb0.x_s, fb0.xd_s)
            self.outputs = ("scheme_command",)
        self._paper = paper
        self.inputs = (InputSpec(self._fb, sc.links.slave_to_master, fb0.values(), 1),)
        self.N = sc.run.ticks
        self.first, self.last = 0, self.N
        self.dt = sc.run.period_s
        self.tmo = sc.safety.master_feedback_timeout_ticks
        self._lag = 1 + self.inputs[0].delay

    def needed(self, k):
        return {self._fb: k - self._lag} if k >= 1 else {}

    def tick(self, k, inputs, ages):
        row = None
        if k >= 1:
            vals = inputs[self._fb]
            age = ages[self._fb]
            tmo = self.tmo
            # no feedback, or the slave in its safe state: stop rendering force
            lost = bool(tmo and age >= tmo)
            told = vals[-1] > 0.5                      # slave_safe, last in both feedbacks
            render = not lost and not told
            if self._paper:
                fb = self._Fb.from_values(vals)
                self.state, diag = self.m.step(self.state, fb, k - 1, render=render)
            else:
                self.state, diag = self.m.step_values(self.state, vals, k - 1, render=render,
                                                      stamp=k - self._lag - age)
            self.rendering = render
            # master_feedback_lost: 1 the feedback timed out, 2 the slave reports its safe state
            row = (k - 1, (k - 1) * self.dt) + diag + (1.0 if lost else 2.0 if told else 0.0, float(age))
        out = ({self.outputs[0]: self.m.output(self.state, k).values() if self._paper
                else self.m.output_values(self.state, k)} if k < self.N else {})
        return self.guard(k, out), row

    rendering = True

    def in_safe_state(self):
        return not self.rendering

    def columns(self):
        return self.m.diag_columns() + ["master_feedback_lost", "age_slave_feedback_ticks"]
