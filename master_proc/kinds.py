"""The master of a scenario, by ``master.kind`` and arm (docs/master.md):

| arm | ``ideal`` | ``physical`` / ``literal`` |
|---|---|---|
| the 2-link paper arm | ``master.IdealMaster`` | ``physical.PhysicalMaster`` (device: ``[master.arm]`` or the light haptic device) |
| any other arm | ``master.IdealMasterN`` (``IdealMasterF`` for planar arms) | ``physical_n.PhysicalMasterN`` (device: the slave arm's model) |
"""
from __future__ import annotations

from .master import IdealMaster, IdealMasterN
from .physical import PhysicalMaster
from .physical_n import PhysicalMasterN


def make_master(sc):
    """The master of a scenario by ``master.kind`` (the table above)."""
    ideal = sc.master.kind == "ideal"
    if not sc.is_paper_arm:
        return IdealMasterN.from_scenario(sc) if ideal else PhysicalMasterN.from_scenario(sc)
    return IdealMaster.from_scenario(sc) if ideal else PhysicalMaster.from_scenario(sc)
