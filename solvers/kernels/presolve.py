"""Presolve: the variables that the equations alone fix, taken out of the problem.

On a gait model with residual actuators the pelvis's residual forces and a reserve on a joint no
muscle crosses (gait10dof18musc: FX, FY, MZ and the lumbar reserve) are fixed by ``A x = b`` alone:
every feasible ``x`` has the same value there.  They stay in the cost, and at p >= 3 they dominate it
(a lumbar reserve variable of 1100 against muscle stresses of 10 N/cm²: 1100^6 against 10^6), so that
every relative test - a solver's own stopping rule, the KKT certificate's max(1, |grad f|) - is then
a test on the fixed variables only, and the muscles, which are what a study reads, go unresolved
(on gait10dof18musc at p = 6 two exact backends that both passed the old test differed by 9 N/cm²).

Such a variable is fixed by the physics (its generalised force stands alone in a row of the
equations of motion), but the accelerations ``A = M^-1 G`` mix the rows in floating point, which
leaves it fixed only to rounding (1e-16).  The exact optimum of that rounded problem trades 1e-16 of
a 1e22 gradient against the muscles: on gait-shaped frames at p = 6 the first step of a 40-digit
Newton solve of it moved a muscle by 147 N/cm².  Taking these variables out is what makes the
answer the physical one.

Variable j is fixed by the equations exactly when ``e_j`` lies in the row space of A, i.e. when its
leverage ``h_j = ||Q_j||^2`` (Q an orthonormal basis of range(A^T), columns of A normalised first)
is 1.  Then ``A^T v_j = e_j`` for some ``v_j`` and ``x_j = v_j^T b``.  The remaining variables
solve ``A_K x_K = b - A_D x_D``, of rank n - k; its rows are rotated onto an orthonormal basis of
range(A_K), the complement of span(v_j) (``A_K^T v_j = 0``), so the reduced system has full row
rank and the same singular values.  The cost of the fixed variables is a constant: the reduced
problem has the same minimisers.  Compiled (numba): the leverages from a Cholesky factor of ``A A^T``
(columns normalised) wherever a bound on their error leaves every decision clear, ``v_j`` from it refined once
(on gait-shaped frames as near the generator's own values as the QR's, tests/test_presolve.py), and the
Householder QR of :mod:`solvers.kernels.qr_compiled` on the other frames.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from solvers.arrays import writable
from solvers.kernels import cholesky_compiled as cholesky
from solvers.kernels.qr_compiled import FAST, apply_q, householder, solve_r

#: A variable is fixed by the equations where 1 - h_j is at most this (h_j its leverage; exactly 1
#: in exact arithmetic, rounding leaves ~1e-16 cond(A) on gait10dof18musc's fixed ones and the
#: others are 0.2-0.8 below 1 there).
FIXED_LEVERAGE_GAP = 1e-10


EPS = np.finfo(np.float64).eps
#: Frames decided by the QR alone after the Cholesky path's error bound refused one, before it is tried again.
CHOLESKY_RETRY_FRAMES = 15
#: How a frame's fixed variables were decided (``fixed_by_equations(..., with_paths=True)``).
PATH_NONE, PATH_CHOLESKY, PATH_QR = 0, 1, 2


@njit(cache=True, fastmath=FAST, inline="always")
def _cholesky_leverages(Mt, n, m, K, W, h, w) -> float:
    """The leverages ``h_j = ||L^-1 a_j||^2`` of the column-normalised frame ``Mt`` (n x m) from a Cholesky
    factor ``K = Mt Mt^T = L L^T`` (L in K's lower triangle, ``W = L^-1 Mt``), and the bound on their error
    it returns: ``(m + 4n) eps kappa_F`` for forming K, the factor and the substitution, with
    ``kappa_F = ||K||_F ||L^-1||_F^2`` an upper bound of K's condition number (inf where K is not positive
    definite).  Half the work of the Householder QR on 23 x 121.  (w: scratch of n.)"""
    knorm2 = cholesky.gram_lower(Mt, m, K)
    if not cholesky.factor(K):
        return np.inf
    linv2 = cholesky.inverse_norm2(K, w)
    for j in range(m):
        h[j] = 0.0
    for i in range(n):  # W = L^-1 Mt by forward substitution, row by row (contiguous); h_j = sum_i W[i, j]^2
        wi = W[i]
        mi = Mt[i]
        for j in range(m):
            wi[j] = mi[j]
        for q in range(i):
            c = K[i, q]
            wq = W[q]
            for j in range(m):
                wi[j] -= c * wq[j]
        r = 1.0 / K[i, i]
        for j in range(m):
            wi[j] *= r
            h[j] += wi[j] * wi[j]
    return (m + 4.0 * n) * EPS * np.sqrt(knorm2) * linv2


@njit(cache=True, fastmath=FAST, inline="always")
def _fixed_vector(Mt, n, m, j, K, W, vj, r, s):
    """``v`` with ``Mt^T v = e_j`` for a fixed variable j: ``v = K^-1 a_j = L^-T W[:, j]``, then refined once
    against its own residual ``e_j - Mt^T v`` (as exact as the QR's where K is well
    conditioned).  (r: (m,), s: (n,) scratch.)"""
    for i in range(n):
        s[i] = W[i, j]
    cholesky.solve_upper(K, s, vj)
    for q in range(m):
        r[q] = 0.0
    r[j] = 1.0
    for i in range(n):
        mi = Mt[i]
        vi = vj[i]
        for q in range(m):
            r[q] -= mi[q] * vi
    for i in range(n):  # s = Mt r; vj += K^-1 s
        mi = Mt[i]
        t = 0.0
        for q in range(m):
            t += mi[q] * r[q]
        s[i] = t
    cholesky.solve(K, s, s)
    for i in range(n):
        vj[i] += s[i]


@njit(cache=True, fastmath=FAST, inline="always")
def _keep_fixed(f, j, b, norms, vj, fixed, value, v):
    """Variable j of frame f is fixed: its ``v_j`` (for A itself: ``A^T v = e_j``) and value ``v_j^T b``."""
    n = vj.shape[0]
    t = 0.0
    for i in range(n):
        v[f, j, i] = vj[i] / norms[j]
        t += vj[i] * b[f, i]
    fixed[f, j] = True
    value[f, j] = t / norms[j]


@njit(cache=True, fastmath=FAST)
def _fixed(A, b, gap, use_cholesky, fixed, value, v, path):
    """Per frame: which variables the equations fix (``fixed``), their values and the vectors
    ``v_j`` with ``A^T v_j = e_j`` (``v[f, j]``).  A frame whose rows are dependent fixes none.
    With ``use_cholesky`` the leverages come from :func:`_cholesky_leverages` wherever its error bound is
    below gap / 4 and no leverage lies within it of the threshold 1 - gap; the QR decides the rest.  ``path[f]``:
    PATH_CHOLESKY or PATH_QR, the way frame f was decided (PATH_NONE: more rows than columns, none fixed)."""
    F, n, m = A.shape
    Mt = np.empty((n, m))
    head = np.empty(n)
    vtv = np.empty(n)
    rinv = np.empty(n)
    w = np.empty(n)
    vj = np.empty(n)
    norms = np.empty(m)
    inv = np.empty(m)
    K = np.empty((n, n))
    W = np.empty((n, m))
    h_all = np.empty(m)
    r_m = np.empty(m)
    s_n = np.empty(n)
    skip = 0  # frames left before the Cholesky path is tried again, after its bound refused a frame
    for f in range(F):
        norms[:] = 0.0
        for i in range(n):  # rows outer: contiguous
            for j in range(m):
                norms[j] += A[f, i, j] * A[f, i, j]
        for j in range(m):
            norms[j] = np.sqrt(norms[j])
            inv[j] = 1.0 / norms[j] if norms[j] > 0.0 else 0.0
        for i in range(n):
            for j in range(m):
                Mt[i, j] = A[f, i, j] * inv[j]
        if n > m:
            continue
        if use_cholesky and skip > 0:
            skip -= 1
        elif use_cholesky:
            err = _cholesky_leverages(Mt, n, m, K, W, h_all, s_n)
            decided = err <= 0.25 * gap
            if not decided:
                # a model whose normalised columns are this ill-conditioned (walk3d: its coupled and residual
                # columns) is so on the next frames too: the QR alone for a while
                skip = CHOLESKY_RETRY_FRAMES
            if decided:
                for j in range(m):
                    if norms[j] > 0.0 and abs((1.0 - h_all[j]) - gap) <= err:
                        decided = False  # a leverage within the error bound of the threshold: the QR decides
            if decided:
                for j in range(m):
                    if not (norms[j] > 0.0 and 1.0 - h_all[j] <= gap):
                        continue
                    _fixed_vector(Mt, n, m, j, K, W, vj, r_m, s_n)
                    _keep_fixed(f, j, b, norms, vj, fixed, value, v)
                path[f] = PATH_CHOLESKY
                continue
        path[f] = PATH_QR
        if not householder(Mt, m, n, head, vtv):
            continue
        for i in range(n):
            rinv[i] = 1.0 / Mt[i, i]
        # W = R^-T A_hat, every column at once, row by row (contiguous): W[:, j] = Q_n[j, :], h_j = |W[:, j]|^2
        for j in range(m):
            h_all[j] = 0.0
        for i in range(n):
            wi = W[i]
            for j in range(m):
                wi[j] = A[f, i, j] * inv[j]
            for q in range(i):
                c = Mt[i, q]
                wq = W[q]
                for j in range(m):
                    wi[j] -= c * wq[j]
            r = rinv[i]
            for j in range(m):
                wi[j] *= r
                h_all[j] += wi[j] * wi[j]
        for j in range(m):
            if not norms[j] > 0.0:
                continue
            if 1.0 - h_all[j] <= gap:
                for i in range(n):
                    w[i] = W[i, j]
                solve_r(Mt, n, w, vj)  # R v = w: A_hat^T v = e_j
                _keep_fixed(f, j, b, norms, vj, fixed, value, v)


@njit(cache=True, fastmath=FAST)
def _reduce(A, b, frames, fixed_idx, keep_idx, value, v, Ar, br):
    """The reduced frames (``frames``: indices into A, b, value and v; row g of Ar and br is frame
    ``frames[g]``, so that a group's frames are never copied out: 8 MB of v a group on walk3d):
    ``Ar = T^T A_K``, ``br = T^T (b - A_D x_D)`` with T (n x (n - k)) the
    orthonormal complement of span(v_j): the last n - k columns of the Householder Q of [v_j]."""
    n = A.shape[1]
    k = fixed_idx.shape[0]
    r = n - k
    Vt = np.empty((k, n))
    head = np.empty(k)
    vtv = np.empty(k)
    T = np.empty((r, n))  # T^T, rows contiguous
    u = np.empty(n)
    kept = keep_idx.shape[0]
    Ak = np.empty((n, kept))
    for g in range(frames.shape[0]):
        f = frames[g]
        for c in range(k):
            for i in range(n):
                Vt[c, i] = v[f, fixed_idx[c], i]
        householder(Vt, n, k, head, vtv)
        for i in range(r):
            T[i, :] = 0.0
            T[i, k + i] = 1.0
            apply_q(Vt, n, k, head, vtv, T[i])
        for i in range(n):
            t = b[f, i]
            for c in range(k):
                t -= A[f, i, fixed_idx[c]] * value[f, fixed_idx[c]]
            u[i] = t
        for q in range(n):  # the kept columns, gathered once into contiguous rows
            for c in range(kept):
                Ak[q, c] = A[f, q, keep_idx[c]]
        for i in range(r):
            t = 0.0
            for q in range(n):
                t += T[i, q] * u[q]
            br[g, i] = t
            row = Ar[g, i]
            row[:] = 0.0
            for q in range(n):
                tq = T[i, q]
                for c in range(kept):
                    row[c] += tq * Ak[q, c]


def fixed_by_equations(A: np.ndarray, b: np.ndarray | None = None, use_cholesky: bool = True,
                       with_paths: bool = False):
    """(fixed (F, m) bool, value (F, m): the fixed variables' values, NaN elsewhere, v (F, m, n))
    for frames A (F, n, m) and b (F, n) (b None: values NaN).  ``use_cholesky`` False: every frame by the QR
    (the reference the Cholesky path is tested against); ``with_paths``: also each frame's PATH_* (F,)."""
    A = writable(A)
    F, n, m = A.shape
    bb = np.zeros((F, n)) if b is None else writable(b)
    fixed = np.zeros((F, m), dtype=np.bool_)
    value = np.full((F, m), np.nan)
    v = np.zeros((F, m, n))
    path = np.zeros(F, dtype=np.int8)
    if F and np.isfinite(A).all():
        _fixed(A, bb, FIXED_LEVERAGE_GAP, bool(use_cholesky), fixed, value, v, path)
    elif F:
        ok = np.isfinite(A).all(axis=(1, 2))
        sub = [writable(x) for x in (A[ok], bb[ok])]
        fo, vo, wo = np.zeros((ok.sum(), m), dtype=np.bool_), np.full((ok.sum(), m), np.nan), np.zeros((ok.sum(), m, n))
        po = np.zeros(ok.sum(), dtype=np.int8)
        _fixed(sub[0], sub[1], FIXED_LEVERAGE_GAP, bool(use_cholesky), fo, vo, wo, po)
        fixed[ok], value[ok], v[ok], path[ok] = fo, vo, wo, po
    if b is None:
        value[:] = np.nan
    return (fixed, value, v, path) if with_paths else (fixed, value, v)


def _groups(fixed: np.ndarray):
    """(pattern, frames) per distinct row of ``fixed`` (one group, without sorting, on a motion
    whose actuators are the same on every frame), in order of first appearance.  Rows are told apart by their
    packed bits (np.unique over rows of booleans sorts them as records: 3.5 ms on walk3d's 301 x 111)."""
    if (fixed == fixed[0]).all():
        return [(fixed[0], slice(None))]
    ids: dict[bytes, int] = {}
    group = np.array([ids.setdefault(row.tobytes(), len(ids)) for row in np.packbits(fixed, axis=1)])
    firsts = np.unique(group, return_index=True)[1]  # each group's first frame
    return [(fixed[firsts[g]], np.flatnonzero(group == g)) for g in range(len(ids))]


def solve_presolved(solve, A, b, lb, ub, start=None):
    """``solve(A, b, lb, ub) -> (sigma (F, m), lam (F, n), iterations (F,), converged (F,))`` on the
    frames with the variables the equations fix taken out (grouped by which are fixed), the answers
    put back together: those variables at their values, their frames' multipliers NaN (they are
    the reduced problem's).  Frames that fix none go to ``solve`` as they are.  ``start`` (F, m): a
    point to start from; ``solve`` then gets its frames' kept columns as a fifth argument."""
    def call(a, b_, lo, hi, frames, cols):
        return solve(a, b_, lo, hi) if start is None else solve(a, b_, lo, hi, start[frames][:, cols])

    F, n, m = A.shape
    fixed, value, v = fixed_by_equations(A, b)
    if not F or not fixed.any():
        return call(A, b, lb, ub, slice(None), slice(None))
    sigma, lam = np.full((F, m), np.nan), np.full((F, n), np.nan)
    iters, conv = np.zeros(F, dtype=np.int64), np.zeros(F, dtype=bool)
    A_c, b_c, value_c, v_c = writable(A), writable(b), writable(value), writable(v)
    for pattern, frames in _groups(fixed):
        lb_g, ub_g = lb[frames], ub[frames]
        if not pattern.any():
            sigma[frames], lam[frames], iters[frames], conv[frames] = call(A[frames], b[frames], lb_g, ub_g, frames,
                                                                         slice(None))
            continue
        fixed_idx, keep_idx = np.flatnonzero(pattern), np.flatnonzero(~pattern)
        k, count = fixed_idx.size, lb_g.shape[0]
        held = value[frames][:, fixed_idx]
        # a fixed value outside its bounds: the frame is infeasible, never claimed
        inside = np.all((held >= lb_g[:, fixed_idx]) & (held <= ub_g[:, fixed_idx]), axis=1)
        out = np.empty((count, m))
        out[:, fixed_idx] = held
        if k == n:  # the equations fix these alone: the others go to their bound nearest 0
            out[:, keep_idx] = np.clip(0.0, lb_g[:, keep_idx], ub_g[:, keep_idx])
            sigma[frames], conv[frames] = out, inside
            continue
        Ar, br = np.empty((count, n - k, keep_idx.size)), np.empty((count, n - k))
        index = np.arange(F)[frames]  # a slice (one group) or the group's frames, as indices
        _reduce(A_c, b_c, index, fixed_idx, keep_idx, value_c, v_c, Ar, br)
        s, _, i_, c_ = call(Ar, br, lb_g[:, keep_idx], ub_g[:, keep_idx], frames, keep_idx)
        out[:, keep_idx] = s
        sigma[frames], iters[frames], conv[frames] = out, i_, c_ & inside
    return sigma, lam, iters, conv


def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels, on a frame that fixes a variable, so that
    this counts as a solver's setup, not as its solve time."""
    import sys

    from solvers.jit_cache import healed

    A = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]])
    b = np.array([[5.0, 2.0]])

    def solve(a, b_, lo, hi):  # any answer of the reduced frames' shapes: only the kernels matter here
        frames, rows, cols = a.shape
        return np.zeros((frames, cols)), np.zeros((frames, rows)), np.zeros(frames, dtype=np.int64), np.ones(
            frames, dtype=bool)

    healed(sys.modules[__name__], lambda: solve_presolved(solve, A, b, np.zeros((1, 3)), np.full((1, 3), np.inf)))
