"""The slave arm and its surface simulated by MuJoCo: soft contact in place of the rigid
constraint (``[plant] engine = "mujoco"``; docs/plants.md).

The model is generated from the scenario.  A URDF arm (``urdf_model``): the scenario's URDF
without its visual and collision elements (MuJoCo computes nothing from meshes), the
``locked_joints`` made fixed, static bodies kept (``fusestatic = false``) so that the tip
frame is a body, joint limits off and joint damping ``friction_nms`` (the built-in plant
has neither limits nor other friction), gravity along -z; the tip sphere at the tip frame
(plus ``tip_offset_m``) and the surface -- a 3-D plane, a sphere or a cylinder, shrunk by the
tip radius, or for a cylinder with the tip inside the circle's wall of boxes (below) in a
static body along the axis, or for a sphere with the tip inside a plane on a mocap body put
before every step tangent to the sphere grown by the tip radius where it is nearest the tip
(``_place_proxy``: MuJoCo has no concave collider) -- are the only geoms.  A planar arm (``mjcf``): one hinge about z per link, each body with the scenario's mass, centre of mass and central inertia
(``izz = I_a``), joint damping ``d_a`` (the viscous friction D), gravity along -y; a small
sphere of radius ``tip_radius_m`` at the tip is the only geom that collides, with a static
geom for the surface: the circle as a vertical cylinder of radius ``r - tip_radius`` (so the
sphere's centre -- the tip point -- touches it at distance r from the centre, as the rigid
surface), the 2-D plane as a MuJoCo plane shifted by the same radius.  Curves whose parallel
curve at the tip radius is no MuJoCo primitive are built from facets within
``FACET_ERROR_M`` of it (``offset_facets``): the ellipse with the tip outside as one convex
mesh (``planar_surface_xml``), the circle and the ellipse with the tip inside as a wall of
boxes (``wall_boxes``; a convex geom cannot hold the tip inside it), where the tip may touch
several facets at once and the force is their resultant.  The contact is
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

from common.surface import Circle

from .plant import ContactPlant, ContactPlantN


class MujocoState(NamedTuple):
    q: tuple           # joint positions [rad]
    qd: tuple          # joint velocities [rad/s]
    contact: bool      # the tip contact carried a positive normal force at the last step
    warm: tuple        # mjData.qacc_warmstart (the constraint solver's warm start)


#: the largest distance [m] between a faceted surface (the ellipse, the inside walls) and the
#: exact curve the tip sphere's surface must touch (docs/plants.md "Curves from facets")
FACET_ERROR_M = 1e-7
#: a wall box covers its neighbours' faces for penetrations up to this [m] (no box corner
#: is reachable before), see ``wall_boxes``
WALL_COVER_M = 1e-4
WALL_THICKNESS_M = 0.01


def offset_facets(surface, d: float, err: float = FACET_ERROR_M):
    """Points and outward unit normals of the curve at signed distance ``d`` [m] along the
    outward normal of a circle or an ellipse (its parallel curve), at ``n`` equal steps
    dpsi of the normal's angle psi, and the curve's largest radius of curvature rho_max.
    dpsi is the largest with rho_max dpsi^2 / 8 <= err: the chord between two points, and
    the tangent lines at two points up to where they meet, stay within ``err`` of the curve.
    The ellipse's point with outward normal (cos psi, sin psi) is
    (a^2 cos psi, b^2 sin psi) / sqrt(a^2 cos^2 psi + b^2 sin^2 psi); its radius of
    curvature there is a^2 b^2 / w^3, at most max(a^2/b, b^2/a)."""
    if type(surface).__name__ == "Circle":
        (cx, cy), a, b = (surface.h, surface.k), surface.r, surface.r
    else:
        (cx, cy), a, b = surface.c, surface.a, surface.b
    rho_max = max(a * a / b, b * b / a) + d
    n = 4 * math.ceil(2.0 * math.pi / math.sqrt(8.0 * err / rho_max) / 4.0)
    psi = np.arange(n) * (2.0 * math.pi / n)
    cs, sn = np.cos(psi), np.sin(psi)
    w = np.sqrt(a * a * cs * cs + b * b * sn * sn)
    pts = np.c_[cx + a * a * cs / w + d * cs, cy + b * b * sn / w + d * sn]
    return pts, np.c_[cs, sn], rho_max


def _f(v) -> str:
    return repr(float(v))


def planar_surface_xml(surface, r: float) -> tuple[str, str]:
    """(asset, worldbody geoms) of the MJCF of a planar surface for a tip sphere of radius r."""
    kind = type(surface).__name__
    if kind == "Circle" and surface.s > 0:
        return "", (f'<geom name="surface" type="cylinder" pos="{surface.h!r} {surface.k!r} 0" '
                    f'size="{surface.r - r!r} 1" contype="1" conaffinity="1"/>')
    if kind == "Plane":
        nx, ny = surface.n
        px, py = surface.p[0] - r * nx, surface.p[1] - r * ny
        return "", (f'<geom name="surface" type="plane" pos="{px!r} {py!r} 0" zaxis="{nx!r} {ny!r} 0" '
                    'size="0 0 1" contype="1" conaffinity="1"/>')
    if kind == "Ellipse" and surface.s > 0:
        # the polygon inscribed in the inner parallel curve at distance r, as the ridge of a
        # convex double pyramid (apexes 1 m above and below the centre): one geom, so one
        # contact (MuJoCo's convex collider); the tip's centre moves in the ridge's plane,
        # where the nearest feature is a ridge edge or vertex
        pts, _, _ = offset_facets(surface, -r)
        c = np.array(surface.c)
        v = np.vstack([np.c_[pts - c, np.zeros(len(pts))], [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
        return (f'<asset><mesh name="surface" vertex="{" ".join(_f(x) for x in v.ravel())}"/></asset>',
                f'<geom name="surface" type="mesh" mesh="surface" pos="{_f(c[0])} {_f(c[1])} 0" '
                'contype="1" conaffinity="1"/>')
    if kind in ("Circle", "Ellipse"):
        return "", "".join(
            f'<geom name="surface{i}" type="box" pos="{_f(x)} {_f(y)} 0" euler="0 0 {_f(psi)}" '
            f'size="{_f(t)} {_f(h)} 1" contype="1" conaffinity="1"/>'
            for i, (x, y, psi, t, h) in enumerate(wall_boxes(surface, r)))
    raise ValueError(f"plant.engine: the MuJoCo plant models a circle, an ellipse or a plane, not a {kind.lower()}")


def wall_boxes(surface, r: float):
    """The wall that holds a tip sphere of radius r inside a circle or an ellipse: one box
    per facet, its inner face on the tangent line of the outer parallel curve (distance r)
    at the facet's point, the box behind it.  Each tangent line is a supporting line of that
    convex curve, so no box reaches into the inside.  A box is long enough (half-length
    >= sqrt(2 rho_max WALL_COVER_M)) that where its face ends, its neighbours' faces lie
    more than WALL_COVER_M in front of it: the sphere touches faces only, never a box's end
    corner.  Rows (centre x, centre y, angle of the box's x axis (the outward normal),
    half-thickness, half-length)."""
    pts, nrm, rho = offset_facets(surface, r)
    t = 0.5 * WALL_THICKNESS_M
    h = max(rho * 2.0 * math.pi / len(pts), math.sqrt(2.0 * rho * WALL_COVER_M))
    ctr = pts + t * nrm
    return [(x, y, math.atan2(ny, nx), t, h) for (x, y), (nx, ny) in zip(ctr, nrm)]


def mjcf(arm, surface, dt: float, timeconst: float, dampratio: float, tip_radius: float) -> str:
    """The MJCF text of a planar arm (``common.arm.PlanarArm``) and its surface."""
    g = arm.g0
    r = float(tip_radius)
    asset, geoms = planar_surface_xml(surface, r)
    parts = [f'<mujoco model="teleop_plant"><compiler angle="radian"/>'
             f'<option timestep="{dt!r}" integrator="Euler" gravity="0 {-g!r} 0" cone="pyramidal"/>',
             f'<default><geom contype="0" conaffinity="0" condim="1" solref="{timeconst!r} {dampratio!r}"/></default>',
             asset, '<worldbody>', geoms]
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

    def collider(parent, name, kind, size, pos, zaxis=None, quat=None):
        g = parent.add_geom()
        g.name, g.type, g.size, g.pos = name, kind, size, pos
        if quat is not None:
            g.quat = quat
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
    elif kind == "Cylinder":
        axis = np.linalg.eigh(np.eye(3) - surface.P)[1][:, -1]          # the unit axis a
        if surface.s > 0:
            collider(spec.worldbody, "surface", G.mjGEOM_CYLINDER, [surface.r - r, 10.0, 0.0],
                     list(surface.c), list(axis))
        else:
            # the planar circle's wall (wall_boxes) in a static body whose z axis is the
            # cylinder's: the boxes' bounding boxes, kept in that frame, stay tight
            wall = spec.worldbody.add_body()
            wall.name, wall.pos = "surface_wall", list(surface.c)
            wall.alt.type = mujoco.mjtOrientation.mjORIENTATION_ZAXIS
            wall.alt.zaxis = list(axis)
            ring = Circle((0.0, 0.0), surface.r, side="inside")
            for i, (x, y, psi, t, h) in enumerate(wall_boxes(ring, r)):
                collider(wall, f"surface{i}", G.mjGEOM_BOX, [t, h, 10.0], [x, y, 0.0],
                         quat=[math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi)])
    elif kind == "Sphere":
        # the tip inside: MuJoCo has no concave collider, so the surface is the tangent plane
        # of the outer parallel sphere (radius R + r) on a mocap body, put before every step
        # where that sphere is nearest the tip (MujocoPlant._place_proxy)
        proxy = spec.worldbody.add_body()
        proxy.name, proxy.mocap = "surface_proxy", True
        collider(proxy, "surface", G.mjGEOM_PLANE, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    else:
        raise ValueError(f"plant.engine: the MuJoCo plant models a 3-D plane, a sphere or a "
                         f"cylinder, not this {kind.lower()}")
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
        self._tip_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "tip")
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._f6 = np.zeros(6)
        body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "surface_proxy")
        # the sphere with the tip inside: (mocap index, centre, R + tip radius) of its proxy
        self._proxy = None if body < 0 else (int(self.model.body_mocapid[body]), surface.c,
                                             surface.r + float(self.model.geom_size[self._tip_id][0]))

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
        """(normal force [N], outward unit normal) of the surface on the tip, or None.  The
        only geoms that collide are the tip and the surface's, so every contact of the tip is
        one with the surface; a faceted wall may touch it at several: then the force is
        |sum f_i n_i| along sum f_i n_i (the resultant of the contacts' normal forces)."""
        d = self.data
        found = []
        for i in range(d.ncon):
            c = d.contact[i]
            if self._tip_id == c.geom1 or self._tip_id == c.geom2:
                self._mj.mj_contactForce(self.model, d, i, self._f6)
                nrm = np.array(c.frame[:self.dim])
                if c.geom1 == self._tip_id:          # the frame's normal points geom1 -> geom2
                    nrm = -nrm
                found.append((float(self._f6[0]), nrm))
        if len(found) < 2:
            return found[0] if found else None
        res = sum(f * nrm for f, nrm in found)
        lam = float(np.linalg.norm(res))
        return (lam, res / lam) if lam > 0.0 else found[0]

    def _place_proxy(self):
        """The sphere with the tip inside, at mjData's qpos: its proxy plane tangent to the
        outer parallel sphere (centre c, radius R + r) at c + (R + r) u, u the unit direction
        from c to the tip's centre, the plane's normal -u (to the centre).  The tip sphere's
        distance from that plane is R - |x - c|, the rigid surface's signed distance, and its
        contact normal is the sphere's at the tip: what a concave sphere collider would
        give at this state (docs/plants.md "The sphere with the tip inside")."""
        mj, d = self._mj, self.data
        i, c, rr = self._proxy
        mj.mj_kinematics(self.model, d)
        u = d.site_xpos[self._site] - c
        u /= np.linalg.norm(u)
        d.mocap_pos[i] = c + rr * u
        mj.mju_quatZ2Vec(d.mocap_quat[i], -u)

    def step(self, st: MujocoState, tau):
        """Advance one tick with ``tau`` held; returns (state at k+1, truth at k)."""
        d = self.data
        d.qpos[:] = st.q
        d.qvel[:] = st.qd
        d.qacc_warmstart[:] = st.warm
        d.qfrc_applied[:] = tau
        d.time = 0.0
        if self._proxy is not None:
            self._place_proxy()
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
