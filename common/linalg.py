"""Tiny dense linear algebra on plain Python floats.

The arms in this project have two or three joints; numpy's per-call overhead (several
microseconds for a 2x2 solve) is far larger than the arithmetic, so the 1 kHz hot path
works on tuples of floats.  Matrices are tuples of row tuples.
"""
from __future__ import annotations

import math

Vec = tuple[float, ...]
Mat = tuple[Vec, ...]


def solve(a: Mat, b: Vec) -> Vec:
    """Solve ``a x = b`` for a small square, non-singular ``a`` (Gaussian elimination)."""
    n = len(b)
    if n == 2:
        (a00, a01), (a10, a11) = a
        det = a00 * a11 - a01 * a10
        if det == 0.0:
            raise ZeroDivisionError("singular 2x2 matrix")
        return ((a11 * b[0] - a01 * b[1]) / det, (a00 * b[1] - a10 * b[0]) / det)
    m = [list(row) + [b[i]] for i, row in enumerate(a)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        if m[p][c] == 0.0:
            raise ZeroDivisionError("singular matrix")
        m[c], m[p] = m[p], m[c]
        piv = m[c][c]
        for r in range(c + 1, n):
            f = m[r][c] / piv
            if f:
                row_r, row_c = m[r], m[c]
                for j in range(c, n + 1):
                    row_r[j] -= f * row_c[j]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        s = m[r][n]
        for j in range(r + 1, n):
            s -= m[r][j] * x[j]
        x[r] = s / m[r][r]
    return tuple(x)


def transpose(a: Mat) -> Mat:
    return tuple(zip(*a))


def dot(x: Vec, y: Vec) -> float:
    return sum(a * b for a, b in zip(x, y))


def norm(x: Vec) -> float:
    return math.sqrt(sum(a * a for a in x))



def cho_factor(a) -> list[list[float]]:
    """The lower Cholesky factor L (a = L L^T) of a small symmetric positive definite
    matrix of Python floats, as a list of rows; reads the lower triangle of ``a``.  With
    ``cho_solve``: the planar n-joint cores' solves (two right-hand sides on one factor in
    the plant's stages), without numpy's per-call cost.  3 x 3 is written out (the same
    operations as the loops of ``_cho_factor_n``)."""
    if len(a) != 3:
        return _cho_factor_n(a)
    (a00, _, _), (a10, a11, _), (a20, a21, a22) = a
    if a00 > 0.0:
        L00 = math.sqrt(a00)
        L10, L20 = a10 / L00, a20 / L00
        s1 = a11 - L10 * L10
        if s1 > 0.0:
            L11 = math.sqrt(s1)
            L21 = (a21 - L20 * L10) / L11
            s2 = a22 - L20 * L20 - L21 * L21
            if s2 > 0.0:
                return [[L00, 0.0, 0.0], [L10, L11, 0.0], [L20, L21, math.sqrt(s2)]]
    raise ZeroDivisionError("matrix not positive definite")


def _cho_factor_n(a):
    n = len(a)
    L = [[0.0] * n for _ in range(n)]
    for j in range(n):
        Lj, aj = L[j], a[j]
        for i in range(j + 1):
            Li = L[i]
            s = aj[i]
            for k in range(i):
                s -= Lj[k] * Li[k]
            if i < j:
                Lj[i] = s / Li[i]
            elif s > 0.0:
                Lj[j] = math.sqrt(s)
            else:
                raise ZeroDivisionError("matrix not positive definite")
    return L


def cho_solve(L, b) -> list[float]:
    """x with L L^T x = b, ``L`` from ``cho_factor`` (3 x 3 written out as ``_cho_solve_n``)."""
    if len(b) != 3:
        return _cho_solve_n(L, b)
    (L00, _, _), (L10, L11, _), (L20, L21, L22) = L
    y0 = b[0] / L00
    y1 = (b[1] - L10 * y0) / L11
    x2 = (b[2] - L20 * y0 - L21 * y1) / L22 / L22
    x1 = (y1 - L21 * x2) / L11
    return [(y0 - L10 * x1 - L20 * x2) / L00, x1, x2]


def _cho_solve_n(L, b):
    n = len(b)
    y = list(b)
    for i in range(n):
        Li = L[i]
        s = y[i]
        for k in range(i):
            s -= Li[k] * y[k]
        y[i] = s / Li[i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k][i] * y[k]
        y[i] = s / L[i][i]
    return y


# ---------------------------------------------------------------- n-joint path (numpy)
def spd_solve(a, b):
    """Solve ``a x = b`` for a small symmetric positive definite numpy matrix (Cholesky,
    LAPACK dposv: a fraction of ``numpy.linalg.solve``'s per-call cost); ``b`` may hold
    several right-hand sides as columns.  Only the upper triangle of ``a`` is read."""
    _, x, info = (_dposv or _lapack())(a, b)
    if info != 0:
        raise not_positive_definite(info)
    return x


def not_positive_definite(info: int) -> ZeroDivisionError:
    """The error of a failed dposv (``info`` != 0)."""
    return ZeroDivisionError(f"matrix not positive definite (LAPACK dposv info {info})")


def spd_solver():
    """LAPACK dposv itself, ``(c, x, info) = dposv(a, b)``, for hot loops that check
    ``info`` (``not_positive_definite``) without ``spd_solve``'s extra call."""
    return _dposv or _lapack()


_dposv = None


def _lapack():
    """scipy's dposv, imported on first use (the 2-link path never loads scipy)."""
    global _dposv
    from scipy.linalg.lapack import dposv
    _dposv = dposv
    return dposv
