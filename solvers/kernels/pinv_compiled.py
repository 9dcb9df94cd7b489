"""The note's pseudoinverse method compiled with numba: the same algorithm as
``solvers.kernels.pinv`` (see there for the rules), written as plain loops over one frame, frames in
parallel.

Per frame the n x n matrix ``G = A_s A_s^T`` is factored (Cholesky, with the singularity test) at the start
and after every exact removal; in between, dividing a column by Z changes G by a rank-one term, and its
inverse ``H = G^-1`` and ``y = H rhs`` follow by the Sherman-Morrison formula (no square root, one division).
An update is taken only while it provably keeps G's squared Cholesky pivots above the singularity test's limit
(with a margin) and G within a factor 1000 of its last factorisation in determinant; otherwise G is factored
afresh and the test decides, as on every pass before.  The answer is always solved from a fresh factorisation of the
exact G.

It is the fast backend (``pinv[numba]``); the stacked-numpy backend is the independent
implementation the tests compare it with, frame by frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from solvers.kernels.batching import CHUNK_FRAMES, run_batched
from solvers.kernels.dual_newton_compiled import transpose_times

SOLVED, RANK_DEFICIENT, INFEASIBLE, FAILED, INVALID_INPUT = 0, 1, 2, 3, 4
PIVOT_RTOL = 1e-13


@njit(cache=True)
def _gram(A, scale, fixed, full, weight):
    """``A_s A_s^T`` (lower triangle) from scratch over the unfixed, scaled columns (``weight``: each column's
    scale^2, 0 when fixed), each sum in column order (no reassociation: the same on every CPU)."""
    n, m = A.shape
    for j in range(m):
        weight[j] = 0.0 if fixed[j] else scale[j] * scale[j]
    for i in range(n):
        for k in range(i + 1):
            acc = 0.0
            for j in range(m):
                acc += weight[j] * A[i, j] * A[k, j]
            full[i, k] = acc


@njit(cache=True)
def _factor(full, gram, rinv) -> float:
    """Cholesky of ``full`` (lower triangle) into ``gram``, inverse pivots in ``rinv``; returns the smallest
    squared pivot over the largest diagonal entry, 0.0 when one is at most PIVOT_RTOL (singular: no factor)."""
    n = full.shape[0]
    biggest = 0.0
    for i in range(n):
        for k in range(i + 1):
            gram[i, k] = full[i, k]
        biggest = max(biggest, gram[i, i])
    smallest = np.inf
    # one square root and one division per pivot (inverse pivots in rinv): divisions are the slow part
    for k in range(n):
        d = gram[k, k]
        for p in range(k):
            d -= gram[k, p] * gram[k, p]
        if not d > PIVOT_RTOL * biggest:
            return 0.0
        smallest = min(smallest, d)
        d = np.sqrt(d)
        r = 1.0 / d
        gram[k, k] = d
        rinv[k] = r
        for i in range(k + 1, n):
            t = gram[i, k]
            for p in range(k):
                t -= gram[i, p] * gram[k, p]
            gram[i, k] = t * r
    return smallest / biggest


@njit(cache=True)
def _cholesky_solve(gram, rinv, rhs, y):
    """``y = G^-1 rhs`` from the factor of :func:`_factor`."""
    n = gram.shape[0]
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


@njit(cache=True)
def _inverse(gram, rinv, inv, e, col):
    """``inv = G^-1 = L^-T L^-1`` (full, symmetric) from the factor L of :func:`_factor` (``e``, ``col``:
    scratch (n,))."""
    n = gram.shape[0]
    # L^-1 (lower triangle) into inv, column by column
    for c in range(n):
        for i in range(c):
            inv[i, c] = 0.0
        inv[c, c] = rinv[c]
        for i in range(c + 1, n):
            t = 0.0
            for p in range(c, i):
                t -= gram[i, p] * inv[p, c]
            inv[i, c] = t * rinv[i]
    # G^-1[i, k] = sum_p L^-1[p, i] L^-1[p, k] over p >= max(i, k): the lower triangle, then mirrored
    for i in range(n):
        for k in range(i + 1):
            t = 0.0
            for p in range(i, n):
                t += inv[p, i] * inv[p, k]
            col[k] = t
        for k in range(i + 1):
            e[k] = col[k]
        for k in range(i + 1):
            inv[i, k] = e[k]
    for i in range(n):
        for k in range(i + 1, n):
            inv[i, k] = inv[k, i]


@njit(cache=True)
def _scan(A, ub, scale, fixed, y, sigma):
    """Physical stresses ``sigma`` from ``y`` (``A^T y`` times scale^2; ub where fixed), and where the most
    negative stress and the largest excess over ``ub`` are among the unfixed muscles."""
    m = A.shape[1]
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
    return k_neg, v_neg, k_sat, v_sat


#: Sherman-Morrison steps are taken while the product ``c`` of their denominators ``1 - delta a^T G^-1 a`` since
#: the last factorisation (how far det G has fallen) stays above this; below it G is factored afresh, so that
#: the updates' rounding is amplified at most so much.
SM_MIN_RATIO = 1e-3
#: ... and while ``c`` times the factorisation's smallest squared-pivot ratio stays this far above PIVOT_RTOL:
#: a rank-one downdate by a step of denominator ``den`` leaves every squared pivot at least ``den`` times what it
#: was (leading minors shrink by no more than the whole determinant) and no diagonal entry larger, so the
#: singularity test would pass on G as it is now; nearer the limit the test itself decides, on a fresh factor.
SM_PIVOT_MARGIN = 100.0


@njit(cache=True)
def _solve_one(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, sigma, eliminated, saturated, work):
    """One frame; ``work`` (:func:`_workspace`): scratch arrays reused across frames (no allocation per
    frame); ``min_ratio``: :data:`SM_MIN_RATIO` (``inf``: no updates, a fresh factorisation on every pass)."""
    n, m = A.shape
    for i in range(n):
        if not np.isfinite(b[i]):
            return INVALID_INPUT, 0, 0, 0
        for j in range(m):
            if not np.isfinite(A[i, j]):
                return INVALID_INPUT, 0, 0, 0
    scale, fixed, weight, full, gram, inv, rhs, y, rinv, u, e, tally = work
    tally[0] = 0  # factorisations of G in this frame
    for j in range(m):
        scale[j] = 1.0
        fixed[j] = False
    for i in range(n):
        rhs[i] = b[i]  # full: A_s A_s^T (lower triangle), kept up to date by rank-one updates
    n_elim = 0
    n_sat = 0
    rebuild, refactor = True, True
    pivot_ratio, shrink = 0.0, 1.0  # the last factorisation's smallest squared-pivot ratio; det G's fall since
    for it in range(1, max_iter + 1):
        if rebuild:
            # From scratch at the start and after any exact removal (saturation, Z = inf):
            # a downdate by a large column would leave rounding where the matrix is singular.
            _gram(A, scale, fixed, full, weight)
            rebuild = False
        if refactor:
            pivot_ratio = _factor(full, gram, rinv)
            tally[0] += 1
            if pivot_ratio == 0.0:
                return (INFEASIBLE if n_sat > 0 else RANK_DEFICIENT), it - 1, n_elim, n_sat  # solves completed
            _cholesky_solve(gram, rinv, rhs, y)
            _inverse(gram, rinv, inv, e, u)
            refactor, shrink = False, 1.0
        k_neg, v_neg, k_sat, v_sat = _scan(A, ub, scale, fixed, y, sigma)
        if v_neg < xi:
            old = scale[k_neg] * scale[k_neg]
            scale[k_neg] /= z
            if scale[k_neg] == 0.0:
                rebuild, refactor = True, True
            else:
                drop = old - scale[k_neg] * scale[k_neg]  # the column's weight in A_s A_s^T falls
                for i in range(n):
                    for k in range(i + 1):
                        full[i, k] -= drop * A[i, k_neg] * A[k, k_neg]
                # G' = G - drop a a^T: H' = H + g u u^T, u = H a, g = drop / (1 - drop a^T u)
                alpha = 0.0
                for i in range(n):
                    acc = 0.0
                    for k in range(n):
                        acc += inv[i, k] * A[k, k_neg]
                    u[i] = acc
                    alpha += A[i, k_neg] * acc
                den = 1.0 - drop * alpha
                if not (shrink * den >= min_ratio
                        and shrink * den * pivot_ratio >= SM_PIVOT_MARGIN * PIVOT_RTOL):
                    refactor = True  # G near singular, or far from its last factor: a fresh one decides
                else:
                    shrink *= den
                    g = drop / den
                    urhs = 0.0
                    for i in range(n):
                        urhs += u[i] * rhs[i]
                    for i in range(n):
                        y[i] += g * u[i] * urhs
                        for k in range(n):
                            inv[i, k] += g * u[i] * u[k]
            eliminated[n_elim] = k_neg
            n_elim += 1
        elif saturation and v_sat > sat_tol:
            fixed[k_sat] = True
            for i in range(n):
                rhs[i] -= A[i, k_sat] * ub[k_sat]
            rebuild, refactor = True, True
            saturated[n_sat] = k_sat
            n_sat += 1
        else:
            # Final answer from an exact Gram matrix and a fresh factorisation: the updates' rounding stays
            # out of it.
            _gram(A, scale, fixed, full, weight)
            tally[0] += 1
            if _factor(full, gram, rinv) == 0.0:  # the exact Gram matrix is singular (very large Z): no answer
                return (INFEASIBLE if n_sat > 0 else RANK_DEFICIENT), it, n_elim, n_sat
            _cholesky_solve(gram, rinv, rhs, y)
            _scan(A, ub, scale, fixed, y, sigma)
            return SOLVED, it, n_elim, n_sat
    return FAILED, max_iter, n_elim, n_sat


@njit(cache=True)
def _workspace(n, m):
    """scale, fixed, weight (m,); full, gram, inv (n, n); rhs, y, rinv, u, e (n,); tally (1,): factorisations."""
    return (np.ones(m), np.zeros(m, dtype=np.bool_), np.zeros(m), np.zeros((n, n)), np.empty((n, n)),
            np.empty((n, n)), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n),
            np.zeros(1, dtype=np.int64))


@njit(cache=True)
def _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, start, stop, sigma, status, iterations,
           eliminated, saturated, counts):
    work = _workspace(A.shape[1], A.shape[2])
    for f in range(start, stop):
        st, it, ne, ns = _solve_one(A[f], b[f], ub[f], xi, z, saturation, sat_tol, max_iter, min_ratio,
                                    sigma[f], eliminated[f], saturated[f], work)
        status[f] = st
        iterations[f] = it
        counts[f, 0] = ne
        counts[f, 1] = ns
        counts[f, 2] = work[11][0]
        if st != SOLVED:
            sigma[f, :] = np.nan


@njit(cache=True)
def _serial(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, sigma, status, iterations, eliminated,
            saturated, counts):
    _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, 0, A.shape[0], sigma, status, iterations,
           eliminated, saturated, counts)


@njit(cache=True, parallel=True)
def _parallel(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, sigma, status, iterations, eliminated,
              saturated, counts):
    frames = A.shape[0]
    chunks = (frames + CHUNK_FRAMES - 1) // CHUNK_FRAMES
    for c in prange(chunks):
        start = c * CHUNK_FRAMES
        _range(A, b, ub, xi, z, saturation, sat_tol, max_iter, min_ratio, start, min(frames, start + CHUNK_FRAMES),
               sigma,
               status, iterations, eliminated, saturated, counts)


def pinv_frames(A, b, ub, xi, z, saturation, sat_tol, max_iter, threads: int | None = None,
                min_ratio: float = SM_MIN_RATIO):
    """All frames: A (F, n, m), b (F, n), ub (F, m) -> sigma (F, m), status (F,), iterations
    (F,), eliminated (F, max_iter) and saturated (F, m) muscle indices in order (-1 padded),
    and their counts with the factorisations of ``A_s A_s^T`` made (F, 3).  One thread for small batches,
    chunks in parallel for large ones (:func:`solvers.kernels.batching.run_batched`)."""
    frames, _, m = A.shape
    sigma = np.full((frames, m), np.nan)
    status = np.empty(frames, dtype=np.int64)
    iterations = np.empty(frames, dtype=np.int64)
    # muscle indices as int16 (as int64 for a model of more muscles): the eliminations' record is frames x
    # max_iter entries, fresh memory on a case's first call, and filling 8-byte entries cost ~1 ms there
    index = np.int16 if m < 2**15 else np.int64
    eliminated = np.full((frames, max_iter), -1, dtype=index)
    saturated = np.full((frames, m), -1, dtype=index)
    counts = np.zeros((frames, 3), dtype=np.int64)
    args = (A, b, ub, xi, z, saturation, sat_tol, max_iter, float(min_ratio), sigma, status, iterations, eliminated,
            saturated, counts)
    run_batched(_serial, _parallel, args, frames, threads)
    return sigma, status, iterations, eliminated, saturated, counts


@njit(cache=True)
def pinv_one(A, b, ub, xi, z, saturation, sat_tol, max_iter):
    """One frame (no thread start-up): same outputs as :func:`pinv_frames` for F = 1."""
    m = A.shape[1]
    sigma = np.full(m, np.nan)
    eliminated = np.full(max_iter, -1, dtype=np.int64)
    saturated = np.full(m, -1, dtype=np.int64)
    st, it, ne, ns = _solve_one(A, b, ub, xi, z, saturation, sat_tol, max_iter, SM_MIN_RATIO, sigma, eliminated,
                                saturated,
                                _workspace(A.shape[0], A.shape[1]))
    if st != SOLVED:
        sigma[:] = np.nan
    return sigma, st, it, eliminated[:ne], saturated[:ns]
