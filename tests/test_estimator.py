"""Tests of slave_proc.estimator.GradientEstimator, the surface-gradient estimator (19)-(20).

Independent references: the closed-form solution of (19) for a held force,
tan(alpha(t)/2) = tan(alpha_0/2) exp(-c t) with c = gamma lambda/(lambda + eps), derived from
d alpha/dt = -c sin(alpha); a fine explicit-Euler integration and scipy's DOP853 integration of
(19) itself, d/dt Jhat^T = gamma/(lambda + eps) (I - Jhat^T Jhat) f.  All randomness is seeded.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from common import config
from slave_proc.estimator import GradientEstimator
from conftest import PAPER

DT = 1e-3


def A(x) -> np.ndarray:
    return np.array(x, dtype=float)


def unit(a: float) -> tuple[float, float]:
    return (math.cos(a), math.sin(a))


def signed_angle(u, v) -> float:
    """Angle from v to u (radians, in (-pi, pi])."""
    return math.atan2(v[0] * u[1] - v[1] * u[0], v[0] * u[0] + v[1] * u[1])


def rhs19(gamma, eps, f, lam):
    f = A(f)

    def rhs(_t, j):
        Q = np.eye(2) - np.outer(j, j)
        return gamma / (lam + eps) * (Q @ f)
    return rhs


@pytest.fixture(scope="module")
def paper_est():
    sc = config.load(PAPER)
    e = sc.slave.estimator
    return GradientEstimator(e.gamma, e.epsilon_n, sc.run.period_s)


# --------------------------------------------------------------------------- (20): the norm
def test_norm_is_kept_over_many_random_steps():
    rng = np.random.default_rng(0)
    est = GradientEstimator(10.0, 1e-4, DT)
    big = GradientEstimator(5000.0, 1e-4, DT)            # c dt = 5: far beyond Euler's range
    for e in (est, big):
        j = unit(rng.uniform(-math.pi, math.pi))
        worst = 0.0
        for _ in range(10_000):
            mag = 10 ** rng.uniform(-8, 3)
            f = tuple(mag * np.array(unit(rng.uniform(-math.pi, math.pi))))
            lam = math.hypot(*f)
            j = e.step(j, f, lam)
            worst = max(worst, abs(math.hypot(*j) - 1.0))
        assert worst < 1e-12


def test_zero_force_estimate_leaves_jhat_unchanged(paper_est):
    j = (0.6, -0.8)
    assert paper_est.step(j, (0.0, 0.0), 0.0) == j
    assert paper_est.step(j, (3.0, 4.0), 0.0) == j        # lambda_hat = 0: no update at all


# --------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("lam", [20.0, 1e-4, 3e-5])
def test_static_contact_converges_as_the_closed_form(lam, paper_est):
    """Held force along u: tan(alpha_k/2) = tan(alpha_0/2) exp(-c k dt), c = gamma lam/(lam+eps).
    lam = eps halves the rate (c = gamma/2)."""
    gamma, eps = paper_est.gamma, paper_est.eps
    c = gamma * lam / (lam + eps)
    u = unit(2.5)
    f = (lam * u[0], lam * u[1])
    a0 = math.radians(150.0)
    j = unit(2.5 + a0)
    for k in range(1, 3001):
        j = paper_est.step(j, f, lam)
        if k % 100 == 0:
            a = signed_angle(j, u)
            expected = 2 * math.atan(math.tan(a0 / 2) * math.exp(-c * k * DT))
            assert a == pytest.approx(expected, rel=1e-9, abs=1e-13)
    if lam == 20.0:
        # after 3 s at c ~ 10 /s: alpha = 2 atan(tan(75 deg) e^-30) ~ 7e-13 rad
        np.testing.assert_allclose(j, u, atol=1e-11)


def test_sixty_degrees_after_ln3_over_2c(paper_est):
    """From 90 deg, tan(alpha/2) = 1 falls to tan(30 deg) = 1/sqrt(3) after t = ln(3)/(2c)."""
    lam = 15.0
    c = paper_est.gamma * lam / (lam + paper_est.eps)
    est = GradientEstimator(paper_est.gamma, paper_est.eps, math.log(3.0) / (2.0 * c))
    u = (0.0, 1.0)
    j = est.step(unit(math.pi / 2 + math.pi / 2), (0.0, lam), lam)     # start at 90 deg from u
    assert math.degrees(signed_angle(j, u)) == pytest.approx(60.0, rel=1e-12)
    j = est.step(unit(math.pi / 2 - math.pi / 2), (0.0, lam), lam)     # other side: -90 deg
    assert math.degrees(signed_angle(j, u)) == pytest.approx(-60.0, rel=1e-12)


def test_large_gain_step_never_overshoots():
    est = GradientEstimator(1e5, 1e-4, DT)                # c dt = 100
    u = unit(-0.7)
    for a0 in (3.0, 1.0, 0.01, -0.5, -3.1):
        j = est.step(unit(-0.7 + a0), (2 * u[0], 2 * u[1]), 2.0)
        a = signed_angle(j, u)
        assert math.copysign(1.0, a) == math.copysign(1.0, a0) or a == 0.0   # same side
        assert abs(a) < 1e-40                  # tan(a0/2) e^-100: essentially on u
        np.testing.assert_allclose(j, u, atol=1e-15)


# --------------------------------------------------------------------------- against (19) itself
def test_one_step_matches_fine_euler_integration_of_19(paper_est):
    gamma, eps = paper_est.gamma, paper_est.eps
    f, lam = (12.0, -5.0), 13.0
    j0 = unit(2.2)
    n = 100_000
    h = DT / n
    j = A(j0)
    fa = A(f)
    k = gamma / (lam + eps)
    for _ in range(n):
        j = j + h * k * (fa - (j @ fa) * j)
    got = A(paper_est.step(j0, f, lam))
    # Euler's global error is O(h): the norm drifts by ~(c h)^2/2 per step
    np.testing.assert_allclose(got, j, atol=1e-9)
    assert np.linalg.norm(got - A(j0)) > 1e-3             # it did move


def test_steps_match_dop853_integration_of_19():
    rng = np.random.default_rng(7)
    for _ in range(20):
        gamma = rng.uniform(1.0, 200.0)
        eps = 10 ** rng.uniform(-5, 0)
        dt = 10 ** rng.uniform(-4, -1)
        est = GradientEstimator(gamma, eps, dt)
        lam = 10 ** rng.uniform(-4, 2)
        f = tuple(lam * np.array(unit(rng.uniform(-math.pi, math.pi))))
        j0 = unit(rng.uniform(-math.pi, math.pi))
        sol = solve_ivp(rhs19(gamma, eps, f, lam), (0.0, dt), A(j0), method="DOP853",
                        rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(est.step(j0, f, lam), sol.y[:, -1], atol=1e-9)


def test_tracks_a_slowly_rotating_normal_with_the_predicted_lag(paper_est):
    """A normal turning at omega is tracked with the steady lag asin(omega/c) (here c ~ gamma),
    the bound docs/model.md quotes for the paper's arc."""
    omega = 0.348
    lam = 20.0
    c = paper_est.gamma * lam / (lam + paper_est.eps)
    j = unit(0.0)
    lags = []
    for k in range(6000):
        th = omega * k * DT
        u = unit(th)
        j = paper_est.step(j, (lam * u[0], lam * u[1]), lam)
        if k > 3000:
            # after the step the force of the next tick is omega dt further on
            lags.append(signed_angle(unit(omega * (k + 1) * DT), j))
    lag = float(np.mean(lags))
    assert lag == pytest.approx(math.asin(omega / c), rel=2e-2)
