"""Tests of common.surface: implicit surfaces phi(x) = 0 with phi >= 0 on the admissible side.

grad and hess are checked against central finite differences of phi, sign conventions
against points placed on a known side, closest_point against phi = 0 (and, where it is the
exact projection, against the distance).  All randomness is seeded.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.surface import SURFACES, Circle, Ellipse, Plane, make_surface


# --------------------------------------------------------------------------- helpers
def A(x) -> np.ndarray:
    return np.array(x, dtype=float)


def hess_mat(h) -> np.ndarray:
    xx, xy, yy = h
    return np.array([[xx, xy], [xy, yy]], dtype=float)


def fd_grad(phi, x, h: float = 1e-6) -> np.ndarray:
    x = A(x)
    out = np.zeros(2)
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        out[i] = (phi(tuple(x + e)) - phi(tuple(x - e))) / (2 * h)
    return out


def fd_hess(phi, x, h: float = 1e-4) -> np.ndarray:
    """Hessian of phi from second differences of phi alone."""
    x = A(x)
    H = np.zeros((2, 2))
    E = np.eye(2) * h
    f0 = phi(tuple(x))
    for i in range(2):
        H[i, i] = (phi(tuple(x + E[i])) - 2 * f0 + phi(tuple(x - E[i]))) / h ** 2
    H[0, 1] = H[1, 0] = (phi(tuple(x + E[0] + E[1])) - phi(tuple(x + E[0] - E[1]))
                         - phi(tuple(x - E[0] + E[1])) + phi(tuple(x - E[0] - E[1]))) / (4 * h * h)
    return H


def fd_jac_of_grad(grad, x, h: float = 1e-6) -> np.ndarray:
    x = A(x)
    out = np.zeros((2, 2))
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        out[:, i] = (A(grad(tuple(x + e))) - A(grad(tuple(x - e)))) / (2 * h)
    return out


def random_circle(rng, side):
    return Circle(tuple(rng.uniform(-0.5, 0.5, 2)), rng.uniform(0.05, 0.4), side=side)


def random_ellipse(rng, side):
    a, b = rng.uniform(0.05, 0.4, 2)
    return Ellipse(tuple(rng.uniform(-0.5, 0.5, 2)), (a, b), side=side)


def ellipse_point(e: Ellipse, t: float) -> tuple[float, float]:
    return (e.c[0] + e.a * math.cos(t), e.c[1] + e.b * math.sin(t))


def ellipse_outward_normal(e: Ellipse, t: float) -> np.ndarray:
    n = np.array([e.b * math.cos(t), e.a * math.sin(t)])     # (x/a^2, y/b^2) direction
    return n / np.linalg.norm(n)


def ellipse_curvature(e: Ellipse, t: float) -> float:
    return e.a * e.b / (e.a ** 2 * math.sin(t) ** 2 + e.b ** 2 * math.cos(t) ** 2) ** 1.5


# --------------------------------------------------------------------------- Circle
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_circle_sign_convention(side):
    c = Circle((0.3, -0.2), 0.1, side=side)
    s = 1.0 if side == "outside" else -1.0
    assert c.phi((0.3, -0.2)) == pytest.approx(-s * 0.1)           # centre: inside the disc
    assert c.phi((0.45, -0.2)) == pytest.approx(s * 0.05)          # 5 cm outside
    assert c.phi((0.3, -0.15)) == pytest.approx(-s * 0.05)         # 5 cm inside
    assert c.phi((0.4, -0.2)) == pytest.approx(0.0, abs=1e-15)     # on the circle
    # the gradient points to the admissible side
    gx, gy = c.grad((0.4, -0.2))
    assert (gx, gy) == pytest.approx((s, 0.0))


def test_circle_default_side_is_outside():
    c = Circle((0.0, 0.0), 1.0)
    assert c.phi((2.0, 0.0)) > 0 > c.phi((0.5, 0.0))


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_circle_is_signed_distance_with_exact_derivatives(side):
    rng = np.random.default_rng(1 if side == "outside" else 2)
    for _ in range(10):
        c = random_circle(rng, side)
        s = 1.0 if side == "outside" else -1.0
        for _ in range(10):
            ang = rng.uniform(-math.pi, math.pi)
            d = c.r * rng.uniform(0.3, 2.5)
            u = np.array([math.cos(ang), math.sin(ang)])
            x = tuple(np.array([c.h, c.k]) + d * u)
            assert c.phi(x) == pytest.approx(s * (d - c.r), abs=1e-14)
            g = A(c.grad(x))
            np.testing.assert_allclose(g, s * u, atol=1e-13)
            assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-14)
            np.testing.assert_allclose(g, fd_grad(c.phi, x), rtol=0, atol=1e-8)
            Hs = hess_mat(c.hess(x))
            np.testing.assert_allclose(Hs, fd_jac_of_grad(c.grad, x), rtol=0,
                                       atol=1e-7 / c.r)
            np.testing.assert_allclose(Hs, fd_hess(c.phi, x), rtol=0, atol=1e-4 / c.r)
            np.testing.assert_allclose(Hs, s * (np.eye(2) - np.outer(u, u)) / d, atol=1e-12 / d)
            # closest point: on the circle, |x - p| = |phi|, x - p along the normal
            p = c.closest_point(x)
            assert c.phi(p) == pytest.approx(0.0, abs=1e-14)
            np.testing.assert_allclose(A(x) - A(p), c.phi(x) * g, atol=1e-13)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_circle_unit_gradient_and_curvature_on_surface(side):
    rng = np.random.default_rng(3)
    s = 1.0 if side == "outside" else -1.0
    for _ in range(20):
        c = random_circle(rng, side)
        ang = rng.uniform(-math.pi, math.pi)
        x = (c.h + c.r * math.cos(ang), c.k + c.r * math.sin(ang))
        assert c.phi(x) == pytest.approx(0.0, abs=1e-14)
        g = A(c.grad(x))
        assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-14)
        t = np.array([-g[1], g[0]])
        assert t @ hess_mat(c.hess(x)) @ t == pytest.approx(s / c.r, rel=1e-12)
        assert g @ hess_mat(c.hess(x)) @ g == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- Plane
def test_plane_sign_convention_and_normalisation():
    p = Plane((0.2, 0.1), (0.0, 3.0))                 # non-unit normal gets normalised
    assert p.n == pytest.approx((0.0, 1.0))
    assert p.phi((5.0, 0.3)) == pytest.approx(0.2)     # free side: along the normal
    assert p.phi((-1.0, 0.0)) == pytest.approx(-0.1)
    assert p.phi((0.7, 0.1)) == pytest.approx(0.0, abs=1e-15)


def test_plane_derivatives_and_projection():
    rng = np.random.default_rng(4)
    for _ in range(20):
        ang = rng.uniform(-math.pi, math.pi)
        scale = rng.uniform(0.1, 10.0)
        normal = (scale * math.cos(ang), scale * math.sin(ang))
        p = Plane(tuple(rng.uniform(-1, 1, 2)), normal)
        n = np.array([math.cos(ang), math.sin(ang)])
        for _ in range(5):
            x = tuple(rng.uniform(-1, 1, 2))
            g = A(p.grad(x))
            np.testing.assert_allclose(g, n, atol=1e-14)
            assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-14)
            np.testing.assert_allclose(g, fd_grad(p.phi, x), atol=1e-9)
            assert p.hess(x) == (0.0, 0.0, 0.0)
            np.testing.assert_allclose(fd_hess(p.phi, x), np.zeros((2, 2)), atol=1e-6)
            assert p.phi(x) == pytest.approx(n @ (A(x) - A(p.p)), abs=1e-14)
            q = p.closest_point(x)
            assert p.phi(q) == pytest.approx(0.0, abs=1e-14)
            np.testing.assert_allclose(A(x) - A(q), p.phi(x) * n, atol=1e-14)
            # shifting along the normal moves phi by the same amount
            for d in (-0.3, 0.05, 0.7):
                assert p.phi(tuple(A(q) + d * n)) == pytest.approx(d, abs=1e-13)


# --------------------------------------------------------------------------- Ellipse
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_on_curve(side):
    rng = np.random.default_rng(5 if side == "outside" else 6)
    s = 1.0 if side == "outside" else -1.0
    for _ in range(10):
        e = random_ellipse(rng, side)
        for _ in range(8):
            t = rng.uniform(-math.pi, math.pi)
            x = ellipse_point(e, t)
            assert e.phi(x) == pytest.approx(0.0, abs=1e-14)
            g = A(e.grad(x))
            assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-6)   # central differences
            np.testing.assert_allclose(g, s * ellipse_outward_normal(e, t), atol=1e-6)
            # on the curve grad is the exact gradient of phi
            np.testing.assert_allclose(g, fd_grad(e.phi, x), rtol=0, atol=1e-6)
            # the tangential curvature term t^T hess t (what the constraint's second
            # derivative uses, tangential velocity on the surface) equals that of phi itself
            # and the curvature of the ellipse
            tang = np.array([-g[1], g[0]])
            Hs = hess_mat(e.hess(x))
            hh = 1e-4 * min(e.a, e.b)
            second = (e.phi(tuple(A(x) + hh * tang)) - 2 * e.phi(x)
                      + e.phi(tuple(A(x) - hh * tang))) / hh ** 2
            kappa = ellipse_curvature(e, t)
            assert tang @ Hs @ tang == pytest.approx(s * kappa, rel=1e-4)
            assert second == pytest.approx(s * kappa, rel=1e-4)
            assert tang @ fd_hess(e.phi, x, hh) @ tang == pytest.approx(s * kappa, rel=1e-4)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_full_hessian_on_curve(side):
    e = Ellipse((0.1, -0.2), (0.3, 0.1), side=side)
    for t in np.linspace(-math.pi, math.pi, 13):
        x = ellipse_point(e, t)
        np.testing.assert_allclose(hess_mat(e.hess(x)), fd_hess(e.phi, x, 1e-5), rtol=0,
                                   atol=1e-3 * ellipse_curvature(e, t))


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_sign_convention(side):
    e = Ellipse((0.1, 0.2), (0.3, 0.1), side=side)
    s = 1.0 if side == "outside" else -1.0
    assert s * e.phi((0.1, 0.2 + 0.05)) < 0          # inside (on the minor axis)
    assert s * e.phi((0.1 + 0.2, 0.2)) < 0           # inside (on the major axis)
    assert s * e.phi((0.1, 0.2 + 0.15)) > 0          # outside
    assert s * e.phi((0.1 + 0.35, 0.2)) > 0          # outside
    assert s * e.phi((0.5, 0.5)) > 0
    # first-order signed distance near the curve on both axes
    assert e.phi((0.1 + 0.3 + 1e-3, 0.2)) == pytest.approx(s * 1e-3, rel=1e-6)
    assert e.phi((0.1, 0.2 - 0.1 - 1e-3)) == pytest.approx(s * 1e-3, rel=1e-6)


def test_ellipse_default_side_is_outside():
    e = Ellipse((0.0, 0.0), (0.2, 0.1))
    assert e.phi((0.3, 0.0)) > 0 > e.phi((0.01, 0.02))


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_near_curve_is_first_order_distance(side):
    rng = np.random.default_rng(7)
    s = 1.0 if side == "outside" else -1.0
    for _ in range(20):
        e = random_ellipse(rng, side)
        t = rng.uniform(-math.pi, math.pi)
        x0 = A(ellipse_point(e, t))
        n = ellipse_outward_normal(e, t)
        for d in (-1e-4, 1e-4, 1e-3):
            x = tuple(x0 + d * n * min(e.a, e.b))
            dd = d * min(e.a, e.b)
            assert e.phi(x) == pytest.approx(s * dd, rel=0, abs=50 * dd * dd / min(e.a, e.b) ** 1)
            # near the curve grad tracks the finite-difference gradient to O(phi)
            err = np.linalg.norm(A(e.grad(x)) - fd_grad(e.phi, x))
            assert err < 50 * abs(dd) / min(e.a, e.b) ** 1 + 1e-7


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_closest_point_on_curve(side):
    rng = np.random.default_rng(8)
    for _ in range(10):
        e = random_ellipse(rng, side)
        for _ in range(10):
            x = tuple(A(e.c) + rng.uniform(-1.0, 1.0, 2))
            p = e.closest_point(x)
            assert e.phi(p) == pytest.approx(0.0, abs=1e-13)
            # on the curve it is a fixed point
            q = ellipse_point(e, rng.uniform(-math.pi, math.pi))
            np.testing.assert_allclose(e.closest_point(q), q, atol=1e-14)


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ellipse_with_equal_axes_is_the_circle(side):
    rng = np.random.default_rng(9)
    for _ in range(10):
        ctr, r = tuple(rng.uniform(-0.5, 0.5, 2)), rng.uniform(0.05, 0.4)
        e, c = Ellipse(ctr, (r, r), side=side), Circle(ctr, r, side=side)
        for _ in range(10):
            x = tuple(A(ctr) + rng.uniform(-2 * r, 2 * r, 2))
            if np.linalg.norm(A(x) - A(ctr)) < 0.05 * r:
                continue
            assert e.phi(x) == pytest.approx(c.phi(x), rel=1e-12, abs=1e-15)
            np.testing.assert_allclose(e.grad(x), c.grad(x), atol=1e-12)
            np.testing.assert_allclose(e.hess(x), c.hess(x), rtol=1e-4, atol=1e-4 / r)
            np.testing.assert_allclose(e.closest_point(x), c.closest_point(x), atol=1e-13)


# --------------------------------------------------------------------------- eval hot path
def _all_surfaces(rng):
    out = []
    for side in ("outside", "inside"):
        out += [random_circle(rng, side) for _ in range(3)]
        out += [random_ellipse(rng, side) for _ in range(3)]
    out += [Plane(tuple(rng.uniform(-1, 1, 2)), tuple(rng.uniform(-2, 2, 2))) for _ in range(3)]
    return out


def test_eval_equals_phi_grad_hess():
    """eval(x, y) = (phi, grad_x, grad_y, hess_xx, hess_xy, hess_yy) in one call."""
    rng = np.random.default_rng(10)
    for surf in _all_surfaces(rng):
        if not hasattr(surf, "eval"):
            pytest.skip(f"{type(surf).__name__}.eval not present")
        for _ in range(10):
            x = tuple(rng.uniform(-1.0, 1.0, 2))
            got = surf.eval(x[0], x[1])
            want = (surf.phi(x),) + tuple(surf.grad(x)) + tuple(surf.hess(x))
            assert len(got) == 6
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14,
                                       err_msg=type(surf).__name__)


# --------------------------------------------------------------------------- registry
def test_make_surface_registry():
    assert {"circle", "plane", "ellipse"} <= set(SURFACES)
    c = make_surface("circle", center_m=(0.1, 0.2), radius_m=0.3, side="inside")
    assert isinstance(c, Circle) and c.phi((0.1, 0.2)) == pytest.approx(0.3)
    p = make_surface("plane", point_m=(0.0, 0.0), normal=(1.0, 0.0))
    assert isinstance(p, Plane) and p.phi((0.25, 3.0)) == pytest.approx(0.25)
    e = make_surface("ellipse", center_m=(0.0, 0.0), semi_axes_m=(0.2, 0.1))
    assert isinstance(e, Ellipse) and e.phi((0.2, 0.0)) == pytest.approx(0.0, abs=1e-15)
    with pytest.raises(ValueError, match="unknown surface kind"):
        make_surface("torus")
