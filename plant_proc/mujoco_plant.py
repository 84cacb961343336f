"""The slave arm and its surface simulated by MuJoCo: soft contact in place of the rigid
constraint (``[plant] engine = "mujoco"``; docs/plants.md).

The model is generated from the scenario.  A URDF arm (``urdf_model``): the scenario's URDF
without its visual and collision elements (MuJoCo computes nothing from meshes), the
``locked_joints`` made fixed, static bodies kept (``fusestatic = false``) so that the tip
frame is a body, joint limits off and joint damping ``friction_nms`` (the built-in plant
has neither limits nor other friction), gravity along -z; the tip sphere at the tip frame
(plus ``tip_offset_m``) and the surface -- a 3-D plane, a sphere or a cylinder, shrunk by the
tip radius -- are the only geoms.  A planar arm (``mjcf``): one hinge about z per link, each body with the scenario's mass, centre of mass and central inertia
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
import xml.etree.ElementTree as ET
from typing import NamedTuple

import numpy as np

from .plant import ContactPlant, ContactPlantN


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


def urdf_model(cfg, surface, dt: float, timeconst: float, dampratio: float, tip_radius: float):
    """The compiled MuJoCo model of a scenario's URDF arm (``cfg``: its ``[arm]`` table) and
    its 3-D surface; see the module docstring."""
    import mujoco
    from common.pinarm import _resolve, example_robot_urdf
    root = ET.parse(_resolve(cfg.urdf) if cfg.urdf else example_robot_urdf(cfg.model)).getroot()
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    for j in root.iter("joint"):
        if j.get("name") in cfg.locked_joints:
            j.set("type", "fixed")
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", fusestatic="false", discardvisual="true")
    spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    spec.option.timestep = dt
    spec.option.gravity = [0.0, 0.0, -cfg.gravity_mps2]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    friction = cfg.friction_nms or [0.0] * len(spec.joints)
    for j, d in zip(spec.joints, friction):
        j.damping = [d, 0.0, 0.0]      # MuJoCo 4: (linear, higher-order terms)
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    body = spec.body(cfg.tip_frame)
    if body is None:
        raise ValueError(f"plant.engine: the tip frame {cfg.tip_frame!r} is not a body of the URDF")
    r = float(tip_radius)
    offset = list(cfg.tip_offset_m or (0.0, 0.0, 0.0))

    def collider(parent, name, kind, size, pos, zaxis=None):
        g = parent.add_geom()
        g.name, g.type, g.size, g.pos = name, kind, size, pos
        if zaxis is not None:
            g.alt.type = mujoco.mjtOrientation.mjORIENTATION_ZAXIS
            g.alt.zaxis = zaxis
        g.contype = g.conaffinity = 1
        g.condim = 1
        g.solref = [timeconst, dampratio]

    collider(body, "tip", mujoco.mjtGeom.mjGEOM_SPHERE, [r, 0.0, 0.0], offset)
    site = body.add_site()
    site.name, site.pos = "tip", offset
    kind = type(surface).__name__
    G = mujoco.mjtGeom
    if kind == "Plane3":
        collider(spec.worldbody, "surface", G.mjGEOM_PLANE, [0.0, 0.0, 1.0],
                 list(surface.p - r * surface.n), list(surface.n))
    elif kind == "Sphere" and surface.s > 0:
        collider(spec.worldbody, "surface", G.mjGEOM_SPHERE, [surface.r - r, 0.0, 0.0], list(surface.c))
    elif kind == "Cylinder" and surface.s > 0:
        axis = np.linalg.eigh(np.eye(3) - surface.P)[1][:, -1]          # the unit axis a
        collider(spec.worldbody, "surface", G.mjGEOM_CYLINDER, [surface.r - r, 10.0, 0.0],
                 list(surface.c), list(axis))
    else:
        raise ValueError(f"plant.engine: the MuJoCo plant models a 3-D plane, or a sphere or a "
                         f"cylinder with the tip outside, not this {kind.lower()}")
    return spec.compile()


class MujocoPlant(ContactPlant):
    """``ContactPlant``'s interface (initial, measure, step, truth_columns) on MuJoCo.
    ``model``: a compiled MuJoCo model of ``arm`` and ``surface`` (default: ``mjcf`` of a
    planar arm)."""

    def __init__(self, arm, surface, dt: float, timeconst: float = 0.002, dampratio: float = 1.0,
                 tip_radius: float = 0.001, encoder_counts_per_rev: int = 0, model=None):
        import mujoco
        self._mj = mujoco
        self.arm, self.surf = arm, surface
        self.n, self.dim = arm.n, arm.dim
        self.dt = float(dt)
        if model is None:
            self.xml = mjcf(arm, surface, dt, timeconst, dampratio, tip_radius)
            model = mujoco.MjModel.from_xml_string(self.xml)
        self.model = model
        self.data = mujoco.MjData(self.model)
        self.q_lsb = 2.0 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev else 0.0
        self._surface_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "surface")
        self._tip_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "tip")
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._f6 = np.zeros(6)

    @classmethod
    def from_scenario(cls, sc):
        p = sc.plant
        surf = sc.surface.build()
        args = (sc.run.period_s, p.contact_timeconst_s, p.contact_dampratio, p.tip_radius_m)
        model = urdf_model(sc.arm, surf, *args) if sc.arm.kind == "urdf" else None
        return cls(sc.arm.build(), surf, *args, p.encoder_counts_per_rev, model)

    truth_columns = ContactPlantN.truth_columns       # the task space's dimension (2 or 3)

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
                nrm = np.array(c.frame[:self.dim])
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
        x = tuple(float(v) for v in d.site_xpos[self._site][:self.dim])
        phi, grad, _ = self.surf.evaln(np.array(x))
        con = self._tip_contact()
        lam, nrm, on = (con[0], con[1], con[0] > 0.0) if con is not None else (0.0, grad, False)
        truth = (tuple(st.q) + tuple(st.qd) + x + (lam, float(phi), 1.0 if on else 0.0)
                 + tuple(float(v) for v in nrm))
        new = MujocoState(tuple(float(v) for v in d.qpos), tuple(float(v) for v in d.qvel), on,
                          tuple(float(v) for v in d.qacc_warmstart))
        return new, truth
