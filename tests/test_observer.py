"""Tests of slave_proc.observer: the GPI observer (13)-(17) and the force estimate (18).

Independent references: numpy.poly for the gains from poles; the update matrix of one step,
built numerically from ``step`` (the map is affine when H and N are given), whose
characteristic polynomial must be prod(z - (1 + s_i dt)); the recurrence that a multiplicity-4
pole at 0.96 imposes on the error sequence; the continuous frequency response of the error
dynamics (46) for a known sinusoidal disturbance injected through inverse dynamics; the exact
steady state at rest against the contact plant; numpy for (18).
"""
from __future__ import annotations

import numpy as np
import pytest

from common import config
from common.arm import PlanarArm
from harness.system import build
from slave_proc.controller import MasterCommand
from slave_proc.observer import GPIObserver, ObserverState, force_estimate
from conftest import PAPER

DT = 1e-3


def A(x) -> np.ndarray:
    return np.array(x, dtype=float)


def T(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


@pytest.fixture(scope="module")
def sc():
    return config.load(PAPER)


@pytest.fixture(scope="module")
def paper_lambdas(sc):
    return sc.slave.observer.lambdas()


def flatten(st: ObserverState) -> np.ndarray:
    return A(st.qhat + st.q2hat + sum(st.z, ()))


def unflatten(v, p: int) -> ObserverState:
    v = [float(x) for x in v]
    return ObserverState(tuple(v[0:2]), tuple(v[2:4]),
                         tuple(tuple(v[4 + 2 * i:6 + 2 * i]) for i in range(p)))


def update_matrix(obs: GPIObserver, q, tau, H, N) -> np.ndarray:
    """Jacobian of one step w.r.t. the observer state, by differences: exact, because with H
    and N given the step is affine in the state."""
    p = obs.p
    nst = 2 * (p + 2)
    base = np.zeros(nst)
    f0 = flatten(obs.step(unflatten(base, p), q, tau, H, N))
    M = np.zeros((nst, nst))
    for i in range(nst):
        e = base.copy()
        e[i] = 1.0
        M[:, i] = flatten(obs.step(unflatten(e, p), q, tau, H, N)) - f0
    return M


# --------------------------------------------------------------------------- gains
def test_paper_gains_from_poles(paper_lambdas):
    assert paper_lambdas == (2.56e6, 2.56e5, 9600.0, 160.0)


@pytest.mark.parametrize("poles", [[-3.0, -7.0, -11.0], [-40.0] * 4, [-10.0, -20.0, -35.0, -50.0, -80.0],
                                   [-1.5, -2.5, -4.0, -6.0, -9.0, -13.0, -17.0]])
def test_gains_from_poles_match_numpy_poly(poles):
    ob = config.Observer(p=len(poles) - 2, poles=poles)
    coeffs = np.poly(poles)                  # highest power first, leading 1
    np.testing.assert_allclose(ob.lambdas(), coeffs[1:][::-1], rtol=1e-13)


def test_gains_given_directly():
    ob = config.Observer(p=2, gains=[1.0, 2.0, 3.0, 4.0])
    assert ob.lambdas() == (1.0, 2.0, 3.0, 4.0)


# --------------------------------------------------------------------------- linear error dynamics
def test_update_matrix_has_the_discrete_poles_of_the_paper(sc, paper_lambdas):
    arm = sc.arm.build()
    obs = GPIObserver(arm, paper_lambdas, DT)
    q = (0.4, 1.1)
    T_ = arm.terms(q, (0.3, -0.2))
    M = update_matrix(obs, q, (1.0, -2.0), T_.H, T_.N)
    # joints decouple: no entry links a state of joint 0 to one of joint 1
    j0, j1 = [0, 2, 4, 6], [1, 3, 5, 7]
    assert np.all(M[np.ix_(j0, j1)] == 0.0) and np.all(M[np.ix_(j1, j0)] == 0.0)
    z = 1.0 - 40.0 * DT
    for blk in (j0, j1):
        B = M[np.ix_(blk, blk)]
        np.testing.assert_allclose(np.poly(B), np.poly([z] * 4), atol=1e-9)
        R = B - z * np.eye(4)
        assert np.abs(np.linalg.matrix_power(R, 4)).max() < 1e-9
        assert np.abs(np.linalg.matrix_power(R, 3)).max() > 1e-6   # one Jordan block of 4
    np.testing.assert_allclose(np.poly(M), np.poly([z] * 8), atol=1e-8)


@pytest.mark.parametrize("poles", [[-25.0, -60.0, -90.0], [-30.0, -40.0, -50.0, -60.0, -70.0]])
def test_update_matrix_poles_map_to_one_plus_s_dt_for_any_p(poles, sc):
    arm = sc.arm.build()
    lam = config.Observer(p=len(poles) - 2, poles=poles).lambdas()
    obs = GPIObserver(arm, lam, DT)
    q = (0.2, 0.9)
    T_ = arm.terms(q, (0.0, 0.0))
    M = update_matrix(obs, q, (0.0, 0.0), T_.H, T_.N)
    ev = np.sort(np.linalg.eigvals(M).real)
    expected = np.sort(np.repeat(1.0 + DT * A(poles), 2))
    np.testing.assert_allclose(ev, expected, atol=1e-7)


def test_error_decays_like_a_fourfold_pole_at_0_96(paper_lambdas):
    """Arm at rest (frictionless, with gravity, tau = g(q)): H and N are computed by the
    observer itself and are consistent with the truth, so an initial error in qhat alone
    evolves like the linear discrete error system: e_k = 0.96^k * cubic(k), i.e. the sequence
    satisfies the recurrence of (z - 0.96)^4."""
    arm = PlanarArm((0.38, 0.38), (3.9473, 0.6232), gravity=9.81)
    obs = GPIObserver(arm, paper_lambdas, DT)
    q = (0.5, 1.3)
    tau = arm.gravity(q)
    st = ObserverState((q[0] + 1e-6, q[1] - 2e-6), (0.0, 0.0), ((0.0, 0.0), (0.0, 0.0)))
    errs = []
    for _ in range(600):
        errs.append(A(q) - A(st.qhat))
        st = obs.step(st, q, tau)
    e = np.array(errs)
    a = 1.0 - 40.0 * DT
    c = [1.0, -4 * a, 6 * a ** 2, -4 * a ** 3, a ** 4]
    res = c[0] * e[4:] + c[1] * e[3:-1] + c[2] * e[2:-2] + c[3] * e[1:-3] + c[4] * e[:-4]
    assert np.abs(res).max() < 1e-8 * np.abs(e).max()
    # closed form from the first four samples: e_k = a^k (c0 + c1 k + c2 k^2 + c3 k^3)
    k = np.arange(len(e))
    V = np.vander(k[:4], 4, increasing=True) * (a ** k[:4])[:, None]
    for j in range(2):
        coef = np.linalg.solve(V, e[:4, j])
        pred = (a ** k) * (np.vander(k, 4, increasing=True) @ coef)
        np.testing.assert_allclose(e[:, j], pred, rtol=0, atol=1e-6 * abs(e[0, j]))
    assert np.abs(e[-1]).max() < 1e-6 * np.abs(e[0]).max()


# --------------------------------------------------------------------------- known disturbance
def _run_synthetic(arm, lam, ticks=4500, settle=1000):
    """q(t) analytic, z1(t) = B sin(wz t) injected through inverse dynamics:
    tau = H(q) (qdd - z1) + N(q, qd), so that qdd = H^-1 (tau - N) + z1 as in (8)."""
    qc, Aq, w = A([0.3, 1.2]), A([0.2, -0.15]), A([2.0, 3.0])
    B, wz = A([5.0, -8.0]), A([1.5, 2.5])

    def traj(t):
        return (qc + Aq * np.sin(w * t), Aq * w * np.cos(w * t), -Aq * w * w * np.sin(w * t),
                B * np.sin(wz * t))

    obs = GPIObserver(arm, lam, DT)
    st = obs.initial(T(traj(0.0)[0]))
    ev, evm, ez = [], [], []
    for k in range(ticks):
        t = k * DT
        q, qd, qdd, z = traj(t)
        H = A(arm.inertia(T(q)))
        N = A(arm.terms(T(q), T(qd)).N)
        tau = H @ (qdd - z) + N
        if k >= settle:
            ev.append(A(st.q2hat) - qd)
            evm.append(A(st.q2hat) - traj(t + 0.5 * DT)[1])
            ez.append(A(st.z[0]) - z)
        st = obs.step(st, T(q), T(tau))
    amp = lambda v: np.abs(np.array(v)).max(axis=0)      # noqa: E731
    return amp(ev), amp(evm), amp(ez), B, wz, np.abs(Aq) * w * w


def test_tracks_a_known_disturbance_with_the_error_the_poles_predict(paper_lambdas):
    """Frictionless arm (so (40) has no H^-1 D term): after the transient, the steady-state
    errors are those of (46) driven by r = z1'': z1~ = (s^2 + l3 s + l2)/P(s) z1'' and
    q2~ = (s + l3)/P(s) z1'' with P(s) = (s + 40)^4.  The Euler step makes q2hat the velocity
    half a tick ahead (q2hat ~ qd + dt/2 qdd), which is added to the bound against qd(t_k)."""
    l0, l1, l2, l3 = paper_lambdas
    arm = PlanarArm((0.38, 0.38), (3.9473, 0.6232), gravity=9.81)
    ev, evm, ez, B, wz, qdd_amp = _run_synthetic(arm, paper_lambdas)
    P = np.poly1d([1.0, l3, l2, l1, l0])
    s = 1j * wz
    rz = np.abs(B) * wz ** 2                                    # |z1''|
    pred_z = np.abs((s ** 2 + l3 * s + l2) / P(s)) * rz
    pred_v = np.abs((s + l3) / P(s)) * rz
    # DC gain check of the prediction: l2/l0 = 3.75e-3 s^2 at low frequency
    assert pred_z[0] == pytest.approx(l2 / l0 * rz[0], rel=0.02)
    np.testing.assert_array_less(0.9 * pred_z, ez)
    np.testing.assert_array_less(ez, 1.1 * pred_z)
    np.testing.assert_array_less(0.9 * pred_v, evm)
    np.testing.assert_array_less(evm, 1.1 * pred_v)
    np.testing.assert_array_less(ev, 1.1 * pred_v + 0.5 * DT * qdd_amp * 1.1)


def test_known_disturbance_with_friction_matches_linearised_error_model(sc, paper_lambdas):
    """Paper arm (friction 1.2): (40) adds -H^-1 D q2~ to the error dynamics; the observed
    amplitudes agree with the frequency response of that linear system (H at the mean q),
    summed over the two disturbance frequencies."""
    arm = sc.arm.build()
    ev, evm, ez, B, wz, _ = _run_synthetic(arm, paper_lambdas)
    l0, l1, l2, l3 = paper_lambdas
    Hi = np.linalg.inv(A(arm.inertia((0.3, 1.2))))
    D = np.diag(arm.d)
    I, O = np.eye(2), np.zeros((2, 2))
    Acl = np.block([[-l3 * I, I, O, O], [-l2 * I, -Hi @ D, I, O],
                    [-l1 * I, O, O, I], [-l0 * I, O, O, O]])
    own, total = np.zeros(2), np.zeros(2)
    for j in range(2):
        b = np.zeros(8)
        b[6 + j] = abs(B[j]) * wz[j] ** 2
        X = np.abs(np.linalg.solve(1j * wz[j] * np.eye(8) - Acl, b))
        total += X[4:6]
        own[j] = X[4 + j]
    np.testing.assert_array_less(0.9 * own, ez)
    np.testing.assert_array_less(ez, 1.1 * total)


def test_static_contact_force_is_recovered_exactly(sc, paper_lambdas):
    """Slave arm at rest pushed on the paper circle with tau = -J_phi^T 10: the plant keeps
    q constant, z1 = H^-1 J_phi^T 10 is constant, and the observer converges to it exactly;
    (18) then gives lambda_hat = 10 N along the true normal (-0.8, 0.6).

    The transient is slower than the -40 rad/s design: in (40) the friction of the model
    enters as -H^-1 D q2~, and with the paper's light second link H^-1 D ~ 40 /s, which moves
    the slowest error poles to about -8.7 +- 11.3j rad/s (checked below); hence 3 s."""
    system = build(sc)
    plant, arm = system.plant, system.plant.arm
    q0 = system.q0
    j = A(plant.surf.grad(arm.fk(q0))) @ A(arm.jacobian(q0))
    tau = T(-10.0 * j)
    obs = GPIObserver(arm, paper_lambdas, DT)
    ps, st = plant.initial(q0), obs.initial(q0)
    for _ in range(3000):
        y = plant.measure(ps)
        st = obs.step(st, y, tau)
        ps, _ = plant.step(ps, tau)
    H = A(arm.inertia(q0))
    z1 = np.linalg.solve(H, 10.0 * j)
    np.testing.assert_allclose(st.z[0], z1, rtol=1e-9)
    np.testing.assert_allclose(st.q2hat, 0.0, atol=1e-10)
    lam_hat, f = force_estimate(arm.jacobian(q0), arm.inertia(q0), st.z[0])
    assert lam_hat == pytest.approx(10.0, rel=1e-9)
    np.testing.assert_allclose(A(f) / lam_hat, (-0.8, 0.6), atol=1e-9)
    # the linearised error dynamics with friction, at this q
    l0, l1, l2, l3 = paper_lambdas
    D = np.diag(arm.d)
    I, O = np.eye(2), np.zeros((2, 2))
    Acl = np.block([[-l3 * I, I, O, O], [-l2 * I, -np.linalg.solve(H, D), I, O],
                    [-l1 * I, O, O, I], [-l0 * I, O, O, O]])
    slowest = max(np.linalg.eigvals(Acl).real)
    assert -10.0 < slowest < -7.0


# --------------------------------------------------------------------------- (18)
def test_force_estimate_matches_numpy():
    rng = np.random.default_rng(3)
    for _ in range(200):
        J = rng.normal(size=(2, 2))
        if abs(np.linalg.det(J)) < 1e-2:
            continue
        L = rng.normal(size=(2, 2))
        H = L @ L.T + 0.1 * np.eye(2)
        z1 = rng.normal(size=2) * 50
        lam, f = force_estimate(tuple(map(T, J)), tuple(map(T, H)), T(z1))
        f_ref = np.linalg.solve(J.T, H @ z1)
        np.testing.assert_allclose(f, f_ref, rtol=1e-9, atol=1e-12)
        assert lam == pytest.approx(np.linalg.norm(f_ref), rel=1e-9)
        assert lam >= 0.0


def test_slave_controller_uses_18_with_the_observer_state(sc):
    """The controller's inline (18) equals force_estimate at the measured q with the zhat_1 of
    the state it started the tick with (diagnostics lambda_hat_n, f_hat_n_*)."""
    system = build(sc)
    slave, arm = system.slave, system.plant.arm
    jhat0 = tuple(sc.slave.estimator.initial_gradient)
    st = slave.initial(system.q0, jhat0)
    rng = np.random.default_rng(8)
    z = (tuple(rng.normal(size=2) * 30), tuple(rng.normal(size=2) * 300))
    st = st._replace(obs=st.obs._replace(z=z))
    q = (system.q0[0] + 1e-3, system.q0[1] - 2e-3)
    cmd = MasterCommand(tuple(system.x0), (0.0, 0.0), 20.0)
    _, tau, fb, diag = slave.step(st, q, cmd)
    d = dict(zip(slave.diag_columns(), diag))
    lam, f = force_estimate(arm.jacobian(q), arm.inertia(q), z[0])
    assert d["lambda_hat_n"] == pytest.approx(lam, rel=1e-12)
    assert (d["f_hat_n_0"], d["f_hat_n_1"]) == pytest.approx(f, rel=1e-12)
    assert fb.lambda_hat == d["lambda_hat_n"]
