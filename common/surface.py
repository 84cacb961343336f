"""Rigid surfaces as smooth implicit functions phi(x) = 0 with unit gradient on the surface.

The admissible side is ``phi >= 0``; the contact force of the surface on the tip is
``lambda * grad phi`` with ``lambda >= 0`` (a push).  Each surface gives phi [m], its
gradient (a unit vector on the surface: the outward normal) and its Hessian [1/m] (for the
constraint's second derivative).  New shapes register with ``@register("name")`` and take
their parameters from the scenario's ``[surface]`` table.
"""
from __future__ import annotations

import math
from typing import Callable, Protocol

import numpy as np

from .linalg import Vec


class Surface(Protocol):
    dim: int          # task-space dimension: 2 (planar arms) or 3 (spatial arms)

    def evaln(self, x) -> tuple[float, "np.ndarray", "np.ndarray"]:
        """(phi, gradient (dim,), Hessian (dim, dim)) at a point of any dimension (numpy;
        the n-joint path)."""
    def eval(self, x: float, y: float) -> tuple[float, float, float, float, float, float]:
        """(phi, grad_x, grad_y, hess_xx, hess_xy, hess_yy) in one call (hot path)."""
    def phi(self, x: Vec) -> float: ...
    def grad(self, x: Vec) -> Vec: ...
    def hess(self, x: Vec) -> tuple[float, float, float]: ...   # (xx, xy, yy)


SURFACES: dict[str, Callable[..., Surface]] = {}


def register(name: str):
    def deco(cls):
        SURFACES[name] = cls
        return cls
    return deco


class _Planar:
    """Mixin of the planar shapes: the n-joint path's ``evaln`` from the 2-D ``eval``."""

    dim = 2

    def evaln(self, x):
        phi, gx, gy, hxx, hxy, hyy = self.eval(float(x[0]), float(x[1]))
        return phi, np.array((gx, gy)), np.array(((hxx, hxy), (hxy, hyy)))


@register("circle")
class Circle(_Planar):
    """Circle of centre (h, k) and radius r, the paper's (86), as a signed distance.

    (86) writes phi = (x-h)^2 + (y-k)^2 - r^2, whose gradient has norm 2r on the surface;
    the paper assumes it normalised.  ``|x - c| - r`` has the same zero set and a unit
    gradient everywhere, so lambda is directly the contact force in newtons.
    ``side = "outside"`` keeps the tip out of the disc, ``"inside"`` inside it.
    """

    def __init__(self, center_m, radius_m, side: str = "outside"):
        self.h, self.k = float(center_m[0]), float(center_m[1])
        self.r = float(radius_m)
        self.s = 1.0 if side == "outside" else -1.0

    def phi(self, x: Vec) -> float:
        return self.s * (math.hypot(x[0] - self.h, x[1] - self.k) - self.r)

    def eval(self, x: float, y: float):
        dx, dy = x - self.h, y - self.k
        d = math.sqrt(dx * dx + dy * dy)
        s = self.s
        ux, uy = dx / d, dy / d
        f = s / d
        return (s * (d - self.r), s * ux, s * uy, f * (1.0 - ux * ux), -f * ux * uy, f * (1.0 - uy * uy))

    def grad(self, x: Vec) -> Vec:
        dx, dy = x[0] - self.h, x[1] - self.k
        d = math.hypot(dx, dy)
        return (self.s * dx / d, self.s * dy / d)

    def hess(self, x: Vec) -> tuple[float, float, float]:
        dx, dy = x[0] - self.h, x[1] - self.k
        d = math.hypot(dx, dy)
        ux, uy = dx / d, dy / d
        f = self.s / d
        return (f * (1.0 - ux * ux), -f * ux * uy, f * (1.0 - uy * uy))

    def closest_point(self, x: Vec) -> Vec:
        dx, dy = x[0] - self.h, x[1] - self.k
        d = math.hypot(dx, dy)
        return (self.h + self.r * dx / d, self.k + self.r * dy / d)


@register("plane")
class Plane(_Planar):
    """Straight line through ``point_m`` with unit normal ``normal`` (pointing to the free side)."""

    flat = True           # zero Hessian (the n-joint plant skips its curvature term)

    def __init__(self, point_m, normal):
        nx, ny = float(normal[0]), float(normal[1])
        nn = math.hypot(nx, ny)
        self.n = (nx / nn, ny / nn)
        self.p = (float(point_m[0]), float(point_m[1]))

    def phi(self, x: Vec) -> float:
        return self.n[0] * (x[0] - self.p[0]) + self.n[1] * (x[1] - self.p[1])

    def eval(self, x: float, y: float):
        nx, ny = self.n
        return (nx * (x - self.p[0]) + ny * (y - self.p[1]), nx, ny, 0.0, 0.0, 0.0)

    def grad(self, x: Vec) -> Vec:
        return self.n

    def hess(self, x: Vec) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def closest_point(self, x: Vec) -> Vec:
        f = self.phi(x)
        return (x[0] - f * self.n[0], x[1] - f * self.n[1])


class ImplicitSurface(_Planar):
    """Base for new shapes: define ``phi`` (unit gradient on the surface) and, optionally,
    ``closest_point``; the gradient and Hessian default to central differences of phi
    (step ``fd_step_m``), accurate to ~1e-6 relative -- override them when exact forms
    are known."""

    fd_step_m = 1e-5

    def phi(self, x: Vec) -> float:
        raise NotImplementedError

    def grad(self, x: Vec) -> Vec:
        h = self.fd_step_m
        f = self.phi
        return ((f((x[0] + h, x[1])) - f((x[0] - h, x[1]))) / (2 * h),
                (f((x[0], x[1] + h)) - f((x[0], x[1] - h))) / (2 * h))

    def hess(self, x: Vec) -> tuple[float, float, float]:
        h = self.fd_step_m
        f = self.phi
        c = f(x)
        xx = (f((x[0] + h, x[1])) - 2 * c + f((x[0] - h, x[1]))) / (h * h)
        yy = (f((x[0], x[1] + h)) - 2 * c + f((x[0], x[1] - h))) / (h * h)
        xy = (f((x[0] + h, x[1] + h)) - f((x[0] + h, x[1] - h)) - f((x[0] - h, x[1] + h))
              + f((x[0] - h, x[1] - h))) / (4 * h * h)
        return (xx, xy, yy)

    def eval(self, x: float, y: float):
        p = (x, y)
        return (self.phi(p),) + self.grad(p) + self.hess(p)


@register("ellipse")
class Ellipse(ImplicitSurface):
    """Axis-aligned ellipse of centre c and semi-axes (a, b): phi = (rho - 1)/|grad rho|
    with rho = |((x-cx)/a, (y-cy)/b)|, a first-order signed distance with unit gradient on
    the curve; derivatives by central differences (an example of a user-added shape)."""

    fd_step_m = 1e-5

    def __init__(self, center_m, semi_axes_m, side: str = "outside"):
        self.c = (float(center_m[0]), float(center_m[1]))
        self.a, self.b = float(semi_axes_m[0]), float(semi_axes_m[1])
        self.s = 1.0 if side == "outside" else -1.0

    def phi(self, x: Vec) -> float:
        u, v = (x[0] - self.c[0]) / self.a, (x[1] - self.c[1]) / self.b
        rho = math.hypot(u, v)
        if rho == 0.0:
            return -self.s * min(self.a, self.b)
        g = math.hypot(u / (rho * self.a), v / (rho * self.b))
        return self.s * (rho - 1.0) / g

    def closest_point(self, x: Vec) -> Vec:
        """A point of the curve on the ray from the centre (not the nearest one if a != b)."""
        u, v = (x[0] - self.c[0]) / self.a, (x[1] - self.c[1]) / self.b
        rho = math.hypot(u, v)
        return (self.c[0] + self.a * u / rho, self.c[1] + self.b * v / rho)


# ------------------------------------------------------------------ shapes in 3-D
class _Spatial:
    dim = 3

    def phi(self, x) -> float:
        return self.evaln(x)[0]

    def grad(self, x) -> Vec:
        return tuple(float(v) for v in self.evaln(x)[1])

    def hess(self, x):
        return self.evaln(x)[2]


def _unit3(v, what: str) -> np.ndarray:
    a = np.array(v, dtype=float)
    nn = float(np.linalg.norm(a))
    if a.shape != (3,) or not nn > 0.0:
        raise ValueError(f"{what} must be a non-zero 3-vector")
    return a / nn


@register("plane3")
class Plane3(_Spatial):
    """Plane through ``point_m`` with unit normal ``normal`` (to the free side):
    phi = n . (x - p), a signed distance; zero Hessian."""

    flat = True

    def __init__(self, point_m, normal):
        self.n = _unit3(normal, "normal")
        self.p = np.array(point_m, dtype=float)
        self._H = np.zeros((3, 3))

    def evaln(self, x):
        return float(self.n.dot(np.asarray(x) - self.p)), self.n.copy(), self._H

    def closest_point(self, x):
        x = np.asarray(x, dtype=float)
        return tuple(x - self.evaln(x)[0] * self.n)


@register("sphere")
class Sphere(_Spatial):
    """Sphere of centre c and radius r: phi = s (|x - c| - r), gradient s u with u the unit
    radial direction, Hessian s (I - u u^T)/|x - c|; s = +1 outside, -1 inside."""

    def __init__(self, center_m, radius_m, side: str = "outside"):
        self.c = np.array(center_m, dtype=float)
        self.r = float(radius_m)
        self.s = 1.0 if side == "outside" else -1.0

    def evaln(self, x):
        d = np.asarray(x, dtype=float) - self.c
        rho = float(np.linalg.norm(d))
        u = d / rho
        s = self.s
        return s * (rho - self.r), s * u, (s / rho) * (np.eye(3) - np.outer(u, u))

    def closest_point(self, x):
        d = np.asarray(x, dtype=float) - self.c
        return tuple(self.c + self.r * d / np.linalg.norm(d))


@register("cylinder")
class Cylinder(_Spatial):
    """Infinite circular cylinder of radius r about the axis through ``center_m`` along
    ``axis``: with P = I - a a^T and d = P (x - c), phi = s (|d| - r), gradient s d/|d|,
    Hessian s (P - u u^T)/|d| (u = d/|d|)."""

    def __init__(self, center_m, axis, radius_m, side: str = "outside"):
        self.c = np.array(center_m, dtype=float)
        a = _unit3(axis, "axis")
        self.P = np.eye(3) - np.outer(a, a)
        self.r = float(radius_m)
        self.s = 1.0 if side == "outside" else -1.0

    def evaln(self, x):
        d = self.P @ (np.asarray(x, dtype=float) - self.c)
        rho = float(np.linalg.norm(d))
        u = d / rho
        s = self.s
        return s * (rho - self.r), s * u, (s / rho) * (self.P - np.outer(u, u))

    def closest_point(self, x):
        x = np.asarray(x, dtype=float)
        d = self.P @ (x - self.c)
        return tuple(x - d + self.r * d / np.linalg.norm(d))


def make_surface(kind: str, **params) -> Surface:
    try:
        cls = SURFACES[kind]
    except KeyError:
        raise ValueError(f"unknown surface kind {kind!r}; known: {sorted(SURFACES)}") from None
    return cls(**params)
