"""Cholesky factors of small symmetric positive definite matrices, compiled with numba, for the exact kernels:
the dual Newton's Hessian (:mod:`solvers.kernels.dual_newton_compiled`), the primal Newton's normal equations
(:mod:`solvers.kernels.primal_newton`) and the presolve's leverages (:mod:`solvers.kernels.presolve`).

A factor lives in the lower triangle of the matrix it was made from (``L``, n x n: ``L L^T`` the matrix); the
upper triangle is left as it was.  No allocation: the callers keep their scratch arrays across frames.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from solvers.kernels.qr_compiled import FAST


@njit(cache=True, fastmath=FAST, inline="always")
def gram_lower(M, k, K) -> float:
    """``K = B B^T`` in K's lower triangle (B: the first k columns of M, n x k; n = K's size), each entry a
    dot product of two rows (contiguous); returns ``||K||_F^2``."""
    n = K.shape[0]
    norm2 = 0.0
    for i in range(n):
        mi = M[i]
        for c in range(i + 1):
            mc = M[c]
            t = 0.0
            for q in range(k):
                t += mi[q] * mc[q]
            K[i, c] = t
            norm2 += t * t if c == i else 2.0 * t * t
    return norm2


@njit(cache=True, fastmath=FAST, inline="always")
def factor(H) -> bool:
    """``H = L L^T`` in place (its lower triangle); False when a pivot is not positive."""
    n = H.shape[0]
    for k in range(n):
        d = H[k, k]
        for q in range(k):
            d -= H[k, q] * H[k, q]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        H[k, k] = d
        for i in range(k + 1, n):
            s = H[i, k]
            for q in range(k):
                s -= H[i, q] * H[k, q]
            H[i, k] = s / d
    return True


@njit(cache=True, fastmath=FAST, inline="always")
def solve_lower(L, rhs, out):
    """``L out = rhs`` (forward substitution)."""
    n = L.shape[0]
    for i in range(n):
        t = rhs[i]
        for q in range(i):
            t -= L[i, q] * out[q]
        out[i] = t / L[i, i]


@njit(cache=True, fastmath=FAST, inline="always")
def solve_upper(L, rhs, out):
    """``L^T out = rhs`` (back substitution; ``out`` may be ``rhs``)."""
    n = L.shape[0]
    for i in range(n - 1, -1, -1):
        t = rhs[i]
        for q in range(i + 1, n):
            t -= L[q, i] * out[q]
        out[i] = t / L[i, i]


@njit(cache=True, fastmath=FAST, inline="always")
def solve(L, rhs, out):
    """``L L^T out = rhs`` with the factor of :func:`factor`."""
    solve_lower(L, rhs, out)
    solve_upper(L, out, out)


@njit(cache=True, fastmath=FAST, inline="always")
def factor_solve(H, rhs, out) -> bool:
    """Solve H out = rhs for symmetric positive definite H (its lower triangle overwritten by the factor);
    False where a pivot is not positive."""
    if not factor(H):
        return False
    solve(H, rhs, out)
    return True


@njit(cache=True, fastmath=FAST, inline="always")
def inverse_norm2(L, w) -> float:
    """``||L^-1||_F^2``, column by column of ``L^-1`` (``w``: scratch of n): with ``||K||_F`` an upper bound of
    ``K = L L^T``'s condition number, ``||K||_F ||L^-1||_F^2``."""
    n = L.shape[0]
    total = 0.0
    for c in range(n):
        for i in range(n):
            w[i] = 0.0
        w[c] = 1.0 / L[c, c]
        total += w[c] * w[c]
        for i in range(c + 1, n):
            t = 0.0
            for q in range(c, i):
                t -= L[i, q] * w[q]
            w[i] = t / L[i, i]
            total += w[i] * w[i]
    return total
