"""Planar serial arms of n revolute joints: kinematics and rigid-body dynamics.

Joint angles ``q`` are relative (``q[j]`` turns link j with respect to link j-1); the
absolute angle of link a is ``theta_a = q_0 + ... + q_a``.  Link a has length ``l_a``,
mass ``m_a``, its centre of mass at ``c_a`` along the link and a central moment of inertia
``I_a`` (a uniform rod by default: ``c_a = l_a/2``, ``I_a = m_a l_a^2 / 12``).

In absolute angles the kinetic energy is ``T = 1/2 sum_ab M_ab cos(theta_a - theta_b)
thetadot_a thetadot_b`` with constant coefficients

    M_aa = I_a + m_a c_a^2 + (sum_{i>a} m_i) l_a^2
    M_ab = l_a (m_b c_b + (sum_{i>b} m_i) l_b)        (a < b, symmetric)

so with ``theta = T q`` (T lower-triangular ones) the joint-space terms of (1)-(2) are

    H(q)      = T^T [M_ab cos(theta_a - theta_b)] T
    C(q, qd)  = T^T [M_ab sin(theta_a - theta_b) thetadot_b] T      (Hdot - 2C skew)
    g(q)      = T^T [g0 cos(theta_a) (m_a c_a + (sum_{i>a} m_i) l_a)]
    D         = diag(d_j)

The sums over ``T`` reduce to suffix sums, which is all the code below does.  Everything
works on tuples of floats (see ``common.linalg``); ``terms`` evaluates all the quantities
a 1 kHz step needs with one set of sines and cosines.
"""
from __future__ import annotations

import math
from math import cos, sin
from typing import NamedTuple

from .linalg import Mat, Vec


class ArmTerms(NamedTuple):
    """Everything one dynamics evaluation needs, at one (q, qd)."""

    H: Mat            # inertia matrix [kg m^2]
    N: Vec            # C(q,qd) qd + D qd + g(q) [N m]
    x: Vec            # tip position [m]
    J: Mat            # analytic Jacobian d x / d q, 2 x n [m/rad]
    Jdot_qd: Vec      # Jdot(q, qd) qd [m/s^2]


class PlanarArm:
    """Kinematics and dynamics of a planar n-link revolute arm (base at the origin).

    Parameters are SI: lengths [m], masses [kg], centre-of-mass fractions along each link
    (0..1), central inertias [kg m^2] (None: uniform rods), viscous friction [N m s/rad],
    gravity [m/s^2] acting along -y (0 for a horizontal arm).
    """

    dim = 2           # task space (x, y)

    def __init__(self, lengths, masses, com_fractions=None, inertias=None, friction=None,
                 gravity: float = 0.0):
        n = len(lengths)
        if n < 1 or len(masses) != n:
            raise ValueError("lengths and masses must have the same, non-zero length")
        self.n = n
        self.l = tuple(float(v) for v in lengths)
        self.m = tuple(float(v) for v in masses)
        fr = com_fractions if com_fractions is not None else [0.5] * n
        self.c = tuple(float(f) * li for f, li in zip(fr, self.l))
        if inertias is None:
            self.I = tuple(mi * li * li / 12.0 for mi, li in zip(self.m, self.l))
        else:
            self.I = tuple(float(v) for v in inertias)
        self.d = tuple(float(v) for v in (friction if friction is not None else [0.0] * n))
        self.g0 = float(gravity)
        tail = [sum(self.m[a + 1:]) for a in range(n)]          # mass beyond link a
        self._G = tuple(self.m[a] * self.c[a] + tail[a] * self.l[a] for a in range(n))
        M = [[0.0] * n for _ in range(n)]
        for a in range(n):
            M[a][a] = self.I[a] + self.m[a] * self.c[a] ** 2 + tail[a] * self.l[a] ** 2
            for b in range(a + 1, n):
                M[a][b] = M[b][a] = self.l[a] * self._G[b]
        self._M = tuple(tuple(r) for r in M)
        # flat constants for the 2-link hot paths (plant, observer, controllers)
        if n == 2:
            self.k2 = (M[0][0], M[0][1], M[1][1], self.l[0], self.l[1], self.g0 * self._G[0],
                       self.g0 * self._G[1], self.d[0], self.d[1])

    # ---------------------------------------------------------------- kinematics
    def _abs(self, q: Vec) -> list[float]:
        th, s = [], 0.0
        for qi in q:
            s += qi
            th.append(s)
        return th

    def fk(self, q: Vec) -> Vec:
        """Tip position x(q) [m]."""
        if self.n == 2:
            a, b = q[0], q[0] + q[1]
            l0, l1 = self.l
            return (l0 * math.cos(a) + l1 * math.cos(b), l0 * math.sin(a) + l1 * math.sin(b))
        th = self._abs(q)
        return (sum(li * math.cos(t) for li, t in zip(self.l, th)),
                sum(li * math.sin(t) for li, t in zip(self.l, th)))

    def elbow_position(self, q: Vec) -> Vec:
        th = self._abs(q)
        return (self.l[0] * math.cos(th[0]), self.l[0] * math.sin(th[0]))

    def joint_positions(self, q: Vec) -> list[Vec]:
        """Base, every joint and the tip, in order (for drawing)."""
        th = self._abs(q)
        pts, x, y = [(0.0, 0.0)], 0.0, 0.0
        for li, t in zip(self.l, th):
            x += li * math.cos(t)
            y += li * math.sin(t)
            pts.append((x, y))
        return pts

    def jacobian(self, q: Vec) -> Mat:
        """Analytic Jacobian dx/dq (2 x n) [m/rad]."""
        if self.n == 2:
            a, b = q[0], q[0] + q[1]
            l0, l1 = self.l
            c1, s1, c12, s12 = l0 * math.cos(a), l0 * math.sin(a), l1 * math.cos(b), l1 * math.sin(b)
            return ((-s1 - s12, -s12), (c1 + c12, c12))
        th = self._abs(q)
        n = self.n
        jx, jy = [0.0] * n, [0.0] * n
        sx = sy = 0.0
        for a in range(n - 1, -1, -1):
            sx -= self.l[a] * math.sin(th[a])
            sy += self.l[a] * math.cos(th[a])
            jx[a], jy[a] = sx, sy
        return (tuple(jx), tuple(jy))

    def ik(self, x: Vec, elbow: int) -> Vec:
        """Inverse kinematics of a 2-link arm for the tip at ``x``.

        ``elbow`` selects the branch by the sign of q_1: -1 puts the elbow on the left of
        the base-to-tip direction ("elbow up" for a tip to the right of the base), +1 on
        the right.  Raises ValueError when ``x`` is out of reach.
        """
        if self.n != 2:
            raise ValueError("closed-form inverse kinematics needs a 2-link arm")
        l1, l2 = self.l
        r2 = x[0] * x[0] + x[1] * x[1]
        c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 - 1e-12 <= c2 <= 1.0 + 1e-12:      # rounding at the workspace boundary
            raise ValueError(f"tip position ({x[0]:.4f}, {x[1]:.4f}) m is out of reach")
        c2 = min(1.0, max(-1.0, c2))
        s2 = math.copysign(math.sqrt(max(0.0, 1.0 - c2 * c2)), elbow)
        q2 = math.atan2(s2, c2)
        q1 = math.atan2(x[1], x[0]) - math.atan2(l2 * s2, l1 + l2 * c2)
        return (q1, q2)

    # ---------------------------------------------------------------- dynamics
    def inertia(self, q: Vec) -> Mat:
        return self.terms(q, (0.0,) * self.n).H

    def gravity(self, q: Vec) -> Vec:
        th = self._abs(q)
        ga = [self.g0 * G * math.cos(t) for G, t in zip(self._G, th)]
        return _suffix(ga)

    def coriolis_matrix(self, q: Vec, qd: Vec) -> Mat:
        """C(q, qd) from the Christoffel symbols (Property 3: Hdot - 2C is skew)."""
        n = self.n
        th, thd = self._abs(q), self._abs(qd)
        Ca = [[self._M[a][b] * math.sin(th[a] - th[b]) * thd[b] for b in range(n)]
              for a in range(n)]
        return _suffix2(Ca)

    def inertia_dot(self, q: Vec, qd: Vec) -> Mat:
        n = self.n
        th, thd = self._abs(q), self._abs(qd)
        Ma = [[-self._M[a][b] * math.sin(th[a] - th[b]) * (thd[a] - thd[b]) for b in range(n)]
              for a in range(n)]
        return _suffix2(Ma)

    def fkj2(self, q0: float, q1: float):
        """2-link hot path: (x, y, J00, J01, J10, J11), tip position and Jacobian."""
        l0, l1 = self.l
        a, b = q0 + q1, q0
        c1, s1 = l0 * math.cos(b), l0 * math.sin(b)
        c12, s12 = l1 * math.cos(a), l1 * math.sin(a)
        x = c1 + c12
        return (x, s1 + s12, -s1 - s12, -s12, x, c12)

    def terms2(self, q0: float, q1: float, v0: float, v1: float):
        """2-link hot path: (H00, H01, H11, N0, N1, x, y, J00, J01, J10, J11, a0, a1) with
        (a0, a1) = Jdot qd, all as plain floats (same formulas as ``terms``)."""
        M00, M01, M11, l0, l1, g0, g1, d0, d1 = self.k2
        c1, s1 = math.cos(q0), math.sin(q0)
        c12, s12 = math.cos(q0 + q1), math.sin(q0 + q1)
        m01 = M01 * math.cos(q1)
        k = -M01 * math.sin(q1)
        w0 = v0 * v0
        w1 = (v0 + v1) * (v0 + v1)
        ca1 = -k * w0
        gg1 = g1 * c12
        H11 = M11
        H01 = m01 + M11
        H00 = M00 + 2.0 * m01 + M11
        N1 = ca1 + gg1 + d1 * v1
        N0 = k * w1 + ca1 + g0 * c1 + gg1 + d0 * v0
        lc1, ls1, lc12, ls12 = l0 * c1, l0 * s1, l1 * c12, l1 * s12
        return (H00, H01, H11, N0, N1, lc1 + lc12, ls1 + ls12, -ls1 - ls12, -ls12,
                lc1 + lc12, lc12, -(lc1 * w0 + lc12 * w1), -(ls1 * w0 + ls12 * w1))

    def terms(self, q: Vec, qd: Vec) -> ArmTerms:
        """H, N = C qd + D qd + g, x, J and Jdot qd at (q, qd), sharing the trigonometry."""
        n = self.n
        th, thd = [], []
        s = sd = 0.0
        for qi, qdi in zip(q, qd):
            s += qi
            sd += qdi
            th.append(s)
            thd.append(sd)
        cs = [math.cos(t) for t in th]
        sn = [math.sin(t) for t in th]
        M = self._M
        if n == 2:
            c01 = cs[0] * cs[1] + sn[0] * sn[1]          # cos(th0 - th1)
            s01 = sn[0] * cs[1] - cs[0] * sn[1]          # sin(th0 - th1)
            m01 = M[0][1] * c01
            a00, a11 = M[0][0], M[1][1]
            H = ((a00 + 2.0 * m01 + a11, m01 + a11), (m01 + a11, a11))
            w0, w1 = thd[0] * thd[0], thd[1] * thd[1]
            k = M[0][1] * s01
            ca0 = k * w1                                  # absolute-angle Coriolis terms
            ca1 = -k * w0
            g0 = self.g0
            ga0 = g0 * self._G[0] * cs[0]
            ga1 = g0 * self._G[1] * cs[1]
            N = (ca0 + ca1 + ga0 + ga1 + self.d[0] * qd[0], ca1 + ga1 + self.d[1] * qd[1])
            l0, l1 = self.l
            x = (l0 * cs[0] + l1 * cs[1], l0 * sn[0] + l1 * sn[1])
            J = ((-l0 * sn[0] - l1 * sn[1], -l1 * sn[1]), (l0 * cs[0] + l1 * cs[1], l1 * cs[1]))
            jd = (-(l0 * cs[0] * w0 + l1 * cs[1] * w1), -(l0 * sn[0] * w0 + l1 * sn[1] * w1))
            return ArmTerms(H, N, x, J, jd)
        rn = range(n)
        Ma = [[0.0] * n for _ in rn]          # symmetric: each product computed once
        for a in rn:
            Ma_a, Mr, ca_, sa_ = Ma[a], M[a], cs[a], sn[a]
            for b in range(a, n):
                Ma_a[b] = Ma[b][a] = Mr[b] * (ca_ * cs[b] + sa_ * sn[b])
        H = _suffix2(Ma)
        w2 = [w * w for w in thd]
        g0, G = self.g0, self._G
        ca = [sum([M[a][b] * (sn[a] * cs[b] - cs[a] * sn[b]) * w2[b] for b in rn])
              + g0 * G[a] * cs[a] for a in rn]
        N = tuple([v + di * qdi for v, di, qdi in zip(_suffix(ca), self.d, qd)])
        ll = self.l
        x = (sum([li * c for li, c in zip(ll, cs)]), sum([li * s_ for li, s_ in zip(ll, sn)]))
        jx, jy = [0.0] * n, [0.0] * n         # self.jacobian(q) on the sines and cosines above
        sx = sy = 0.0
        for a in range(n - 1, -1, -1):
            sx -= ll[a] * sn[a]
            sy += ll[a] * cs[a]
            jx[a], jy[a] = sx, sy
        jd = (-sum([li * c * w * w for li, c, w in zip(ll, cs, thd)]),
              -sum([li * s_ * w * w for li, s_, w in zip(ll, sn, thd)]))
        return ArmTerms(H, N, x, (tuple(jx), tuple(jy)), jd)


    # ---------------------------------------------------------------- n-joint path (floats)
    def kinf(self, q):
        """(x, y, Jx, Jy): the tip position and the two rows of J(q) as lists of Python
        floats, from one set of sines and cosines (``fk`` and ``jacobian``, the same values):
        the planar n-joint cores' kinematics (``common.ik.RedundantIKF``)."""
        return self._kin3(q) if self.n == 3 else self._kinn(q)

    def _kinn(self, q):
        lc, ls, s = [], [], 0.0
        for qi, li in zip(q, self.l):
            s += qi
            lc.append(li * cos(s))
            ls.append(li * sin(s))
        jx, jy = lc[:], lc[:]
        sx = sy = 0.0
        for a in range(self.n - 1, -1, -1):
            sx -= ls[a]
            sy += lc[a]
            jx[a] = sx
            jy[a] = sy
        return sum(lc), sum(ls), jx, jy

    def _kin3(self, q):
        """``kinf`` for three links written out (the same operations as ``_kinn``)."""
        l0, l1, l2 = self.l
        a = q[0]
        b = a + q[1]
        c = b + q[2]
        x0, x1, x2 = l0 * cos(a), l1 * cos(b), l2 * cos(c)
        y0, y1, y2 = l0 * sin(a), l1 * sin(b), l2 * sin(c)
        jx2 = -y2
        jx1 = jx2 - y1
        jy1 = x2 + x1
        return x0 + x1 + x2, y0 + y1 + y2, [jx1 - y0, jx1, jx2], [jy1 + x0, jy1, x2]

    def dynf(self, q, qd, jdq: bool = True):
        """(H, N, x, y, Jx, Jy, ax, ay) at (q, qd) on Python floats: H as a list of rows,
        N = C qd + D qd + g, the tip position, the rows of J and (ax, ay) = Jdot qd (0.0
        without ``jdq``); the planar n-joint cores' dynamics.  The formulas of ``terms``
        written as suffix sums over the links with the diagonal cos(0) = 1 exact: with
        c_ab = M_ab cos(th_a - th_b), s_ab = M_ab sin(th_a - th_b),

            R_ak = sum_{b >= k} c_ab,   H_jk = sum_{a >= j} R_ak,
            N_j  = sum_{a >= j} (sum_b s_ab thd_b^2 + g0 G_a cos th_a) + d_j qd_j."""
        return self._dyn3(q, qd, jdq) if self.n == 3 else self._dynn(q, qd, jdq)

    def _dynn(self, q, qd, jdq: bool):
        n, M, l = self.n, self._M, self.l
        rn = range(n)
        cs, sn, w2, s, sd = [], [], [], 0.0, 0.0
        for qi, vi in zip(q, qd):
            s += qi
            sd += vi
            cs.append(cos(s))
            sn.append(sin(s))
            w2.append(sd * sd)
        C = [list(Mr) for Mr in M]         # C[a][b] = M_ab cos(th_a - th_b), C[a][a] = M_aa
        ca = [self.g0 * G * c for G, c in zip(self._G, cs)]
        for a in rn:
            Ca, Ma, c_a, s_a = C[a], M[a], cs[a], sn[a]
            for b in range(a + 1, n):
                c_b, s_b = cs[b], sn[b]
                Ca[b] = C[b][a] = Ma[b] * (c_a * c_b + s_a * s_b)
                k = Ma[b] * (s_a * c_b - c_a * s_b)          # M_ab sin(th_a - th_b)
                ca[a] += k * w2[b]
                ca[b] -= k * w2[a]
        for Ca in C:                       # row suffix sums R_ak
            for b in range(n - 2, -1, -1):
                Ca[b] += Ca[b + 1]
        for a in range(n - 2, -1, -1):     # column suffix sums: H_jk
            Ca, Cn = C[a], C[a + 1]
            for b in rn:
                Ca[b] += Cn[b]
            ca[a] += ca[a + 1]
        N = [c + di * vi for c, di, vi in zip(ca, self.d, qd)]
        lc = [li * c for li, c in zip(l, cs)]
        ls = [li * s_ for li, s_ in zip(l, sn)]
        jx, jy = lc[:], lc[:]
        sx = sy = 0.0
        for a in range(n - 1, -1, -1):
            sx -= ls[a]
            sy += lc[a]
            jx[a] = sx
            jy[a] = sy
        ax = ay = 0.0
        if jdq:
            for c, s_, w in zip(lc, ls, w2):
                ax -= c * w
                ay -= s_ * w
        return C, N, sum(lc), sum(ls), jx, jy, ax, ay

    def _dyn3(self, q, qd, jdq: bool):
        """``dynf`` for three links written out: the same operations in the same order as
        ``_dynn`` (tests/test_arms.py checks them equal bit for bit), without the loops'
        and lists' cost."""
        (M00, M01, M02), (_, M11, M12), (_, _, M22) = self._M
        l0, l1, l2 = self.l
        g = self.g0
        G0, G1, G2 = self._G
        v0, v1, v2 = qd
        a = q[0]
        b = a + q[1]
        c = b + q[2]
        wa = v0
        wb = wa + v1
        wc = wb + v2
        wa, wb, wc = wa * wa, wb * wb, wc * wc
        ca, sa, cb, sb, cc, sc = cos(a), sin(a), cos(b), sin(b), cos(c), sin(c)
        c01 = M01 * (ca * cb + sa * sb)          # M_ab cos(th_a - th_b)
        k01 = M01 * (sa * cb - ca * sb)          # M_ab sin(th_a - th_b)
        c02 = M02 * (ca * cc + sa * sc)
        k02 = M02 * (sa * cc - ca * sc)
        c12 = M12 * (cb * cc + sb * sc)
        k12 = M12 * (sb * cc - cb * sc)
        n0 = g * G0 * ca + k01 * wb + k02 * wc
        n1 = g * G1 * cb - k01 * wa + k12 * wc
        n2 = g * G2 * cc - k02 * wa - k12 * wb
        n1 += n2
        n0 += n1
        r2 = c12 + M22                           # H_2k = R_2k; H_1k = R_1k + H_2k; ...
        H2 = [c02 + r2, r2, M22]
        H1 = [c01 + (M11 + c12) + H2[0], M11 + c12 + r2, c12 + M22]
        H0 = [M00 + (c01 + c02) + H1[0], c01 + c02 + H1[1], c02 + H1[2]]
        d0, d1, d2 = self.d
        x0, x1, x2 = l0 * ca, l1 * cb, l2 * cc
        y0, y1, y2 = l0 * sa, l1 * sb, l2 * sc
        jx2 = -y2
        jx1 = jx2 - y1
        jy1 = x2 + x1
        ax = ay = 0.0
        if jdq:
            ax = -(x0 * wa) - x1 * wb - x2 * wc
            ay = -(y0 * wa) - y1 * wb - y2 * wc
        return ([H0, H1, H2], [n0 + d0 * v0, n1 + d1 * v1, n2 + d2 * v2], x0 + x1 + x2,
                y0 + y1 + y2, [jx1 - y0, jx1, jx2], [jy1 + x0, jy1, x2], ax, ay)

    # ---------------------------------------------------------------- n-joint path (numpy)
    def dyn(self, q, qd, jdq: bool = True):
        """``terms`` as numpy arrays (H, N, x, J, Jdot qd): the interface of the n-joint
        cores, shared with ``common.pinarm.PinArm`` (``jdq`` is for its sake: Jdot qd
        comes with the other terms here)."""
        import numpy as np
        t = self.terms(_floats(q), _floats(qd))
        return (np.array(t.H), np.array(t.N), np.array(t.x), np.array(t.J), np.array(t.Jdot_qd))

    def fkj(self, q):
        """(x, J) as numpy arrays (n-joint path)."""
        import numpy as np
        q = _floats(q)
        return np.array(self.fk(q)), np.array(self.jacobian(q))


def _floats(v) -> Vec:
    """A numpy vector or a sequence as a tuple of Python floats."""
    tolist = getattr(v, "tolist", None)
    return tuple(tolist()) if tolist is not None else tuple(float(x) for x in v)


def _suffix(v: list[float]) -> Vec:
    out, s = [0.0] * len(v), 0.0
    for i in range(len(v) - 1, -1, -1):
        s += v[i]
        out[i] = s
    return tuple(out)


def _suffix2(m: list[list[float]]) -> Mat:
    """Return T^T m T for T lower-triangular ones: sums over a >= j, b >= k."""
    n = len(m)
    rows = [_suffix([m[a][b] for a in range(n)]) for b in range(n)]   # column suffix sums
    colsum = [[rows[b][j] for b in range(n)] for j in range(n)]
    return tuple(_suffix(r) for r in colsum)
