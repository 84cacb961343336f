"""Inverse kinematics of the tip position for arms of any number of joints (numpy).

The 2-link paper arm has its closed form (``PlanarArm.ik``, the elbow branch chosen by the
scenario).  Every other arm uses ``RedundantIK``: Newton steps with the damped
pseudo-inverse J^+ = J^T (J J^T + mu^2 I)^-1 from a seed (the previous solution), each
followed by a step in the null space of J towards the rest posture,

    q <- q + J^+ (x* - x(q)) + k_0 (I - J^+ J)(q_rest - q),

with ``k_0`` = ``null_space_gain`` applied once per call (so the posture drifts towards
q_rest at a rate of k_0 per tick while the tip tracks x*; k_0 = 0 keeps the minimum-norm
solution nearest the seed).  This is the redundancy resolution of the n-joint scheme
(docs/model.md): it makes q_d (human) and q_sd (slave) unique, smooth and deterministic.
"""
from __future__ import annotations

import numpy as np


class RedundantIK:
    def __init__(self, arm, q_rest, null_space_gain: float = 0.002, damping: float = 1e-6,
                 tol_m: float = 1e-12, max_iter: int = 20):
        self.arm = arm
        self.q_rest = np.array(q_rest, dtype=float)
        self.k0 = float(null_space_gain)
        self.mu2 = damping * damping
        self.tol = tol_m
        self.max_iter = max_iter
        self._I = np.eye(arm.n)
        self._Im = np.eye(arm.dim)

    def pinv(self, J):
        """Damped pseudo-inverse J^T (J J^T + mu^2 I)^-1 (n x m)."""
        return J.T @ np.linalg.inv(J @ J.T + self.mu2 * self._Im)

    def solve(self, x, seed):
        """q with x(q) = x to ``tol_m`` from ``seed``; raises ValueError when Newton does
        not converge (out of reach or singular: the caller keeps its last solution)."""
        x = np.asarray(x, dtype=float)
        q = np.array(seed, dtype=float)
        arm = self.arm
        xq, J = arm.fkj(q)
        if self.k0:
            Jp = self.pinv(J)
            q = q + self.k0 * ((self._I - Jp @ J) @ (self.q_rest - q))
            xq, J = arm.fkj(q)
        for _ in range(self.max_iter):
            err = x - xq
            if float(err @ err) <= self.tol * self.tol:
                return q
            q = q + self.pinv(J) @ err
            xq, J = arm.fkj(q)
        err = x - xq
        if float(err @ err) <= (1e3 * self.tol) ** 2:
            return q
        raise ValueError(f"no inverse kinematics for the tip at {tuple(np.round(x, 4))} m "
                         f"(residual {np.sqrt(err @ err):.3g} m)")

    def rest_posture(self, x, iterations: int = 500):
        """The fixed point of ``solve`` at a fixed target: the IK solution whose offset from
        q_rest is orthogonal to the self-motion (the start posture of every n-joint core,
        so that the null-space pull starts at rest)."""
        q = self.q_rest
        for _ in range(iterations):
            qn = self.solve(x, q)
            if float(np.max(np.abs(qn - q))) < 1e-13:
                return qn
            q = qn
        return q

    def velocity(self, q, xd):
        """Minimum-norm joint velocity J(q)^+ xd [rad/s]."""
        _, J = self.arm.fkj(q)
        return self.pinv(J) @ np.asarray(xd, dtype=float)
