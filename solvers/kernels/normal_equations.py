"""The primal Newton's step (:mod:`solvers.kernels.primal_newton`) from the normal equations ``B B^T``: Cholesky,
each part refined once against its own residual, where a bound on their condition number allows (otherwise the
caller takes the QR of ``B^T``).  Inlined into the kernel (numba ``inline="always"``): one compiled frame loop."""

from __future__ import annotations

import numpy as np
from numba import njit

from solvers.kernels import cholesky_compiled as cholesky
from solvers.kernels.qr_compiled import FAST

#: Up to this exponent a Newton step is solved from the normal equations B B^T (:func:`normal_step`) where they
#: are well conditioned; above it (and where they are not) from the QR of B^T.
NE_MAX_P = 4.0
#: The normal equations are used where ``||K||_F ||L^-1||_F^2`` (an upper bound of K's condition number, the
#: square of B's) is at most this: B's condition number at most 1e5, where one step of refinement against
#: each part's own residual leaves them as accurate as the QR (for least squares, Bjorck 1996, sec. 6.6).
NE_MAX_COND = 1e10


@njit(cache=True, fastmath=FAST, inline="always")
def _times(M, k, n, u, out):
    """``out = B u`` (B: M's first k columns)."""
    for i in range(n):
        row = M[i]
        t = 0.0
        for q in range(k):
            t += row[q] * u[q]
        out[i] = t


@njit(cache=True, fastmath=FAST, inline="always")
def _add_transpose_times(M, k, n, v, scale, out):
    """``out += scale B^T v``."""
    for i in range(n):
        row = M[i]
        vi = scale * v[i]
        for q in range(k):
            out[q] += row[q] * vi


@njit(cache=True, fastmath=FAST, inline="always")
def normal_step(M, k, n, K, c, r, nu, e, trial, w1, w2) -> bool:
    """The Newton step's parts from the normal equations ``K = B B^T`` (B = M's first k columns, n x k):
    multipliers ``nu`` (K nu = B c), the optimality part ``e = -(c - B^T nu)`` and the correction
    ``trial = -B^T K^-1 r``, each refined once against its own residual.  False (nothing written that the QR
    path needs) where K is not positive definite or its condition bound exceeds NE_MAX_COND."""
    knorm2 = cholesky.gram_lower(M, k, K)
    if not cholesky.factor(K):
        return False
    linv2 = cholesky.inverse_norm2(K, w1)
    if not np.sqrt(knorm2) * linv2 <= NE_MAX_COND:
        return False
    _times(M, k, n, c, w1)
    cholesky.solve(K, w1, nu)
    for q in range(k):
        e[q] = -c[q]
    _add_transpose_times(M, k, n, nu, 1.0, e)  # e = -(c - B^T nu)
    _times(M, k, n, e, w1)  # refinement: B s = -B e, s = c - B^T nu; K delta = B s
    cholesky.solve(K, w1, w2)
    for i in range(n):
        nu[i] -= w2[i]
    _add_transpose_times(M, k, n, w2, -1.0, e)
    cholesky.solve(K, r, w1)
    for q in range(k):
        trial[q] = 0.0
    _add_transpose_times(M, k, n, w1, -1.0, trial)  # trial = -B^T K^-1 r
    _times(M, k, n, trial, w1)  # refinement: B trial + r
    for i in range(n):
        w1[i] += r[i]
    cholesky.solve(K, w1, w2)
    _add_transpose_times(M, k, n, w2, -1.0, trial)
    return True
