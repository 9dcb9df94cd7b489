"""Householder QR of small tall matrices, compiled with numba, for the exact kernels' active-set
solves (:mod:`solvers.kernels.dual_newton_compiled`'s p = 2 finish, :mod:`solvers.kernels.primal_newton`).

The k x n matrix (k >= n: a frame's free variables by its equations) is stored transposed, ``Mt``
(n x k, column j of the matrix in row j), so that every loop runs over contiguous memory.  After
:func:`householder`, ``Mt`` holds R (``R[i, c] = Mt[c, i]`` for i <= c) and the reflections' vectors
(reflection j: its first entry in ``head[j]``, the rest in ``Mt[j, j+1:k]``, ``v^T v`` in ``vtv[j]``).
No allocation: the callers keep their scratch arrays across frames.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: As solvers.kernels.dual_newton_compiled.FAST (no finite-math flags: bounds may be infinite).
FAST = {"reassoc", "contract", "nsz"}


@njit(cache=True, fastmath=FAST, inline="always")
def householder(Mt, k, n, head, vtv):
    """QR in place (see the module's docstring).  Returns False where a column is (numerically)
    dependent on the ones before it (|R_jj| <= 1e-13 of the largest column so far)."""
    rmax = 0.0
    for j in range(n):
        norm2 = 0.0
        for q in range(j, k):
            norm2 += Mt[j, q] * Mt[j, q]
        norm = np.sqrt(norm2)
        rmax = max(rmax, norm)
        if not norm > 1e-13 * rmax:
            return False
        x0 = Mt[j, j]
        alpha = -norm if x0 >= 0.0 else norm
        v0 = x0 - alpha
        vv = 2.0 * (norm2 - alpha * x0)
        head[j] = v0
        vtv[j] = vv
        Mt[j, j] = alpha
        # rows as views: on a row of a view numba's loops vectorise (faster than indexing Mt[c, q] here)
        vj = Mt[j]
        for c in range(j + 1, n):
            row = Mt[c]
            t = v0 * row[j]
            for q in range(j + 1, k):
                t += vj[q] * row[q]
            t *= 2.0 / vv
            row[j] -= t * v0
            for q in range(j + 1, k):
                row[q] -= t * vj[q]
    return True


@njit(cache=True, fastmath=FAST, inline="always")
def _reflect(Mt, k, j, head, vtv, u):
    """u = H_j u: reflection j of :func:`householder`."""
    v0 = head[j]
    vj = Mt[j]
    t = v0 * u[j]
    for q in range(j + 1, k):
        t += vj[q] * u[q]
    t *= 2.0 / vtv[j]
    u[j] -= t * v0
    for q in range(j + 1, k):
        u[q] -= t * vj[q]


@njit(cache=True, fastmath=FAST, inline="always")
def apply_qt(Mt, k, n, head, vtv, u):
    """u = Q^T u in place (u of length k)."""
    for j in range(n):
        _reflect(Mt, k, j, head, vtv, u)


@njit(cache=True, fastmath=FAST, inline="always")
def apply_q(Mt, k, n, head, vtv, u):
    """u = Q u in place (the reflections applied last first)."""
    for j in range(n - 1, -1, -1):
        _reflect(Mt, k, j, head, vtv, u)


@njit(cache=True, fastmath=FAST, inline="always")
def solve_rt(Mt, n, r, w):
    """R^T w = r (forward substitution)."""
    for i in range(n):
        t = r[i]
        for q in range(i):
            t -= Mt[i, q] * w[q]
        w[i] = t / Mt[i, i]


@njit(cache=True, fastmath=FAST, inline="always")
def solve_r(Mt, n, y, out):
    """R out = y (back substitution)."""
    for i in range(n - 1, -1, -1):
        t = y[i]
        for c in range(i + 1, n):
            t -= Mt[c, i] * out[c]
        out[i] = t / Mt[i, i]
