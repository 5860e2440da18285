"""Matrix-vector products and small solves for the compiled control steps.

Numba's ``@`` goes through SciPy's BLAS, which this project does not need otherwise; at n <= 7 a
plain loop is as fast as BLAS and has no call overhead.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A x``."""
    rows, cols = A.shape
    out = np.zeros(rows)
    for i in range(rows):
        acc = 0.0
        for j in range(cols):
            acc += A[i, j] * x[j]
        out[i] = acc
    return out


@njit(cache=True)
def mtv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A^T x``."""
    rows, cols = A.shape
    out = np.zeros(cols)
    for j in range(cols):
        acc = 0.0
        for i in range(rows):
            acc += A[i, j] * x[i]
        out[j] = acc
    return out


@njit(cache=True)
def solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """``A⁻¹ b`` by Gaussian elimination with partial pivoting (``A`` square, n <= 7: no LAPACK
    call for numba to need). Returns ``(x, ok)``; ``ok`` is False for a (numerically) singular ``A``,
    and ``x`` is then zero."""
    n = A.shape[0]
    a, x = A.astype(np.float64), b.astype(np.float64)
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(a[i, j]))
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(a[i, k]) > abs(a[p, k]):
                p = i
        if not abs(a[p, k]) > 1e-14 * scale:
            return np.zeros(n), False
        if p != k:
            for j in range(n):
                a[k, j], a[p, j] = a[p, j], a[k, j]
            x[k], x[p] = x[p], x[k]
        for i in range(k + 1, n):
            f = a[i, k] / a[k, k]
            for j in range(k, n):
                a[i, j] -= f * a[k, j]
            x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for j in range(k + 1, n):
            acc -= a[k, j] * x[j]
        x[k] = acc / a[k, k]
    return x, True


@njit(cache=True)
def _damped_gram_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(A Aᵀ + μ I)⁻¹ b``, ``μ`` a 1e-12 fraction of ``trace(A Aᵀ)`` (it only matters where
    ``A Aᵀ`` is singular)."""
    r, c = A.shape
    G = np.zeros((r, r))
    for i in range(r):
        for k in range(r):
            acc = 0.0
            for j in range(c):
                acc += A[i, j] * A[k, j]
            G[i, k] = acc
    mu = 0.0
    for i in range(r):
        mu += G[i, i]
    mu = 1e-12 * mu if mu > 0.0 else 1e-300
    for i in range(r):
        G[i, i] += mu
    x, _ = solve(G, b)
    return x


@njit(cache=True)
def task_force(J: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The task-space force ``f`` with ``J^T f = τ``, as ``numpy.linalg.lstsq`` gives it away from
    singularities: exact for a square non-singular ``J``; the least-squares solution
    ``(J Jᵀ)⁻¹ J τ`` for more joints than task axes; the least-norm one ``J (Jᵀ J)⁻¹ τ`` for fewer.
    The Gram matrix is damped by a 1e-12 fraction of its trace, which only matters at a singularity
    (there ``lstsq``'s least-norm answer is met only approximately)."""
    m, n = J.shape
    if m == n:
        f, ok = solve(J.T.copy(), tau)
        if ok:
            return f
    if m <= n:
        return _damped_gram_solve(J, mv(J, tau))
    return mv(J, _damped_gram_solve(J.T.copy(), tau))
