"""The note's pseudoinverse method compiled with numba: the same algorithm as
``solvers.kernels.pinv`` (see there for the rules), written as plain loops over one frame, with an
n x n Cholesky factorisation of ``A_s A_s^T`` per pass and frames in parallel.

It is the fast backend (``pinv[numba]``); the stacked-numpy backend is the independent
implementation the tests compare it with, frame by frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from solvers.kernels.dual_newton_compiled import transpose_times

SOLVED, RANK_DEFICIENT, INFEASIBLE, FAILED, INVALID_INPUT = 0, 1, 2, 3, 4
CHUNK_FRAMES = 64  # frames per unit of parallel work (as solvers.kernels.dual_newton_compiled)
PIVOT_RTOL = 1e-13


@njit(cache=True)
def _gram(A, scale, fixed, full):
    """``A_s A_s^T`` (lower triangle) from scratch over the unfixed, scaled columns (inner
    loop over the contiguous columns)."""
    n, m = A.shape
    for i in range(n):
        for k in range(i + 1):
            acc = 0.0
            for j in range(m):
                if not fixed[j]:
                    acc += scale[j] * scale[j] * A[i, j] * A[k, j]
            full[i, k] = acc


@njit(cache=True)
def _stresses(A, ub, scale, fixed, full, rhs, gram, sigma, y, rinv):
    """Solve ``(A_s A_s^T) y = rhs`` by Cholesky and fill the physical stresses.

    Returns (ok, k_neg, v_neg, k_sat, v_sat): ok is False when a squared pivot is below
    PIVOT_RTOL times the largest diagonal entry (singular); the rest locate the most negative
    stress and the largest excess over ``ub`` among the unfixed muscles.
    """
    n, m = A.shape
    biggest = 0.0
    for i in range(n):
        for k in range(i + 1):
            gram[i, k] = full[i, k]
        biggest = max(biggest, gram[i, i])
    # Cholesky with one square root and one division per pivot (inverse pivots in rinv):
    # divisions are the slow part of a 5 x 5 solve.
    for k in range(n):
        d = gram[k, k]
        for p in range(k):
            d -= gram[k, p] * gram[k, p]
        if not d > PIVOT_RTOL * biggest:
            return False, -1, 0.0, -1, 0.0
        d = np.sqrt(d)
        r = 1.0 / d
        gram[k, k] = d
        rinv[k] = r
        for i in range(k + 1, n):
            s = gram[i, k]
            for p in range(k):
                s -= gram[i, p] * gram[k, p]
            gram[i, k] = s * r
    for i in range(n):
        y[i] = rhs[i]
    for i in range(n):
        for p in range(i):
            y[i] -= gram[i, p] * y[p]
        y[i] *= rinv[i]
    for i in range(n - 1, -1, -1):
        for p in range(i + 1, n):
            y[i] -= gram[p, i] * y[p]
        y[i] *= rinv[i]
    transpose_times(A, y, sigma)  # A^T y
    k_neg, v_neg, k_sat, v_sat = -1, np.inf, -1, -np.inf
    for j in range(m):
        if fixed[j]:
            sigma[j] = ub[j]
            continue
        s = sigma[j] * (scale[j] * scale[j])  # physical stress x_j * scale_j, x_j = scale_j A_j^T y
        sigma[j] = s
        if s < v_neg:
            k_neg, v_neg = j, s
        if s - ub[j] > v_sat:
            k_sat, v_sat = j, s - ub[j]
    return True, k_neg, v_neg, k_sat, v_sat


@njit(cache=True)
def _solve_one(A, b, ub, xi, z, saturation, sat_tol, max_iter, sigma, eliminated, saturated, work):
    """One frame; ``work`` = (scale (m,), fixed (m,), full, gram (n, n), rhs, y, rinv (n,)): scratch
    arrays reused across frames (no allocation per frame)."""
    n, m = A.shape
    for i in range(n):
        if not np.isfinite(b[i]):
            return INVALID_INPUT, 0, 0, 0
        for j in range(m):
            if not np.isfinite(A[i, j]):
                return INVALID_INPUT, 0, 0, 0
    scale, fixed, full, gram, rhs, y, rinv = work
    for j in range(m):
        scale[j] = 1.0
        fixed[j] = False
    for i in range(n):
        rhs[i] = b[i]  # full: A_s A_s^T (lower triangle), kept up to date by rank-one updates
    n_elim = 0
    n_sat = 0
    rebuild = True
    for it in range(1, max_iter + 1):
        if rebuild:
            # From scratch at the start and after any exact removal (saturation, Z = inf):
            # a downdate by a large column would leave rounding where the matrix is singular.
            _gram(A, scale, fixed, full)
            rebuild = False
        ok, k_neg, v_neg, k_sat, v_sat = _stresses(A, ub, scale, fixed, full, rhs, gram, sigma, y, rinv)
        if not ok:
            return (INFEASIBLE if n_sat > 0 else RANK_DEFICIENT), it - 1, n_elim, n_sat  # solves completed
        if v_neg < xi:
            old = scale[k_neg] * scale[k_neg]
            scale[k_neg] /= z
            if scale[k_neg] == 0.0:
                rebuild = True
            else:
                drop = old - scale[k_neg] * scale[k_neg]  # the column's weight in A_s A_s^T falls
                for i in range(n):
                    for k in range(i + 1):
                        full[i, k] -= drop * A[i, k_neg] * A[k, k_neg]
            eliminated[n_elim] = k_neg
            n_elim += 1
        elif saturation and v_sat > sat_tol:
            fixed[k_sat] = True
            for i in range(n):
                rhs[i] -= A[i, k_sat] * ub[k_sat]
            rebuild = True
            saturated[n_sat] = k_sat
            n_sat += 1
        else:
            # Final answer from an exact Gram matrix: the downdates' rounding stays out of it.
            _gram(A, scale, fixed, full)
            ok, _, _, _, _ = _stresses(A, ub, scale, fixed, full, rhs, gram, sigma, y, rinv)
            if not ok:  # the exact Gram matrix is singular (very large Z): no answer
                return (INFEASIBLE if n_sat > 0 else RANK_DEFICIENT), it, n_elim, n_sat
            return SOLVED, it, n_elim, n_sat
    return FAILED, max_iter, n_elim, n_sat


@njit(cache=True)
def _workspace(n, m):
    return (np.ones(m), np.zeros(m, dtype=np.bool_), np.zeros((n, n)), np.empty((n, n)), np.empty(n),
            np.empty(n), np.empty(n))


@njit(cache=True)
def _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, start, stop, sigma, status, iterations,
           eliminated, saturated, counts):
    work = _workspace(A.shape[1], A.shape[2])
    for f in range(start, stop):
        st, it, ne, ns = _solve_one(A[f], b[f], ub[f], xi, z, saturation, sat_tol, max_iter,
                                    sigma[f], eliminated[f], saturated[f], work)
        status[f] = st
        iterations[f] = it
        counts[f, 0] = ne
        counts[f, 1] = ns
        if st != SOLVED:
            sigma[f, :] = np.nan


@njit(cache=True)
def _serial(A, b, ub, xi, z, saturation, sat_tol, max_iter, sigma, status, iterations, eliminated,
            saturated, counts):
    _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, 0, A.shape[0], sigma, status, iterations,
           eliminated, saturated, counts)


@njit(cache=True, parallel=True)
def _parallel(A, b, ub, xi, z, saturation, sat_tol, max_iter, sigma, status, iterations, eliminated,
              saturated, counts):
    frames = A.shape[0]
    chunks = (frames + CHUNK_FRAMES - 1) // CHUNK_FRAMES
    for c in prange(chunks):
        start = c * CHUNK_FRAMES
        _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, start, min(frames, start + CHUNK_FRAMES), sigma,
               status, iterations, eliminated, saturated, counts)


def pinv_frames(A, b, ub, xi, z, saturation, sat_tol, max_iter, threads: int | None = None):
    """All frames: A (F, n, m), b (F, n), ub (F, m) -> sigma (F, m), status (F,), iterations
    (F,), eliminated (F, max_iter) and saturated (F, m) muscle indices in order (-1 padded),
    and their counts (F, 2).  One thread for small batches, chunks in parallel for large ones
    (:func:`solvers.kernels.dual_newton_compiled.run_batched`)."""
    from solvers.kernels.dual_newton_compiled import run_batched

    frames, _, m = A.shape
    sigma = np.full((frames, m), np.nan)
    status = np.empty(frames, dtype=np.int64)
    iterations = np.empty(frames, dtype=np.int64)
    eliminated = np.full((frames, max_iter), -1, dtype=np.int64)
    saturated = np.full((frames, m), -1, dtype=np.int64)
    counts = np.zeros((frames, 2), dtype=np.int64)
    args = (A, b, ub, xi, z, saturation, sat_tol, max_iter, sigma, status, iterations, eliminated, saturated, counts)
    run_batched(_serial, _parallel, args, frames, threads)
    return sigma, status, iterations, eliminated, saturated, counts


@njit(cache=True)
def pinv_one(A, b, ub, xi, z, saturation, sat_tol, max_iter):
    """One frame (no thread start-up): same outputs as :func:`pinv_frames` for F = 1."""
    m = A.shape[1]
    sigma = np.full(m, np.nan)
    eliminated = np.full(max_iter, -1, dtype=np.int64)
    saturated = np.full(m, -1, dtype=np.int64)
    st, it, ne, ns = _solve_one(A, b, ub, xi, z, saturation, sat_tol, max_iter, sigma, eliminated, saturated,
                                _workspace(A.shape[0], A.shape[1]))
    if st != SOLVED:
        sigma[:] = np.nan
    return sigma, st, it, eliminated[:ne], saturated[:ns]
