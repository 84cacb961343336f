"""Initial conditions of a scenario (docs/model.md), shared by the three processes.

Everything at rest; master, slave and the human's desired point coincide at the start of
the human's path; the slave's tip is on the surface (q0 on the configured elbow branch);
the gradient estimate starts at ``slave.estimator.initial_gradient``.  Messages "sent
before tick 0" (what a delayed link delivers during its first ticks) are these initial
values and zero torque.  Each process builds its own core's initial state from ``q0``,
``x0`` and ``jhat0``.
"""
from __future__ import annotations

from typing import NamedTuple

from .schema import MasterCommand, SlaveFeedback
from .trajectory import DesiredForce


class Initial(NamedTuple):
    q0: tuple                       # joint positions [rad]
    x0: tuple                       # tip position [m] (the human path's start)
    jhat0: tuple                    # initial surface normal estimate
    joint_state: tuple              # q before the plant's first message
    master_command: MasterCommand   # before the master's first message
    joint_command: tuple            # zero torque [N m] before the slave's first message
    slave_feedback: SlaveFeedback   # before the slave's first feedback


def initial_conditions(sc) -> Initial:
    arm = sc.arm.build()
    x0 = tuple(sc.human.path.start_m)
    if sc.is_paper_arm:
        q0 = arm.ik(x0, -1 if sc.slave.controller.elbow == "up" else 1)
    else:                 # n joints: the IK solution nearest the rest posture (common.ik)
        from .ik import RedundantIK
        q0 = tuple(float(v) for v in RedundantIK(arm, sc.arm.rest(), 0.5).rest_posture(x0))
    jhat0 = tuple(sc.slave.estimator.initial_gradient)
    zero = (0.0,) * len(x0)
    mc0 = MasterCommand(x0, zero, DesiredForce(sc.human.force)(0.0))
    fb0 = SlaveFeedback(0.0, jhat0, arm.fk(q0), zero)
    return Initial(q0, x0, jhat0, q0, mc0, (0.0,) * arm.n, fb0)
