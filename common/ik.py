"""Inverse kinematics of the tip position for arms of any number of joints (numpy).

The 2-link paper arm has its closed form (``PlanarArm.ik``, the elbow branch chosen by the
scenario).  Every other arm uses ``RedundantIK``: Newton steps with the damped
pseudo-inverse J^+ = J^T (J J^T + mu^2 I)^-1 from a seed (the previous solution), the
first of them combined with a step in the null space of J towards the rest posture,

    q <- q + J^+ (x* - x(q)) + k_0 (I - J^+ J)(q_rest - q)      (first step; then Newton)

with ``k_0`` = ``null_space_gain`` applied once per call (so the posture drifts towards
q_rest at a rate of k_0 per tick while the tip tracks x*; k_0 = 0 keeps the minimum-norm
solution nearest the seed).  This is the redundancy resolution of the n-joint scheme
(docs/model.md): it makes q_d (human) and q_sd (slave) unique, smooth and deterministic.
"""
from __future__ import annotations

import math

import numpy as np

from .linalg import not_positive_definite, spd_solver


class RedundantIK:
    def __init__(self, arm, q_rest, null_space_gain: float = 0.002, damping: float = 1e-6,
                 tol_m: float = 1e-12, max_iter: int = 20):
        self.arm = arm
        self.q_rest = np.array(q_rest, dtype=float)
        self.k0 = float(null_space_gain)
        self.mu2 = damping * damping
        self.tol = tol_m
        self.max_iter = max_iter
        self._mu2I = self.mu2 * np.eye(arm.dim)
        self._key = None                 # q.tobytes() of the last solution, its x(q) and J(q):
        self._xq = None                  # the next call's seed is usually that solution

    def _pinv_times(self, J, v):
        """J^+ v without forming J^+ (one m x m Cholesky solve).  ``ndarray.dot`` in place
        of ``@`` here and in ``solve``: the same BLAS calls (the same numbers, bit for
        bit), at about half the per-call cost on these small arrays."""
        a = J.dot(J.T)
        a += self._mu2I
        _, y, info = spd_solver()(a, v)      # (not kept on self: the cores stay deep-copyable)
        if info:
            raise not_positive_definite(info)
        return J.T.dot(y)

    def _solved(self, q, xq, J):
        self._key, self._xq, self.last_J = q.tobytes(), xq, J
        return q

    def solve(self, x, seed):
        """q with x(q) = x to ``tol_m`` from ``seed``; raises ValueError when Newton does
        not converge (out of reach or singular: the caller keeps its last solution)."""
        x = np.asarray(x, dtype=float)
        q = np.array(seed, dtype=float)
        arm = self.arm
        xq, J = (self._xq, self.last_J) if q.tobytes() == self._key else arm.fkj(q)
        if self.k0:     # the null-space step and the first Newton step in one solve:
            d = self.k0 * (self.q_rest - q)          # (I - J^+ J) d + J^+ e = d + J^+ (e - J d)
            q = q + d + self._pinv_times(J, (x - xq) - J.dot(d))
            xq, J = arm.fkj(q)
        tol2 = self.tol * self.tol
        for _ in range(self.max_iter):
            err = x - xq
            if err.dot(err) <= tol2:
                return self._solved(q, xq, J)
            q = q + self._pinv_times(J, err)
            xq, J = arm.fkj(q)
        err = x - xq
        if err.dot(err) <= (1e3 * self.tol) ** 2:
            return self._solved(q, xq, J)
        raise ValueError(f"no inverse kinematics for the tip at {tuple(np.round(x, 4))} m "
                         f"(residual {np.sqrt(err @ err):.3g} m)")

    def rest_posture(self, x, iterations: int = 500):
        """The fixed point of ``solve`` at a fixed target: the IK solution whose offset from
        q_rest is orthogonal to the self-motion (the start posture of every n-joint core,
        so that the null-space pull starts at rest)."""
        q = self.q_rest
        for _ in range(iterations):
            qn = self.solve(x, q)
            if float(np.max(np.abs(np.subtract(qn, q)))) < 1e-13:
                return qn
            q = qn
        return q

    last_J = None       # the Jacobian at the last solution ``solve`` returned

    def velocity(self, q, xd, J=None):
        """Minimum-norm joint velocity J(q)^+ xd [rad/s] (``J``: J(q) when known)."""
        if J is None:
            J = self.arm.fkj(q)[1]
        return self._pinv_times(J, np.asarray(xd, dtype=float))


class RedundantIKF(RedundantIK):
    """``RedundantIK`` for planar arms of any number of links on Python floats (the
    arm's ``kinf``: x, y and the rows of J as lists): the same steps, the 2 x 2 solve of
    J^+ in closed form.  ``solve`` and ``velocity`` return tuples; ``last_J`` is the
    pair of rows (Jx, Jy)."""

    def __init__(self, arm, q_rest, null_space_gain: float = 0.002, damping: float = 1e-6,
                 tol_m: float = 1e-12, max_iter: int = 20):
        super().__init__(arm, q_rest, null_space_gain, damping, tol_m, max_iter)
        self.q_rest = tuple(self.q_rest.tolist())

    def _pinv_f(self, jx, jy, v0: float, v1: float) -> list[float]:
        """J^+ v = J^T (J J^T + mu^2 I)^-1 v for the rows (jx, jy) of J."""
        a00 = a01 = a11 = 0.0
        for p, r in zip(jx, jy):
            a00 += p * p
            a01 += p * r
            a11 += r * r
        a00 += self.mu2
        a11 += self.mu2
        det = a00 * a11 - a01 * a01
        y0 = (a11 * v0 - a01 * v1) / det
        y1 = (a00 * v1 - a01 * v0) / det
        return [p * y0 + r * y1 for p, r in zip(jx, jy)]

    def _solved(self, q, xq, J):
        self._key, self._xq, self.last_J = q, xq, J
        return q

    def solve(self, x, seed):
        x0, x1 = x
        q = tuple(seed)
        kin, tol2 = self.arm.kinf, self.tol * self.tol
        if q == self._key:
            (xq, yq), (jx, jy) = self._xq, self.last_J
        else:
            xq, yq, jx, jy = kin(q)
        if self.k0:     # the null-space step and the first Newton step in one solve
            k0 = self.k0
            d = [k0 * (r - qi) for r, qi in zip(self.q_rest, q)]
            p = self._pinv_f(jx, jy, (x0 - xq) - sum([a * b for a, b in zip(jx, d)]),
                             (x1 - yq) - sum([a * b for a, b in zip(jy, d)]))
            q = tuple([qi + di + pi for qi, di, pi in zip(q, d, p)])
            xq, yq, jx, jy = kin(q)
        for _ in range(self.max_iter):
            e0, e1 = x0 - xq, x1 - yq
            if e0 * e0 + e1 * e1 <= tol2:
                return self._solved(q, (xq, yq), (jx, jy))
            q = tuple([qi + pi for qi, pi in zip(q, self._pinv_f(jx, jy, e0, e1))])
            xq, yq, jx, jy = kin(q)
        e0, e1 = x0 - xq, x1 - yq
        if e0 * e0 + e1 * e1 <= (1e3 * self.tol) ** 2:
            return self._solved(q, (xq, yq), (jx, jy))
        raise ValueError(f"no inverse kinematics for the tip at ({x0:.4f}, {x1:.4f}) m "
                         f"(residual {math.hypot(e0, e1):.3g} m)")

    def velocity(self, q, xd, J=None):
        jx, jy = J if J is not None else self.arm.kinf(q)[2:]
        return tuple(self._pinv_f(jx, jy, xd[0], xd[1]))
