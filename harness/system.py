"""The three process cores of a scenario side by side, with their initial conditions.

A tool for the harness and the tests (``bench compute``, single-core checks): each process
builds its own core in its node (``plant_proc.node``, ``slave_proc.node``,
``master_proc.node``); the initial conditions are ``common.initial`` (docs/model.md).
"""
from __future__ import annotations

from dataclasses import dataclass

from common.initial import initial_conditions
from master_proc.master import IdealMaster
from master_proc.kinds import make_master
from plant_proc.engine import make_plant
from plant_proc.plant import ContactPlant
from slave_proc.controller import SlaveController, make_slave_controller


@dataclass
class System:
    sc: object
    plant: ContactPlant          # or ContactPlantN, SlaveControllerN, IdealMasterN (n joints)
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
        ic = initial_conditions(self.sc)
        return (ic.joint_state, ic.master_command, ic.joint_command, ic.slave_feedback)

    def plant_columns(self):
        return self.plant.truth_columns() + [f"tau_applied_nm_{i}" for i in range(self.plant.n)]


def build(sc) -> System:
    """The cores of ``sc``: those of its ``[scheme]`` (docs/schemes.md) when not the paper's."""
    ic = initial_conditions(sc)
    if sc.scheme.kind != "paper":
        from master_proc.schemes import SchemeMaster
        from slave_proc.schemes import SchemeSlave
        return System(sc, make_plant(sc), SchemeSlave.from_scenario(sc),
                      SchemeMaster.from_scenario(sc), ic.q0, ic.x0)
    return System(sc, make_plant(sc), make_slave_controller(sc), make_master(sc), ic.q0, ic.x0)
