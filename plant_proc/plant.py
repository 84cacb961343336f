"""The slave arm in contact with a rigid surface of unknown shape: the "hardware".

Pure tick-driven model (no I/O, no clock).  Per 1 ms tick the joint torque is held
(zero-order hold) and the constrained dynamics

    H(q) qdd + C(q, qd) qd + D qd + g(q) = tau + J_phi(q)^T lambda,     phi(x(q)) = 0   (2)-(4)

are integrated with ``substeps`` fixed RK4 steps.  The multiplier is (A2) with the sign
that makes (2) consistent (docs/model.md):

    lambda = -(J_phi H^-1 J_phi^T)^-1 [J_phi H^-1 (tau - N) + Jdot_phi qd + 2 a phidot + b^2 phi]

(a, b: optional Baumgarte terms).  At the start of every substep in contact, q and qd are
projected back onto the constraint (one Newton step on phi, a mass-weighted velocity
projection) when |phi| or |phidot| exceeds 1e-10 m (m/s), so the tip stays on the surface
to 0.1 nm.  The contact is unilateral: when the multiplier
would pull (lambda < -release_threshold) the tip leaves the surface and moves freely; when
phi becomes negative again the tip re-contacts with a perfectly inelastic impact (the
normal velocity is removed by the impulse H^-1 J_phi^T mu).

Inputs per tick: tau [N m].  Outputs: ``measure`` -> joint positions q [rad] (optionally
quantised to encoder counts) -- the only thing a controller may see; ``step`` also returns
the ground truth of the tick (qd, x, lambda, phi, contact, true normal) for recording.
"""
from __future__ import annotations

import math
from math import cos, sin
from typing import NamedTuple

import numpy as np

from common.linalg import Vec, cho_factor, cho_solve, spd_solve


# drift of the constraint beyond which the state is projected back (checked at the start of
# each substep with the evaluation RK4 needs anyway; RK4 with the exact constraint
# acceleration drifts by ~1e-15 a step, so the projection runs only rarely)
PROJECT_TOL_M = 1e-10
PROJECT_TOL_M_S = 1e-10


class PlantState(NamedTuple):
    q: Vec            # joint positions [rad]
    qd: Vec           # joint velocities [rad/s]
    contact: bool     # tip on the surface (bilateral constraint active)


class ContactPlant:
    """Constrained planar arm; see the module docstring.  ``dt`` is the tick period [s]."""

    def __init__(self, arm, surface, dt: float, substeps: int = 2, alpha: float = 0.0,
                 beta: float = 0.0, project: bool = True, encoder_counts_per_rev: int = 0,
                 release_threshold: float = 0.0):
        if arm.n != 2:
            raise ValueError("the plant's hot path is written for 2-link arms")
        self._setup(arm, surface, dt, substeps, alpha, beta, project, encoder_counts_per_rev,
                    release_threshold)
        self._t2 = arm.terms2
        self._k2 = arm.k2
        self._sev = surface.eval

    def _setup(self, arm, surface, dt, substeps, alpha, beta, project, encoder_counts_per_rev,
               release_threshold):
        self.arm, self.surf = arm, surface
        self.n, self.dim = arm.n, arm.dim
        self.dt = float(dt)
        self.m = int(substeps)
        self.h = self.dt / self.m
        self.a2, self.b2 = 2.0 * alpha, beta * beta
        self.project = project
        self.q_lsb = 2.0 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev else 0.0
        self.release = float(release_threshold)

    @classmethod
    def from_scenario(cls, sc):
        p = sc.plant
        return cls(sc.arm.build(), sc.surface.build(), sc.run.period_s, p.substeps,
                   p.baumgarte_alpha_per_s, p.baumgarte_beta_per_s, p.project,
                   p.encoder_counts_per_rev, p.release_threshold_n)

    # ------------------------------------------------------------------ interface
    def initial(self, q0: Vec) -> PlantState:
        """At rest at q0; in contact when the tip is on the surface (|phi| < 1 um)."""
        x = self.arm.fk(q0)
        return PlantState(tuple(q0), (0.0,) * self.n, abs(self.surf.phi(x)) < 1e-6)

    def measure(self, st: PlantState) -> Vec:
        """Encoder reading of q (rounded to the nearest count when quantised)."""
        if not self.q_lsb:
            return st.q
        lsb = self.q_lsb
        return tuple(round(qi / lsb) * lsb for qi in st.q)

    def step(self, st: PlantState, tau: Vec):
        """Advance one tick with ``tau`` held.  Returns (state at k+1, truth at k): the
        truth row holds q, qd, x, lambda, phi, contact and the true unit normal at the start
        of the tick (``truth_columns``); lambda is 0 whenever the tip is free."""
        (q0, q1), (v0, v1), contact = st
        t0, t1 = tau
        lam_start = 0.0
        ev0 = None
        acc = self._accel
        h = self.h
        h2, h6 = 0.5 * h, h / 6.0
        for i in range(self.m):
            if contact:
                a0, a1, lam = acc(q0, q1, v0, v1, t0, t1, True)
                if i == 0:
                    ev0 = self._last_ev       # surface at the tick's start, for the truth row
                if self.project and (abs(self._last_ev[2]) > PROJECT_TOL_M
                                     or abs(self._phid) > PROJECT_TOL_M_S):
                    q0, q1, v0, v1 = self._project(q0, q1, v0, v1, 1)
                    a0, a1, lam = acc(q0, q1, v0, v1, t0, t1, True)
                if lam < -self.release:
                    contact, lam = False, 0.0
                    a0, a1, _ = acc(q0, q1, v0, v1, t0, t1, False)
                if i == 0:
                    lam_start = lam
            else:
                a0, a1, _ = acc(q0, q1, v0, v1, t0, t1, False)
            # classical RK4, mode fixed over the substep
            b0, b1, _ = acc(q0 + h2 * v0, q1 + h2 * v1, v0 + h2 * a0, v1 + h2 * a1, t0, t1, contact)
            u0, u1 = v0 + h2 * a0, v1 + h2 * a1
            c0, c1, _ = acc(q0 + h2 * u0, q1 + h2 * u1, v0 + h2 * b0, v1 + h2 * b1, t0, t1, contact)
            w0, w1 = v0 + h2 * b0, v1 + h2 * b1
            d0, d1, _ = acc(q0 + h * w0, q1 + h * w1, v0 + h * c0, v1 + h * c1, t0, t1, contact)
            z0, z1 = v0 + h * c0, v1 + h * c1
            q0 += h6 * (v0 + 2.0 * u0 + 2.0 * w0 + z0)
            q1 += h6 * (v1 + 2.0 * u1 + 2.0 * w1 + z1)
            v0 += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            v1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            if not contact:
                x = self.arm.fk((q0, q1))
                if self.surf.phi(x) < 0.0:
                    q0, q1, v0, v1 = self._project(q0, q1, v0, v1, 3)
                    contact = True
        if ev0 is None:
            x0 = self.arm.fk(st.q)
            ev0 = (x0[0], x0[1]) + self._sev(x0[0], x0[1])
        truth = st.q + st.qd + (ev0[0], ev0[1], lam_start, ev0[2], 1.0 if st.contact else 0.0, ev0[3], ev0[4])
        return PlantState((q0, q1), (v0, v1), contact), truth

    def truth_columns(self) -> list[str]:
        n = self.n
        return ([f"q_s_rad_{i}" for i in range(n)] + [f"qd_s_rad_s_{i}" for i in range(n)]
                + ["x_s_m_0", "x_s_m_1", "lambda_s_n", "phi_m", "contact", "n_true_0", "n_true_1"])

    # ------------------------------------------------------------------ internals
    def constrained_accel(self, q: Vec, qd: Vec, tau: Vec, contact: bool = True):
        """qdd [rad/s^2] and lambda [N] at (q, qd) under tau (for tests and tools)."""
        a0, a1, lam = self._accel(q[0], q[1], qd[0], qd[1], tau[0], tau[1], contact)
        return (a0, a1), lam

    def _accel(self, q0, q1, v0, v1, t0, t1, contact):
        # PlanarArm.terms2 written out (four calls a tick make the call overhead count);
        # tests/test_plant.py checks the result against an independent numpy evaluation
        M00, M01, M11, l0, l1, g0, g1, d0, d1 = self._k2
        c1, s1 = cos(q0), sin(q0)
        c12, s12 = cos(q0 + q1), sin(q0 + q1)
        m01 = M01 * cos(q1)
        kk = -M01 * sin(q1)
        w0 = v0 * v0
        w1 = (v0 + v1) * (v0 + v1)
        ca1 = -kk * w0
        gg1 = g1 * c12
        H01 = m01 + M11
        H00 = M00 + 2.0 * m01 + M11
        H11 = M11
        r1 = t1 - (ca1 + gg1 + d1 * v1)
        r0 = t0 - (kk * w1 + ca1 + g0 * c1 + gg1 + d0 * v0)
        det = H00 * H11 - H01 * H01
        a0 = (H11 * r0 - H01 * r1) / det
        a1 = (H00 * r1 - H01 * r0) / det
        if not contact:
            return a0, a1, 0.0
        lc1, ls1, lc12, ls12 = l0 * c1, l0 * s1, l1 * c12, l1 * s12
        x, y = lc1 + lc12, ls1 + ls12
        phi, nx, ny, hxx, hxy, hyy = ev = self._sev(x, y)
        self._last_ev = (x, y, phi, nx, ny)
        J00, J01, J10, J11 = -ls1 - ls12, -ls12, x, lc12
        j0 = nx * J00 + ny * J10                 # J_phi = n^T J
        j1 = nx * J01 + ny * J11
        self._phid = j0 * v0 + j1 * v1
        xd = J00 * v0 + J01 * v1
        yd = J10 * v0 + J11 * v1
        jdq = (hxx * xd * xd + 2.0 * hxy * xd * yd + hyy * yd * yd
               - nx * (lc1 * w0 + lc12 * w1) - ny * (ls1 * w0 + ls12 * w1))
        w0_ = (H11 * j0 - H01 * j1) / det        # H^-1 J_phi^T
        w1_ = (H00 * j1 - H01 * j0) / det
        lam = -(j0 * a0 + j1 * a1 + jdq + self.a2 * (j0 * v0 + j1 * v1) + self.b2 * phi) / (j0 * w0_ + j1 * w1_)
        return a0 + w0_ * lam, a1 + w1_ * lam, lam

    def _project(self, q0, q1, v0, v1, newton: int):
        """Newton steps on phi(q) = 0 (minimum-norm), then remove the normal velocity with
        the mass-weighted projection qd -= H^-1 J^T (J H^-1 J^T)^-1 J qd: an inelastic
        impulse at re-contact, a rounding-size drift correction otherwise."""
        H00, H01, H11, N0, N1, x, y, J00, J01, J10, J11, jd0, jd1 = self._t2(q0, q1, v0, v1)
        for i in range(newton):
            if i:
                H00, H01, H11, N0, N1, x, y, J00, J01, J10, J11, jd0, jd1 = self._t2(q0, q1, v0, v1)
            phi, nx, ny = self._sev(x, y)[:3]
            j0 = nx * J00 + ny * J10
            j1 = nx * J01 + ny * J11
            f = phi / (j0 * j0 + j1 * j1)
            q0 -= j0 * f
            q1 -= j1 * f
        # the position correction is of rounding size except at an impact, so the velocity
        # projection reuses this evaluation's H and J_phi (exact enough: O(correction))
        if newton > 1:
            H00, H01, H11, N0, N1, x, y, J00, J01, J10, J11, jd0, jd1 = self._t2(q0, q1, v0, v1)
            phi, nx, ny = self._sev(x, y)[:3]
            j0 = nx * J00 + ny * J10
            j1 = nx * J01 + ny * J11
        det = H00 * H11 - H01 * H01
        w0 = (H11 * j0 - H01 * j1) / det
        w1 = (H00 * j1 - H01 * j0) / det
        mu = (j0 * v0 + j1 * v1) / (j0 * w0 + j1 * w1)
        return q0, q1, v0 - w0 * mu, v1 - w1 * mu


class ContactPlantN(ContactPlant):
    """``ContactPlant`` for n joints and a task space of dimension m (2 or 3), numpy.

    The same model, integrator and contact logic as the 2-link plant (module docstring),
    written with the arm's ``dyn`` (H, N, x, J, Jdot qd) and the surface's ``evaln``
    (phi, grad phi, Hess phi):

        J_phi = n^T J,   phidd = J_phi qdd + n^T Jdot qd + xd^T Hess(phi) xd
        lambda = -(J_phi H^-1 J_phi^T)^-1 [J_phi H^-1 (tau - N) + n^T Jdot qd
                                           + xd^T Hess(phi) xd + 2 a phid + b^2 phi]

    With a Pinocchio arm (``contact_accel``) a stage in contact is computeAllTerms and the
    KKT solve of that system in C++ (the same qdd and lambda to rounding).
    """

    def __init__(self, arm, surface, dt: float, substeps: int = 2, alpha: float = 0.0,
                 beta: float = 0.0, project: bool = True, encoder_counts_per_rev: int = 0,
                 release_threshold: float = 0.0):
        self._setup(arm, surface, dt, substeps, alpha, beta, project, encoder_counts_per_rev,
                    release_threshold)
        self._flat = bool(getattr(surface, "flat", False))      # Hess(phi) = 0 everywhere
        self._kkt = hasattr(arm, "contact_accel")              # a Pinocchio arm
        # RK4's step factors h/2, h, h/6 as n-vectors: an array times an array is the same
        # product per element as a Python float times an array, without numpy's conversion
        # of the scalar on every call
        self._steps = tuple(np.full(self.n, f) for f in (0.5 * self.h, self.h, self.h / 6.0))

    def initial(self, q0) -> PlantState:
        x = self.arm.fk(q0)
        return PlantState(np.array(q0, dtype=float), np.zeros(self.n), abs(self.surf.phi(x)) < 1e-6)

    def measure(self, st: PlantState):
        if not self.q_lsb:
            return tuple(st.q.tolist())
        lsb = self.q_lsb
        return tuple(round(float(qi) / lsb) * lsb for qi in st.q)

    def _accel_n(self, q, v, tau, contact):
        """(qdd, lambda, (x, phi, grad, phid)) at (q, v) under tau."""
        if not contact:
            H, N = self.arm.dyn(q, v)[:2]
            return spd_solve(H, tau - N), 0.0, None
        if self._kkt:                     # Pinocchio: terms and the KKT solve in C++
            x, J, jdq = self.arm.contact_terms(q, v)
        else:
            H, N, x, J, jdq = self.arm.dyn(q, v)
        phi, g, Hs = self.surf.evaln(x)
        jphi = g.dot(J)                   # ndarray.dot: the same BLAS calls as @, cheaper
        phid = float(jphi.dot(v))
        gj, curv = float(g.dot(jdq)), 0.0                      # n^T Jdot qd, xd^T Hess(phi) xd
        if not self._flat:
            xd = J.dot(v)
            curv = float(xd.dot(Hs).dot(xd))
        if self._kkt:                                          # drift = phidd - J_phi qdd
            drift = gj + curv + self.a2 * phid + self.b2 * phi
            a, lam = self.arm.contact_accel(v, tau, jphi, drift)
            return a, lam, (x, phi, g, phid)
        W = spd_solve(H, np.array((tau - N, jphi)).T)        # both solves on one factorisation
        a, w = W[:, 0], W[:, 1]
        lam = -(float(jphi.dot(a)) + gj + curv + self.a2 * phid + self.b2 * phi) / float(jphi.dot(w))
        return a + w * lam, lam, (x, phi, g, phid)

    def constrained_accel(self, q, qd, tau, contact: bool = True):
        a, lam, _ = self._accel_n(np.asarray(q, float), np.asarray(qd, float),
                                  np.asarray(tau, float), contact)
        return tuple(a), lam

    def step(self, st: PlantState, tau):
        q, v, contact = st
        tau = np.asarray(tau, dtype=float)
        lam_start, ev0 = 0.0, None
        acc = self._accel_n
        h2, h, h6 = self._steps
        for i in range(self.m):
            q, v, a, lam, ev, contact = self._first_stage(acc, self._project_n, q, v, tau, contact)
            if i == 0:
                lam_start, ev0 = lam, ev
            u = v + h2 * a                  # the stages' velocities, each computed once
            b, _, _ = acc(q + h2 * v, u, tau, contact)
            w = v + h2 * b
            c, _, _ = acc(q + h2 * u, w, tau, contact)
            z = v + h * c
            d, _, _ = acc(q + h * w, z, tau, contact)
            q = q + h6 * (v + (u + u) + (w + w) + z)      # 2 x = x + x exactly
            v = v + h6 * (a + (b + b) + (c + c) + d)
            if not contact and self.surf.phi(self.arm.fk(q)) < 0.0:
                q, v = self._project_n(q, v, 3)
                contact = True
        if ev0 is None:
            x0 = np.array(self.arm.fk(st.q))
            phi0, g0, _ = self.surf.evaln(x0)
        else:
            x0, phi0, g0, _ = ev0
        truth = tuple(st.q.tolist() + st.qd.tolist() + np.asarray(x0).tolist()
                      + [lam_start, phi0, 1.0 if st.contact else 0.0] + g0.tolist())
        return PlantState(q, v, contact), truth

    def _first_stage(self, acc, project, q, v, tau, contact):
        """The first RK4 stage of a substep: in contact, the state projected back onto the
        constraint when it has drifted, and the release when lambda would pull.  Returns
        (q, v, qdd, lambda, the surface at the substep's start or None, contact)."""
        if not contact:
            return q, v, acc(q, v, tau, False)[0], 0.0, None, False
        a, lam, ev = acc(q, v, tau, True)
        ev_start = ev                     # (x, phi, grad, phid)
        if self.project and (abs(ev[1]) > PROJECT_TOL_M or abs(ev[3]) > PROJECT_TOL_M_S):
            q, v = project(q, v, 1)
            a, lam, ev = acc(q, v, tau, True)
        if lam < -self.release:
            contact, lam = False, 0.0
            a, _, _ = acc(q, v, tau, False)
        return q, v, a, lam, ev_start, contact

    def truth_columns(self) -> list[str]:
        n, m = self.n, range(self.dim)
        return ([f"q_s_rad_{i}" for i in range(n)] + [f"qd_s_rad_s_{i}" for i in range(n)]
                + [f"x_s_m_{i}" for i in m] + ["lambda_s_n", "phi_m", "contact"]
                + [f"n_true_{i}" for i in m])

    def _project_n(self, q, v, newton: int):
        """Newton steps on phi(q) = 0 (minimum norm), then the mass-weighted removal of the
        normal velocity (as ``ContactPlant._project``)."""
        for _ in range(newton):
            x, J = self.arm.fkj(q)
            phi, g, _ = self.surf.evaln(x)
            jphi = g.dot(J)
            q = q - jphi * (phi / float(jphi.dot(jphi)))
        H, _, x, J, _ = self.arm.dyn(q, v)
        jphi = self.surf.evaln(x)[1].dot(J)
        w = spd_solve(H, jphi)
        return q, v - w * (float(jphi.dot(v)) / float(jphi.dot(w)))


class ContactPlantF(ContactPlantN):
    """``ContactPlantN`` for planar arms of any number of links on Python floats: the same
    model, integrator, projection and contact logic, each stage one ``arm.dynf`` (H, N,
    x, J, Jdot qd), the surface's 2-D ``eval`` and one Cholesky factor of H for both
    solves (H^-1 (tau - N) and H^-1 J_phi^T).  For n = 3 this is several times cheaper
    than numpy's per-call cost on 3-vectors; the results equal ``ContactPlantN``'s to
    rounding (numpy's dot products are fused multiply-adds)."""

    def __init__(self, arm, surface, dt: float, substeps: int = 2, alpha: float = 0.0,
                 beta: float = 0.0, project: bool = True, encoder_counts_per_rev: int = 0,
                 release_threshold: float = 0.0):
        super().__init__(arm, surface, dt, substeps, alpha, beta, project, encoder_counts_per_rev,
                         release_threshold)
        self._sev = surface.eval
        # the stage (under the name of ContactPlantN's, which `teleop bench compute` times)
        self._accel_n = self._accel3 if arm.n == 3 else self._accel_f

    def initial(self, q0) -> PlantState:
        q0 = tuple(float(v) for v in q0)
        return PlantState(q0, (0.0,) * self.n, abs(self.surf.phi(self.arm.fk(q0))) < 1e-6)

    def measure(self, st: PlantState):
        if not self.q_lsb:
            return st.q
        lsb = self.q_lsb
        return tuple(round(qi / lsb) * lsb for qi in st.q)

    def _accel_f(self, q, v, tau, contact):
        """(qdd, lambda, ((x, y), phi, (nx, ny), phid)) at (q, v) under tau."""
        H, N, x, y, jx, jy, ax, ay = self.arm.dynf(q, v, contact)
        L = cho_factor(H)
        a = cho_solve(L, [t - n_ for t, n_ in zip(tau, N)])
        if not contact:
            return a, 0.0, None
        phi, nx, ny, hxx, hxy, hyy = self._sev(x, y)
        jphi = [nx * p + ny * r for p, r in zip(jx, jy)]          # J_phi = n^T J
        phid = ja = xd = yd = 0.0
        for j, p, r, vi, ai in zip(jphi, jx, jy, v, a):
            phid += j * vi
            ja += j * ai
            xd += p * vi
            yd += r * vi
        drift = nx * ax + ny * ay + self.a2 * phid + self.b2 * phi   # n^T Jdot qd + Baumgarte
        if not self._flat:                                          # xd^T Hess(phi) xd
            drift += hxx * xd * xd + 2.0 * hxy * xd * yd + hyy * yd * yd
        w = cho_solve(L, jphi)
        lam = -(ja + drift) / sum([j * wi for j, wi in zip(jphi, w)])
        return [ai + wi * lam for ai, wi in zip(a, w)], lam, ((x, y), phi, (nx, ny), phid)

    def _accel3(self, q, v, tau, contact):
        """``_accel_f`` for three links written out (the same operations in the same order;
        tests/test_arms.py checks them equal bit for bit)."""
        (H0, H1, H2), (N0, N1, N2), x, y, (p0, p1, p2), (r0, r1, r2), ax, ay = self.arm._dyn3(q, v, contact)
        _, _, a22 = H2
        _, a11, a21 = H1
        a00, a10, a20 = H0[0], H1[0], H2[0]
        if not (a00 > 0.0):
            raise ZeroDivisionError("matrix not positive definite")
        L00 = math.sqrt(a00)                                  # linalg.cho_factor
        L10, L20 = a10 / L00, a20 / L00
        s1 = a11 - L10 * L10
        if not (s1 > 0.0):
            raise ZeroDivisionError("matrix not positive definite")
        L11 = math.sqrt(s1)
        L21 = (a21 - L20 * L10) / L11
        s2 = a22 - L20 * L20 - L21 * L21
        if not (s2 > 0.0):
            raise ZeroDivisionError("matrix not positive definite")
        L22 = math.sqrt(s2)
        t0, t1, t2 = tau                                      # linalg.cho_solve
        y0 = (t0 - N0) / L00
        y1 = ((t1 - N1) - L10 * y0) / L11
        b2 = ((t2 - N2) - L20 * y0 - L21 * y1) / L22 / L22
        b1 = (y1 - L21 * b2) / L11
        b0 = (y0 - L10 * b1 - L20 * b2) / L00
        if not contact:
            return [b0, b1, b2], 0.0, None
        phi, nx, ny, hxx, hxy, hyy = self._sev(x, y)
        j0, j1, j2 = nx * p0 + ny * r0, nx * p1 + ny * r1, nx * p2 + ny * r2
        v0, v1, v2 = v
        phid = j0 * v0 + j1 * v1 + j2 * v2
        xd = p0 * v0 + p1 * v1 + p2 * v2
        yd = r0 * v0 + r1 * v1 + r2 * v2
        drift = nx * ax + ny * ay + self.a2 * phid + self.b2 * phi
        if not self._flat:
            drift += hxx * xd * xd + 2.0 * hxy * xd * yd + hyy * yd * yd
        y0 = j0 / L00
        y1 = (j1 - L10 * y0) / L11
        w2 = (j2 - L20 * y0 - L21 * y1) / L22 / L22
        w1 = (y1 - L21 * w2) / L11
        w0 = (y0 - L10 * w1 - L20 * w2) / L00
        lam = -(j0 * b0 + j1 * b1 + j2 * b2 + drift) / (j0 * w0 + j1 * w1 + j2 * w2)
        return [b0 + w0 * lam, b1 + w1 * lam, b2 + w2 * lam], lam, ((x, y), phi, (nx, ny), phid)

    def constrained_accel(self, q, qd, tau, contact: bool = True):
        a, lam, _ = self._accel_n(tuple(q), tuple(qd), tuple(tau), contact)
        return tuple(a), lam

    def _rk4_f(self, q, v, a, tau, contact):
        """The rest of one classical RK4 substep from its first stage's qdd ``a`` (the
        mode fixed over the substep): (q, v) at its end."""
        acc, h = self._accel_n, self.h
        h2, h6 = 0.5 * h, h / 6.0
        u = [vi + h2 * ai for vi, ai in zip(v, a)]          # the stages' velocities
        b, _, _ = acc([qi + h2 * vi for qi, vi in zip(q, v)], u, tau, contact)
        w = [vi + h2 * bi for vi, bi in zip(v, b)]
        c, _, _ = acc([qi + h2 * ui for qi, ui in zip(q, u)], w, tau, contact)
        z = [vi + h * ci for vi, ci in zip(v, c)]
        d, _, _ = acc([qi + h * wi for qi, wi in zip(q, w)], z, tau, contact)
        return (tuple([qi + h6 * (vi + 2.0 * ui + 2.0 * wi + zi)
                       for qi, vi, ui, wi, zi in zip(q, v, u, w, z)]),
                tuple([vi + h6 * (ai + 2.0 * bi + 2.0 * ci + di)
                       for vi, ai, bi, ci, di in zip(v, a, b, c, d)]))

    def step(self, st: PlantState, tau):
        q, v, contact = st
        lam_start, ev0 = 0.0, None
        for i in range(self.m):
            q, v, a, lam, ev, contact = self._first_stage(self._accel_n, self._project_f, q, v,
                                                          tau, contact)
            lam_start, ev0 = (lam, ev) if i == 0 else (lam_start, ev0)
            q, v = self._rk4_f(q, v, a, tau, contact)
            if not contact and self.surf.phi(self.arm.fk(q)) < 0.0:
                q, v = self._project_f(q, v, 3)
                contact = True
        if ev0 is None:
            x0, y0 = self.arm.fk(st.q)
            phi0, nx, ny = self._sev(x0, y0)[:3]
        else:
            (x0, y0), phi0, (nx, ny), _ = ev0
        truth = st.q + st.qd + (x0, y0, lam_start, phi0, 1.0 if st.contact else 0.0, nx, ny)
        return PlantState(q, v, contact), truth

    def _project_f(self, q, v, newton: int):
        """``ContactPlantN._project_n`` on floats."""
        arm, sev = self.arm, self._sev
        for _ in range(newton):
            x, y, jx, jy = arm.kinf(q)
            phi, nx, ny = sev(x, y)[:3]
            jphi = [nx * p + ny * r for p, r in zip(jx, jy)]
            f = phi / sum([j * j for j in jphi])
            q = tuple([qi - j * f for qi, j in zip(q, jphi)])
        H, _, x, y, jx, jy, _, _ = arm.dynf(q, v, False)
        nx, ny = sev(x, y)[1:3]
        jphi = [nx * p + ny * r for p, r in zip(jx, jy)]
        w = cho_solve(cho_factor(H), jphi)
        mu = sum([j * vi for j, vi in zip(jphi, v)]) / sum([j * wi for j, wi in zip(jphi, w)])
        return q, tuple([vi - wi * mu for vi, wi in zip(v, w)])
