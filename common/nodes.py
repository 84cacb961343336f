"""The node base class and the link table of the three processes.

A node says, for tick k, which message it needs on each input link (the stamp, or None)
and turns those inputs into outputs and a record row.  Each process package owns its node
(``plant_proc.node``, ``slave_proc.node``, ``master_proc.node``: its ports, state, period
and safety behaviour); the same nodes run under the lock-step and the real-time runtime
(``common.runtime``) and in the reference run (``harness.sim``), so a lock-step run
reproduces the reference record exactly.

Per tick k (N = scenario ticks):
* plant  k = 0..N : k >= 1 applies tau[k-1-d_sp] over tick k-1 (record row k-1); k < N
  publishes q[k].
* slave  k = 0..N-1 : q[k-d_ps], MC[k-d_ms] -> tau[k], FB[k] (record row k).
* master k = 0..N : k >= 1 consumes FB[k-1-d_sm] for tick k-1 (record row k-1); k < N
  publishes MC[k].
"""
from __future__ import annotations

from math import isfinite as _isfinite
from typing import NamedTuple

from . import schema

LINKS = {
    # link: (key name, message type, scenario delay attribute)
    "joint_state": ("plant/joint_state", schema.JOINT_STATE, "plant_to_slave"),
    "joint_command": ("slave/joint_command", schema.JOINT_COMMAND, "slave_to_plant"),
    "master_command": ("master/command", schema.MASTER_COMMAND, "master_to_slave"),
    "slave_feedback": ("slave/feedback", schema.SLAVE_FEEDBACK, "slave_to_master"),
    # the non-paper schemes' links (``[scheme]``, docs/schemes.md)
    "scheme_command": ("master/scheme_command", schema.SCHEME_COMMAND, "master_to_slave"),
    "scheme_feedback": ("slave/scheme_feedback", schema.SCHEME_FEEDBACK, "slave_to_master"),
    "force_sensor": ("plant/force_sensor", schema.FORCE_SENSOR, "plant_to_slave"),
}
NAMES = ("plant", "slave", "master")
PEERS = {  # who produces each input of a node
    "joint_state": "plant", "joint_command": "slave", "master_command": "master",
    "slave_feedback": "slave", "scheme_command": "master", "scheme_feedback": "slave",
    "force_sensor": "plant",
}


class InputSpec(NamedTuple):
    link: str
    delay: int
    initial: tuple      # payload values delivered before the first real message
    offset: int         # tick k needs the message stamped k - offset - delay


def _finite(vals) -> bool:
    return all(map(_isfinite, vals))        # the loop in C: every tick, every output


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


def clamp_torque(tau, limits):
    """Drive saturation of a joint torque: each value within +-its limit [N m] (``tau``
    itself when it is inside; the 2-joint case written out)."""
    if len(limits) != 2:
        if all(-m <= t <= m for t, m in zip(tau, limits)):
            return tau
        return tuple(max(-m, min(m, t)) for t, m in zip(tau, limits))
    m0, m1 = limits
    t0, t1 = tau
    if not (-m0 <= t0 <= m0 and -m1 <= t1 <= m1):
        return (max(-m0, min(m0, t0)), max(-m1, min(m1, t1)))
    return tau
