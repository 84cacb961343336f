"""Tests of plant_proc.plant.ContactPlant: the constrained arm, its multiplier and contact modes.

Independent references: the multiplier of (A2) with the corrected sign solved with numpy from
the arm's separate ``inertia``/``coriolis_matrix``/``gravity`` methods and a finite-difference
``Jdot_phi qd``; second differences of phi(x(q(t))) along an exact quadratic trajectory; the
residual of (2); closed-form values at rest; energy conservation of a frictionless bilateral
constraint; and the impulse direction of an inelastic impact compared with a free step of the
same plant.  All randomness is seeded.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from common import config
from common.arm import PlanarArm
from common.surface import Circle, Plane
from harness.system import build
from plant_proc.plant import ContactPlant, PlantState
from conftest import PAPER

DT = 1e-3


# --------------------------------------------------------------------------- helpers
def A(x) -> np.ndarray:
    return np.array(x, dtype=float)


def T(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


@pytest.fixture(scope="module")
def paper_system():
    return build(config.load(PAPER))


@pytest.fixture(scope="module")
def paper_plant(paper_system) -> ContactPlant:
    return paper_system.plant


def truth_index(plant: ContactPlant) -> dict[str, int]:
    return {c: i for i, c in enumerate(plant.truth_columns())}


def gravity_arm() -> PlanarArm:
    """A non-symmetric arm with gravity and friction (every term of N non-zero)."""
    return PlanarArm((0.42, 0.31), (2.3, 1.1), com_fractions=(0.45, 0.6),
                     inertias=(0.03, 0.012), friction=(0.7, 0.4), gravity=9.81)


def tilted_plane() -> Plane:
    return Plane((0.35, 0.25), (-0.3, -1.0))        # free side below-left of the line


def J_phi(arm, surf, q) -> np.ndarray:
    return A(surf.grad(arm.fk(q))) @ A(arm.jacobian(q))


def N_ref(arm, q, qd) -> np.ndarray:
    """C(q, qd) qd + D qd + g(q) from the arm's separate methods (not the plant's terms2)."""
    return A(arm.coriolis_matrix(q, qd)) @ A(qd) + A(arm.d) * A(qd) + A(arm.gravity(q))


def Jdot_phi_qd_fd(arm, surf, q, qd, h: float = 1e-6) -> float:
    """d/dt (J_phi(q(t))) qd at t = 0 along q(t) = q + t qd, by central differences."""
    qp, qm = T(A(q) + h * A(qd)), T(A(q) - h * A(qd))
    return float((J_phi(arm, surf, qp) - J_phi(arm, surf, qm)) @ A(qd) / (2 * h))


def lambda_ref(arm, surf, q, qd, tau) -> tuple[float, np.ndarray]:
    """(A2) with the sign that makes (2) consistent, solved with numpy; and qdd from (2)."""
    H = A(arm.inertia(q))
    N = N_ref(arm, q, qd)
    j = J_phi(arm, surf, q)
    Hi_r = np.linalg.solve(H, A(tau) - N)
    Hi_j = np.linalg.solve(H, j)
    lam = -(j @ Hi_r + Jdot_phi_qd_fd(arm, surf, q, qd)) / (j @ Hi_j)
    qdd = np.linalg.solve(H, A(tau) - N + j * lam)
    return float(lam), qdd


def on_circle_state(arm, circ: Circle, theta: float, speed: float, elbow: int = -1):
    """Joint state with the tip on the circle at angle theta, moving tangentially at speed."""
    x = (circ.h + circ.r * math.cos(theta), circ.k + circ.r * math.sin(theta))
    q = arm.ik(x, elbow)
    t = np.array([-math.sin(theta), math.cos(theta)])
    qd = np.linalg.solve(A(arm.jacobian(q)), speed * t)
    return q, T(qd)


def on_plane_state(arm, pl: Plane, s: float, speed: float, elbow: int = -1):
    t = np.array([-pl.n[1], pl.n[0]])
    x = T(A(pl.p) + s * t)
    q = arm.ik(x, elbow)
    qd = np.linalg.solve(A(arm.jacobian(q)), speed * t)
    return q, T(qd)


def random_cases(seed: int, count: int):
    """(arm, surface, q, qd, tau) on the paper circle and on a tilted plane with gravity."""
    rng = np.random.default_rng(seed)
    sc = config.load(PAPER)
    paper_arm, circ = sc.arm.build(), sc.surface.build()
    garm, pl = gravity_arm(), tilted_plane()
    out = []
    for i in range(count):
        if i % 2 == 0:
            q, qd = on_circle_state(paper_arm, circ, rng.uniform(0.3, 2.8), rng.uniform(-1.0, 1.0))
            out.append((paper_arm, circ, q, qd, T(rng.uniform(-20, 20, 2))))
        else:
            q, qd = on_plane_state(garm, pl, rng.uniform(-0.15, 0.15), rng.uniform(-1.0, 1.0))
            out.append((garm, pl, q, qd, T(rng.uniform(-20, 20, 2))))
    return out


def kinetic_energy(arm, st: PlantState) -> float:
    qd = A(st.qd)
    return 0.5 * float(qd @ A(arm.inertia(st.q)) @ qd)


# --------------------------------------------------------------------------- multiplier
@pytest.mark.parametrize("case", range(12))
def test_multiplier_matches_numpy_A2_with_corrected_sign(case):
    arm, surf, q, qd, tau = random_cases(11, 12)[case]
    plant = ContactPlant(arm, surf, DT)
    qdd, lam = plant.constrained_accel(q, qd, tau, True)
    lam_ref, qdd_ref = lambda_ref(arm, surf, q, qd, tau)
    assert lam == pytest.approx(lam_ref, rel=1e-7, abs=1e-7)
    np.testing.assert_allclose(qdd, qdd_ref, rtol=1e-7, atol=1e-7)
    # the printed (A2) sign would give a different multiplier (the test discriminates)
    H = A(arm.inertia(q))
    j = J_phi(arm, surf, q)
    printed = (j @ np.linalg.solve(H, A(tau) - N_ref(arm, q, qd))
               + Jdot_phi_qd_fd(arm, surf, q, qd)) / (j @ np.linalg.solve(H, j))
    if abs(lam_ref) > 1e-3:
        assert abs(lam - printed) > 1e-3


@pytest.mark.parametrize("case", range(12))
def test_constrained_accel_keeps_constraint_acceleration_zero(case):
    """Along the exact trajectory q(t) = q + qd t + qdd t^2/2 the second difference of
    phi(x(q(t))) vanishes with the returned qdd, and (2) holds with the returned lambda."""
    arm, surf, q, qd, tau = random_cases(23, 12)[case]
    plant = ContactPlant(arm, surf, DT)
    qdd, lam = plant.constrained_accel(q, qd, tau, True)
    qdd_free, lam_free = plant.constrained_accel(q, qd, tau, False)
    assert lam_free == 0.0

    def phidd(acc, h=2e-4):
        def phi(t):
            return surf.phi(arm.fk(T(A(q) + A(qd) * t + 0.5 * A(acc) * t * t)))

        def d2(h):
            return (phi(h) - 2 * phi(0.0) + phi(-h)) / (h * h)
        return (4.0 * d2(0.5 * h) - d2(h)) / 3.0          # Richardson: O(h^4)

    assert abs(surf.phi(arm.fk(q))) < 1e-12
    assert abs(phidd(qdd)) < 1e-6 * max(1.0, abs(phidd(qdd_free)))      # m/s^2
    assert abs(phidd(qdd_free)) > 1e-2                 # the free acceleration would leave it
    # (2): H qdd + N - tau = J_phi^T lambda
    H = A(arm.inertia(q))
    resid = H @ A(qdd) + N_ref(arm, q, qd) - A(tau)
    np.testing.assert_allclose(resid, J_phi(arm, surf, q) * lam, rtol=1e-9, atol=1e-9)


def test_pushing_torque_at_rest_gives_exact_positive_multiplier(paper_system):
    """tau = -J_phi^T 10 at rest on the paper arm (no gravity, N = 0): lambda = +10 exactly and
    the arm does not move (H^-1 (tau + J_phi^T lambda) = 0)."""
    plant = paper_system.plant
    q = paper_system.q0
    j = J_phi(plant.arm, plant.surf, q)
    tau = T(-10.0 * j)
    qdd, lam = plant.constrained_accel(q, (0.0, 0.0), tau)
    assert lam == pytest.approx(10.0, rel=1e-12)
    np.testing.assert_allclose(qdd, 0.0, atol=1e-10)
    st, truth = plant.step(plant.initial(q), tau)
    idx = truth_index(plant)
    assert truth[idx["lambda_s_n"]] == pytest.approx(10.0, rel=1e-12)
    assert st.contact
    np.testing.assert_allclose(st.q, q, atol=1e-13)
    np.testing.assert_allclose(st.qd, 0.0, atol=1e-10)


def test_pushing_torque_at_rest_with_gravity():
    """With gravity the multiplier is 10 plus the part of g(q) along the constraint:
    lambda = 10 + (J H^-1 g) / (J H^-1 J^T), computed with numpy."""
    arm, pl = gravity_arm(), tilted_plane()
    plant = ContactPlant(arm, pl, DT)
    q, _ = on_plane_state(arm, pl, 0.05, 0.0)
    j = J_phi(arm, pl, q)
    H, g = A(arm.inertia(q)), A(arm.gravity(q))
    expected = 10.0 + (j @ np.linalg.solve(H, g)) / (j @ np.linalg.solve(H, j))
    assert abs(expected - 10.0) > 0.5                  # gravity matters here
    _, lam = plant.constrained_accel(q, (0.0, 0.0), T(-10.0 * j))
    assert lam == pytest.approx(expected, rel=1e-10)
    assert lam > 0


# --------------------------------------------------------------------------- staying on the surface
@pytest.mark.parametrize("which", ["paper-circle", "gravity-plane"])
def test_tip_stays_on_surface_under_random_pushing_torques(which, paper_system):
    rng = np.random.default_rng(5)
    if which == "paper-circle":
        plant = paper_system.plant
        q0 = paper_system.q0
    else:
        arm, pl = gravity_arm(), tilted_plane()
        plant = ContactPlant(arm, pl, DT, substeps=2)
        q0, _ = on_plane_state(arm, pl, 0.0, 0.0)
    arm, surf = plant.arm, plant.surf
    idx = truth_index(plant)
    st = plant.initial(q0)
    assert st.contact
    worst = 0.0
    for k in range(1000):
        j = J_phi(arm, surf, st.q)
        push = rng.uniform(5.0, 30.0)
        # a random bounded torque with no component on the multiplier (dynamically
        # consistent tangential part), a PD about the start to stay in the workspace, and
        # the push -J_phi^T push on top
        r = rng.uniform(-2.0, 2.0, 2)
        Hi_j = np.linalg.solve(A(arm.inertia(st.q)), j)
        r = r - j * (Hi_j @ r) / (Hi_j @ j)
        tau = (-20.0 * (A(st.q) - A(q0)) - 2.0 * A(st.qd) - push * j + r
               + A(arm.gravity(st.q)))
        st, truth = plant.step(st, T(tau))
        assert st.contact, f"lost contact at tick {k}"
        assert truth[idx["lambda_s_n"]] > 0
        worst = max(worst, abs(surf.phi(arm.fk(st.q))))
    assert worst < 1e-9
    moved = np.linalg.norm(A(arm.fk(st.q)) - A(arm.fk(q0)))
    assert moved > 1e-4                                 # the tip really moved along it


def test_frictionless_bilateral_contact_conserves_kinetic_energy():
    """The constraint force does no work: a frictionless, gravity-free arm sliding along the
    circle with zero torque keeps its kinetic energy (bilateral: release threshold huge)."""
    arm = PlanarArm((0.38, 0.38), (3.9473, 0.6232))
    circ = Circle((0.4, 0.0), 0.1)
    plant = ContactPlant(arm, circ, DT, substeps=2, release_threshold=1e9)
    q, qd = on_circle_state(arm, circ, 1.9, 0.3)
    st = PlantState(q, qd, True)
    e0 = kinetic_energy(arm, st)
    idx = truth_index(plant)
    lams = []
    for _ in range(1000):
        st, truth = plant.step(st, (0.0, 0.0))
        lams.append(truth[idx["lambda_s_n"]])
    assert st.contact
    assert abs(circ.phi(arm.fk(st.q))) < 1.01e-10      # the projection tolerance (plant.PROJECT_TOL_M)
    assert kinetic_energy(arm, st) == pytest.approx(e0, rel=1e-7)
    assert min(lams) < 0.0     # the convex outside needs a pull: it is held bilaterally


# --------------------------------------------------------------------------- unilateral contact
def test_pulling_torque_releases_within_one_tick(paper_system):
    plant = paper_system.plant
    arm, surf = plant.arm, plant.surf
    q = paper_system.q0
    j = J_phi(arm, surf, q)
    tau = T(10.0 * j)                                   # pulls the tip away from the surface
    _, lam_contact = plant.constrained_accel(q, (0.0, 0.0), tau)
    assert lam_contact == pytest.approx(-10.0, rel=1e-12)
    idx = truth_index(plant)
    st, truth = plant.step(plant.initial(q), tau)
    assert not st.contact
    assert truth[idx["lambda_s_n"]] == 0.0
    assert truth[idx["contact"]] == 1.0                 # the truth row is the start of the tick
    # free motion from rest: phi(dt) = 1/2 J_phi H^-1 J_phi^T 10 dt^2 + O(dt^3)
    H = A(arm.inertia(q))
    expected = 0.5 * float(j @ np.linalg.solve(H, 10.0 * j)) * DT * DT
    phi1 = surf.phi(arm.fk(st.q))
    assert phi1 == pytest.approx(expected, rel=3e-2)    # friction: O(dt H^-1 D) ~ 1 %
    prev = phi1
    for _ in range(50):
        st, truth = plant.step(st, tau)
        assert not st.contact
        assert truth[idx["lambda_s_n"]] == 0.0 and truth[idx["contact"]] == 0.0
        phi = surf.phi(arm.fk(st.q))
        assert phi > prev
        prev = phi
    assert prev > 1e-4


def test_release_threshold_keeps_a_small_pull():
    sc = config.load(PAPER)
    sc2 = config.replace(sc, plant=config.Plant(release_threshold_n=15.0))
    sys_ = build(sc2)
    plant = sys_.plant
    j = J_phi(plant.arm, plant.surf, sys_.q0)
    idx = truth_index(plant)
    st, truth = plant.step(plant.initial(sys_.q0), T(10.0 * j))   # pull 10 N < 15 N
    assert st.contact
    assert truth[idx["lambda_s_n"]] == pytest.approx(-10.0, rel=1e-9)
    assert abs(plant.surf.phi(plant.arm.fk(st.q))) < 1e-12
    st, _ = plant.step(st, T(20.0 * j))                            # 20 N > 15 N
    assert not st.contact


def test_recontact_is_a_perfectly_inelastic_impact():
    """A free tip 10 um off the circle moving at 5 cm/s towards it hits it in the first tick:
    afterwards contact is on, phi = 0 and the normal velocity is gone, the tangential one is
    kept, the velocity change is an impulse along J_phi^T (H dqd = mu J_phi^T, mu > 0) with
    respect to the same tick integrated without the surface, and kinetic energy is lost."""
    sc = config.load(PAPER)
    arm, circ = sc.arm.build(), sc.surface.build()
    plant = ContactPlant(arm, circ, DT, substeps=1)
    far = ContactPlant(arm, Plane((-10.0, 0.0), (1.0, 0.0)), DT, substeps=1)   # never reached
    theta = 2.0
    nrm = np.array([math.cos(theta), math.sin(theta)])
    tan = np.array([-math.sin(theta), math.cos(theta)])
    x = A((circ.h, circ.k)) + (circ.r + 1e-5) * nrm
    q = arm.ik(T(x), -1)
    v = -0.05 * nrm + 0.2 * tan
    qd = T(np.linalg.solve(A(arm.jacobian(q)), v))
    st0 = plant.initial(q)
    assert not st0.contact
    st0 = PlantState(q, qd, False)
    tau = (0.0, 0.0)
    st1, truth = plant.step(st0, tau)
    free, _ = far.step(st0, tau)
    assert circ.phi(arm.fk(free.q)) < 0                 # without contact it would penetrate
    assert st1.contact
    assert truth[truth_index(plant)["lambda_s_n"]] == 0.0
    assert abs(circ.phi(arm.fk(st1.q))) < 1e-12
    j1 = J_phi(arm, circ, st1.q)
    assert abs(j1 @ A(st1.qd)) < 1e-12
    xd1 = A(arm.jacobian(st1.q)) @ A(st1.qd)
    g1 = A(circ.grad(arm.fk(st1.q)))
    assert abs(g1 @ xd1) < 1e-12
    t1 = np.array([-g1[1], g1[0]])
    assert abs(t1 @ xd1) > 0.1                          # sliding on at a similar speed
    np.testing.assert_allclose(st1.q, free.q, atol=1e-4)
    imp = A(arm.inertia(st1.q)) @ (A(st1.qd) - A(free.qd))
    cross = imp[0] * j1[1] - imp[1] * j1[0]
    assert abs(cross) < 1e-9 * np.linalg.norm(imp) * np.linalg.norm(j1) + 1e-15
    assert imp @ j1 > 0                                 # pushes out of the surface
    assert kinetic_energy(arm, st1) < kinetic_energy(arm, free)


def test_recontact_while_pushing_keeps_contact(paper_system):
    """Released by a pull, then pushed back: the tip returns to the surface, re-contacts and
    stays on it with a positive multiplier."""
    plant = paper_system.plant
    arm, surf = plant.arm, plant.surf
    idx = truth_index(plant)
    st = plant.initial(paper_system.q0)
    for _ in range(20):
        st, _ = plant.step(st, T(5.0 * J_phi(arm, surf, st.q)))
    assert not st.contact and surf.phi(arm.fk(st.q)) > 0
    back = None
    for k in range(500):
        st, truth = plant.step(st, T(-5.0 * J_phi(arm, surf, st.q) - 1.0 * A(st.qd)))
        if st.contact:
            back = k
            break
    assert back is not None
    assert abs(surf.phi(arm.fk(st.q))) < 1e-12
    assert abs(J_phi(arm, surf, st.q) @ A(st.qd)) < 1e-12
    for _ in range(20):
        st, truth = plant.step(st, T(-5.0 * J_phi(arm, surf, st.q)))
        assert st.contact and truth[idx["lambda_s_n"]] > 0


# --------------------------------------------------------------------------- encoder and rest
@pytest.mark.parametrize("counts", [4096, 2 ** 19, 1000])
def test_encoder_quantisation(counts, paper_system):
    base = paper_system.plant
    plant = ContactPlant(base.arm, base.surf, DT, encoder_counts_per_rev=counts)
    lsb = 2 * math.pi / counts
    rng = np.random.default_rng(counts)
    differs = 0
    for _ in range(500):
        q = T(rng.uniform(-2 * math.pi, 2 * math.pi, 2))
        y = plant.measure(PlantState(q, (0.0, 0.0), False))
        for yi, qi in zip(y, q):
            n = yi / lsb
            assert abs(n - round(n)) < 1e-6
            assert abs(yi - qi) <= 0.5 * lsb * (1 + 1e-9)
            differs += yi != qi
    assert differs > 900


def test_no_quantisation_returns_exact_q(paper_plant):
    q = (0.123456789, -1.987654321)
    assert paper_plant.measure(PlantState(q, (0.0, 0.0), True)) == q


def test_zero_torque_from_rest_stays_at_rest(paper_system):
    plant = paper_system.plant
    idx = truth_index(plant)
    st = plant.initial(paper_system.q0)
    for _ in range(100):
        st, truth = plant.step(st, (0.0, 0.0))
        assert st.contact
        assert truth[idx["lambda_s_n"]] == 0.0
    np.testing.assert_allclose(st.q, paper_system.q0, atol=1e-14)
    np.testing.assert_allclose(st.qd, 0.0, atol=1e-14)
    # free, off the surface: also at rest
    qf = plant.arm.ik((0.2, 0.3), -1)
    st = plant.initial(qf)
    assert not st.contact
    st, _ = plant.step(st, (0.0, 0.0))
    assert st.q == qf and st.qd == (0.0, 0.0)


def test_truth_row_layout(paper_system):
    plant = paper_system.plant
    q = paper_system.q0
    st0 = plant.initial(q)
    _, truth = plant.step(st0, (0.0, 0.0))
    cols = plant.truth_columns()
    assert len(truth) == len(cols)
    r = dict(zip(cols, truth))
    x = plant.arm.fk(q)
    assert (r["q_s_rad_0"], r["q_s_rad_1"]) == q
    assert (r["x_s_m_0"], r["x_s_m_1"]) == pytest.approx(x, abs=1e-15)
    assert (r["x_s_m_0"], r["x_s_m_1"]) == pytest.approx(tuple(paper_system.x0), abs=1e-12)
    assert (r["n_true_0"], r["n_true_1"]) == pytest.approx((-0.8, 0.6), abs=1e-12)
    assert r["contact"] == 1.0 and abs(r["phi_m"]) < 1e-12
