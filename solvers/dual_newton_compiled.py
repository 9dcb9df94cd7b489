"""The batched dual Newton method of :mod:`solvers.dual_newton`, compiled with numba.

Same algorithm, same start, same steps, same stopping rule and regularisation, written as
plain loops over one frame: ``z = A^T lam``, ``sigma = clip(sign(z) |z|^(1/(p-1)), lb, ub)``,
the n x n generalised Hessian ``A diag(dsigma/dz) A^T`` factorised by a hand-written
Cholesky (no LAPACK call, no allocation inside the frame loop: each chunk of frames gets
its scratch arrays once), Armijo backtracking on the dual function.  Frames run in chunks,
in parallel for large batches; small batches run on one thread, where thread start-up would
cost more than it saves and where a busy neighbour process cannot stall a straggling thread.

The numpy path stays as the independent implementation the tests compare this one with
(``qp_bounded[dual_newton_numpy]``, ``nlp_p3[dual_newton_numpy]``).
"""

from __future__ import annotations

import os

import numpy as np
from numba import njit, prange

MAX_SLOPE = 1e8  # as in solvers.dual_newton
#: Below this many frames one thread does the batch.
PARALLEL_FROM_FRAMES = 20000
#: Chunks per thread (several, so that a thread slowed by another process hands work over).
CHUNKS_PER_THREAD = 8


@njit(cache=True, inline="always")
def _primal(z, lb, ub, p, sigma, slope):
    """sigma(z) and dsigma/dz (0 on a bound) for one frame, in place."""
    m = z.shape[0]
    for j in range(m):
        zj = z[j]
        if p == 2.0:
            raw = zj
            s = 1.0
        else:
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


@njit(cache=True)
def _psi(A, b, lb, ub, p, lam, z, sigma, slope):
    """Dual function at lam; fills z, sigma, slope."""
    n, m = A.shape
    for j in range(m):
        acc = 0.0
        for i in range(n):
            acc += A[i, j] * lam[i]
        z[j] = acc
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


@njit(cache=True)
def _cholesky_solve(H, rhs, out):
    """Solve H out = rhs for symmetric positive definite H (lower triangle of H is
    overwritten by its factor).  Returns False when a pivot is not positive."""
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
    for i in range(n):
        s = rhs[i]
        for q in range(i):
            s -= H[i, q] * out[q]
        out[i] = s / H[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for q in range(i + 1, n):
            s -= H[q, i] * out[q]
        out[i] = s / H[i, i]
    return True


@njit(cache=True)
def _weighted_gram(A, w, H):
    """H = A diag(w) A^T (full), returns its trace."""
    n, m = A.shape
    for i in range(n):
        for k in range(i + 1):
            acc = 0.0
            for j in range(m):
                acc += A[i, j] * w[j] * A[k, j]
            H[i, k] = acc
            H[k, i] = acc
    tr = 0.0
    for i in range(n):
        tr += H[i, i]
    return tr


@njit(cache=True)
def _frame(A, b, lb, ub, p, tol_rel, max_iterations, lam, z, sigma, slope, grad, H, step, trial, ones):
    """One frame; returns (iterations, converged).  ``sigma`` and ``lam`` hold the answer."""
    n, m = A.shape
    # start: lam = (A A^T)^-1 b (regularised only if that is singular, as the numpy path
    # falls back to a pseudoinverse)
    tr_a = _weighted_gram(A, ones, H)
    scale_a = tr_a / n
    if not _cholesky_solve(H, b, lam):
        _weighted_gram(A, ones, H)
        eps = 1e-12 * max(tr_a, 1e-300) / n + 1e-300
        for i in range(n):
            H[i, i] += eps
        if not _cholesky_solve(H, b, lam):
            for i in range(n):
                lam[i] = 0.0
    bmax = 1.0
    for i in range(n):
        bmax = max(bmax, abs(b[i]))
    tol = tol_rel * bmax
    iterations = 0
    for it in range(max_iterations + 1):
        val = _psi(A, b, lb, ub, p, lam, z, sigma, slope)
        gmax = 0.0
        for i in range(n):
            acc = -b[i]
            for j in range(m):
                acc += A[i, j] * sigma[j]
            grad[i] = acc
            gmax = max(gmax, abs(acc))
        if gmax <= tol:
            return iterations, True
        if it == max_iterations:
            break
        iterations += 1
        tr = _weighted_gram(A, slope, H)
        reg = 1e-12 * max(tr, 1e-300) / n + 1e-14 + 1e-12 * scale_a
        for i in range(n):
            H[i, i] += reg
            trial[i] = -grad[i]
        if not _cholesky_solve(H, trial, step):
            break
        slope_dir = 0.0
        for i in range(n):
            slope_dir += grad[i] * step[i]
        t = 1.0
        for _ in range(40):
            for i in range(n):
                trial[i] = lam[i] + t * step[i]
            new_val = _psi(A, b, lb, ub, p, trial, z, sigma, slope)
            if new_val <= val + 1e-4 * t * slope_dir + 1e-14 * abs(val):
                break
            t *= 0.5
        for i in range(n):
            lam[i] = lam[i] + t * step[i]
    # sigma at the last multipliers
    _psi(A, b, lb, ub, p, lam, z, sigma, slope)
    return iterations, False


@njit(cache=True)
def _chunk(A, b, lb, ub, p, tol_rel, max_iterations, start, stop, sigma, lam, iters, conv):
    n, m = A.shape[1], A.shape[2]
    z = np.empty(m)
    slope = np.empty(m)
    ones = np.ones(m)
    grad = np.empty(n)
    H = np.empty((n, n))
    step = np.empty(n)
    trial = np.empty(n)
    for f in range(start, stop):
        it, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, max_iterations, lam[f], z, sigma[f], slope,
                        grad, H, step, trial, ones)
        iters[f] = it
        conv[f] = ok


@njit(cache=True)
def _serial(A, b, lb, ub, p, tol_rel, max_iterations, sigma, lam, iters, conv):
    _chunk(A, b, lb, ub, p, tol_rel, max_iterations, 0, A.shape[0], sigma, lam, iters, conv)


@njit(cache=True, parallel=True)
def _parallel(A, b, lb, ub, p, tol_rel, max_iterations, chunks, sigma, lam, iters, conv):
    frames = A.shape[0]
    size = (frames + chunks - 1) // chunks
    for c in prange(chunks):
        start = c * size
        stop = min(frames, start + size)
        if start < stop:
            _chunk(A, b, lb, ub, p, tol_rel, max_iterations, start, stop, sigma, lam, iters, conv)


def threads_for(frames: int) -> int:
    """Threads for a batch: one below PARALLEL_FROM_FRAMES, else the cores this process may
    use (``$BENCH_THREADS`` overrides)."""
    forced = os.environ.get("BENCH_THREADS")
    if forced:
        return max(1, int(forced))
    if frames < PARALLEL_FROM_FRAMES:
        return 1
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def dual_newton_compiled(A, b, ub, p: float = 2.0, tol_rel: float = 1e-12, max_iterations: int = 100,
                         lb=None, threads: int | None = None):
    """As :func:`solvers.dual_newton.dual_newton` (same returns); p <= 4 (above it the numpy
    path scales the problem first)."""
    import numba

    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    ub = np.ascontiguousarray(ub, dtype=float)
    lb = np.zeros_like(ub) if lb is None else np.ascontiguousarray(np.broadcast_to(lb, ub.shape), dtype=float)
    frames, n, m = A.shape
    sigma = np.empty((frames, m))
    lam = np.empty((frames, n))
    iters = np.zeros(frames, dtype=np.int64)
    conv = np.zeros(frames, dtype=np.bool_)
    if frames == 0:
        return sigma, lam, iters, conv
    k = threads or threads_for(frames)
    if k <= 1:
        _serial(A, b, lb, ub, float(p), float(tol_rel), int(max_iterations), sigma, lam, iters, conv)
    else:
        k = min(k, numba.config.NUMBA_NUM_THREADS)
        previous = numba.get_num_threads()
        numba.set_num_threads(k)
        try:
            _parallel(A, b, lb, ub, float(p), float(tol_rel), int(max_iterations), k * CHUNKS_PER_THREAD,
                      sigma, lam, iters, conv)
        finally:
            numba.set_num_threads(previous)
    return sigma, lam, iters, conv


def warm_up(n: int, m: int, p: float = 2.0) -> None:
    """Compile (or load from numba's cache) the serial kernel for these shapes' types, so
    that compilation counts as a solver's setup, not as its solve time."""
    a = np.eye(n, m) + 0.1
    dual_newton_compiled(a[None], np.ones((1, n)), np.full((1, m), 30.0), p=p, threads=1)

