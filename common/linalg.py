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



# ---------------------------------------------------------------- n-joint path (numpy)
def spd_solve(a, b):
    """Solve ``a x = b`` for a small symmetric positive definite numpy matrix (Cholesky,
    LAPACK dposv: a fraction of ``numpy.linalg.solve``'s per-call cost); ``b`` may hold
    several right-hand sides as columns.  Only the upper triangle of ``a`` is read."""
    _, x, info = (_dposv or _lapack())(a, b)
    if info != 0:
        raise ZeroDivisionError(f"matrix not positive definite (LAPACK dposv info {info})")
    return x


_dposv = None


def _lapack():
    """scipy's dposv, imported on first use (the 2-link path never loads scipy)."""
    global _dposv
    from scipy.linalg.lapack import dposv
    _dposv = dposv
    return dposv
