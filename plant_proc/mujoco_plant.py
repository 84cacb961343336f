"""The slave arm and its surface simulated by MuJoCo: soft contact in place of the rigid
constraint (``[plant] engine = "mujoco"``; docs/plants.md).

The MJCF model is generated from the scenario (``mjcf``): one hinge about z per link of the
planar arm, each body with the scenario's mass, centre of mass and central inertia
(``izz = I_a``), joint damping ``d_a`` (the viscous friction D), gravity along -y; a small
sphere of radius ``tip_radius_m`` at the tip is the only geom that collides, with a static
geom for the surface: the circle as a vertical cylinder of radius ``r - tip_radius`` (so the
sphere's centre -- the tip point -- touches it at distance r from the centre, as the rigid
surface), the 2-D plane as a MuJoCo plane shifted by the same radius.  The contact is
frictionless (condim 1), as the paper's surface, with ``solref = (contact_timeconst_s,
contact_dampratio)`` and MuJoCo's default ``solimp``.

Per 1 ms tick the torque is held: ``qfrc_applied = tau``, one ``mj_step`` of the
semi-implicit Euler integrator (joint damping implicit) at ``timestep = run.period_s``.
``mj_step`` runs the forward dynamics at the state of the tick's start, so the contact of
that state is what the truth row reports: lambda_s is the normal force of the tip contact
from ``mj_contactForce``, the true normal is the contact frame's normal (oriented from the
surface to the tip), phi is the rigid surface's signed distance at the tip (negative: the
soft contact's penetration), and ``contact`` says whether the tip contact carries a
positive normal force.

State: (q, qd, contact, the solver's warm start); the step sets mjData from it before
stepping, so the plant stays a pure tick-driven function of its state and the torque.
The encoders (and the CAN quantisation) see ``measure`` as for the built-in plant.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .plant import ContactPlant


class MujocoState(NamedTuple):
    q: tuple           # joint positions [rad]
    qd: tuple          # joint velocities [rad/s]
    contact: bool      # the tip contact carried a positive normal force at the last step
    warm: tuple        # mjData.qacc_warmstart (the constraint solver's warm start)


def mjcf(arm, surface, dt: float, timeconst: float, dampratio: float, tip_radius: float) -> str:
    """The MJCF text of a planar arm (``common.arm.PlanarArm``) and its surface."""
    g = arm.g0
    r = float(tip_radius)
    parts = [f'<mujoco model="teleop_plant"><compiler angle="radian"/>'
             f'<option timestep="{dt!r}" integrator="Euler" gravity="0 {-g!r} 0" cone="pyramidal"/>',
             f'<default><geom contype="0" conaffinity="0" condim="1" solref="{timeconst!r} {dampratio!r}"/></default>',
             '<worldbody>']
    kind = type(surface).__name__
    if kind == "Circle":
        parts.append(f'<geom name="surface" type="cylinder" pos="{surface.h!r} {surface.k!r} 0" '
                     f'size="{surface.r - r!r} 1" contype="1" conaffinity="1"/>')
    elif kind == "Plane":
        nx, ny = surface.n
        px, py = surface.p[0] - r * nx, surface.p[1] - r * ny
        parts.append(f'<geom name="surface" type="plane" pos="{px!r} {py!r} 0" zaxis="{nx!r} {ny!r} 0" '
                     'size="0 0 1" contype="1" conaffinity="1"/>')
    else:
        raise ValueError(f"plant.engine: the MuJoCo plant models a circle or a plane, not a {kind.lower()}")
    offset = 0.0
    for a in range(arm.n):
        I = arm.I[a]
        parts.append(f'<body name="link{a}" pos="{offset!r} 0 0">'
                     f'<joint name="j{a}" type="hinge" axis="0 0 1" damping="{arm.d[a]!r}"/>'
                     f'<inertial pos="{arm.c[a]!r} 0 0" mass="{arm.m[a]!r}" diaginertia="1e-06 {I!r} {I!r}"/>')
        offset = arm.l[a]
    parts.append(f'<geom name="tip" type="sphere" pos="{offset!r} 0 0" size="{r!r}" contype="1" conaffinity="1"/>'
                 f'<site name="tip" pos="{offset!r} 0 0"/>')
    parts.append("</body>" * arm.n + "</worldbody></mujoco>")
    return "".join(parts)


class MujocoPlant(ContactPlant):
    """``ContactPlant``'s interface (initial, measure, step, truth_columns) on MuJoCo."""

    def __init__(self, arm, surface, dt: float, timeconst: float = 0.002, dampratio: float = 1.0,
                 tip_radius: float = 0.001, encoder_counts_per_rev: int = 0):
        import mujoco
        self._mj = mujoco
        self.arm, self.surf = arm, surface
        self.n, self.dim = arm.n, 2
        self.dt = float(dt)
        self.xml = mjcf(arm, surface, dt, timeconst, dampratio, tip_radius)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.q_lsb = 2.0 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev else 0.0
        self._surface_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "surface")
        self._tip_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "tip")
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._f6 = np.zeros(6)

    @classmethod
    def from_scenario(cls, sc):
        p = sc.plant
        return cls(sc.arm.build(), sc.surface.build(), sc.run.period_s, p.contact_timeconst_s,
                   p.contact_dampratio, p.tip_radius_m, p.encoder_counts_per_rev)

    def initial(self, q0) -> MujocoState:
        x = self.arm.fk(q0)
        return MujocoState(tuple(q0), (0.0,) * self.n, abs(self.surf.phi(x)) < 1e-6, (0.0,) * self.n)

    def _tip_contact(self):
        """(normal force [N], outward unit normal) of the tip-surface contact, or None."""
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            pair = (c.geom1, c.geom2)
            if self._surface_id in pair and self._tip_id in pair:
                self._mj.mj_contactForce(self.model, d, i, self._f6)
                nrm = np.array(c.frame[:2])
                if c.geom1 == self._tip_id:          # the frame's normal points geom1 -> geom2
                    nrm = -nrm
                return float(self._f6[0]), nrm
        return None

    def step(self, st: MujocoState, tau):
        """Advance one tick with ``tau`` held; returns (state at k+1, truth at k)."""
        d = self.data
        d.qpos[:] = st.q
        d.qvel[:] = st.qd
        d.qacc_warmstart[:] = st.warm
        d.qfrc_applied[:] = tau
        d.time = 0.0
        self._mj.mj_step(self.model, d)      # forward dynamics at the tick's start, then Euler
        x = d.site_xpos[self._site]
        x0, x1 = float(x[0]), float(x[1])
        phi, gx, gy = self.surf.eval(x0, x1)[:3]
        con = self._tip_contact()
        lam, (nx, ny), on = ((con[0], con[1], con[0] > 0.0) if con is not None
                             else (0.0, (gx, gy), False))
        truth = tuple(st.q) + tuple(st.qd) + (x0, x1, lam, phi, 1.0 if on else 0.0, float(nx), float(ny))
        new = MujocoState(tuple(float(v) for v in d.qpos), tuple(float(v) for v in d.qvel), on,
                          tuple(float(v) for v in d.qacc_warmstart))
        return new, truth
