"""Serial arms from a URDF through Pinocchio: dynamics, kinematics and Jacobians of the tip.

The joint-space terms of (1)-(2) for any serial arm of n one-degree-of-freedom joints:

    H(q)            joint-space inertia (CRBA)                           [kg m^2]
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

# the algorithms of the hot path as module globals (one attribute look-up less per call)
_crba, _nle, _fk = pin.crba, pin.nonLinearEffects, pin.forwardKinematics
_jacobians, _placement = pin.computeJointJacobians, pin.updateFramePlacement
_frame_jacobian, _classical_acc = pin.getFrameJacobian, pin.getFrameClassicalAcceleration
_frame_velocity = pin.getFrameVelocity
_all_terms, _kkt = pin.computeAllTerms, pin.forwardDynamics
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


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
        self._drift = np.zeros(1)        # contact_accel's right-hand side of the constraint
        M = _crba(self.model, self.data, pin.neutral(self.model) + 0.5)
        self._crba_full = bool(np.array_equal(M, M.T))  # Pinocchio >= 3 fills both triangles
        self._upper = np.triu(np.ones((self.n, self.n)))          # CRBA fills the upper triangle
        self._strict = np.triu(np.ones((self.n, self.n)), 1)

    # ---------------------------------------------------------------- kinematics
    # Every call below is one Pinocchio algorithm; the frame placement is taken from
    # ``updateFramePlacement``'s return value (indexing ``data.oMf`` converts the whole
    # vector of frames to Python, ~30 us a call), and no result is copied twice.
    def _tip(self, oMf, J6):
        """Tip position and 3 x n Jacobian from the tip frame's placement and 6 x n Jacobian."""
        if not self._has_offset:
            return oMf.translation.copy(), J6[:3]
        r = oMf.rotation @ self.offset
        # v_tip = v_frame + w x r = v_frame - [r]x w
        J = J6[:3] - _skew(r) @ J6[3:]
        return oMf.translation + r, J

    def fkj(self, q):
        """(x [m], J [m/rad]) at q."""
        model, data, fid = self.model, self.data, self.fid
        _jacobians(model, data, np.asarray(q, dtype=float))
        oMf = _placement(model, data, fid)
        if self._has_offset:
            return self._tip(oMf, _frame_jacobian(model, data, fid, _LWA))
        return oMf.translation.copy(), _frame_jacobian(model, data, fid, _LWA)[:3]

    def fk(self, q) -> tuple[float, ...]:
        return tuple(self.fkj(q)[0].tolist())

    def jacobian(self, q):
        return self.fkj(q)[1]

    # ---------------------------------------------------------------- dynamics
    def dyn(self, q, qd, jdq: bool = True):
        """(H, N, x, J, Jdot qd) at (q, qd), numpy arrays; see the module docstring.
        ``jdq = False``: None in place of Jdot qd (two Pinocchio calls less)."""
        model, data = self.model, self.data
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        H = _crba(model, data, q)
        if not self._crba_full:          # Pinocchio < 3 fills the upper triangle only
            H = H * self._upper + (H * self._strict).T
        N = _nle(model, data, q, qd) + self.d * qd
        if not jdq:
            return (H, N) + self.fkj(q) + (None,)
        _fk(model, data, q, qd, self._zero)   # kinematics at (q, qd, 0): the frame's
        _jacobians(model, data)               # classical acceleration is Jdot qd
        return (H, N) + self._tip_terms()

    def _tip_terms(self):
        """(x, J, Jdot qd) of the tip once placements, joint Jacobians, velocities and the
        accelerations at qdd = 0 of data are up to date."""
        model, data, fid = self.model, self.data, self.fid
        oMf = _placement(model, data, fid)
        if not self._has_offset:
            return (oMf.translation.copy(), _frame_jacobian(model, data, fid, _LWA)[:3],
                    _classical_acc(model, data, fid, _LWA).linear.copy())
        x, J = self._tip(oMf, _frame_jacobian(model, data, fid, _LWA))
        acc = _classical_acc(model, data, fid, _LWA)
        w = _frame_velocity(model, data, fid, _LWA).angular
        r = oMf.rotation @ self.offset
        return x, J, acc.linear + np.cross(acc.angular, r) + np.cross(w, np.cross(w, r))

    # The constrained plant's evaluation in two calls: ``contact_terms`` runs Pinocchio's
    # computeAllTerms (H, C qd + g, joint Jacobians and the kinematics at (q, qd, 0), the
    # same numbers as crba, nonLinearEffects and forwardKinematics) and returns the tip's
    # terms; ``contact_accel`` then solves the contact KKT system on those H and N in C++
    # (Cholesky of H, one constraint row), in place of several numpy calls a stage.
    def contact_terms(self, q, qd):
        """(x, J, Jdot qd) at (q, qd), keeping H(q) and C qd + g for ``contact_accel``."""
        _all_terms(self.model, self.data, q, qd)
        return self._tip_terms()

    def contact_accel(self, qd, tau, jphi, drift: float):
        """(qdd, lambda) of H qdd + N = tau + jphi^T lambda with jphi qdd = -drift (one
        scalar constraint, jphi 1 x n) at the (q, qd) of the last ``contact_terms``."""
        self._drift[0] = drift
        qdd = _kkt(self.model, self.data, tau - self.d * qd, jphi[None], self._drift)
        return qdd, float(self.data.lambda_c[0])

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
