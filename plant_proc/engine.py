"""The plant of a scenario by ``[plant] engine`` (docs/plants.md)."""
from __future__ import annotations

from .plant import ContactPlant, ContactPlantF, ContactPlantN


def make_plant(sc):
    """The plant of a scenario: MuJoCo when asked, else the built-in rigid integrator (the
    2-link fast path for the paper arm, the float path for other planar arms)."""
    if sc.plant.engine == "mujoco":
        from .mujoco_plant import MujocoPlant      # imports mujoco only when asked
        return MujocoPlant.from_scenario(sc)
    if sc.is_paper_arm:
        return ContactPlant.from_scenario(sc)
    if sc.arm.kind == "planar":
        return ContactPlantF.from_scenario(sc)
    return ContactPlantN.from_scenario(sc)
