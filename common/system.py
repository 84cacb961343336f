"""Build the three process cores of a scenario and their initial conditions.

The same objects run in one process (``common.sim``, the reference run) and in three
(``plant_proc``, ``slave_proc``, ``master_proc``).  Initial conditions (docs/model.md):
everything at rest; master, slave and the human's desired point coincide at the start of
the human's path; the slave's tip is on the surface; the observer starts at the measured
position with zero velocity and disturbance; the gradient estimate starts at
``slave.estimator.initial_gradient``.  Messages "sent before tick 0" (what a delayed link
delivers during its first ticks) are these initial values and zero torque.
"""
from __future__ import annotations

from dataclasses import dataclass

from master_proc.master import IdealMaster
from master_proc.physical import make_master
from plant_proc.plant import ContactPlant
from slave_proc.controller import MasterCommand, SlaveController, SlaveFeedback


@dataclass
class System:
    sc: object
    plant: ContactPlant
    slave: SlaveController
    master: IdealMaster
    q0: tuple
    x0: tuple

    def initial_states(self):
        jhat0 = tuple(self.sc.slave.estimator.initial_gradient)
        return (self.plant.initial(self.q0), self.slave.initial(self.q0, jhat0),
                self.master.initial(self.q0, self.x0))

    def initial_messages(self):
        """Values a link delivers before its first real message: (q, master command,
        torque, feedback)."""
        jhat0 = tuple(self.sc.slave.estimator.initial_gradient)
        mc0 = MasterCommand(self.x0, (0.0, 0.0), self.master.force(0.0))
        return (self.q0, mc0, (0.0,) * self.plant.n, self.slave.initial_feedback(self.q0, jhat0))

    def plant_columns(self):
        return self.plant.truth_columns() + [f"tau_applied_nm_{i}" for i in range(self.plant.n)]


def build(sc) -> System:
    plant = ContactPlant.from_scenario(sc)
    slave = SlaveController.from_scenario(sc)
    master = IdealMaster.from_scenario(sc) if sc.master.kind == "ideal" else make_master(sc)
    x0 = tuple(sc.human.path.start_m)
    q0 = plant.arm.ik(x0, -1 if sc.slave.controller.elbow == "up" else 1)
    return System(sc, plant, slave, master, q0, x0)
