"""Tests of common.arm.PlanarArm: kinematics, rigid-body dynamics and their structure.

Independent references: central finite differences, the Lagrangian energy written out here
from scratch, and Pinocchio's CRBA / RNEA on the same arm built as a Pinocchio model.
All randomness is seeded, so the tests are deterministic.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.arm import ArmTerms, PlanarArm
from common.linalg import solve

pin = pytest.importorskip("pinocchio")

PAPER_L = (0.38, 0.38)
PAPER_M = (3.9473, 0.6232)
G0 = 9.81


# --------------------------------------------------------------------------- helpers
def A(x) -> np.ndarray:
    return np.array(x, dtype=float)


def T(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


def paper_arm(gravity: float = G0, friction=None) -> PlanarArm:
    return PlanarArm(PAPER_L, PAPER_M, friction=friction, gravity=gravity)


def random_arm(rng: np.random.Generator, n: int, gravity: float = G0, friction: bool = True,
               explicit: bool = True) -> PlanarArm:
    """A random n-link arm; ``explicit`` gives non-default com fractions and inertias."""
    lengths = rng.uniform(0.15, 0.6, n)
    masses = rng.uniform(0.3, 5.0, n)
    com = rng.uniform(0.1, 0.9, n) if explicit else None
    inert = rng.uniform(0.002, 0.08, n) if explicit else None
    fric = rng.uniform(0.05, 2.0, n) if friction else None
    return PlanarArm(lengths, masses, com_fractions=com, inertias=inert, friction=fric,
                     gravity=gravity)


def random_state(rng: np.random.Generator, n: int, speed: float = 3.0):
    return T(rng.uniform(-math.pi, math.pi, n)), T(rng.uniform(-speed, speed, n))


def potential(arm: PlanarArm, q) -> float:
    """V(q) = g0 * sum_a m_a y_com_a, written out independently of the class."""
    y_joint, th, V = 0.0, 0.0, 0.0
    for a in range(arm.n):
        th += q[a]
        V += arm.m[a] * (y_joint + arm.c[a] * math.sin(th))
        y_joint += arm.l[a] * math.sin(th)
    return arm.g0 * V


def kinetic(arm: PlanarArm, q, qd) -> float:
    """T = sum_a 1/2 m_a |v_com_a|^2 + 1/2 I_a thetadot_a^2, written out from scratch."""
    vx_joint = vy_joint = 0.0
    th = thd = 0.0
    E = 0.0
    for a in range(arm.n):
        th += q[a]
        thd += qd[a]
        vcx = vx_joint - arm.c[a] * math.sin(th) * thd
        vcy = vy_joint + arm.c[a] * math.cos(th) * thd
        E += 0.5 * arm.m[a] * (vcx * vcx + vcy * vcy) + 0.5 * arm.I[a] * thd * thd
        vx_joint -= arm.l[a] * math.sin(th) * thd
        vy_joint += arm.l[a] * math.cos(th) * thd
    return E


def fd_H_along(arm: PlanarArm, q, qd, h: float = 1e-6) -> np.ndarray:
    """d/dt H(q + t qd) at t = 0 by central differences."""
    qp = T(A(q) + h * A(qd))
    qm = T(A(q) - h * A(qd))
    return (A(arm.inertia(qp)) - A(arm.inertia(qm))) / (2.0 * h)


def fd_dH(arm: PlanarArm, q, h: float = 1e-6) -> np.ndarray:
    """dH[i] = dH/dq_i by central differences, shape (n, n, n)."""
    n = arm.n
    out = np.zeros((n, n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        out[i] = (A(arm.inertia(T(A(q) + e))) - A(arm.inertia(T(A(q) - e)))) / (2.0 * h)
    return out


def pin_model(arm: PlanarArm, Ixx: float = 0.37, Iyy: float = 0.53):
    """The same arm as a Pinocchio model: RZ joints, link a along local x, tip frame."""
    model = pin.Model()
    parent = 0
    for a in range(arm.n):
        offset = np.array([arm.l[a - 1] if a else 0.0, 0.0, 0.0])
        jid = model.addJoint(parent, pin.JointModelRZ(), pin.SE3(np.eye(3), offset), f"j{a}")
        inertia = pin.Inertia(arm.m[a], np.array([arm.c[a], 0.0, 0.0]),
                              np.diag([Ixx * (a + 1), Iyy * (a + 1), arm.I[a]]))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        parent = jid
    tip = pin.SE3(np.eye(3), np.array([arm.l[-1], 0.0, 0.0]))
    fid = model.addFrame(pin.Frame("tip", parent, tip, pin.FrameType.OP_FRAME))
    model.gravity = pin.Motion(np.array([0.0, -arm.g0, 0.0]), np.zeros(3))
    return model, model.createData(), fid


def close(got, want, rtol: float = 1e-9, atol: float = 1e-12, msg: str = ""):
    np.testing.assert_allclose(A(got), A(want), rtol=rtol, atol=atol, err_msg=msg)


def all_arms():
    """Arms exercised by the structural tests: (id, arm)."""
    rng = np.random.default_rng(20240611)
    arms = [("paper-g", paper_arm(G0, friction=(0.3, 0.1))), ("paper-0", paper_arm(0.0))]
    for k in range(2):
        arms.append((f"rand2-{k}", random_arm(rng, 2)))
        arms.append((f"rand3-{k}", random_arm(rng, 3)))
    arms.append(("rand3-rods", random_arm(rng, 3, explicit=False)))
    arms.append(("rand4", random_arm(rng, 4)))
    arms.append(("one-link", random_arm(rng, 1)))
    return arms


ARMS = all_arms()
ARM_IDS = [a for a, _ in ARMS]
ARM_LIST = [b for _, b in ARMS]


# --------------------------------------------------------------------------- construction
def test_defaults_uniform_rod():
    arm = PlanarArm((0.5, 0.3), (2.0, 1.0))
    assert arm.c == pytest.approx((0.25, 0.15))
    assert arm.I == pytest.approx((2.0 * 0.25 / 12.0, 1.0 * 0.09 / 12.0))
    assert arm.d == (0.0, 0.0)
    assert arm.g0 == 0.0


@pytest.mark.parametrize("lengths, masses", [((), ()), ((0.3, 0.3), (1.0,)), ((0.3,), (1.0, 1.0))])
def test_bad_parameters_rejected(lengths, masses):
    with pytest.raises(ValueError):
        PlanarArm(lengths, masses)


# --------------------------------------------------------------------------- inertia matrix
@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_inertia_symmetric_positive_definite(arm):
    rng = np.random.default_rng(1)
    for _ in range(25):
        q, qd = random_state(rng, arm.n)
        H = A(arm.inertia(q))
        assert H.shape == (arm.n, arm.n)
        np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-14)
        assert np.linalg.eigvalsh(H).min() > 0.0
        # terms() gives the same H and it does not depend on qd
        close(arm.terms(q, qd).H, H, rtol=1e-13)


@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_inertia_is_kinetic_energy_hessian(arm):
    """1/2 qd^T H qd equals the kinetic energy summed over the links."""
    rng = np.random.default_rng(2)
    for _ in range(25):
        q, qd = random_state(rng, arm.n)
        H = A(arm.inertia(q))
        assert 0.5 * A(qd) @ H @ A(qd) == pytest.approx(kinetic(arm, q, qd), rel=1e-12)


def test_inertia_paper_closed_form():
    """Textbook 2-link uniform-rod H at a few elbow angles (Spong's form)."""
    arm = paper_arm(0.0)
    (l1, l2), (m1, m2) = PAPER_L, PAPER_M
    lc1, lc2 = l1 / 2, l2 / 2
    I1, I2 = m1 * l1 ** 2 / 12, m2 * l2 ** 2 / 12
    for q1, q2 in [(0.0, 0.0), (0.4, 1.2), (-2.0, -0.7), (1.0, math.pi)]:
        c2 = math.cos(q2)
        h11 = m1 * lc1 ** 2 + m2 * (l1 ** 2 + lc2 ** 2 + 2 * l1 * lc2 * c2) + I1 + I2
        h12 = m2 * (lc2 ** 2 + l1 * lc2 * c2) + I2
        h22 = m2 * lc2 ** 2 + I2
        close(arm.inertia((q1, q2)), [[h11, h12], [h12, h22]], rtol=1e-13)


# --------------------------------------------------------------------------- Coriolis / Hdot
@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_inertia_dot_and_skew_symmetry(arm):
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd = random_state(rng, arm.n)
        Hdot_fd = fd_H_along(arm, q, qd)
        Hdot = A(arm.inertia_dot(q, qd))
        C = A(arm.coriolis_matrix(q, qd))
        scale = max(1.0, np.abs(Hdot_fd).max())
        np.testing.assert_allclose(Hdot, Hdot_fd, rtol=0, atol=1e-7 * scale)
        S_fd = Hdot_fd - 2.0 * C
        np.testing.assert_allclose(S_fd, -S_fd.T, rtol=0, atol=2e-7 * scale)
        S = Hdot - 2.0 * C
        np.testing.assert_allclose(S, -S.T, rtol=0, atol=1e-13 * scale)
        # equivalently Hdot = C + C^T, and x^T (Hdot - 2C) x = 0
        np.testing.assert_allclose(C + C.T, Hdot, rtol=0, atol=1e-13 * scale)
        x = rng.normal(size=arm.n)
        assert abs(x @ S @ x) < 1e-12 * scale * (x @ x)


@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_coriolis_is_christoffel(arm):
    """C_kj = sum_i Gamma_ijk qd_i with Gamma_ijk = 1/2 (dH_kj/dq_i + dH_ki/dq_j - dH_ij/dq_k)."""
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, qd = random_state(rng, arm.n)
        dH = fd_dH(arm, q)                          # dH[i, k, j] = dH_kj / dq_i
        gamma = 0.5 * (dH + dH.transpose(2, 1, 0) - dH.transpose(1, 0, 2))
        # gamma[i, k, j] = 1/2 (dH_kj/dq_i + dH_ki/dq_j - dH_ij/dq_k)
        C_ref = np.einsum("ikj,i->kj", gamma, A(qd))
        C = A(arm.coriolis_matrix(q, qd))
        np.testing.assert_allclose(C, C_ref, rtol=0, atol=1e-7 * max(1.0, np.abs(C_ref).max()))


@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_N_is_C_qd_plus_D_qd_plus_g(arm):
    rng = np.random.default_rng(5)
    D = np.diag(arm.d)
    for _ in range(20):
        q, qd = random_state(rng, arm.n)
        C = A(arm.coriolis_matrix(q, qd))
        g = A(arm.gravity(q))
        N = A(arm.terms(q, qd).N)
        close(N, C @ A(qd) + D @ A(qd) + g, rtol=1e-11, atol=1e-12)
        # at rest N is the gravity torque alone
        close(arm.terms(q, (0.0,) * arm.n).N, g, rtol=1e-12, atol=1e-14)
        # N - g - D qd is quadratic in qd
        N2 = A(arm.terms(q, T(2.0 * A(qd))).N)
        close(N2 - g - 2.0 * D @ A(qd), 4.0 * (N - g - D @ A(qd)), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_gravity_is_gradient_of_potential(arm):
    rng = np.random.default_rng(6)
    h = 1e-6
    for _ in range(15):
        q, _ = random_state(rng, arm.n)
        grad = np.zeros(arm.n)
        for i in range(arm.n):
            e = np.zeros(arm.n)
            e[i] = h
            grad[i] = (potential(arm, T(A(q) + e)) - potential(arm, T(A(q) - e))) / (2 * h)
        close(arm.gravity(q), grad, rtol=0, atol=1e-7 * max(1.0, np.abs(grad).max()))


def test_gravity_zero_when_g0_zero_and_sign():
    arm = paper_arm(0.0)
    assert arm.gravity((0.3, -1.1)) == (0.0, 0.0)
    # horizontal outstretched arm under gravity along -y: holding it needs +z torques
    g = paper_arm(G0).gravity((0.0, 0.0))
    (l1, l2), (m1, m2) = PAPER_L, PAPER_M
    close(g, [G0 * (m1 * l1 / 2 + m2 * (l1 + l2 / 2)), G0 * m2 * l2 / 2], rtol=1e-13)
    # hanging straight down: no gravity torque
    close(paper_arm(G0).gravity((-math.pi / 2, 0.0)), [0.0, 0.0], atol=1e-14)


@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_power_balance(arm):
    """d/dt (T + V) = qd . (tau - D qd) along the forward dynamics H qdd = tau - N."""
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(10):
        q, qd = random_state(rng, arm.n)
        tau = rng.uniform(-5.0, 5.0, arm.n)
        t = arm.terms(q, qd)
        qdd = np.linalg.solve(A(t.H), tau - A(t.N))

        def energy(s):
            qs = T(A(q) + s * A(qd) + 0.5 * s * s * qdd)
            qds = T(A(qd) + s * qdd)
            return kinetic(arm, qs, qds) + potential(arm, qs)

        dE = (energy(h) - energy(-h)) / (2 * h)
        want = A(qd) @ (tau - np.diag(arm.d) @ A(qd))
        assert dE == pytest.approx(want, rel=1e-6, abs=1e-7)


# --------------------------------------------------------------------------- Pinocchio
PIN_ARMS = []
_rng = np.random.default_rng(99)
for _g in (0.0, G0):
    PIN_ARMS.append((f"paper-g{_g}", paper_arm(_g)))
    PIN_ARMS.append((f"rand3-g{_g}", random_arm(_rng, 3, gravity=_g, friction=False)))
    PIN_ARMS.append((f"rand2-g{_g}", random_arm(_rng, 2, gravity=_g, friction=False)))
    PIN_ARMS.append((f"rand3-rods-g{_g}", random_arm(_rng, 3, gravity=_g, friction=False,
                                                      explicit=False)))
PIN_ARMS.append(("rand3-friction", random_arm(_rng, 3, gravity=G0, friction=True)))


@pytest.mark.parametrize("arm", [b for _, b in PIN_ARMS], ids=[a for a, _ in PIN_ARMS])
def test_dynamics_match_pinocchio(arm):
    model, data, _ = pin_model(arm)
    rng = np.random.default_rng(11)
    D = np.diag(arm.d)
    for _ in range(20):
        q, qd = random_state(rng, arm.n)
        qn, vn = A(q), A(qd)
        M = pin.crba(model, data, qn).copy()
        M = np.triu(M) + np.triu(M, 1).T                  # CRBA fills the upper triangle
        H = A(arm.inertia(q))
        close(H, M, rtol=1e-9, atol=1e-12, msg="H vs CRBA")
        g_pin = pin.computeGeneralizedGravity(model, data, qn).copy()
        close(arm.gravity(q), g_pin, rtol=1e-9, atol=1e-11, msg="g vs computeGeneralizedGravity")
        Cqd_pin = pin.rnea(model, data, qn, vn, np.zeros(arm.n)) - g_pin
        C = A(arm.coriolis_matrix(q, qd))
        close(C @ vn, Cqd_pin, rtol=1e-9, atol=1e-11, msg="C qd vs RNEA - g")
        nle = pin.nonLinearEffects(model, data, qn, vn).copy()
        t = arm.terms(q, qd)
        close(A(t.N) - D @ vn, nle, rtol=1e-9, atol=1e-11, msg="N - D qd vs nonLinearEffects")
        close(t.H, M, rtol=1e-9, atol=1e-12, msg="terms().H vs CRBA")
        # Hdot = C + C^T for any C with the skew property, Pinocchio's included
        Cp = pin.computeCoriolisMatrix(model, data, qn, vn).copy()
        close(arm.inertia_dot(q, qd), Cp + Cp.T, rtol=1e-9, atol=1e-11, msg="Hdot")
        # inverse dynamics with a random acceleration
        qdd = rng.uniform(-10, 10, arm.n)
        tau_pin = pin.rnea(model, data, qn, vn, qdd)
        close(A(t.H) @ qdd + A(t.N) - D @ vn, tau_pin, rtol=1e-9, atol=1e-10, msg="RNEA")


@pytest.mark.parametrize("arm", [b for _, b in PIN_ARMS], ids=[a for a, _ in PIN_ARMS])
def test_kinematics_match_pinocchio(arm):
    model, data, fid = pin_model(arm)
    rng = np.random.default_rng(12)
    for _ in range(20):
        q, qd = random_state(rng, arm.n)
        qn, vn = A(q), A(qd)
        pin.forwardKinematics(model, data, qn, vn, np.zeros(arm.n))
        pin.updateFramePlacements(model, data)
        tip = data.oMf[fid].translation
        t = arm.terms(q, qd)
        close(arm.fk(q), tip[:2], rtol=1e-12, atol=1e-14)
        close(t.x, tip[:2], rtol=1e-12, atol=1e-14)
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
        close(t.Jdot_qd, acc[:2], rtol=1e-10, atol=1e-12)
        Jp = pin.computeFrameJacobian(model, data, qn, fid, pin.LOCAL_WORLD_ALIGNED)[:2]
        close(arm.jacobian(q), Jp, rtol=1e-12, atol=1e-14)
        close(t.J, Jp, rtol=1e-12, atol=1e-14)
        pts = arm.joint_positions(q)
        for a in range(arm.n):
            close(pts[a], data.oMi[a + 1].translation[:2], rtol=1e-12, atol=1e-14)
        close(pts[-1], tip[:2], rtol=1e-12, atol=1e-14)
        elbow = data.oMi[2].translation[:2] if arm.n >= 2 else tip[:2]
        close(arm.elbow_position(q), elbow, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("arm", ARM_LIST, ids=ARM_IDS)
def test_jacobian_and_jdot_finite_differences(arm):
    rng = np.random.default_rng(13)
    h = 1e-6
    for _ in range(20):
        q, qd = random_state(rng, arm.n)
        qn = A(q)
        J_fd = np.zeros((2, arm.n))
        for i in range(arm.n):
            e = np.zeros(arm.n)
            e[i] = h
            J_fd[:, i] = (A(arm.fk(T(qn + e))) - A(arm.fk(T(qn - e)))) / (2 * h)
        J = A(arm.jacobian(q))
        np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-9)
        t = arm.terms(q, qd)
        close(t.J, J, rtol=1e-13, atol=1e-15)
        close(t.x, arm.fk(q), rtol=1e-13, atol=1e-15)
        # Jdot qd = d/dt J(q + t qd) qd
        Jdot_fd = (A(arm.jacobian(T(qn + h * A(qd)))) - A(arm.jacobian(T(qn - h * A(qd))))) / (2 * h)
        scale = max(1.0, np.abs(Jdot_fd @ A(qd)).max())
        np.testing.assert_allclose(A(t.Jdot_qd), Jdot_fd @ A(qd), rtol=0, atol=1e-8 * scale)
        # and the tip's second derivative along q(t) = q + t qd
        hh = 1e-4
        x2 = (A(arm.fk(T(qn + hh * A(qd)))) - 2 * A(arm.fk(q)) + A(arm.fk(T(qn - hh * A(qd))))) / hh ** 2
        np.testing.assert_allclose(A(t.Jdot_qd), x2, rtol=0, atol=1e-5 * scale)


def test_fk_paper_values():
    arm = paper_arm()
    close(arm.fk((0.0, 0.0)), (0.76, 0.0), atol=1e-15)
    close(arm.fk((math.pi / 2, 0.0)), (0.0, 0.76), atol=1e-15)
    close(arm.fk((0.0, math.pi / 2)), (0.38, 0.38), atol=1e-15)
    close(arm.fk((0.0, math.pi)), (0.0, 0.0), atol=1e-15)
    close(arm.elbow_position((math.pi / 2, 1.0)), (0.0, 0.38), atol=1e-15)


IK_ARMS = [paper_arm(), PlanarArm((0.5, 0.3), (1.0, 1.0)), PlanarArm((0.25, 0.45), (2.0, 0.5))]


@pytest.mark.parametrize("arm", IK_ARMS, ids=["paper", "long-short", "short-long"])
@pytest.mark.parametrize("elbow", [-1, 1])
def test_ik_round_trip(arm, elbow):
    l1, l2 = arm.l
    rmin, rmax = abs(l1 - l2), l1 + l2
    rng = np.random.default_rng(21 + elbow)
    for _ in range(100):
        r = rng.uniform(rmin + 1e-3 * rmax, rmax * (1 - 1e-3))
        ang = rng.uniform(-math.pi, math.pi)
        x = (r * math.cos(ang), r * math.sin(ang))
        q = arm.ik(x, elbow)
        assert len(q) == 2
        close(arm.fk(q), x, rtol=0, atol=1e-12)
        assert math.copysign(1.0, q[1]) == elbow and q[1] != 0.0
        assert -math.pi <= q[1] <= math.pi
        # elbow = -1: elbow to the left of the base-to-tip direction (+1: to the right)
        e = arm.elbow_position(q)
        cross = x[0] * e[1] - x[1] * e[0]
        assert cross * elbow < 0
    # the two branches are mirror images about the base-to-tip line
    x = (0.5 * rmax, 0.2 * rmax)
    qa, qb = arm.ik(x, -1), arm.ik(x, 1)
    assert qa[1] == pytest.approx(-qb[1], abs=1e-12)


def test_ik_elbow_up_for_tip_right_of_base():
    arm = paper_arm()
    q = arm.ik((0.5, 0.0), -1)
    assert arm.elbow_position(q)[1] > 0.0            # "elbow up"
    q = arm.ik((0.5, 0.0), 1)
    assert arm.elbow_position(q)[1] < 0.0


def test_ik_near_boundary_and_out_of_reach():
    arm = paper_arm()
    q = arm.ik((0.76 * (1 - 1e-9), 0.0), 1)          # all but fully stretched
    close(arm.fk(q), (0.76 * (1 - 1e-9), 0.0), atol=1e-12)
    assert 0.0 < q[1] < 1e-3
    for x in [(0.7601, 0.0), (0.0, -0.8), (1.0, 1.0), (-0.54, 0.54)]:
        for elbow in (-1, 1):
            with pytest.raises(ValueError):
                arm.ik(x, elbow)
    short = PlanarArm((0.5, 0.3), (1.0, 1.0))         # annulus: inner radius 0.2
    for x in [(0.0, 0.0), (0.1, 0.1), (0.0, 0.199)]:
        with pytest.raises(ValueError):
            short.ik(x, 1)
    with pytest.raises(ValueError):
        PlanarArm((0.3, 0.3, 0.3), (1.0, 1.0, 1.0)).ik((0.2, 0.2), 1)


def test_ik_accepts_fk_of_boundary_configurations():
    for arm in IK_ARMS:
        for q2 in (0.0, math.pi):
            for k in range(50):
                q1 = -math.pi + 2 * math.pi * k / 50
                x = arm.fk((q1, q2))
                q = arm.ik(x, 1)
                close(arm.fk(q), x, rtol=0, atol=1e-7)


# --------------------------------------------------------------------------- n == 2 fast path
@pytest.mark.parametrize("seed", range(4))
def test_two_link_fast_path_equals_general_path(seed):
    """A 3-link arm whose third link is massless and of zero length is physically the 2-link
    arm, and its terms() go through the general-n code; the 2-link ones through the n == 2
    branch.  Their H, N, x, J and Jdot qd must agree (H and J on the first two joints)."""
    rng = np.random.default_rng(100 + seed)
    if seed == 0:
        l, m, c, inertia = PAPER_L, PAPER_M, (0.5, 0.5), None
    else:
        l, m = rng.uniform(0.15, 0.6, 2), rng.uniform(0.3, 5.0, 2)
        c, inertia = rng.uniform(0.1, 0.9, 2), rng.uniform(0.002, 0.08, 2)
    d = rng.uniform(0.05, 2.0, 2)
    two = PlanarArm(l, m, com_fractions=c, inertias=inertia, friction=d, gravity=G0)
    three = PlanarArm(tuple(l) + (0.0,), tuple(m) + (0.0,), com_fractions=tuple(c) + (0.5,),
                      inertias=(two.I + (0.0,)), friction=tuple(d) + (0.7,), gravity=G0)
    assert two.I == three.I[:2]
    for _ in range(25):
        q, qd = random_state(rng, 3)
        q2, qd2 = q[:2], qd[:2]
        qd3 = qd2 + (0.0,)                  # third joint at rest: no friction torque there
        a, b = two.terms(q2, qd2), three.terms(q, qd3)
        assert isinstance(a, ArmTerms)
        close(a.H, A(b.H)[:2, :2], rtol=1e-13, atol=1e-15)
        close(a.N, A(b.N)[:2], rtol=1e-12, atol=1e-14)
        close(a.x, b.x, rtol=1e-13, atol=1e-15)
        close(a.J, A(b.J)[:, :2], rtol=1e-13, atol=1e-15)
        close(a.Jdot_qd, b.Jdot_qd, rtol=1e-12, atol=1e-14)
        # and the fast path agrees with the 2-link arm's own general-purpose methods
        C = A(two.coriolis_matrix(q2, qd2))
        close(a.N, C @ A(qd2) + np.diag(two.d) @ A(qd2) + A(two.gravity(q2)), rtol=1e-12,
              atol=1e-14)
        close(a.J, two.jacobian(q2), rtol=1e-13, atol=1e-15)
        close(a.x, two.fk(q2), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_terms2_flat_hot_path_equals_terms(seed):
    """terms2 (plain-float 2-link path) returns the same numbers as terms()."""
    if not hasattr(PlanarArm, "terms2"):
        pytest.skip("PlanarArm.terms2 not present")
    rng = np.random.default_rng(200 + seed)
    arm = paper_arm(G0, friction=(0.3, 0.1)) if seed == 0 else random_arm(rng, 2)
    model, data, _ = pin_model(arm)
    for _ in range(25):
        q, qd = random_state(rng, 2)
        t = arm.terms(q, qd)
        got = arm.terms2(q[0], q[1], qd[0], qd[1])
        assert len(got) == 13 and all(isinstance(v, float) for v in got)
        H00, H01, H11, N0, N1, x, y, J00, J01, J10, J11, a0, a1 = got
        close([[H00, H01], [H01, H11]], t.H, rtol=1e-13, atol=1e-15)
        close([N0, N1], t.N, rtol=1e-12, atol=1e-14)
        close([x, y], t.x, rtol=1e-13, atol=1e-15)
        close([[J00, J01], [J10, J11]], t.J, rtol=1e-13, atol=1e-15)
        close([a0, a1], t.Jdot_qd, rtol=1e-12, atol=1e-14)
        # and directly against Pinocchio
        nle = pin.nonLinearEffects(model, data, A(q), A(qd))
        close(A([N0, N1]) - A(arm.d) * A(qd), nle, rtol=1e-9, atol=1e-11)


# --------------------------------------------------------------------------- energy
def _rk4_energy_drift(arm: PlanarArm, q0, qd0, t_end: float = 0.5, dt: float = 2.5e-4):
    n = arm.n

    def f(q, qd):
        t = arm.terms(q, qd)
        return qd, solve(t.H, tuple(-v for v in t.N))

    def E(q, qd):
        return kinetic(arm, q, qd) + potential(arm, q)

    def axpy(x, a, y):
        return tuple(xi + a * yi for xi, yi in zip(x, y))

    q, qd = q0, qd0
    E0 = E(q, qd)
    worst = 0.0
    for _ in range(int(round(t_end / dt))):
        k1q, k1v = f(q, qd)
        k2q, k2v = f(axpy(q, dt / 2, k1q), axpy(qd, dt / 2, k1v))
        k3q, k3v = f(axpy(q, dt / 2, k2q), axpy(qd, dt / 2, k2v))
        k4q, k4v = f(axpy(q, dt, k3q), axpy(qd, dt, k3v))
        q = tuple(q[i] + dt / 6 * (k1q[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]) for i in range(n))
        qd = tuple(qd[i] + dt / 6 * (k1v[i] + 2 * k2v[i] + 2 * k3v[i] + k4v[i]) for i in range(n))
        worst = max(worst, abs(E(q, qd) - E0))
    return E0, worst, q, qd, q0


@pytest.mark.parametrize("which", ["paper", "paper-horizontal", "rand3"])
def test_energy_conserved_without_friction_and_torque(which):
    rng = np.random.default_rng(31)
    if which == "paper":
        arm = paper_arm(G0)
    elif which == "paper-horizontal":
        arm = paper_arm(0.0)
    else:
        arm = random_arm(rng, 3, gravity=G0, friction=False)
    q0, qd0 = random_state(rng, arm.n, speed=2.0)
    E0, worst, q, qd, _ = _rk4_energy_drift(arm, q0, qd0)
    scale = max(1.0, abs(E0), kinetic(arm, q0, qd0))
    assert worst < 1e-8 * scale, (E0, worst)
    # the arm did move (a non-trivial trajectory)
    assert np.abs(A(q) - A(q0)).max() > 0.1


def test_friction_dissipates_energy():
    arm = paper_arm(G0, friction=(0.5, 0.2))
    q, qd = (0.3, 0.5), (1.0, -1.5)
    E0 = kinetic(arm, q, qd) + potential(arm, q)
    dt = 1e-3
    for _ in range(300):
        t = arm.terms(q, qd)
        qdd = solve(t.H, tuple(-v for v in t.N))
        # semi-implicit Euler is good enough to see the trend
        qd = tuple(v + dt * a for v, a in zip(qd, qdd))
        q = tuple(p + dt * v for p, v in zip(q, qd))
    E1 = kinetic(arm, q, qd) + potential(arm, q)
    assert E1 < E0 - 1e-3
