"""Serial arms from a URDF through Pinocchio: dynamics, kinematics and Jacobians of the tip.

The joint-space terms of (1)-(2) for any serial arm of n one-degree-of-freedom joints:

    H(q)            joint-space inertia (CRBA, symmetrised)              [kg m^2]
    N(q, qd)        C(q, qd) qd + g(q) (RNEA with qdd = 0) + D qd         [N m]
    x(q)            position of the tip point in the world frame          [m]
    J(q)            d x / d q, 3 x n (LOCAL_WORLD_ALIGNED linear part)    [m/rad]
    Jdot(q, qd) qd  the tip's classical acceleration at qdd = 0           [m/s^2]

The tip point is a frame of the model (``tip_frame``) plus an optional offset in that
frame (a tool centre point).  Joints listed in ``locked`` (e.g. a gripper's fingers) are
removed from the model at their neutral value (``pinocchio.buildReducedModel``).  Gravity
acts along -z of the URDF's world with magnitude ``gravity`` (0: none), or along any
``gravity_vector``.  Friction is viscous, D = diag(d_j), from the scenario.

Everything returns numpy arrays (the n-joint path; the 2-link paper arm keeps the
hand-written ``common.arm.PlanarArm``).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pinocchio as pin

REPO = Path(__file__).resolve().parent.parent


class PinArm:
    """A Pinocchio model of a serial arm with a tip point; see the module docstring."""

    dim = 3

    def __init__(self, model: "pin.Model", tip_frame: str, tip_offset=(0.0, 0.0, 0.0),
                 friction=None, gravity: float = 0.0, gravity_vector=None):
        if model.nq != model.nv:
            raise ValueError("only arms of one-degree-of-freedom joints (nq == nv) are supported")
        if not model.existFrame(tip_frame):
            names = [f.name for f in model.frames][1:]
            raise ValueError(f"no frame {tip_frame!r} in the model; frames: {names}")
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self.fid = model.getFrameId(tip_frame)
        self.offset = np.array(tip_offset, dtype=float)
        self._has_offset = bool(np.any(self.offset))
        d = np.zeros(self.n) if friction is None else np.array(friction, dtype=float)
        if d.shape != (self.n,):
            raise ValueError(f"friction needs {self.n} entries (one per joint), got {len(d)}")
        self.d = d
        gv = (0.0, 0.0, -float(gravity)) if gravity_vector is None else gravity_vector
        self.model.gravity.linear = np.array(gv, dtype=float)
        self._zero = np.zeros(self.n)
        self._LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._upper = np.triu(np.ones((self.n, self.n)))          # CRBA fills the upper triangle
        self._strict = np.triu(np.ones((self.n, self.n)), 1)

    # ---------------------------------------------------------------- kinematics
    def _tip(self):
        """Tip position and 3 x n Jacobian after the kinematics of data are up to date."""
        oMf = self.data.oMf[self.fid]
        J6 = pin.getFrameJacobian(self.model, self.data, self.fid, self._LWA)
        if not self._has_offset:
            return oMf.translation.copy(), J6[:3].copy()
        r = oMf.rotation @ self.offset
        # v_tip = v_frame + w x r = v_frame - [r]x w
        J = J6[:3] - _skew(r) @ J6[3:]
        return oMf.translation + r, J

    def fkj(self, q):
        """(x [m], J [m/rad]) at q."""
        q = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.fid)
        return self._tip()

    def fk(self, q) -> tuple[float, ...]:
        x, _ = self.fkj(q)
        return tuple(float(v) for v in x)

    def jacobian(self, q):
        return self.fkj(q)[1]

    # ---------------------------------------------------------------- dynamics
    def dyn(self, q, qd):
        """(H, N, x, J, Jdot qd) at (q, qd), numpy arrays; see the module docstring."""
        model, data = self.model, self.data
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        M = pin.crba(model, data, q)
        H = M * self._upper + (M * self._strict).T
        N = pin.nonLinearEffects(model, data, q, qd) + self.d * qd
        # kinematics at (q, qd, 0): the frame's classical acceleration is Jdot qd
        pin.forwardKinematics(model, data, q, qd, self._zero)
        pin.computeJointJacobians(model, data)          # from the placements just computed
        pin.updateFramePlacement(model, data, self.fid)
        x, J = self._tip()
        acc = pin.getFrameClassicalAcceleration(model, data, self.fid, self._LWA)
        jdq = acc.linear.copy()
        if self._has_offset:
            v = pin.getFrameVelocity(model, data, self.fid, self._LWA)
            w = v.angular
            r = data.oMf[self.fid].rotation @ self.offset
            jdq = jdq + np.cross(acc.angular, r) + np.cross(w, np.cross(w, r))
        return H, N, x, J, jdq

    def gravity(self, q):
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, dtype=float))

    def coriolis_matrix(self, q, qd):
        return pin.computeCoriolisMatrix(self.model, self.data, np.asarray(q, dtype=float),
                                         np.asarray(qd, dtype=float)).copy()

    def inertia(self, q):
        return self.dyn(q, self._zero)[0]


def _skew(r):
    return np.array(((0.0, -r[2], r[1]), (r[2], 0.0, -r[0]), (-r[1], r[0], 0.0)))


def _resolve(path: str) -> Path:
    """A URDF path as given, else relative to the repository (scenarios ship relative paths)."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    return REPO / p


def model_from_urdf(urdf: str | None = None, model: str | None = None, xml: str | None = None):
    """The Pinocchio model of a URDF file, an example-robot-data model name, or URDF text."""
    if xml is not None:
        return pin.buildModelFromXML(xml)
    if urdf is not None:
        p = _resolve(urdf)
        if not p.is_file():
            raise ValueError(f"urdf: no such file {urdf!r}")
        try:
            return pin.buildModelFromUrdf(str(p))
        except (RuntimeError, ValueError) as e:
            raise ValueError(f"urdf: {urdf!r} does not load: {e}") from None
    p = example_robot_urdf(model)
    return pin.buildModelFromUrdf(str(p))


def example_robot_urdf(name: str) -> Path:
    """The URDF ``robots/<name>_description/urdf/<name>.urdf`` of the installed
    example-robot-data package (found through the package's file list at run time)."""
    from importlib.metadata import PackageNotFoundError, files
    try:
        listed = files("example-robot-data") or []
    except PackageNotFoundError:
        raise ValueError("model: needs the example-robot-data package") from None
    want = f"robots/{name}_description/urdf/{name}.urdf"
    for f in listed:
        if str(f).endswith(want):
            return Path(f.locate())
    known = sorted({str(f).split("robots/")[1].split("_description")[0] for f in listed
                    if "robots/" in str(f) and str(f).endswith(".urdf")})
    raise ValueError(f"model: example-robot-data has no model {name!r}; known: {known}")


@functools.lru_cache(maxsize=16)
def _reduced(urdf, model, locked: tuple[str, ...]):
    m = model_from_urdf(urdf=urdf, model=model)
    if not locked:
        return m
    ids = []
    for name in locked:
        if not m.existJointName(name):
            raise ValueError(f"locked_joints: no joint {name!r} in the model; joints: {list(m.names)[1:]}")
        ids.append(m.getJointId(name))
    return pin.buildReducedModel(m, ids, pin.neutral(m))


def load_urdf_arm(urdf=None, model=None, tip_frame="", tip_offset=(0.0, 0.0, 0.0), locked=(),
                  friction=None, gravity=0.0) -> PinArm:
    """The ``PinArm`` of a scenario's ``[arm]`` (``kind = "urdf"``); the parsed model is
    cached, every call gets its own Pinocchio data."""
    m = _reduced(urdf, model, tuple(locked))
    try:
        return PinArm(m.copy(), tip_frame, tip_offset, friction, gravity)
    except ValueError as e:
        key = "tip_frame" if "frame" in str(e) else "friction_nms"
        raise ValueError(f"{key}: {e}") from None
