"""On-line estimate of the unit surface normal in task space, (19)-(20).

State: Jhat, the estimated unit gradient of the surface [-] (a row of R^2).
Input per tick: the estimated contact force f = J^-T H zhat_1 [N] and its norm lambda_hat.

(19) is   d/dt Jhat^T = gamma/(lambda_hat + eps) Qhat f,   Qhat = I - Jhat^T Jhat,
which rotates Jhat towards f/|f| on the unit circle: with alpha the angle from f to Jhat,
d alpha/dt = -c sin(alpha), c = gamma |f|/(lambda_hat + eps).  With f held over a tick
this has the closed-form solution tan(alpha_1/2) = tan(alpha_0/2) exp(-c dt), used here:
the step never overshoots, and ||Jhat|| = 1 is kept to rounding at every tick (20), where
an Euler step would make the norm grow by (c dt sin alpha)^2 / 2 per tick.
"""
from __future__ import annotations

import math

import numpy as np

from common.linalg import Vec


class GradientEstimator:
    def __init__(self, gamma: float, epsilon: float, dt: float):
        self.gamma, self.eps, self.dt = gamma, epsilon, dt

    def step(self, jhat: Vec, f: Vec, lam_hat: float) -> Vec:
        if lam_hat <= 0.0:
            return jhat
        c = self.gamma * lam_hat / (lam_hat + self.eps)
        fx, fy = f[0] / lam_hat, f[1] / lam_hat               # unit direction of f
        # signed angle from f to jhat
        alpha = math.atan2(fx * jhat[1] - fy * jhat[0], fx * jhat[0] + fy * jhat[1])
        a1 = 2.0 * math.atan(math.tan(0.5 * alpha) * math.exp(-c * self.dt))
        ca, sa = math.cos(a1), math.sin(a1)
        return (ca * fx - sa * fy, sa * fx + ca * fy)


class GradientEstimatorN:
    """(19)-(20) in a task space of any dimension (numpy): Jhat turns towards u = f/|f|
    in the plane of (u, Jhat), with the same closed form as ``GradientEstimator``
    (tan(alpha_1/2) = tan(alpha_0/2) exp(-c dt), alpha the angle from u to Jhat), so the
    step never overshoots and ||Jhat|| = 1 to rounding.  In 2-D this is the same map."""

    def __init__(self, gamma: float, epsilon: float, dt: float):
        self.gamma, self.eps, self.dt = gamma, epsilon, dt

    def step(self, jhat, f, lam_hat: float):
        if lam_hat <= 0.0:
            return jhat
        c = self.gamma * lam_hat / (lam_hat + self.eps)
        u = np.asarray(f, dtype=float) / lam_hat
        ca = float(u.dot(jhat))
        perp = jhat - ca * u
        sa = math.sqrt(perp.dot(perp))
        if sa == 0.0:                 # aligned (nothing to turn) or exactly opposite (no plane)
            return u if ca > 0.0 else jhat
        a1 = 2.0 * math.atan(math.tan(0.5 * math.atan2(sa, ca)) * math.exp(-c * self.dt))
        return math.cos(a1) * u + (math.sin(a1) / sa) * perp


class GradientEstimatorF(GradientEstimatorN):
    """``GradientEstimatorN`` on tuples of Python floats (the planar n-joint slave)."""

    def step(self, jhat, f, lam_hat: float):
        if lam_hat <= 0.0:
            return jhat
        c = self.gamma * lam_hat / (lam_hat + self.eps)
        u = [fi / lam_hat for fi in f]
        ca = sum([a * b for a, b in zip(u, jhat)])
        perp = [j - ca * ui for j, ui in zip(jhat, u)]
        sa = math.sqrt(sum([p * p for p in perp]))
        if sa == 0.0:
            return tuple(u) if ca > 0.0 else jhat
        a1 = 2.0 * math.atan(math.tan(0.5 * math.atan2(sa, ca)) * math.exp(-c * self.dt))
        c1, s1 = math.cos(a1), math.sin(a1) / sa
        return tuple([c1 * ui + s1 * p for ui, p in zip(u, perp)])
