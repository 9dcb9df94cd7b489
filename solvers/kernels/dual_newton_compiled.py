"""The batched dual Newton method of :mod:`solvers.kernels.dual_newton`, compiled with numba.

Same iteration, stopping rule and regularisation, written as plain loops over one frame:
``z = A^T lam``, ``sigma = clip(sign(z) |z|^(1/(p-1)), lb, ub)``,
the n x n generalised Hessian ``A diag(dsigma/dz) A^T`` factorised by a hand-written
Cholesky (no LAPACK call, no allocation inside the frame loop: each chunk of frames gets
its scratch arrays once), Armijo backtracking on the dual function.  Each frame starts from
the previous frame's multipliers (frames of a motion are close: 1.7 instead of 3.3 Newton
steps on the salute), or with ``warm=False`` from the numpy path's start.  Frames run in
fixed chunks (so the answer does not depend on the thread count), in parallel only for large
batches: see :data:`solvers.kernels.batching.PARALLEL_FROM_FRAMES`.

The numpy path stays as the independent implementation the tests compare this one with
(``qp_bounded[dual_newton_numpy]``, ``nlp_p3[dual_newton_numpy]``).
"""

from __future__ import annotations

import os
import sys

# OpenMP threads that spin while waiting would compete with other processes for the cores;
# set before numba's threading layer starts (a user's own setting wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from solvers.arrays import writable  # noqa: E402
from solvers.kernels import cholesky_compiled as cholesky  # noqa: E402
from solvers.kernels.batching import CHUNK_FRAMES, run_batched  # noqa: E402
from solvers.kernels.qr_compiled import apply_q, householder, solve_r, solve_rt  # noqa: E402

MAX_SLOPE = 1e8  # as in solvers.kernels.dual_newton
#: As in solvers.kernels.dual_newton: at p = 2, a frame within NEAR_REL of its target for NEAR_ITERATIONS
#: Newton steps (rounding stops the last digits on ill-conditioned frames) is handed to the
#: active-set polish (solvers.kernels.dual_newton.polish_p2) unconverged instead of iterating on.
NEAR_REL = 1e-9
NEAR_ITERATIONS = 5
#: Reassociation and contraction let LLVM vectorise the sums; no "finite-math" flags, since
#: bounds may be infinite (qp_nonneg's ub).
FAST = {"reassoc", "contract", "nsz"}



@njit(cache=True, fastmath=FAST, inline="always")
def _primal(z, lb, ub, p, sigma, slope):
    """sigma(z) and dsigma/dz (0 on a bound) for one frame, in place."""
    m = z.shape[0]
    if p == 2.0:  # the loop without the power: min(max(z, lb), ub), slope 1 inside
        for j in range(m):
            raw = z[j]
            lo, hi = lb[j], ub[j]
            inside = raw > lo and raw < hi
            sigma[j] = min(max(raw, lo), hi)
            slope[j] = 1.0 if inside else 0.0
        return
    for j in range(m):
        zj = z[j]
        za = abs(zj)
        mag = np.sqrt(za) if p == 3.0 else za ** (1.0 / (p - 1.0))
        raw = mag if zj > 0 else (-mag if zj < 0 else 0.0)
        s = mag / ((p - 1.0) * za) if za > 0 else MAX_SLOPE
        if s > MAX_SLOPE:
            s = MAX_SLOPE
        if raw <= lb[j]:
            sigma[j] = lb[j]
            slope[j] = 0.0
        elif raw >= ub[j]:
            sigma[j] = ub[j]
            slope[j] = 0.0
        else:
            sigma[j] = raw
            slope[j] = s


@njit(cache=True, inline="always")
def transpose_times(A, v, out):
    """out = A^T v, row by row over the contiguous columns (summed over i = 0..n-1 in order,
    the rounding of a dot product per column)."""
    n, m = A.shape
    for j in range(m):
        out[j] = 0.0
    for i in range(n):
        vi = v[i]
        for j in range(m):
            out[j] += A[i, j] * vi


@njit(cache=True, fastmath=FAST, inline="always")
def _psi(A, b, lb, ub, p, lam, z, sigma, slope):
    """Dual function at lam; fills z, sigma, slope."""
    n, m = A.shape
    transpose_times(A, lam, z)
    _primal(z, lb, ub, p, sigma, slope)
    value = 0.0
    if p == 2.0:
        for j in range(m):
            value += z[j] * sigma[j] - 0.5 * sigma[j] * sigma[j]
    elif p == 3.0:
        for j in range(m):
            value += z[j] * sigma[j] - abs(sigma[j]) * sigma[j] * sigma[j] / 3.0
    else:
        for j in range(m):
            value += z[j] * sigma[j] - abs(sigma[j]) ** p / p
    for i in range(n):
        value -= lam[i] * b[i]
    return value


@njit(cache=True, fastmath=FAST, inline="always")
def _weighted_gram(A, w, H):
    """H = A diag(w) A^T (full), returns its trace (inner loops over the m columns, which
    are contiguous: they vectorise)."""
    n, m = A.shape
    tr = 0.0
    for i in range(n):
        for k in range(i + 1):
            acc = 0.0
            for j in range(m):
                acc += A[i, j] * w[j] * A[k, j]
            H[i, k] = acc
            H[k, i] = acc
        tr += H[i, i]
    return tr



#: At p = 2 the exact finish (:func:`_exact_p2`) is tried once the dual gradient is within this
#: fraction of max(1, |b|) of zero and the active set has stayed the same over a Newton step (or
#: at once from a warm start): the active set is then likely the optimum's.
EXACT_TRY_REL = 1e-2
#: Refinements of the exact finish's Cholesky solve before it hands the frame to its QR; after a
#: frame where that happens, the next CHOLESKY_SKIP calls go to the QR at once (on gait10dof18musc
#: refinement rarely converges and trying costs 20 %; on gait-shaped frames it does and is 3x faster).
CHOLESKY_REFINEMENTS = 3
CHOLESKY_SKIP = 16


@njit(cache=True, fastmath=FAST)
def _exact_p2(A, b, lb, ub, slope, tol, sigma, lam, z, free, M, H, head, vtv, r, w, wt, u, x, skip):
    """The exact p = 2 answer on the active set ``slope`` marks (free where slope > 0, the rest on
    the bound ``sigma`` holds): the minimum-norm solution of A_F x_F = b - A_fixed sigma_fixed, first
    by a Cholesky factor of A_F A_F^T with up to CHOLESKY_REFINEMENTS refinements on the residual (a
    third of the QR's work: n^2 k / 2 against 2 n^2 k), and where that does not meet ``tol`` (a
    Gram matrix too ill-conditioned for refinement to converge) by a Householder QR of A_F^T
    (:mod:`solvers.kernels.qr_compiled`), then one refinement.  QR works at the conditioning of A_F, the
    Gram matrix at its square: reserve columns 1e4 smaller than the muscles' leave Newton's last
    digits to rounding.  It is the optimum when the equations hold to ``tol``,
    the free stresses lie in their bounds and the bound multipliers have an optimum's signs (the
    Lagrangian's minimiser z = A^T lam at or below lb, at or above ub); then ``sigma`` and ``lam``
    take it and 2 is returned.  Otherwise ``sigma`` and ``lam`` are unchanged and the return
    is 1 when the active set's multipliers were found (they are left in ``r``: a semismooth Newton
    step from the active set, a good start), 0 when A_F has fewer columns than rows or is rank
    deficient."""
    n, m = A.shape
    k = 0
    for j in range(m):
        if slope[j] > 0.0:
            free[k] = j
            k += 1
    if k < n:
        return 0
    for i in range(n):  # w = b - A_fixed sigma_fixed
        t = b[i]
        for j in range(m):
            if not slope[j] > 0.0:
                t -= A[i, j] * sigma[j]
        w[i] = t
    solved = False
    chol = skip[0] <= 0
    if not chol:
        skip[0] -= 1
    if chol:
        _weighted_gram(A, slope, H)
    if chol and cholesky.factor_solve(H, w, r):  # lam in r; H's lower triangle holds the factor
        last = np.inf
        for _ in range(CHOLESKY_REFINEMENTS + 1):
            for q in range(k):  # x = A_F^T lam
                t = 0.0
                for i in range(n):
                    t += A[i, free[q]] * r[i]
                x[q] = t
            worst = 0.0
            for i in range(n):  # the residual of A_F x = w
                t = w[i]
                for q in range(k):
                    t -= A[i, free[q]] * x[q]
                wt[i] = t
                worst = max(worst, abs(t))
            if worst <= 0.5 * tol:
                solved = True
                break
            if worst > 0.1 * last:  # refinement not converging (too ill-conditioned): the QR
                break
            last = worst
            cholesky.solve(H, wt, u)
            for i in range(n):
                r[i] += u[i]
    if not solved:
        if chol:  # refinement did not converge: the next CHOLESKY_SKIP calls go to the QR at once
            skip[0] = CHOLESKY_SKIP
        for i in range(n):
            for q in range(k):
                M[i, q] = A[i, free[q]]
        if not householder(M, k, n, head, vtv):
            return 0
        for q in range(k):
            x[q] = 0.0
        for i in range(n):
            wt[i] = 0.0
        for _ in range(2):  # the solve, then one refinement on its residual
            for i in range(n):
                t = b[i]
                for j in range(m):
                    if not slope[j] > 0.0:
                        t -= A[i, j] * sigma[j]
                for q in range(k):
                    t -= A[i, free[q]] * x[q]
                r[i] = t
            solve_rt(M, n, r, w)  # the minimum-norm u of A_F u = r: R^T w = r, u = Q [w; 0]
            for q in range(k):
                u[q] = w[q] if q < n else 0.0
            apply_q(M, k, n, head, vtv, u)
            for q in range(k):
                x[q] += u[q]
            for i in range(n):
                wt[i] += w[i]
        solve_r(M, n, wt, r)  # R lam = wt: x = A_F^T lam
    res = 0.0
    for i in range(n):
        t = -b[i]
        for j in range(m):
            if not slope[j] > 0.0:
                t += A[i, j] * sigma[j]
        for q in range(k):
            t += A[i, free[q]] * x[q]
        res = max(res, abs(t))
    if not res <= tol:
        return 1
    for q in range(k):
        j = free[q]
        edge = 1e-12 * max(1.0, abs(x[q]))
        if x[q] < lb[j] - edge or x[q] > ub[j] + edge:
            return 1
    lmax = 0.0
    for i in range(n):
        lmax = max(lmax, abs(r[i]))
    for j in range(m):
        if slope[j] > 0.0:
            continue
        zj = 0.0
        col = 0.0
        for i in range(n):
            zj += A[i, j] * r[i]
            col += abs(A[i, j])
        bound = sigma[j]
        if lb[j] == ub[j]:  # pinned: either sign
            continue
        slack = 1e-12 * col * lmax + 1e-9 * max(1.0, abs(bound))
        if bound == lb[j] and zj > bound + slack:
            return 1
        if bound == ub[j] and zj < bound - slack:
            return 1
    for q in range(k):
        j = free[q]
        sigma[j] = min(max(x[q], lb[j]), ub[j])
    for i in range(n):
        lam[i] = r[i]
    return 2


@njit(cache=True, fastmath=FAST)
def _frame(A, b, lb, ub, p, tol_rel, max_iterations, lam, z, sigma, slope, grad, H, step, trial, ones, warm,
           free, M, head, vtv, r, w, wt, u, x, prev, skip):
    """One frame; returns (iterations, converged).  ``sigma`` and ``lam`` hold the answer.
    ``warm``: ``lam`` already holds a start (the previous frame's multipliers)."""
    n, m = A.shape
    if warm:
        tr_a = 0.0
        for i in range(n):
            for j in range(m):
                tr_a += A[i, j] * A[i, j]
        scale_a = tr_a / n
    else:
        # start: lam = (A A^T)^-1 b (regularised only if that is singular, as the numpy
        # path falls back to a pseudoinverse)
        tr_a = _weighted_gram(A, ones, H)
        scale_a = tr_a / n
    if not warm and not cholesky.factor_solve(H, b, lam):
        _weighted_gram(A, ones, H)
        eps = 1e-12 * max(tr_a, 1e-300) / n + 1e-300
        for i in range(n):
            H[i, i] += eps
        if not cholesky.factor_solve(H, b, lam):
            for i in range(n):
                lam[i] = 0.0
    bmax = 1.0
    for i in range(n):
        bmax = max(bmax, abs(b[i]))
    tol = tol_rel * bmax
    iterations = 0
    near = 0  # iterations spent within ACCEPT_REL of the target
    tried = False  # the exact finish failed on the current active set
    val = _psi(A, b, lb, ub, p, lam, z, sigma, slope)
    for it in range(max_iterations + 1):
        # z, sigma, slope and val belong to lam here (the line search's accepted trial)
        gmax = 0.0
        for i in range(n):
            acc = -b[i]
            for j in range(m):
                acc += A[i, j] * sigma[j]
            grad[i] = acc
            gmax = max(gmax, abs(acc))
        if gmax <= tol:
            if p == 2.0 and not tried:
                # the gradient test bounds the equations' residual, not the stresses' error, which
                # grows with the multipliers (large where reserve columns are small: 1.5e-6 N/cm2 on
                # gait-shaped frames): the QR finish on this active set, kept where it holds
                _exact_p2(A, b, lb, ub, slope, tol, sigma, lam, z, free, M, H, head, vtv, r, w, wt, u, x, skip)
            return iterations, True
        if p == 2.0:
            same = it > 0
            for j in range(m):
                if (slope[j] > 0.0) != (prev[j] > 0.0):
                    same = False
                prev[j] = slope[j]
            if not same:
                tried = False
            if (same or (warm and it == 0)) and not tried and gmax <= EXACT_TRY_REL * bmax:
                if _exact_p2(A, b, lb, ub, slope, tol, sigma, lam, z, free, M, H, head, vtv, r, w, wt, u, x, skip) == 2:
                    return iterations, True
                tried = True  # not again on this active set
        if p == 2.0 and gmax <= NEAR_REL * bmax:
            near += 1
            if near > NEAR_ITERATIONS:  # rounding stops the last digits: the polish finishes
                return iterations, False
        if it == max_iterations:
            break
        iterations += 1
        tr = _weighted_gram(A, slope, H)
        reg = 1e-12 * max(tr, 1e-300) / n + 1e-14 + 1e-12 * scale_a
        for i in range(n):
            H[i, i] += reg
            trial[i] = -grad[i]
        if not cholesky.factor_solve(H, trial, step):
            break
        slope_dir = 0.0
        for i in range(n):
            slope_dir += grad[i] * step[i]
        t = 1.0
        new_val = val
        for _ in range(40):
            for i in range(n):
                trial[i] = lam[i] + t * step[i]
            new_val = _psi(A, b, lb, ub, p, trial, z, sigma, slope)
            if new_val <= val + 1e-4 * t * slope_dir + 1e-14 * abs(val):
                break
            t *= 0.5
        for i in range(n):
            lam[i] = trial[i]  # the last trial evaluated: z, sigma, slope are its
        val = new_val
    return iterations, False


@njit(cache=True)
def _chunk(A, b, lb, ub, p, tol_rel, max_iterations, warm, start, stop, sigma, lam, iters, conv):
    """Frames start..stop-1 in order; with ``warm`` each starts from the previous frame's answer when
    that frame converged (consecutive frames of a motion are close): at p = 2 its active set, tried
    by the exact finish before any Newton step; otherwise its multipliers."""
    n, m = A.shape[1], A.shape[2]
    z = np.empty(m)
    slope = np.empty(m)
    ones = np.ones(m)
    grad = np.empty(n)
    H = np.empty((n, n))
    step = np.empty(n)
    trial = np.empty(n)
    free = np.empty(m, dtype=np.int64)  # the exact finish's scratch (p = 2)
    M = np.empty((n, m))  # A_F^T, stored transposed (solvers.kernels.qr_compiled)
    head = np.empty(n)
    vtv = np.empty(n)
    r = np.empty(n)
    w = np.empty(n)
    wt = np.empty(n)
    u = np.empty(m)
    x = np.empty(m)
    prev = np.empty(m)
    skip = np.zeros(1, dtype=np.int64)  # calls of the exact finish left that go to its QR at once
    for f in range(start, stop):
        use = warm and f > start and conv[f - 1]
        if use and p == 2.0:
            # p = 2: the previous frame's active set, tried at once by the exact finish (its
            # multipliers are a poor start where reserve columns are small: they are large and move
            # a lot between frames, 23-44 Newton steps on gait10dof18musc against ~3 from the
            # least-squares start)
            for j in range(m):
                if sigma[f - 1, j] == lb[f - 1, j]:
                    slope[j] = 0.0
                    sigma[f, j] = lb[f, j]
                elif sigma[f - 1, j] == ub[f - 1, j]:
                    slope[j] = 0.0
                    sigma[f, j] = ub[f, j]
                else:
                    slope[j] = 1.0
            bmax = 1.0
            for i in range(n):
                bmax = max(bmax, abs(b[f, i]))
            code = _exact_p2(A[f], b[f], lb[f], ub[f], slope, tol_rel * bmax, sigma[f], lam[f], z, free, M, H,
                             head, vtv, r, w, wt, u, x, skip)
            if code == 2:
                iters[f] = 0
                conv[f] = True
                continue
            if code == 1:  # Newton from that active set's multipliers
                for i in range(n):
                    lam[f, i] = r[i]
                it, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, max_iterations, lam[f], z, sigma[f], slope,
                                grad, H, step, trial, ones, use, free, M, head, vtv, r, w, wt, u, x, prev, skip)
                if ok:
                    iters[f] = it
                    conv[f] = True
                    continue
            use = False  # Newton from the least-squares start
        if use:
            for i in range(n):
                lam[f, i] = lam[f - 1, i]
        it, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, max_iterations, lam[f], z, sigma[f], slope,
                        grad, H, step, trial, ones, use, free, M, head, vtv, r, w, wt, u, x, prev, skip)
        if use and not ok:  # the warm start led astray (rare, p != 2): the numpy path's start
            it2, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, max_iterations, lam[f], z, sigma[f], slope,
                             grad, H, step, trial, ones, not use, free, M, head, vtv, r, w, wt, u, x, prev, skip)
            it += it2
        iters[f] = it
        conv[f] = ok


@njit(cache=True)
def _serial(A, b, lb, ub, p, tol_rel, max_iterations, warm, sigma, lam, iters, conv):
    frames = A.shape[0]
    for start in range(0, frames, CHUNK_FRAMES):
        _chunk(A, b, lb, ub, p, tol_rel, max_iterations, warm, start, min(frames, start + CHUNK_FRAMES),
               sigma, lam, iters, conv)


@njit(cache=True, parallel=True)
def _parallel(A, b, lb, ub, p, tol_rel, max_iterations, warm, sigma, lam, iters, conv):
    frames = A.shape[0]
    chunks = (frames + CHUNK_FRAMES - 1) // CHUNK_FRAMES
    for c in prange(chunks):
        start = c * CHUNK_FRAMES
        _chunk(A, b, lb, ub, p, tol_rel, max_iterations, warm, start, min(frames, start + CHUNK_FRAMES),
               sigma, lam, iters, conv)


def dual_newton_compiled(A, b, ub, p: float = 2.0, tol_rel: float = 1e-12, max_iterations: int = 100,
                         lb=None, threads: int | None = None, warm: bool = True):
    """As :func:`solvers.kernels.dual_newton.dual_newton` (same returns); p <= 4 (above it the numpy
    path scales the problem first).  ``warm``: each frame starts from the previous one's
    multipliers (frames in motion order); the optimum does not depend on it."""
    A, b, ub = (writable(x) for x in (A, b, ub))
    lb = np.zeros_like(ub) if lb is None else writable(np.broadcast_to(lb, ub.shape))
    frames, n, m = A.shape
    sigma = np.empty((frames, m))
    lam = np.empty((frames, n))
    iters = np.zeros(frames, dtype=np.int64)
    conv = np.zeros(frames, dtype=np.bool_)
    if frames == 0:
        return sigma, lam, iters, conv
    args = (A, b, lb, ub, float(p), float(tol_rel), int(max_iterations), bool(warm), sigma, lam, iters, conv)
    run_batched(_serial, _parallel, args, frames, threads)
    return sigma, lam, iters, conv


def warm_up(n: int, m: int, p: float = 2.0) -> None:
    """Compile (or load from numba's cache) the serial kernel for these shapes' types, so
    that compilation counts as a solver's setup, not as its solve time."""
    import numba

    from solvers.jit_cache import healed

    a = np.eye(n, m) + 0.1
    args = (a[None], np.ones((1, n)), np.full((1, m), 30.0))

    def warm() -> None:
        dual_newton_compiled(*args, p=p, threads=1)
        if numba.config.NUMBA_NUM_THREADS > 1:  # the parallel variant too, for large batches
            dual_newton_compiled(*args, p=p, threads=2)

    healed(sys.modules[__name__], warm)  # a damaged cache is rebuilt, not an error row

